"""Recovery augmentation for closed loop (ChauffeurNet-style ego perturbation).

A planner trained only on expert samples never sees the ego off the expert's path, so in
closed loop small tracking errors grow (it extrapolates its own heading and yaw rate). This
moves the ego of a sample to a perturbed pose P = (0, dy, dpsi) in its frame and asks the
plan to return to the expert's path over the horizon:

- the ego's history moves rigidly with P, so in the new ego frame it is unchanged;
- every other coordinate (other agents' histories and futures, map polylines, the route's
  reference line) is re-expressed in the frame of P, and the ego's lane-relative offset and
  heading error (sample v2 ``agent_frenet``) grow by dy and dpsi (exact where the lane is
  straight and the ego parallel to it, to first order elsewhere);
- the ego's future target blends from "continue as before" (the expert future seen from
  P) to the expert's own path, with a smoothstep weight reaching 1 at ``recover`` s.

Applied per sample with probability ``p``; ``dy`` and ``dpsi`` uniform in +-``offset``
[m] and +-``yaw`` [rad]. Everything is array-wise over the batch.
"""

from __future__ import annotations

import torch

from models.parallel import Generator, rand


def _rot(v: torch.Tensor, c: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Rotate (..., 2) vectors by per-sample angles (cos c, sin s broadcast over ...)."""
    return torch.stack((c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]), -1)


def perturb_ego(batch: dict[str, torch.Tensor], generator: Generator, p: float = 0.5,
                offset: float = 1.0, yaw: float = 0.1, recover: float = 1.5,
                step: float = 0.5) -> dict[str, torch.Tensor]:
    """A copy of ``batch`` with the ego of some samples perturbed (see the module doc)."""
    B = batch["agent_hist"].shape[0]
    dev = batch["agent_hist"].device
    on = rand(generator, B, device=dev) < p
    dy = (rand(generator, B, device=dev) * 2 - 1) * offset * on
    dpsi = (rand(generator, B, device=dev) * 2 - 1) * yaw * on
    if not bool(on.any()):
        return batch
    return move_ego(batch, dy, dpsi, recover, step)


def move_ego(batch: dict[str, torch.Tensor], dy: torch.Tensor, dpsi: torch.Tensor,
             recover: float = 1.5, step: float = 0.5) -> dict[str, torch.Tensor]:
    """A copy of ``batch`` with each sample's ego moved to P = (0, dy, dpsi) of its frame,
    dy (B,) [m] and dpsi (B,) [rad] (the module doc; also the lateral-response probe)."""
    B = batch["agent_hist"].shape[0]
    out = dict(batch)
    c, s = torch.cos(-dpsi), torch.sin(-dpsi)  # the inverse rotation of P
    shift = torch.stack((torch.zeros_like(dy), dy), -1)

    def to_p(pts: torch.Tensor, dims: int) -> torch.Tensor:
        """Points (B, ..., 2) into P's frame."""
        view = (B,) + (1,) * dims
        # Per-sample shift (B, 2) and angle (B,) broadcast over pts' middle axes.
        return _rot(pts - shift.view(*view, 2), c.view(view), s.view(view))

    def dirs_p(v: torch.Tensor, dims: int) -> torch.Tensor:
        view = (B,) + (1,) * dims
        return _rot(v, c.view(view), s.view(view))

    hist = batch["agent_hist"].clone()
    hm = hist[..., 6:7] > 0.5
    others = torch.ones_like(hist[..., :1], dtype=torch.bool)
    others[:, 0] = False  # the ego's history is unchanged in P's frame
    keep = ~(hm & others)
    hist[..., 0:2] = torch.where(keep, hist[..., 0:2], to_p(hist[..., 0:2], 2))
    hist[..., 2:4] = torch.where(keep, hist[..., 2:4], dirs_p(hist[..., 2:4], 2))
    hist[..., 4:6] = torch.where(keep, hist[..., 4:6], dirs_p(hist[..., 4:6], 2))
    out["agent_hist"] = hist

    fut = batch["agent_fut"].clone()
    fm = batch["agent_fut_valid"][..., None]
    moved_xy = to_p(fut[..., :2], 2)
    moved_yaw = fut[..., 2] - dpsi.view(B, 1, 1)  # (B, A, T): per sample, every agent, step
    T = fut.shape[2]
    t = torch.arange(1, T + 1, dtype=fut.dtype, device=fut.device) * step
    x = torch.clamp(t / recover, 0.0, 1.0)
    w = (x * x * (3 - 2 * x)).view(1, T, 1)  # 0 -> 1: from "as before" to the expert path
    ego_xy = w * moved_xy[:, 0] + (1 - w) * fut[:, 0, :, :2]
    ego_yaw = w[..., 0] * moved_yaw[:, 0] + (1 - w[..., 0]) * fut[:, 0, :, 2]
    new_xy = moved_xy.clone()
    new_xy[:, 0] = ego_xy
    new_yaw = moved_yaw.clone()
    new_yaw[:, 0] = ego_yaw
    new_yaw = torch.atan2(torch.sin(new_yaw), torch.cos(new_yaw))
    fut = torch.where(fm, torch.cat((new_xy, new_yaw[..., None]), -1), fut)
    out["agent_fut"] = fut

    poly = batch["map_polylines"].clone()
    pm = batch["map_mask"][..., None]
    poly[..., 0:2] = torch.where(pm, to_p(poly[..., 0:2], 2), poly[..., 0:2])
    poly[..., 2:4] = torch.where(pm, dirs_p(poly[..., 2:4], 2), poly[..., 2:4])
    out["map_polylines"] = poly
    if "route_ref" in batch:
        route = batch["route_ref"].clone()
        route[..., 0:2] = to_p(route[..., 0:2], 1)
        route[..., 2:4] = dirs_p(route[..., 2:4], 1)
        out["route_ref"] = route
    if "agent_frenet" in batch:
        fr = batch["agent_frenet"].clone()
        ok = fr[:, 0, 2] > 0.5
        fr[:, 0, 0] = torch.where(ok, fr[:, 0, 0] + dy, fr[:, 0, 0])
        fr[:, 0, 1] = torch.where(ok, fr[:, 0, 1] + dpsi, fr[:, 0, 1])
        out["agent_frenet"] = fr
    return out
