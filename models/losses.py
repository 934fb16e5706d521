"""Training losses: winner-take-all regression + mode classification, FUMP's distribution loss
against lane-centreline candidate endpoints, the drivable-area loss on the plan's footprints
and the state-predictor loss."""

from __future__ import annotations

import math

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
                      radius: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """FUMP's distribution loss: every candidate endpoint should be near one of the K plan
    endpoints (B, K, 2) -- the plan modes spread over the lanes the ego can reach.
    Distances are divided by the radius, so slow and fast scenes weigh alike. ``weight``
    (B,): each sample's weight (the ego's: 0 where its targets are masked)."""
    d = torch.sqrt(((cand[:, :, None] - endpoints[:, None]) ** 2).sum(-1) + 1e-6)  # (B, C, K)
    dmin = d.amin(-1) / radius[:, None].clamp(min=1.0)
    w = cmask.to(d.dtype)
    per = (dmin * w).sum(-1) / w.sum(-1).clamp(min=1.0)
    has = cmask.any(-1).to(d.dtype)
    if weight is not None:
        has = has * weight
    return (per * has).sum() / global_count(has.sum())


def footprint_corners(poses: torch.Tensor, size: torch.Tensor) -> torch.Tensor:
    """(..., 4, 2) corners of boxes at poses (..., 3) = x, y, yaw with size (..., 2) =
    length, width (broadcast), counter-clockwise from front-left (sim.geometry.box_corners)."""
    half = size / 2
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=poses.dtype, device=poses.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=poses.dtype, device=poses.device)
    lx, ly = half[..., :1] * sx, half[..., 1:2] * sy  # (..., 4)
    c, s = torch.cos(poses[..., 2:3]), torch.sin(poses[..., 2:3])
    return torch.stack((poses[..., :1] + c * lx - s * ly, poses[..., 1:2] + s * lx + c * ly), -1)


def centreline_distance(pts: torch.Tensor, points: torch.Tensor, types: torch.Tensor,
                        mask: torch.Tensor) -> torch.Tensor:
    """Distance [m] of points (B, N, 2) to the lane centrelines of their sample's map
    (points (B, M, P, 4), types (B, M), mask (B, M, P)), all in one frame; +inf where the
    sample has no centreline point.

    The search is without gradient: the nearest centreline vertex, then the distance to the
    nearer of its two segments (on polylines sampled every 1.5 m, the nearest point of the
    map but where two centrelines pass within a spacing of each other), which carries the
    gradient to ``pts``."""
    B, M, P, _ = points.shape
    ok = (mask & (types == CENTERLINE)[..., None]).flatten(1)  # (B, M P)
    xy = points[..., :2].flatten(1, 2)  # (B, M P, 2)
    with torch.no_grad():
        d2 = torch.cdist(pts.detach(), xy)  # (B, N, M P)
        d2.masked_fill_(~ok[:, None], math.inf)
        near, v = d2.min(-1)  # (B, N)
    seg_ok = ok & torch.roll(ok, -1, 1)  # vertices j and j + 1 are real centreline points
    best = torch.full_like(near, math.inf)
    for start in (v - 1, v):  # the segment ending at the vertex, the one starting there
        j = start.clamp(0, M * P - 2)  # = start wherever the segment is valid
        valid = (start >= 0) & (start % P != P - 1) & torch.gather(seg_ok, 1, j)  # one line
        a = torch.gather(xy, 1, j[..., None].expand(-1, -1, 2))
        b = torch.gather(xy, 1, (j + 1)[..., None].expand(-1, -1, 2))
        d = b - a
        rel = pts - a
        t = ((rel * d).sum(-1) / (d * d).sum(-1).clamp(min=1e-9)).clamp(0.0, 1.0)
        dist = torch.sqrt(((rel - t[..., None] * d) ** 2).sum(-1) + 1e-9)
        best = torch.where(valid, torch.minimum(best, dist), best)
    vert = torch.sqrt(((pts - torch.gather(xy, 1, v[..., None].expand(-1, -1, 2))) ** 2).sum(-1)
                      + 1e-9)  # a lone vertex (no segment) keeps its point distance
    best = torch.where(torch.isfinite(best), best, vert)
    return torch.where(torch.isfinite(near), best, torch.full_like(best, math.inf))


def drivable_loss(plan: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor,
                  size: torch.Tensor, points: torch.Tensor, types: torch.Tensor,
                  mask: torch.Tensor, limit: float) -> torch.Tensor:
    """The drivable-area loss on every mode of the ego plan (PLUTO's auxiliary cost, with the
    lane centrelines standing in for the drivable area's distance field).

    plan (B, K, T, 3) and gt (B, T, 3) in the ego frame, valid (B, T), the ego's size (B, 2),
    the sample's map arrays. A footprint corner of a planned pose is pulled back when it lies
    farther from every lane centreline than ``limit`` [m] and than the expert's own corner at
    that step (so no demonstration is ever penalised): the worst corner's excess [m] per
    planned pose, averaged over the modes and valid steps of the samples with a centreline."""
    B, K, T, _ = plan.shape
    corners = footprint_corners(plan, size[:, None, None])  # (B, K, T, 4, 2)
    own = footprint_corners(gt, size[:, None])  # (B, T, 4, 2)
    dist = centreline_distance(torch.cat((corners.reshape(B, -1, 2), own.reshape(B, -1, 2)), 1),
                               points, types, mask)
    d_plan = dist[:, :K * T * 4].reshape(B, K, T, 4)
    d_own = dist[:, K * T * 4:].reshape(B, 1, T, 4)
    has = valid & torch.isfinite(d_own[:, 0]).all(-1)  # (B, T)
    allowed = torch.where(torch.isfinite(d_own), d_own, torch.zeros_like(d_own)).clamp(min=limit)
    excess = torch.relu(d_plan - allowed).amax(-1)  # (B, K, T)
    excess = torch.where(has[:, None], excess, torch.zeros_like(excess))
    return excess.sum() / global_count(has.to(plan.dtype).sum() * K)


STATE_SCALE = (10.0, 2.0, 0.5, 0.5)
"""Ego-state normalisation: speed [m/s], longitudinal accel [m/s^2], yaw rate [rad/s],
steering angle [rad]."""


def state_loss(pred_norm: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
    """Smooth L1 between the predicted (normalised) and the true ego state (B, S)."""
    scale = torch.tensor(STATE_SCALE, dtype=state.dtype, device=state.device)
    return F.smooth_l1_loss(pred_norm, state / scale)

