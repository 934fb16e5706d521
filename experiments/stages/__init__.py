"""The stages of a study, each a command: demonstration data (``generate``, ``data_tools``),
training (``train``, ``recipes``, ``selection``), open- and closed-loop evaluation
(``eval_open``, ``open_metrics``, ``long_tail``, ``eval_closed``) and the single-purpose tools
(``demo``, ``sysid``, ``probe``)."""
