"""Training losses: winner-take-all regression + mode classification, FUMP's distribution loss
against lane-centreline candidate endpoints, and the state-predictor loss."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from models.geometry import to_local, unrotate
from models.parallel import global_count

CLS_TAU = 0.2
"""Temperature [m] of the soft mode-classification targets softmax(-error / tau)."""
CENTERLINE = 0
"""``map_type`` of lane centrelines (sim.roads.MapType.CENTERLINE)."""


def wrap(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def mode_errors(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean displacement of every mode over the valid steps: pred (..., K, T, >=2),
    gt (..., T, >=2), valid (..., T) -> (..., K) [m] (zero where nothing is valid)."""
    d = torch.sqrt(((pred[..., :2] - gt[..., None, :, :2]) ** 2).sum(-1) + 1e-9)  # (..., K, T)
    v = valid[..., None, :].to(pred.dtype)
    return (d * v).sum(-1) / v.sum(-1).clamp(min=1.0)


def wta_loss(pred: torch.Tensor, scores: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
             weight: torch.Tensor) -> dict[str, torch.Tensor]:
    """Winner-take-all over K modes for every trajectory with ``weight`` > 0.

    pred (..., K, T, 3), scores (..., K), gt (..., T, 3), valid (..., T), weight (...).
    The best mode (lowest mean displacement) is regressed (smooth L1 on x, y and the wrapped
    yaw error, over valid steps) and classified (cross-entropy of the scores). Returns
    ``reg``, ``cls`` (weighted means), ``ade`` (..., the best mode's error) and ``best``.
    """
    err = mode_errors(pred, gt, valid)  # (..., K)
    best = err.detach().argmin(-1)
    has = (valid.any(-1).to(pred.dtype) * weight)
    sel = torch.gather(pred, -3, best[..., None, None, None].expand(*best.shape, 1,
                                                                     *pred.shape[-2:])).squeeze(-3)
    v = valid.to(pred.dtype)
    xy = F.smooth_l1_loss(sel[..., :2], gt[..., :2], reduction="none").sum(-1)
    yaw = F.smooth_l1_loss(wrap(sel[..., 2] - gt[..., 2]), torch.zeros_like(gt[..., 2]),
                           reduction="none")
    reg = ((xy + yaw) * v).sum(-1) / v.sum(-1).clamp(min=1.0)
    # Soft targets: modes nearly as good as the winner share the probability, so the
    # classification target does not flip between near-equal modes from step to step.
    target = torch.softmax(-err.detach() / CLS_TAU, -1)
    ce = -(target * torch.log_softmax(scores, -1)).sum(-1)
    n = global_count(has.sum())  # the whole batch's count under DDP (models.parallel)
    ade = torch.gather(err, -1, best[..., None]).squeeze(-1)
    return {"reg": (reg * has).sum() / n, "cls": (ce * has).sum() / n, "ade": ade, "best": best}


def candidate_endpoints(points: torch.Tensor, types: torch.Tensor, mask: torch.Tensor,
                        pos: torch.Tensor, cs: torch.Tensor, radius: torch.Tensor
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Where the semicircle of ``radius`` (B,) ahead of the ego (pose pos, cs (B, 2)) meets
    the lane centrelines running away from the ego (oncoming lanes are left out).

    points (B, M, P, 4), types (B, M), mask (B, M, P). Returns candidates (B, C, 2) in the
    ego's frame and their mask (B, C), C = 2 M (P - 1) (two roots per segment)."""
    p = to_local(points[..., :2], pos[:, None, None], cs[:, None, None])  # (B, M, P, 2)
    dirs = unrotate(points[..., 2:4], cs[:, None, None])
    a, b = p[:, :, :-1], p[:, :, 1:]
    seg_ok = mask[:, :, :-1] & mask[:, :, 1:] & (types == CENTERLINE)[..., None]
    d = b - a
    r = radius[:, None, None]
    qa = (d * d).sum(-1).clamp(min=1e-9)
    qb = 2.0 * (a * d).sum(-1)
    qc = (a * a).sum(-1) - r * r
    disc = qb * qb - 4 * qa * qc
    sq = torch.sqrt(disc.clamp(min=0.0))
    t = torch.stack(((-qb - sq) / (2 * qa), (-qb + sq) / (2 * qa)), -1)  # (B, M, P-1, 2)
    pt = a[..., None, :] + t[..., None] * d[..., None, :]  # (B, M, P-1, 2, 2)
    # Lane direction must point away from the ego (dot with the radial direction > 0).
    radial = pt / r[..., None, None].clamp(min=1e-3)
    away = (dirs[:, :, :-1, None] * radial).sum(-1) > 0
    ok = (seg_ok[..., None] & (disc[..., None] >= 0) & (t >= 0) & (t <= 1) & (pt[..., 0] >= 0)
          & away & (radius[:, None, None, None] > 1.0))
    B = points.shape[0]
    return pt.reshape(B, -1, 2), ok.reshape(B, -1)  # (B, M (P-1) 2, 2), (B, M (P-1) 2)


def distribution_loss(endpoints: torch.Tensor, cand: torch.Tensor, cmask: torch.Tensor,
                      radius: torch.Tensor) -> torch.Tensor:
    """FUMP's distribution loss: every candidate endpoint should be near one of the K plan
    endpoints (B, K, 2) -- the plan modes spread over the lanes the ego can reach.
    Distances are divided by the radius, so slow and fast scenes weigh alike."""
    d = torch.sqrt(((cand[:, :, None] - endpoints[:, None]) ** 2).sum(-1) + 1e-6)  # (B, C, K)
    dmin = d.amin(-1) / radius[:, None].clamp(min=1.0)
    w = cmask.to(d.dtype)
    per = (dmin * w).sum(-1) / w.sum(-1).clamp(min=1.0)
    has = cmask.any(-1).to(d.dtype)
    return (per * has).sum() / global_count(has.sum())


STATE_SCALE = (10.0, 2.0, 0.5, 0.5)
"""Ego-state normalisation: speed [m/s], longitudinal accel [m/s^2], yaw rate [rad/s],
steering angle [rad]."""


def state_loss(pred_norm: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Smooth L1 between the predicted (normalised) and the true ego state (B, S)."""
    scale = torch.tensor(STATE_SCALE, dtype=state.dtype, device=state.device)
    return F.smooth_l1_loss(pred_norm, state / scale)

