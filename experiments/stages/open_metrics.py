"""Open-loop metrics (docs/metrics.md): planning L2 and motion minADE / minFDE / miss rate.

One implementation scores every model and planner. Arrays are numpy; trajectories are
(N, T, >=2) at 0.5 s steps in the sample's ego frame.
"""

from __future__ import annotations

import math

import numpy as np

from sim.geometry import box_corners, boxes_overlap

HORIZONS = (1.0, 2.0, 3.0)
"""Horizons [s] of the L2 table."""
MISS_THRESHOLD = 2.0
"""Miss rate: minFDE above this [m]."""


def horizon_table(per_step: np.ndarray, name: str, step: float) -> dict[str, float]:
    """``{name}_{t}s``: the mean of the per-step values (T,) up to t, for t in HORIZONS;
    ``{name}_at_{t}s``: the value at t; ``{name}_avg``: the mean of the ``{name}_{t}s``."""
    out: dict[str, float] = {}
    for t in HORIZONS:
        k = int(round(t / step))
        if k <= per_step.shape[0]:
            out[f"{name}_{t:g}s"] = float(per_step[:k].mean())
            out[f"{name}_at_{t:g}s"] = float(per_step[k - 1])
    out[f"{name}_avg"] = float(np.mean([out[f"{name}_{t:g}s"] for t in HORIZONS
                                        if f"{name}_{t:g}s" in out]))
    return out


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
    if full.any():
        out.update(horizon_table(err.mean(0), "l2", step))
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


def plan_collisions(plan: np.ndarray, gt_ego: np.ndarray, ego_size: np.ndarray,
                    agents_fut: np.ndarray, agents_valid: np.ndarray, agents_size: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per-step collisions of the planned ego box with the other agents' ground-truth boxes.

    plan, gt_ego (N, T, 3); ego_size (N, 2); agents_fut (N, A, T, 3), agents_valid (N, A, T),
    agents_size (N, A, 2) -- the other agents only. Returns (collide (N, T), counted (N, T)):
    a step counts only where the expert's own box does not collide there (docs/metrics.md)."""
    L, W = ego_size[:, None, None, 0], ego_size[:, None, None, 1]
    al, aw = agents_size[:, :, None, 0], agents_size[:, :, None, 1]
    theirs = box_corners(agents_fut[..., :2], agents_fut[..., 2], al, aw)  # (N, A, T, 4, 2)

    def hits(traj):
        mine = box_corners(traj[:, None, :, :2], traj[:, None, :, 2], L, W)
        return (boxes_overlap(mine, theirs) & agents_valid).any(1)  # (N, T)

    return hits(plan), ~hits(gt_ego)


def collision_rates(collide: np.ndarray, counted: np.ndarray, valid: np.ndarray,
                    step: float = 0.5) -> dict[str, float]:
    """Collision rate [%] at 1, 2, 3 s: cumulative average of the per-step rates up to t
    (``col_{t}s``, avg ``col_avg``) and the rate exactly at t (``col_at_{t}s``), over
    samples with a complete ground-truth future."""
    full = np.asarray(valid, bool).all(-1)
    c, k = collide[full], counted[full]
    per_step = (c & k).sum(0) / np.maximum(k.sum(0), 1)  # (T,)
    return horizon_table(per_step * 100, "col", step) if full.any() else {}


def cegr(acc: float, acc_base: float, d_ego: int, d_agent: int) -> float:
    """CEGR [%] for a lower-is-better metric (L2, collision): the relative *reduction* from
    the ego-only baseline, weighted by the share of other-vehicle demonstrations."""
    if acc_base <= 0:
        raise ValueError(f"CEGR needs a positive baseline metric, got {acc_base}")
    return (acc_base - acc) / acc_base * (1.0 - d_ego / (d_ego + d_agent)) * 100.0


def rce(clean: float, noisy: float, higher_is_better: bool = True) -> float:
    """Relative corruption error [%] (docs/metrics.md, Robustness): the relative degradation from
    the clean to the noisy metric, positive when the noise made it worse."""
    if not (math.isfinite(clean) and math.isfinite(noisy)) or clean == 0:
        raise ValueError(f"RCE needs finite metrics and a non-zero clean one, got {clean}, "
                         f"{noisy}")
    drop = clean - noisy if higher_is_better else noisy - clean
    return drop / abs(clean) * 100.0


def rce_interval(clean, noisy_levels, higher_is_better: bool = True, n_boot: int = 2000,
                 seed: int = 0) -> dict:
    """RCE per severity and its mean over the severities, each with a 95 % paired bootstrap
    interval: the same scenes (or samples) -- index i of ``clean`` (n,) and of each array
    of ``noisy_levels`` (L, n) -- are resampled together. Pairs with a non-finite value
    anywhere are left out. Returns {"levels": [[rce, lo, hi], ...], "mean": [rce, lo, hi],
    "n": pairs}; nan where the clean mean is 0 or no pair is left."""
    c = np.asarray(clean, float)
    v = np.asarray(noisy_levels, float).reshape(-1, c.size)
    keep = np.isfinite(c) & np.isfinite(v).all(0)
    c, v = c[keep], v[:, keep]
    nan3 = [math.nan] * 3
    if c.size == 0 or c.mean() == 0:
        return {"levels": [nan3] * len(v), "mean": nan3, "n": int(c.size)}
    sign = 1.0 if higher_is_better else -1.0

    def stat(cm, vm):  # (B,), (L, B) -> (L + 1, B): per severity, then their mean
        r = sign * (cm - vm) / np.abs(cm) * 100.0
        return np.concatenate([r, r.mean(0, keepdims=True)])

    point = stat(c.mean(keepdims=True), v.mean(1, keepdims=True))[:, 0]
    idx = np.random.default_rng(seed).integers(0, c.size, (n_boot, c.size))
    cm = c[idx].mean(1)
    ok = cm != 0
    boot = stat(cm[ok], v[:, idx[ok]].mean(2))
    lo, hi = np.percentile(boot, [2.5, 97.5], axis=1)
    rows = [[float(a), float(b), float(d)] for a, b, d in zip(point, lo, hi, strict=True)]
    return {"levels": rows[:-1], "mean": rows[-1], "n": int(c.size)}


def t_interval(values) -> tuple[float, float]:
    """Mean and 95 % Student-t half-width of per-seed means (docs/metrics.md, Statistics); the
    half-width is nan for a single value."""
    from scipy.stats import t as student

    v = np.asarray(values, float)
    if v.size == 0:
        raise ValueError("t_interval of no values")
    if v.size == 1:
        return float(v[0]), math.nan
    return float(v.mean()), float(student.ppf(0.975, v.size - 1) * v.std(ddof=1)
                                  / math.sqrt(v.size))


def bounded_yerr(means, halves, lo: float = 0.0, hi: float = 1.0) -> tuple[np.ndarray, bool]:
    """Error bars (matplotlib's (2, N) ``yerr``) of symmetric half-widths cut where they pass
    a metric's range [lo, hi] (a t-interval over three seeds of a success rate of 0.9 passes
    1), and whether any was cut; a missing half-width (nan) draws no bar."""
    m = np.asarray(means, float)
    h = np.nan_to_num(np.asarray(halves, float), nan=0.0)
    below = np.clip(np.minimum(h, m - lo), 0.0, None)
    above = np.clip(np.minimum(h, hi - m), 0.0, None)
    ok = np.isfinite(m)
    cut = bool(np.any(ok & ((below < h) | (above < h))))
    return np.where(ok, [below, above], 0.0), cut
