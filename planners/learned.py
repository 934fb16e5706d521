"""A planner from any model checkpoint (models.fump), with mode selection by score and
navigation command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from models.checkpoint import SAMPLE_ROUTE_BEFORE_V3, load_checkpoint
from models.data import to_tensors
from models.device import autocast, resolve_device, to_device
from models.fump import FUMP
from planners.base import PlanContext, Planner, Trajectory
from planners.rules import PDMClosed
from sim.perception import COMMANDS

TURN_YAW = 0.35
"""A plan turns left (right) when its final heading exceeds +TURN_YAW (-TURN_YAW) [rad]."""


def contradicts(plans: np.ndarray, command: np.ndarray) -> np.ndarray:
    """Plans (B, K, T, 3) that turn *against* the command (B,): right under "left", left
    under "right". The command looks 40 m along the route (sim.perception) while a plan
    spans 3 s, so a plan that does not turn yet agrees with any command."""
    yaw = plans[..., -1, 2]
    cmd = np.asarray(command)[:, None]
    return (((cmd == COMMANDS.index("left")) & (yaw < -TURN_YAW))
            | ((cmd == COMMANDS.index("right")) & (yaw > TURN_YAW)))


def select_mode(plans: np.ndarray, scores: np.ndarray, command: np.ndarray | None
                ) -> np.ndarray:
    """Highest-scored plan among the modes that do not contradict the command (all modes
    where every one does). plans (B, K, T, 3), scores (B, K), command (B,) -> (B, T, 3)."""
    s = np.array(scores, dtype=float)
    if command is not None:
        bad = contradicts(plans, command)
        s = np.where(~bad.all(-1, keepdims=True) & bad, -np.inf, s)
    return plans[np.arange(len(plans)), s.argmax(-1)]


class LearnedPlanner(Planner):
    """Runs a trained variant on samples; ``use_command`` turns command-aware selection on.
    ``device`` (models.device: auto, cpu, cuda) is where the model runs; None: a
    checkpoint on the CPU, a model object where it is. The samples go there and the outputs
    come back to the CPU as float32 numpy arrays."""

    train_config: dict | None = None
    """The checkpoint's training recipe (None for a model object)."""
    sample_route: str | None = None
    """The route its training samples were told (sim.routes.ROUTE_MODES; None for a model
    object): the closed loop refuses to drive it with another."""

    def __init__(self, model: FUMP | str | Path, use_command: bool = True,
                 overrides: dict | None = None, device: str | None = None,
                 name: str | None = None, oracle: bool = False):
        """``overrides``: model config fields that leave the weights alone (stp_at_eval);
        ``name``: the display name (default: the variant, ``+oracle`` when ``oracle``, the
        refinement given the true ego state)."""
        if device is not None:
            self.device = resolve_device(device)
        elif isinstance(model, (str, Path)):
            self.device = torch.device("cpu")
        else:
            self.device = next(model.parameters()).device
        if isinstance(model, (str, Path)):
            model, meta = load_checkpoint(model, **(overrides or {}))
            self.train_config = dict(meta.get("train_config", {}))
            self.sample_route = str(meta.get("sample_route", SAMPLE_ROUTE_BEFORE_V3))
            # What the closed loop pools seeds by (experiments.stages.recipes) reads this.
            self.seed = self.train_config.get("seed")
        self.model = model.eval().to(self.device)
        self.use_command = use_command
        self.name = name or self.model.cfg.variant + ("+oracle" if oracle else "")
        self.dt = float(self.model.cfg.step)

    @torch.no_grad()
    def outputs(self, samples: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch = to_device(to_tensors(samples), self.device)
        with autocast(self.device):
            out = self.model(batch)
        return {k: (v.float() if v.is_floating_point() else v).cpu().numpy()
                for k, v in out.items()}

    def plan_with_outputs(self, samples: dict[str, np.ndarray]
                          ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        out = self.outputs(samples)
        plans = select_mode(out["plan"], out["plan_scores"],
                            np.asarray(samples["command"]) if self.use_command else None)
        return plans, out

    def plan_batch(self, samples: dict[str, np.ndarray]) -> np.ndarray:
        return self.plan_with_outputs(samples)[0]


class ScoredLearnedPlanner(Planner):
    """A learned planner's modes, the executed one chosen by the PDM score (drivable area,
    collisions and TTC against the others at constant velocity, route progress, comfort;
    planners.rules) instead of the model's own score; ties go to the model's score. The
    hybrid of learned proposals and rule-based scoring (closed loop only)."""

    needs_context = True

    def __init__(self, learned: LearnedPlanner, name: str | None = None) -> None:
        self.learned, self.scorer = learned, PDMClosed(all_lanes=True)  # progress: own lane
        self.name, self.seed, self.dt = name or f"{learned.name}+pdm", learned.seed, learned.dt
        self.train_config, self.sample_route = learned.train_config, learned.sample_route

    def reset(self) -> None:
        self.scorer.reset()

    def plan(self, sample, context: PlanContext | None = None) -> Trajectory:
        out = self.learned.outputs({k: np.asarray(v)[None] for k, v in sample.items()})
        modes, own = out["plan"][0], out["plan_scores"][0]
        pdm = self.scorer.score_plans(sample, modes, self.dt, context)
        rank = np.argsort(np.argsort(own)) / max(len(own), 1)  # in [0, 1): ties only
        return Trajectory(modes[int(np.argmax(pdm + 1e-3 * rank))], self.dt)
