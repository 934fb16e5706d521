"""Frames and relative quantities in torch, for the invariant (ECSA) path.

An element's *pose* is its position ``pos`` (..., 2) and heading as a unit vector ``cs``
(..., 2) = (cos yaw, sin yaw), both in the sample's ego frame. Every relation between two
elements is built from quantities of the sender expressed in the receiver's frame, so it
does not change when the whole scene is moved rigidly; signed angles keep left and right
apart (traffic is chiral). Distances are ``sqrt(r^2 + eps)``: no NaN gradient when two
elements coincide.
"""

from __future__ import annotations

import torch

EPS = 1e-6
"""Added under square roots of squared distances [m^2]."""
REL_DIM = 9
"""Length of :func:`relative_features`."""


def rotate(v: torch.Tensor, cs: torch.Tensor) -> torch.Tensor:
    """Rotate vectors ``v`` (..., 2) by the headings ``cs`` (..., 2) (local -> outer frame)."""
    c, s = cs[..., 0], cs[..., 1]
    return torch.stack((c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]), -1)


def unrotate(v: torch.Tensor, cs: torch.Tensor) -> torch.Tensor:
    """Express vectors ``v`` (..., 2) in the frames of headings ``cs`` (outer -> local)."""
    c, s = cs[..., 0], cs[..., 1]
    return torch.stack((c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]), -1)


def to_local(p: torch.Tensor, pos: torch.Tensor, cs: torch.Tensor) -> torch.Tensor:
    """Points ``p`` (..., 2) in the frames of the poses (pos, cs), broadcast."""
    return unrotate(p - pos, cs)


def from_local(p: torch.Tensor, pos: torch.Tensor, cs: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`to_local`."""
    return rotate(p, cs) + pos


def unit(v: torch.Tensor) -> torch.Tensor:
    """``v`` / |v|; a (near) zero vector, as in padding, becomes (1, 0)."""
    n = torch.sqrt((v * v).sum(-1, keepdim=True) + EPS)
    e = torch.zeros_like(v)
    e[..., 0] = 1.0
    return torch.where(n > 1e-2, v / n, e)


def relative_heading(cs_i: torch.Tensor, cs_j: torch.Tensor) -> torch.Tensor:
    """(cos, sin) of yaw_j - yaw_i."""
    c = cs_i[..., 0] * cs_j[..., 0] + cs_i[..., 1] * cs_j[..., 1]
    s = cs_i[..., 0] * cs_j[..., 1] - cs_i[..., 1] * cs_j[..., 0]
    return torch.stack((c, s), -1)


def relative_features(pos_i: torch.Tensor, cs_i: torch.Tensor, vel_i: torch.Tensor,
                      pos_j: torch.Tensor, cs_j: torch.Tensor, vel_j: torch.Tensor,
                      scale: float = 30.0) -> torch.Tensor:
    """Invariant description of sender j seen from receiver i, broadcast over the leading
    dimensions: (distance, cos and sin of the bearing of j in i's frame, relative position
    in i's frame, cos and sin of the relative heading, relative velocity in i's frame), with
    lengths divided by ``scale`` [m] and velocities by 10 m/s.  Returns (..., REL_DIM)."""
    d = unrotate(pos_j - pos_i, cs_i)  # (..., 2) j in i's frame [m]
    dist = torch.sqrt((d * d).sum(-1, keepdim=True) + EPS)
    bearing = d / dist
    dv = unrotate(vel_j - vel_i, cs_i) / 10.0
    head = relative_heading(cs_i, cs_j)
    return torch.cat((dist / scale, bearing, d / scale, head, dv), -1)


def along_route(raw: torch.Tensor, ref: torch.Tensor, spacing: float) -> torch.Tensor:
    """Route-relative trajectories -> poses (PLUTO / PDM-style anchoring).

    raw (B, K, T, 3): arclength s [m] from the ego's foot point, lateral offset d [m] (left +)
    and heading residual [rad] along a reference line ref (B, R, 4) (x, y, cos, sin every
    ``spacing`` m, sample v2 ``route_ref``). Returns (B, K, T, 3) x, y, yaw in ref's frame;
    linear between the line's points (so differentiable in s), extrapolated past its ends.
    """
    B, K, T, _ = raw.shape
    R = ref.shape[1]
    f = raw[..., 0] / spacing
    # A non-finite s (a diverged model) reads row 0 and stays non-finite in the output (a
    # non-finite plan, which the planner declares a failure) instead of indexing garbage.
    i = torch.nan_to_num(f.detach(), nan=0.0).floor().clamp(0, R - 2)
    w = (f - i)[..., None]  # outside [0, 1] past the ends: linear extrapolation
    idx = i.long().reshape(B, K * T, 1).expand(-1, -1, 4)  # one reference row per (mode, step)
    p0 = torch.gather(ref, 1, idx).reshape(B, K, T, 4)  # the points before and after s
    p1 = torch.gather(ref, 1, idx + 1).reshape(B, K, T, 4)
    pos = p0[..., :2] + w * (p1[..., :2] - p0[..., :2])
    wc = w.clamp(0.0, 1.0)
    dirv = unit(p0[..., 2:] + wc * (p1[..., 2:] - p0[..., 2:]))
    normal = torch.stack((-dirv[..., 1], dirv[..., 0]), -1)
    xy = pos + raw[..., 1:2] * normal
    yaw = torch.atan2(dirv[..., 1], dirv[..., 0]) + raw[..., 2]
    return torch.cat((xy, torch.atan2(torch.sin(yaw), torch.cos(yaw))[..., None]), -1)
