"""The closed-loop runtime: one episode (``closed_loop``: planner -> tracker -> MuJoCo among
reactive experts), the same loop behind Gymnasium and PettingZoo (``env``), and the local /
Ray task runner that spreads scenes and shards over workers (``tasks``)."""
