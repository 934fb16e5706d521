"""Element encoders: agent histories and map polylines -> one feature per element.

With ``local=True`` (the invariant path) every element is encoded in its *own* frame: an
agent's history relative to its current pose, a polyline's points relative to its middle
point and direction. The element poses are returned beside the features; relations between
elements are then built from relative quantities only (models.geometry), so nothing the
model computes depends on the frame the sample is written in. With ``local=False`` the
raw ego-frame coordinates go in (the UMP / ego-only baselines, as in SparseDrive).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from models.attention import mlp
from models.geometry import relative_heading, to_local, unit, unrotate

POS_SCALE_LOCAL = 20.0
"""Positions inside an element's own frame are divided by this [m]."""
POS_SCALE_EGO = 50.0
"""Ego-frame positions (non-invariant baselines) are divided by this [m]."""
VEL_SCALE = 10.0
"""Velocities are divided by this [m/s]."""


@dataclass
class Elements:
    """Scene elements (agents first, then map polylines) with their poses in the sample frame.

    h (B, N, D) features; pos (B, N, 2) [m]; cs (B, N, 2) heading (cos, sin); vel (B, N, 2)
    [m/s] (zero for map elements); mask (B, N) True for real elements; n_agents = A.
    """

    h: torch.Tensor
    pos: torch.Tensor
    cs: torch.Tensor
    vel: torch.Tensor
    mask: torch.Tensor
    n_agents: int


def agent_poses(hist: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Current pose and velocity of every agent from ``agent_hist`` (B, A, H, 7): the last
    valid history step (the current one for every agent the sampler keeps)."""
    valid = hist[..., 6] > 0.5  # (B, A, H)
    H = hist.shape[-2]
    idx = torch.where(valid, torch.arange(H, device=hist.device), -1).amax(-1).clamp(min=0)
    cur = torch.gather(hist, 2, idx[..., None, None].expand(*idx.shape, 1, 7)).squeeze(2)
    return cur[..., :2], unit(cur[..., 2:4]), cur[..., 4:6]


def polyline_poses(points: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Pose of every polyline (B, M, P, 4): its middle valid point and the direction there."""
    n = mask.sum(-1)
    mid = ((n - 1).clamp(min=0) // 2)[..., None, None].expand(*n.shape, 1, 4)
    p = torch.gather(points, 2, mid).squeeze(2)
    return p[..., :2], unit(p[..., 2:4])


LANE_DIM = 6
"""Lane-relative features per agent (:func:`lane_features`)."""


def lane_features(frenet: torch.Tensor, lead: torch.Tensor) -> torch.Tensor:
    """(..., 6) scaled lane-relative features of agents: lateral offset and heading error to
    the lane (sample v2 ``agent_frenet``) and the lead's gap and relative speed
    (``agent_lead``), each with its valid flag. Frame-free scalars: invariant."""
    return torch.cat((frenet[..., :1] / 2.0, frenet[..., 1:2] * 2.0, frenet[..., 2:3],
                      lead[..., :1] / 20.0, lead[..., 1:2] / 5.0, lead[..., 2:3]), -1)


class AgentEncoder(nn.Module):
    """Agent history (H steps), size, class and lane-relative features -> (B, A, D)."""

    def __init__(self, d: int, H: int, n_classes: int, local: bool):
        super().__init__()
        self.local = local
        self.net = mlp(H * 7 + 2 + LANE_DIM, 2 * d, d, layers=3)
        self.cls = nn.Embedding(n_classes, d)

    def forward(self, hist: torch.Tensor, size: torch.Tensor, cls: torch.Tensor,
                pos: torch.Tensor, cs: torch.Tensor, lane: torch.Tensor) -> torch.Tensor:
        valid = hist[..., 6:7]  # (B, A, H, 1)
        if self.local:
            p = to_local(hist[..., :2], pos[:, :, None], cs[:, :, None]) / POS_SCALE_LOCAL
            head = relative_heading(cs[:, :, None], unit(hist[..., 2:4]))
            v = unrotate(hist[..., 4:6], cs[:, :, None]) / VEL_SCALE
        else:
            p, head, v = hist[..., :2] / POS_SCALE_EGO, hist[..., 2:4], hist[..., 4:6] / VEL_SCALE
        x = torch.cat((p, head, v, valid), -1) * valid  # (B, A, H, 7)
        x = torch.cat((x.flatten(2), size / 5.0, lane), -1)  # (B, A, H * C + 2 + LANE_DIM)
        return self.net(x) + self.cls(cls.clamp(0, self.cls.num_embeddings - 1))


class MapEncoder(nn.Module):
    """Polyline points (P) with their speeds, type and route flag -> (B, M, D), PointNet
    style (per-point MLP, max-pool)."""

    def __init__(self, d: int, n_types: int, local: bool, n_route_flags: int = 3):
        super().__init__()
        self.local = local
        self.point = mlp(7, d, d)
        self.out = mlp(d, d, d)
        self.type_emb = nn.Embedding(n_types, d)
        self.route_emb = nn.Embedding(n_route_flags, d)

    def forward(self, points: torch.Tensor, mask: torch.Tensor, types: torch.Tensor,
                pos: torch.Tensor, cs: torch.Tensor, speed: torch.Tensor,
                route: torch.Tensor) -> torch.Tensor:
        if self.local:
            p = to_local(points[..., :2], pos[:, :, None], cs[:, :, None]) / POS_SCALE_LOCAL
            d = unrotate(points[..., 2:4], cs[:, :, None])
        else:
            p, d = points[..., :2] / POS_SCALE_EGO, points[..., 2:4]
        m = mask[..., None].to(points.dtype)
        f = self.point(torch.cat((p, d, m, speed / VEL_SCALE), -1))  # (B, M, P, D)
        f = f.masked_fill(~mask[..., None], -1e4).amax(2)
        f = torch.where(mask.any(-1, keepdim=True), f, torch.zeros_like(f))
        return (self.out(f) + self.type_emb(types.clamp(0, self.type_emb.num_embeddings - 1))
                + self.route_emb(route.clamp(0, self.route_emb.num_embeddings - 1)))


ROUTE_CTX_DIM = 7
"""Route speed context of the ego (:func:`route_context`)."""


def route_context(route_speed: torch.Tensor, route_mask: torch.Tensor, spacing: float
                  ) -> torch.Tensor:
    """(B, 7) the speed limit at the ego and 10, 20, 40 m ahead along the route, and the
    lowest curvature-limited speed within 0-20, 20-40 and 0-60 m, all / VEL_SCALE (zero
    where the route has no such point)."""
    R = route_speed.shape[1]
    sp = route_speed * route_mask[..., None]
    at = [min(int(round(m / spacing)), R - 1) for m in (0.0, 10.0, 20.0, 40.0)]
    limits = sp[:, at, 0]
    big = torch.full_like(sp[..., 1], 1e3)
    curv = torch.where(route_mask, sp[..., 1], big)
    wins = []
    for lo, hi in ((0.0, 20.0), (20.0, 40.0), (0.0, 60.0)):
        a, b = int(lo / spacing), max(min(int(hi / spacing), R), int(lo / spacing) + 1)
        m = curv[:, a:b].amin(1)
        wins.append(torch.where(m < 1e3, m, torch.zeros_like(m)))
    return torch.cat((limits, torch.stack(wins, 1)), -1) / VEL_SCALE
