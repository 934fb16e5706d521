"""A training recipe's identity: which checkpoints are seeds of one experiment.

Two checkpoints share a recipe when their training configs agree on everything but what
differs from seed to seed (the seed; for a fine-tune its start checkpoint and that policy's
collected data). ``eval_closed.over_seeds`` and ``seed_grouping`` pool seeds by it, and
tell two recipes apart by the fields that differ between them.
"""
from __future__ import annotations

import hashlib
import json
from typing import Any


def recipe_identity(train_config: dict[str, Any] | None
                    ) -> tuple[str | None, dict[str, Any] | None]:
    """(an 8-hex-digit hash of the recipe, its non-default fields dotted as
    ``model.memory_gamma``) of a checkpoint's ``train_config``; (None, None) without one.

    A fine-tune stays apart from runs from scratch; extra data sets of a run from scratch
    are part of its recipe (more training scenes). Fields at their default are left out, so
    a field added to TrainConfig later does not split one recipe into two (older
    checkpoints lack it)."""
    if not train_config:
        return None, None
    from experiments.kit.config import to_dict
    from experiments.stages.train import TrainConfig

    train = dict(train_config)
    train.pop("seed", None)
    if train.get("init"):
        train.update(init="(a fine-tune)", extra_data=[])
    defaults = to_dict(TrainConfig())
    train = {k: v for k, v in train.items() if k not in defaults or v != defaults[k]}
    if "model" in train:  # likewise inside the model config
        dm = defaults["model"]
        train["model"] = {k: v for k, v in train["model"].items() if k not in dm or v != dm[k]}
    if not train:
        return None, {}
    digest = hashlib.sha1(json.dumps(train, sort_keys=True, default=str).encode()).hexdigest()
    fields = {**{k: v for k, v in train.items() if k != "model"},
              **{f"model.{k}": v for k, v in train.get("model", {}).items()}}
    return digest[:8], fields
