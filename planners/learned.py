"""A planner from any model checkpoint (models.fump), with mode selection by score and
navigation command."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from models.data import to_tensors
from models.fump import FUMP, load_model
from planners.base import Planner
from sim.perception import COMMANDS

TURN_YAW = 0.35
"""A plan turns left (right) when its final heading exceeds +TURN_YAW (-TURN_YAW) [rad]."""


def command_of(plans: np.ndarray) -> np.ndarray:
    """The command (index into COMMANDS) each plan (..., T, 3) agrees with, by final yaw."""
    yaw = plans[..., -1, 2]
    left, right = COMMANDS.index("left"), COMMANDS.index("right")
    return np.where(yaw > TURN_YAW, left, np.where(yaw < -TURN_YAW, right,
                                                   COMMANDS.index("straight")))


def select_mode(plans: np.ndarray, scores: np.ndarray, command: np.ndarray | None
                ) -> np.ndarray:
    """Highest-scored plan among the modes that agree with the command (all modes where none
    agrees). plans (B, K, T, 3), scores (B, K), command (B,) -> (B, T, 3)."""
    s = np.array(scores, dtype=float)
    if command is not None:
        agree = command_of(plans) == np.asarray(command)[:, None]
        s = np.where(agree.any(-1, keepdims=True) & ~agree, -np.inf, s)
    return plans[np.arange(len(plans)), s.argmax(-1)]


class LearnedPlanner(Planner):
    """Runs a trained variant on samples; ``use_command`` turns command-aware selection on."""

    def __init__(self, model: FUMP | str | Path, use_command: bool = True):
        self.model = load_model(model) if isinstance(model, (str, Path)) else model.eval()
        self.use_command = use_command
        self.name = self.model.cfg.variant

    @torch.no_grad()
    def outputs(self, samples: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        batch = to_tensors(samples)
        return {k: v.numpy() for k, v in self.model(batch).items()}

    def plan_batch(self, samples: dict[str, np.ndarray]) -> np.ndarray:
        out = self.outputs(samples)
        return select_mode(out["plan"], out["plan_scores"],
                           np.asarray(samples["command"]) if self.use_command else None)
