"""``docs/cli.md``, the reference of every ``fump`` command, written from the parser itself.

``python -m experiments.cli_reference`` rewrites it (``make docs``); ``tests/test_docs.py``
fails when the committed file differs from what the parser prints, so the reference cannot
drift from ``--help``."""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from experiments.cli import build_parser
from experiments.kit.tables import header

DOC = Path(__file__).resolve().parents[1] / "docs" / "cli.md"
WIDTH = 96
"""The help text's line width (argparse reads ``COLUMNS``; fixed so the file is stable)."""

INTRO = """\
# The `fump` command line

Every command of the `fump` entry point with its `--help`, as the parser prints it (this
file is written by `python -m experiments.cli_reference`, and a test checks it against
the parser). Every command reads a frozen config dataclass: `--config file.toml` and
`--set section.field=value` set any field; the named flags are shortcuts for common fields
(their help and default come from the field's docstring and annotation). A bad value or
an unknown field is one line naming it, exit 2. Flags left at `None` take the config's
value.
"""


def _subparsers(parser: argparse.ArgumentParser) -> argparse._SubParsersAction:
    return next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    return dict(_subparsers(parser).choices)


def reference() -> str:
    """The Markdown of docs/cli.md."""
    old = os.environ.get("COLUMNS")
    os.environ["COLUMNS"] = str(WIDTH)
    try:
        parser = build_parser()
        subs = _subcommands(parser)
        lines = [INTRO, *header("command", "what it does")]
        helps = {a.dest: a.help for a in _subparsers(parser)._choices_actions}
        lines += [f"| [`fump {n}`](#fump-{n}) | {helps.get(n, '')} |" for n in subs]
        for name, sp in subs.items():
            lines += ["", f"## fump {name}", "", "```text", sp.format_help().rstrip(), "```"]
    finally:
        if old is None:
            os.environ.pop("COLUMNS", None)
        else:
            os.environ["COLUMNS"] = old
    return "\n".join(lines) + "\n"


def main() -> int:
    DOC.parent.mkdir(exist_ok=True)
    tmp = DOC.with_suffix(".md.tmp")
    tmp.write_text(reference())
    tmp.replace(DOC)
    print(f"wrote {DOC.relative_to(Path.cwd()) if DOC.is_relative_to(Path.cwd()) else DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
