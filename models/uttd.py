"""UTTD: Unified Two-Stage Trajectory Decoder.

* **JMTG** (joint motion trajectory generation, stage 1): K mode queries per agent -- the
  ego is agent 0, one more agent -- cross-attend to the scene (with relative encodings on
  the invariant path) and self-attend across modes; *one* trajectory head, which sees no
  vehicle state, decodes every query into a trajectory in its target's own frame.
* **CPTR** (conditional plan trajectory refinement, stage 2): the ego's stage-1 modes and
  queries are refined with the ego state, the navigation command and the nearest hard
  motion sample from the memory queue, fused into the plan query; the head predicts a
  residual on the stage-1 plan and new scores.
* **STP** (state predictor): the ego state from the plan query and the ego's history
  feature; at evaluation its prediction replaces the true state.
"""

from __future__ import annotations

import torch
from torch import nn

from models.attention import RelAttention, mlp

TRAJ_SCALE = 10.0
"""Trajectory heads output positions in units of this [m]."""


class TrajectoryHead(nn.Module):
    """Query (..., D) -> trajectory (..., T, 3) (x, y [m], yaw [rad]) and a score (...)."""

    def __init__(self, d: int, T: int):
        super().__init__()
        self.T = T
        self.traj = mlp(d, 2 * d, 3 * T)
        self.score = mlp(d + 3 * T, 2 * d, 1)

    def forward(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        raw = self.traj(q)
        t = raw.unflatten(-1, (self.T, 3))  # (..., T, 3)
        t = torch.cat((t[..., :2] * TRAJ_SCALE, t[..., 2:]), -1)
        # The score reads the query and the trajectory it decoded (held fixed for scoring).
        return t, self.score(torch.cat((q, raw.detach()), -1)).squeeze(-1)


class JMTG(nn.Module):
    """Stage 1: mode queries of every target attend to the scene; one shared head."""

    def __init__(self, d: int, heads: int, K: int, T: int, layers: int, rel_dim: int | None):
        super().__init__()
        self.modes = nn.Parameter(torch.randn(K, d) * 0.5)
        self.cross = nn.ModuleList(RelAttention(d, heads, rel_dim) for _ in range(layers))
        self.self_ = nn.ModuleList(RelAttention(d, heads) for _ in range(layers))
        self.head = TrajectoryHead(d, T)

    def forward(self, h_target: torch.Tensor, scene_h: torch.Tensor, scene_mask: torch.Tensor,
                rel: torch.Tensor | None,
                targets: tuple[torch.Tensor, torch.Tensor] | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """h_target (B, I, D) targets; scene_h (B, N, D); scene_mask (B, N); rel (B, I, N, R),
        or (R, N, R_dim) for the R ``targets`` in batch order. Returns
        queries (B, I, K, D), trajectories (B, I, K, T, 3) in each target's decoding frame,
        scores (B, I, K).

        ``targets`` (b, i), (R,) each: only these targets are decoded, in batch order (the
        others, padding, get zeros). Each target's queries attend only to its own scene, so
        the R real targets are packed into one batch of receivers (R, 1, K, D): the cost
        follows the agents a batch has, not its padded size."""
        B, I, _ = h_target.shape
        if targets is None:
            q, rows = h_target[:, :, None] + self.modes[None, None], None  # (B, I, K, D)
        else:
            b, i = targets
            q = (h_target[b, i][:, None] + self.modes)[:, None]  # (R, 1, K, D)
            rows = b
            rel = None if rel is None else rel[:, None]  # (R, 1, N, R_dim)
        ones = torch.ones(q.shape[:3], dtype=torch.bool, device=q.device)
        for cross, self_ in zip(self.cross, self.self_, strict=True):
            q = cross(q, scene_h, scene_mask, rel, rows)
            q = self_(q, q, ones)
        traj, score = self.head(q)
        if targets is None:
            return q, traj, score
        return (_unpack(q[:, 0], b, i, B, I), _unpack(traj[:, 0], b, i, B, I),
                _unpack(score[:, 0], b, i, B, I))


def _unpack(x: torch.Tensor, b: torch.Tensor, i: torch.Tensor, B: int, I: int) -> torch.Tensor:
    """Rows x (R, ...) of targets (b, i) -> (B, I, ...), zeros elsewhere."""
    out = x.new_zeros((B, I, *x.shape[1:]))
    out[b, i] = x
    return out


class CPTR(nn.Module):
    """Stage 2: refine the ego's K stage-1 plans with state, command and memory."""

    def __init__(self, d: int, heads: int, T: int, layers: int, rel_dim: int | None,
                 n_commands: int, state_dim: int):
        super().__init__()
        self.n_commands = n_commands
        self.plan_in = mlp(3 * T, d, d)
        self.cond = mlp(state_dim + n_commands, d, d)
        self.mem_in = mlp(3 * T, d, d)
        self.no_mem = nn.Parameter(torch.zeros(d))
        self.fuse = mlp(4 * d, 2 * d, d)
        self.cross = nn.ModuleList(RelAttention(d, heads, rel_dim) for _ in range(layers))
        self.self_ = nn.ModuleList(RelAttention(d, heads) for _ in range(layers))
        self.head = TrajectoryHead(d, T)

    def forward(self, q: torch.Tensor, plan: torch.Tensor, state: torch.Tensor,
                command: torch.Tensor, mem: torch.Tensor, mem_ok: torch.Tensor,
                scene_h: torch.Tensor, scene_mask: torch.Tensor, rel: torch.Tensor | None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """q (B, K, D) ego queries; plan (B, K, T, 3) stage-1 plans in the ego's frame;
        state (B, S) normalised (zeros where masked); command (B,); mem (B, K, T, 3) matched
        memory entries, mem_ok (B, K); rel (B, 1, N, R). Returns refined plans and scores."""
        B, K, _ = q.shape
        scale = torch.tensor((TRAJ_SCALE, TRAJ_SCALE, 1.0), dtype=q.dtype, device=q.device)
        p = self.plan_in((plan.detach() / scale).flatten(-2))  # (B, K, D)
        onehot = nn.functional.one_hot(command.clamp(0, self.n_commands - 1), self.n_commands)
        c = self.cond(torch.cat((state, onehot.to(q.dtype)), -1))[:, None].expand(-1, K, -1)
        # (B, K, T, 3) memory entries flattened to (B, K, 3 T) for their MLP -> (B, K, D).
        m = torch.where(mem_ok[..., None], self.mem_in((mem / scale).flatten(-2)), self.no_mem)
        x = q + self.fuse(torch.cat((q, p, c, m), -1))
        x = x[:, None]  # (B, 1, K, D): the ego is the only receiver
        ones = torch.ones(B, 1, K, dtype=torch.bool, device=q.device)
        for cross, self_ in zip(self.cross, self.self_, strict=True):
            x = cross(x, scene_h, scene_mask, rel)
            x = self_(x, x, ones)
        delta, score = self.head(x[:, 0])
        return plan + delta, score
