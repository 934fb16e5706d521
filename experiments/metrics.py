"""Open-loop metrics (METRICS.md): planning L2 and motion minADE / minFDE / miss rate.

One implementation scores every model and planner. Arrays are numpy; trajectories are
(N, T, >=2) at 0.5 s steps in the sample's ego frame.
"""

from __future__ import annotations

import numpy as np

HORIZONS = (1.0, 2.0, 3.0)
"""Horizons [s] of the L2 table."""
MISS_THRESHOLD = 2.0
"""Miss rate: minFDE above this [m]."""


def plan_l2(plan: np.ndarray, gt: np.ndarray, valid: np.ndarray, step: float = 0.5
            ) -> dict[str, float]:
    """L2 of planned vs expert ego positions. ``l2_{t}s`` is the mean of the per-step errors
    up to t (steps 1 .. t / step), averaged over samples; ``l2_avg`` the mean over 1, 2, 3 s;
    ``l2_at_{t}s`` the error exactly at t (UniAD's variant). Samples without a complete
    ground-truth future are skipped; ``n`` counts the samples used, ``skipped`` the rest."""
    plan, gt, valid = np.asarray(plan), np.asarray(gt), np.asarray(valid, bool)
    full = valid.all(-1)
    err = np.linalg.norm(plan[full, :, :2] - gt[full, :, :2], axis=-1)  # (n, T)
    out: dict[str, float] = {"n": int(full.sum()), "skipped": int((~full).sum())}
    if not full.any():
        return out
    for t in HORIZONS:
        k = int(round(t / step))
        if k > err.shape[1]:
            continue
        out[f"l2_{t:g}s"] = float(err[:, :k].mean())
        out[f"l2_at_{t:g}s"] = float(err[:, k - 1].mean())
    keys = [f"l2_{t:g}s" for t in HORIZONS if f"l2_{t:g}s" in out]
    out["l2_avg"] = float(np.mean([out[k] for k in keys]))
    return out


def motion_metrics(motion: np.ndarray, gt: np.ndarray, valid: np.ndarray) -> dict[str, float]:
    """minADE over all trajectories with a valid step, minFDE and miss rate over those with a
    complete future. motion (N, K, T, >=2), gt (N, T, >=2), valid (N, T)."""
    motion, gt, valid = np.asarray(motion), np.asarray(gt), np.asarray(valid, bool)
    any_ = valid.any(-1)
    d = np.linalg.norm(motion[..., :2] - gt[:, None, :, :2], axis=-1)  # (N, K, T)
    v = valid[:, None].astype(float)
    ade = (d * v).sum(-1) / np.maximum(v.sum(-1), 1.0)
    out: dict[str, float] = {"n_agents": int(any_.sum())}
    if any_.any():
        out["min_ade"] = float(ade[any_].min(-1).mean())
    full = valid.all(-1)
    if full.any():
        fde = d[full, :, -1].min(-1)
        out["min_fde"] = float(fde.mean())
        out["miss_rate"] = float((fde > MISS_THRESHOLD).mean())
    return out
