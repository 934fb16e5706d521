"""The closed-loop scene splits: which families a split drives, the seed of each test scene,
and which root seeds are dev (the scenes every choice is made on) and which is the sealed test
root (run by ``fump protocol`` alone)."""
from __future__ import annotations

import tomllib

import numpy as np

from experiments.kit.config import CONFIG_DIR
from sim.scenarios import ADVERSARIAL, FAMILIES, FAMILY_NAMES, LONG_TAIL, MUST_ACT

SPLITS = {
    "held_out": tuple(sorted(f for f in FAMILIES if f not in ADVERSARIAL)),
    "long_tail": LONG_TAIL,
    "adversarial": ADVERSARIAL,
    "must_act": MUST_ACT,
}
"""The closed-loop test splits, from the scenario catalogue (sim.scenarios.register)."""


def in_split(r: dict, split: str) -> bool:
    """Whether an episode record belongs to a split: the long_tail split by the record's
    OPTICS flag where it has one (a run with tail_data), every split else by its family."""
    if split == "long_tail" and "long_tail" in r:
        return bool(r["long_tail"])
    return r["family"] in SPLITS[split]


def scene_seed(root: int, family: str, k: int) -> int:
    """Seed of the k-th test scene of a family (disjoint from dataset scene seeds)."""
    fam = FAMILY_NAMES.index(family)
    return int(np.random.SeedSequence([int(root), 104729, fam, int(k)]
                                      ).generate_state(1, np.uint64)[0])


DEV_SEEDS = (7000,)
"""Root seeds of the closed-loop scenes that chose checkpoints, recipes and sweeps."""


def sealed_test_seeds() -> tuple[int, ...]:
    """The test roots of every protocol file (experiments/configs/protocol*.toml: final-v1's
    protocol.toml, protocol-v2.toml, ...): their scenes are run by ``fump protocol`` alone."""
    return tuple(sorted(int(tomllib.loads(p.read_text())["test_seed"])
                        for p in CONFIG_DIR.glob("protocol*.toml")))


def scene_split(seed: int) -> str:
    """The split a root seed's scenes belong to: dev, test (a sealed protocol root) or
    other (scenes no choice was made on, outside the protocols)."""
    if seed in DEV_SEEDS:
        return "dev"
    return "test" if seed in sealed_test_seeds() else "other"
