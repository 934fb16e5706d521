"""Checkpoints: save and load in one place.

A checkpoint is one ``torch.save`` dict: ``format`` (CHECKPOINT_FORMAT), ``model_config``
(a ModelConfig as a dict), ``train_config`` (the recipe as a dict), ``model`` and
``optimizer`` state dicts stored as CPU tensors (so a checkpoint trained on a GPU loads
anywhere), ``step``, ``rows`` (the metrics so far), ``best``, ``best_cl`` and ``pending``
(the training losses of the steps since the last logged row, saved by an interrupted run
so that its resumed loss curve is the uninterrupted one) and ``sample_route``, the route
its training samples were told (sim.routes.ROUTE_MODES; a checkpoint without it was
trained on format-v2 samples, ``expert_lane``: SAMPLE_ROUTE_BEFORE_V3). It is written
atomically (the previous one stays whole until the new one is complete) and read with
``torch.load(weights_only=True)``: nothing is unpickled beyond tensors and plain types.
"""
from __future__ import annotations

import io
import math
import pickle
import zipfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from models.fump import FUMP, build
from sim.files import write_atomic

CHECKPOINT_FORMAT = 1
"""Version of the checkpoint layout."""
SAMPLE_ROUTE_BEFORE_V3 = "expert_lane"
"""The route of the samples that a checkpoint without ``sample_route`` was trained on."""


def on_cpu(obj):
    """A (nested) state dict with every tensor on the CPU."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: on_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(on_cpu(v) for v in obj)
    return obj


def save_checkpoint(path: Path, model: FUMP, opt: torch.optim.Optimizer,
                    train_config: dict[str, Any], step: int, rows: list[dict], best: float,
                    best_cl: float = -math.inf, pending: dict[str, list[float]] | None = None,
                    sample_route: str = "road") -> None:
    """Write a checkpoint atomically (module docstring)."""
    buf = io.BytesIO()
    torch.save({"format": CHECKPOINT_FORMAT, "model_config": model.cfg.to_dict(),
                "train_config": train_config, "model": on_cpu(model.state_dict()),
                "optimizer": on_cpu(opt.state_dict()), "step": step, "rows": rows,
                "best": best, "best_cl": best_cl, "pending": pending or {},
                "sample_route": sample_route}, buf)
    write_atomic(path, buf.getvalue())


def read_checkpoint(path, map_location: str = "cpu") -> dict[str, Any]:
    """The checkpoint's dict, or a one-line ValueError naming the file when it is empty,
    truncated, not a torch file or not a FUMP checkpoint (FileNotFoundError when missing)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint {path} not found")
    if path.stat().st_size == 0:
        raise ValueError(f"{path}: empty file, not a checkpoint")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except (RuntimeError, EOFError, pickle.UnpicklingError, zipfile.BadZipFile,
            ValueError, OSError) as e:
        # torch's own message advises weights_only=False, which this project never does.
        raise ValueError(f"{path}: not a readable checkpoint (truncated, corrupt or not "
                         f"written by fump train; torch.load raised {type(e).__name__})"
                         ) from None
    if not isinstance(ck, dict) or "model_config" not in ck or "model" not in ck:
        raise ValueError(f"{path}: not a FUMP checkpoint (needs model_config and model)")
    if ck.get("format", CHECKPOINT_FORMAT) != CHECKPOINT_FORMAT:
        raise ValueError(f"{path}: checkpoint format {ck.get('format')}, this code reads "
                         f"{CHECKPOINT_FORMAT}")
    return ck


def load_checkpoint(path, map_location: str = "cpu", **overrides: Any) -> tuple[FUMP, dict]:
    """The model of a checkpoint, in eval mode, and its other entries (train_config, step,
    ...; not the weights). ``overrides`` change config fields that do not alter parameters
    (e.g. stp_at_eval)."""
    ck = read_checkpoint(path, map_location)
    model = build(replace(build(ck["model_config"]).cfg, **overrides))
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise ValueError(f"{path}: weights do not fit its {model.cfg.variant} config: "
                         f"{str(e).splitlines()[0]}") from e
    meta = {k: v for k, v in ck.items() if k not in ("model", "optimizer")}
    return model.eval(), meta


def load_model(path, map_location: str = "cpu", **overrides: Any) -> FUMP:
    """:func:`load_checkpoint`'s model alone."""
    return load_checkpoint(path, map_location, **overrides)[0]
