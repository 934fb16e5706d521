"""``fump probe``: how a learned planner's plan answers a disturbance of the ego (anchoring).

Two probes on real validation samples, each against the plan of the undisturbed sample:

* **lateral shift**: the ego moved ``shift`` m to the left (the scene re-expressed around it,
  models.augment.move_ego). The *restoring fraction* at t is the share of the shift the plan
  has removed by then: 1 - (lateral offset of the shifted plan from the original plan at t,
  in the original plan's frame at t) / shift. 1: back on the undisturbed path; 0: the offset
  is kept (a plan that ignores the road).
* **yaw-rate bump**: ``yaw_rate`` rad/s added to the ego's measured yaw rate. Reported as the
  displacement of the plan's end, and as a share of the kinematic extrapolation of the bump
  (0.5 v w t^2: 1 means the plan copies the state forward, 0 that it ignores it).

Both use the planner's own mode selection (models -> planners.learned), as closed loop does.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from experiments.kit.config import write_json
from experiments.kit.tables import header
from models.augment import move_ego
from models.data import to_tensors
from planners.learned import LearnedPlanner
from sim.files import write_atomic
from sim.shards import DatasetReader


@dataclass(frozen=True)
class ProbeConfig:
    checkpoints: tuple[str, ...] = ()
    """Model checkpoints (fump train's best.pt / last.pt)."""
    data: str = "data/demos-seed0-n200"
    """Dataset folder (its val split is probed)."""
    samples: int = 256
    """Validation samples probed (the first ones of the split)."""
    shift: float = 0.5
    """Lateral shift of the ego [m]."""
    yaw_rate: float = 0.05
    """Yaw-rate bump [rad/s]."""
    device: str = "cpu"
    """Where the model runs: auto (CUDA where a GPU is visible, else the CPU), cpu or cuda
    (bf16 autocast; models.device)."""


def _plans(planner: LearnedPlanner, batch: dict[str, torch.Tensor]) -> np.ndarray:
    samples = {k: v.numpy() for k, v in batch.items()}
    return planner.plan_batch(samples)


def probe(planner: LearnedPlanner, batch: dict[str, torch.Tensor], shift: float = 0.5,
          yaw_rate: float = 0.05, step: float = 0.5) -> dict[str, object]:
    """Restoring fraction per future step and the yaw-rate response (module docstring)."""
    B = batch["agent_hist"].shape[0]
    base = _plans(planner, batch)  # (B, T, 3)
    moved = move_ego(batch, torch.full((B,), shift), torch.zeros(B))
    back = _plans(planner, moved)
    back[..., 1] += shift  # P is a pure translation by (0, shift): back to the original frame
    n = np.stack([-np.sin(base[..., 2]), np.cos(base[..., 2])], -1)
    lateral = ((back[..., :2] - base[..., :2]) * n).sum(-1)  # (B, T)
    restoring = 1.0 - lateral / shift
    bumped = dict(batch)
    st = batch["ego_state"].clone()
    st[:, 2] += yaw_rate
    bumped["ego_state"] = st
    end = _plans(planner, bumped)[:, -1, :2]
    moved_end = np.linalg.norm(end - base[:, -1, :2], axis=1)
    T = base.shape[1]
    kin = 0.5 * batch["ego_state"][:, 0].numpy() * yaw_rate * (T * step) ** 2
    return {"restoring_fraction": np.median(restoring, 0).tolist(),
            "restoring_mean": restoring.mean(0).tolist(),
            "yaw_rate_end_shift": float(np.median(moved_end)),
            "yaw_rate_share_of_kinematic": float(np.median(moved_end / np.maximum(kin, 1e-3))),
            "samples": int(B)}


def run_probe(cfg: ProbeConfig, out: Path) -> dict:
    if not cfg.checkpoints:
        raise ValueError("probe: give at least one checkpoint")
    reader = DatasetReader(cfg.data, "val")
    if len(reader) == 0:
        raise ValueError(f"{cfg.data}: the validation split has no samples")
    idx = range(min(cfg.samples, len(reader)))
    batch = to_tensors({k: np.stack([reader[i][k] for i in idx]) for k in reader[0]})
    res = {}
    for ck in cfg.checkpoints:
        planner = LearnedPlanner(ck, device=cfg.device)
        with torch.no_grad():
            res[ck] = probe(planner, batch, cfg.shift, cfg.yaw_rate) | {
                "variant": planner.name}
    out = Path(out)
    write_json(out / "probe.json", {"config": cfg.__dict__, "results": res})
    write_atomic(out / "probe.md", markdown(res, cfg))
    return res


def markdown(res: dict, cfg: ProbeConfig) -> str:
    lines = [f"Lateral-response probe ({cfg.shift} m shift, {cfg.yaw_rate} rad/s yaw-rate bump, "
             f"median over samples)", "",
             *header("checkpoint", "variant", "restoring 1 s", "2 s", "3 s",
                     "yaw-rate bump: end moved [m]", "share of kinematic")]
    for ck, r in res.items():
        rf = r["restoring_fraction"]
        lines.append(f"| {ck} | {r['variant']} | {rf[1]:.2f} | {rf[3]:.2f} | {rf[-1]:.2f} | "
                     f"{r['yaw_rate_end_shift']:.2f} | {r['yaw_rate_share_of_kinematic']:.2f} |")
    return "\n".join(lines) + "\n"
