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
