"""Planar geometry shared by the simulator, the perception code and the metrics (numpy)."""

from __future__ import annotations

import math

import numpy as np


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Wrap angles to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def to_frame(points: np.ndarray, origin: np.ndarray, yaw: float | np.ndarray) -> np.ndarray:
    """Express world points (..., 2) in the frame at ``origin`` (2,) with heading ``yaw``."""
    c, s = np.cos(yaw), np.sin(yaw)
    d = np.asarray(points, dtype=float) - origin
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_frame(points: np.ndarray, origin: np.ndarray, yaw: float | np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_frame`."""
    c, s = np.cos(yaw), np.sin(yaw)
    p = np.asarray(points, dtype=float)
    return np.stack([c * p[..., 0] - s * p[..., 1], s * p[..., 0] + c * p[..., 1]], -1) + origin


def box_corners(xy: np.ndarray, yaw: np.ndarray, length: np.ndarray,
                width: np.ndarray) -> np.ndarray:
    """(..., 4, 2) corners of oriented boxes, counter-clockwise from front-left.

    Args:
        xy: (..., 2) centres; yaw: (...); length, width: broadcastable to (...).
    """
    yaw = np.asarray(yaw, dtype=float)
    hl = np.broadcast_to(np.asarray(length, dtype=float) / 2, yaw.shape)
    hw = np.broadcast_to(np.asarray(width, dtype=float) / 2, yaw.shape)
    local = np.stack([np.stack([hl, hw], -1), np.stack([-hl, hw], -1),
                      np.stack([-hl, -hw], -1), np.stack([hl, -hw], -1)], -2)  # (..., 4, 2)
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y], -1) + np.asarray(xy, dtype=float)[..., None, :]


def boxes_overlap(corners_a: np.ndarray, corners_b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quadrilaterals, broadcast over leading dims.

    Args:
        corners_a, corners_b: (..., 4, 2) corners in order (as from :func:`box_corners`).

    Returns:
        (...) bool, True where the two boxes overlap (touching counts as no overlap).
    """
    a, b = np.broadcast_arrays(np.asarray(corners_a, float), np.asarray(corners_b, float))
    # Bounding circles first: only pairs whose circles meet get the full test.
    ca, cb = a.mean(-2), b.mean(-2)
    ra = np.sqrt(((a - ca[..., None, :]) ** 2).sum(-1).max(-1))
    rb = np.sqrt(((b - cb[..., None, :]) ** 2).sum(-1).max(-1))
    near = ((ca - cb) ** 2).sum(-1) < (ra + rb) ** 2
    out = np.zeros(near.shape, bool)
    if near.any():
        out[near] = _separating_axes(a[near], b[near])
    return out


def _separating_axes(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(K,) overlap of quadrilaterals a, b (K, 4, 2) by the separating-axis theorem."""
    edges = np.concatenate([np.roll(a, -1, -2) - a, np.roll(b, -1, -2) - b], -2)  # (K, 8, 2)
    axes = np.stack([-edges[..., 1], edges[..., 0]], -1)  # (K, 8, 2) edge normals
    pa = np.einsum("kad,kcd->kac", axes, a)  # (K, 8, 4)
    pb = np.einsum("kad,kcd->kac", axes, b)
    separated = (pa.max(-1) <= pb.min(-1)) | (pb.max(-1) <= pa.min(-1))
    return ~np.any(separated, axis=-1)


def polyline_arclength(points: np.ndarray) -> np.ndarray:
    """(P,) cumulative arclength of a (P, 2) polyline, starting at 0."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(seg)])


def _nearest_segment(line: np.ndarray, q: np.ndarray, dist_mask: np.ndarray | None = None):
    """For points q (n, 2): index k of the nearest segment of ``line`` (P, 2) (segments
    where ``dist_mask`` (n, P - 1) is False are skipped), the position t on it, the offsets
    rel (n, P - 1, 2), segment vectors d, squared lengths L2, and whether one was found."""
    a, d = line[:-1], np.diff(line, axis=0)
    L2 = np.maximum((d * d).sum(-1), 1e-12)
    rel = q[:, None] - a[None]
    t = np.clip((rel * d[None]).sum(-1) / L2, 0.0, 1.0)
    off = rel - t[..., None] * d[None]
    dist = (off * off).sum(-1)
    if dist_mask is not None:
        dist = np.where(dist_mask, dist, np.inf)
    k = np.argmin(dist, axis=1)
    r = np.arange(len(q))
    return k, t[r, k], rel[r, k], d[k], L2[k], np.isfinite(dist[r, k])


def _frenet(k, t, rel, d, L2, s_line):
    seg = d / np.sqrt(L2)[:, None]
    s = s_line[k] + t * np.sqrt(L2)
    lat = seg[:, 0] * rel[:, 1] - seg[:, 1] * rel[:, 0]  # cross product: left +
    return s, lat


def polyline_project(line: np.ndarray, q: np.ndarray, s_line: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Arclength and signed lateral offset (left +) of points q (..., 2) at their nearest
    point on a polyline (P, 2); ``s_line`` (P,) the vertices' arclengths (from 0 when None)."""
    s_line = polyline_arclength(line) if s_line is None else s_line
    shape = q.shape[:-1]
    k, t, rel, d, L2, _ = _nearest_segment(line, q.reshape(-1, 2))
    s, lat = _frenet(k, t, rel, d, L2, s_line)
    return s.reshape(shape), lat.reshape(shape)


def project_gated(xy: np.ndarray, s_line: np.ndarray, heading: np.ndarray, q: np.ndarray,
                  q_yaw: np.ndarray, gate: float = math.radians(60)
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`polyline_project` of points q (n, 2) with headings q_yaw (n,) among the
    segments whose heading (``heading`` (V - 1,)) is within ``gate`` of the point's own (a
    route that passes close to itself, as a U-turn's does, is then never read backwards).
    Returns arclength, lateral offset, heading error (q_yaw - segment) and ok (False where no
    segment agrees)."""
    herr = wrap_angle(q_yaw[:, None] - heading[None])  # (n, V-1)
    k, t, rel, d, L2, ok = _nearest_segment(xy, q, np.abs(herr) < gate)
    s, lat = _frenet(k, t, rel, d, L2, s_line)
    return s, lat, herr[np.arange(len(q)), k], ok


def point_curvature(points: np.ndarray) -> np.ndarray:
    """(n,) unsigned three-point curvature [1/m] at the vertices of a polyline (n, 2); end
    points take their neighbour's (zeros for fewer than three points)."""
    n = len(points)
    kappa = np.zeros(n)
    if n >= 3:
        a, b, c = points[:-2], points[1:-1], points[2:]
        ab, bc, ca = (np.linalg.norm(b - a, axis=1), np.linalg.norm(c - b, axis=1),
                      np.linalg.norm(a - c, axis=1))
        cross = np.abs((b - a)[:, 0] * (c - a)[:, 1] - (b - a)[:, 1] * (c - a)[:, 0])
        kappa[1:-1] = 2 * cross / np.maximum(ab * bc * ca, 1e-12)
        kappa[0], kappa[-1] = kappa[1], kappa[-2]
    return kappa


def resample_polyline(points: np.ndarray, spacing: float) -> np.ndarray:
    """Resample a polyline uniformly by arclength, keeping both end points exactly.

    The spacing is the largest value <= ``spacing`` that divides the length evenly.
    """
    s = polyline_arclength(points)
    n = max(int(np.ceil(s[-1] / spacing)), 1)
    targets = np.linspace(0.0, s[-1], n + 1)
    out = np.stack([np.interp(targets, s, points[:, 0]), np.interp(targets, s, points[:, 1])], 1)
    out[0], out[-1] = points[0], points[-1]
    return out
