"""Synthetic samples in the docs/design.md format, for tests and benchmarks (no simulator needed).

Every vehicle moves at constant speed and yaw rate (CTRV), so its future follows from its
history and a model can fit it; the map is a set of straight and curved polylines. The
arrays have the dataset's shapes and dtypes (after ``models.data.to_tensors``).
"""

from __future__ import annotations

import numpy as np
import torch


def _ctrv(x, y, yaw, v, w, t):
    """Poses at times t (..., n) of vehicles at (x, y, yaw) with speed v and yaw rate w."""
    yaw_t = yaw[..., None] + w[..., None] * t
    small = np.abs(w[..., None]) < 1e-4
    ws = np.where(small, 1.0, w[..., None])
    dx = np.where(small, v[..., None] * t * np.cos(yaw[..., None]),
                  v[..., None] / ws * (np.sin(yaw_t) - np.sin(yaw[..., None])))
    dy = np.where(small, v[..., None] * t * np.sin(yaw[..., None]),
                  -v[..., None] / ws * (np.cos(yaw_t) - np.cos(yaw[..., None])))
    return x[..., None] + dx, y[..., None] + dy, yaw_t


def synthetic_batch(batch: int = 4, agents: int = 16, polylines: int = 64, points: int = 11,
                    history: int = 5, future: int = 6, step: float = 0.5, seed: int = 0,
                    min_agents: int | None = None) -> dict[str, torch.Tensor]:
    """A batch of ``batch`` random scenes with ``agents`` slots (a random number of them,
    at least ``min_agents``, real) and ``polylines`` map pieces of ``points`` points."""
    rng = np.random.default_rng(seed)
    B, A, M, P, H, T = batch, agents, polylines, points, history, future
    lo = A // 2 if min_agents is None else min_agents
    n_real = rng.integers(max(lo, 1), A + 1, size=B)
    n_real[:] = np.maximum(n_real, 1)
    mask = np.arange(A)[None] < n_real[:, None]
    # World poses at the current time; the ego is re-expressed at the origin afterwards.
    x = rng.uniform(-40, 40, (B, A))
    y = rng.uniform(-40, 40, (B, A))
    yaw = rng.uniform(-np.pi, np.pi, (B, A))
    v = rng.uniform(0.0, 14.0, (B, A))
    w = rng.uniform(-0.35, 0.35, (B, A)) * (rng.random((B, A)) < 0.5)
    x[:, 0], y[:, 0] = rng.uniform(-5, 5, B), rng.uniform(-5, 5, B)
    yaw[:, 0] = rng.uniform(-3, 3, B)
    v[:, 0] = rng.uniform(2.0, 14.0, B)
    t_hist = (np.arange(H) - (H - 1)) * step
    t_fut = np.arange(1, T + 1) * step
    hx, hy, hyaw = _ctrv(x, y, yaw, v, w, t_hist)  # (B, A, H)
    fx, fy, fyaw = _ctrv(x, y, yaw, v, w, t_fut)
    ego = np.stack((x[:, 0], y[:, 0], yaw[:, 0]), -1)

    def ego_frame(px, py, pyaw):  # world (B, A, n) -> each scene's ego frame
        c, s = np.cos(ego[:, 2])[:, None, None], np.sin(ego[:, 2])[:, None, None]
        dx, dy = px - ego[:, 0, None, None], py - ego[:, 1, None, None]
        dyaw = pyaw - ego[:, 2, None, None]
        yaw_l = np.arctan2(np.sin(dyaw), np.cos(dyaw))
        return c * dx + s * dy, -s * dx + c * dy, yaw_l

    lx, ly, lyaw = ego_frame(hx, hy, hyaw)
    hist = np.stack((lx, ly, np.cos(lyaw), np.sin(lyaw), v[..., None] * np.cos(lyaw),
                     v[..., None] * np.sin(lyaw), np.ones_like(lx)), -1).astype(np.float32)
    fut = np.stack(ego_frame(fx, fy, fyaw), -1).astype(np.float32)
    # Some agents appear late (missing early history) or leave early (truncated future).
    late = rng.random((B, A)) < 0.2
    late[:, 0] = False
    hist[late, : rng.integers(1, H), 6] = 0.0
    fut_valid = np.ones((B, A, T), bool)
    cut = rng.random((B, A)) < 0.2
    cut[:, 0] = False
    fut_valid[cut, rng.integers(1, T):] = False
    hist[..., :6] *= hist[..., 6:7]
    hist[~mask] = 0.0
    fut[~mask] = 0.0
    fut_valid &= mask[..., None]
    fut[~fut_valid] = 0.0

    # Map: polylines around the ego, straight or curved, in the ego frame.
    n_poly = rng.integers(M // 2, M + 1, size=B)
    pmask_line = np.arange(M)[None] < n_poly[:, None]
    px0, py0 = rng.uniform(-50, 50, (B, M)), rng.uniform(-50, 50, (B, M))
    pyaw0 = rng.uniform(-np.pi, np.pi, (B, M))
    kappa = rng.uniform(-0.03, 0.03, (B, M)) * (rng.random((B, M)) < 0.4)
    s = np.arange(P) * 1.5
    pyaw = pyaw0[..., None] + kappa[..., None] * s
    # Exact integral of a constant-curvature arc (straight where kappa = 0).
    ks = np.where(np.abs(kappa) < 1e-6, 1.0, kappa)[..., None]
    px = np.where(np.abs(kappa[..., None]) < 1e-6, px0[..., None] + s * np.cos(pyaw0[..., None]),
                  px0[..., None] + (np.sin(pyaw) - np.sin(pyaw0[..., None])) / ks)
    py = np.where(np.abs(kappa[..., None]) < 1e-6, py0[..., None] + s * np.sin(pyaw0[..., None]),
                  py0[..., None] - (np.cos(pyaw) - np.cos(pyaw0[..., None])) / ks)
    poly = np.stack((px, py, np.cos(pyaw), np.sin(pyaw)), -1).astype(np.float32)
    pmask = np.repeat(pmask_line[..., None], P, -1)
    short = rng.random((B, M)) < 0.2
    pmask[short, rng.integers(2, P):] = False
    poly[~pmask] = 0.0
    ptype = rng.integers(0, 4, (B, M))
    ptype[~pmask_line] = 0

    # v2 arrays: lane-relative offsets, leads, map speeds and route flags drawn at random;
    # the route reference line is the ego's own CTRV arc (its future path, extended).
    frenet = np.stack((rng.normal(0, 0.3, (B, A)), rng.normal(0, 0.05, (B, A)),
                       np.ones((B, A))), -1)
    lead = np.stack((rng.uniform(2, 60, (B, A)), rng.normal(0, 2, (B, A)),
                     (rng.random((B, A)) < 0.6).astype(float)), -1)
    lead[..., :2] *= lead[..., 2:]
    frenet[~mask], lead[~mask] = 0.0, 0.0
    mspeed = np.repeat(rng.uniform(5, 15, (B, M, 1, 1)), P, 2).repeat(2, -1)
    mspeed[~pmask] = 0.0
    mroute = np.where(pmask_line, rng.integers(0, 3, (B, M)), 0)
    R = 64
    kr = w[:, 0] / np.maximum(v[:, 0], 0.5)  # curvature of the ego's arc
    sr = np.arange(R) * 1.5
    kk = np.where(np.abs(kr) < 1e-6, 1.0, kr)[:, None]
    straight = (np.abs(kr) < 1e-6)[:, None]
    rx = np.where(straight, sr, np.sin(kk * sr) / kk)
    ry = np.where(straight, 0.0, (1 - np.cos(kk * sr)) / kk)
    ryaw = np.where(straight, 0.0, kk * sr)
    route = np.stack((rx, ry, np.cos(ryaw), np.sin(ryaw)), -1).astype(np.float32)
    rspeed = np.repeat(np.maximum(v[:, :1, None], 5.0), R, 1).repeat(2, -1)

    speed = v[:, 0]
    steer = np.arctan(2.8 * w[:, 0] / np.maximum(speed, 0.5))
    ego_state = np.stack((speed, np.zeros(B), w[:, 0], steer), -1).astype(np.float32)
    agent_state = np.stack((v, np.zeros((B, A)), w, np.arctan(2.8 * w / np.maximum(v, 0.5))), -1)
    agent_state[~mask] = 0.0
    command = np.where(w[:, 0] > 0.1, 0, np.where(w[:, 0] < -0.1, 2, 1))
    size = np.where(mask[..., None], np.array([4.5, 1.9]), 0.0)
    cls = np.where(mask, rng.integers(0, 3, (B, A)), 0)
    return {
        "agent_hist": torch.as_tensor(hist),
        "agent_size": torch.as_tensor(size, dtype=torch.float32),
        "agent_class": torch.as_tensor(cls, dtype=torch.int64),
        "agent_fut": torch.as_tensor(fut),
        "agent_fut_valid": torch.as_tensor(fut_valid),
        "agent_mask": torch.as_tensor(mask),
        "map_polylines": torch.as_tensor(poly),
        "map_type": torch.as_tensor(ptype, dtype=torch.int64),
        "map_mask": torch.as_tensor(pmask),
        "ego_state": torch.as_tensor(ego_state),
        "command": torch.as_tensor(command, dtype=torch.int64),
        "agent_state": torch.as_tensor(agent_state, dtype=torch.float32),
        "agent_frenet": torch.as_tensor(frenet, dtype=torch.float32),
        "agent_lead": torch.as_tensor(lead, dtype=torch.float32),
        "map_speed": torch.as_tensor(mspeed, dtype=torch.float32),
        "map_route": torch.as_tensor(mroute, dtype=torch.int64),
        "route_ref": torch.as_tensor(route),
        "route_speed": torch.as_tensor(rspeed, dtype=torch.float32),
        "route_mask": torch.ones(B, R, dtype=torch.bool),
    }


def transform_batch(batch: dict[str, torch.Tensor], angle: float, shift: tuple[float, float],
                    mirror: bool = False) -> dict[str, torch.Tensor]:
    """The same scenes moved rigidly (rotation by ``angle`` then translation by ``shift``),
    or mirrored across the x axis (y -> -y), in every coordinate the model reads."""
    c, s = np.cos(angle), np.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=torch.float32)
    if mirror:
        R = torch.tensor([[1.0, 0.0], [0.0, -1.0]])
    t = torch.tensor(shift, dtype=torch.float32)
    out = dict(batch)

    def pts(v, m):
        return torch.where(m[..., None], v @ R.T + t, v)

    def dirs(v, m):
        return torch.where(m[..., None], v @ R.T, v)

    hist = batch["agent_hist"].clone()
    hm = hist[..., 6] > 0.5
    hist[..., 0:2] = pts(hist[..., 0:2], hm)
    hist[..., 2:4] = dirs(hist[..., 2:4], hm)
    hist[..., 4:6] = dirs(hist[..., 4:6], hm)
    out["agent_hist"] = hist
    fut = batch["agent_fut"].clone()
    fm = batch["agent_fut_valid"]
    fut[..., :2] = pts(fut[..., :2], fm)
    yaw = fut[..., 2]
    moved = -yaw if mirror else yaw + angle
    fut[..., 2] = torch.where(fm, torch.atan2(torch.sin(moved), torch.cos(moved)), yaw)
    out["agent_fut"] = fut
    poly = batch["map_polylines"].clone()
    pm = batch["map_mask"]
    poly[..., 0:2] = pts(poly[..., 0:2], pm)
    poly[..., 2:4] = dirs(poly[..., 2:4], pm)
    out["map_polylines"] = poly
    if "route_ref" in batch:
        route = batch["route_ref"].clone()
        rm = batch["route_mask"] | True  # extended points move with the scene too
        route[..., 0:2] = pts(route[..., 0:2], rm)
        route[..., 2:4] = dirs(route[..., 2:4], rm)
        out["route_ref"] = route
    if mirror:
        if "agent_frenet" in batch:
            fr = batch["agent_frenet"].clone()
            fr[..., :2] = -fr[..., :2]  # lateral offset and heading error change sign
            out["agent_frenet"] = fr
        st = batch["ego_state"].clone()
        st[:, 2:] = -st[:, 2:]  # yaw rate and steering change sign
        out["ego_state"] = st
        cmd = batch["command"].clone()
        out["command"] = torch.where(cmd == 0, 2, torch.where(cmd == 2, 0, cmd))
    return out
