"""The closed-loop runtime: one episode (``loop``: planner -> tracker -> MuJoCo among reactive
experts), the same loop behind Gymnasium, dm_env and PettingZoo (``env``), the local / Ray task
runner that spreads scenes and shards over workers (``tasks``), the scene splits and seeds
(``splits``) and the top-down animation (``animate``)."""
