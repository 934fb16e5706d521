"""FUMP and its baselines: one model, the variants are flags.

| variant    | elements, scene       | plan decoder                       | CPTR, memory, STP |
|------------|-----------------------|------------------------------------|-------------------|
| `ad_mlp`   | ego state + history   | MLP                                | no                |
| `ego_only` | ego frame, attention  | its own, trained on the ego only   | no                |
| `ump`      | ego frame, attention  | shared with motion (ego = agent 0) | no                |
| `ump_ecsa` | own frames, ECSA      | shared, targets in their own frame | no                |
| `fump`     | own frames, ECSA      | shared, targets in their own frame | yes               |

Every variant returns the same outputs, in the sample's ego frame: ``plan`` (B, K, T, 3)
with ``plan_scores`` (B, K), ``motion`` (B, A, K, T, 2) with ``motion_scores`` (B, A, K),
and ``state`` (B, S), the predicted ego state. Variants without stage 2 read the ego state
and command through the ego's token; FUMP reads them only in CPTR, where the state is
masked in training (p = 0.0625) and replaced by the STP prediction at evaluation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from models.attention import RelAttention, mlp
from models.ecsa import ECSA
from models.encoders import (
    LANE_DIM,
    POS_SCALE_LOCAL,
    ROUTE_CTX_DIM,
    VEL_SCALE,
    AgentEncoder,
    Elements,
    MapEncoder,
    agent_poses,
    lane_features,
    polyline_poses,
    route_context,
)
from models.geometry import (
    REL_DIM,
    along_route,
    from_local,
    relative_features,
    to_local,
    unrotate,
)
from models.losses import (
    STATE_SCALE,
    candidate_endpoints,
    distribution_loss,
    drivable_loss,
    state_loss,
    wrap,
    wta_loss,
)
from models.memory import MemoryQueue
from models.parallel import Generator, base, gather_rows, rand
from models.uttd import CPTR, JMTG, TRAJ_SCALE

VARIANTS = ("ad_mlp", "ego_only", "ump", "ump_ecsa", "fump")
SAMPLE_INPUTS = ("agent_hist", "agent_size", "agent_class", "agent_mask", "agent_frenet",
                 "agent_lead", "map_polylines", "map_type", "map_mask", "map_speed", "map_route",
                 "route_ref", "route_speed", "route_mask", "ego_state", "command")
DROPPED_STATE = (1, 2, 3)
"""ego_state entries that state dropout zeroes: longitudinal accel, yaw rate, steering."""
N_COMMANDS = 3
STATE_DIM = 4


@dataclass(frozen=True)
class ModelConfig:
    """Architecture and loss weights. ``variant`` picks the flags (module docstring)."""

    variant: str = "fump"
    """One of ad_mlp, ego_only, ump, ump_ecsa, fump."""
    d_model: int = 64
    """Feature width."""
    heads: int = 4
    """Attention heads."""
    modes: int = 6
    """K: trajectory modes per target."""
    future: int = 6
    """T: future steps (0.5 s each)."""
    history: int = 5
    """H: history steps, the current one included."""
    step: float = 0.5
    """Trajectory step [s]."""
    knn: int = 8
    """ECSA: neighbours per node inside its zone."""
    egnn_layers: int = 2
    """ECSA: EGNN layers on the zone subgraphs."""
    global_layers: int = 1
    """ECSA: message-passing rounds on the graph of zone nodes."""
    coord_step: float = 1.0
    """ECSA: largest coordinate step of one EGNN layer [m]."""
    scene_layers: int = 2
    """Self-attention layers over the scene (ego-frame variants)."""
    decoder_layers: int = 2
    """JMTG layers (cross-attention to the scene + self-attention across modes)."""
    refine_layers: int = 1
    """CPTR layers."""
    memory_capacity: int = 700
    """Memory queue capacity (hard motion samples)."""
    memory_gamma: float = 0.2
    """EMA factor of the memory admission threshold."""
    state_mask_p: float = 0.0625
    """Probability that a training sample's ego state is zeroed before CPTR."""
    stp_at_eval: bool = True
    """At evaluation, CPTR reads the STP prediction instead of the true ego state."""
    n_classes: int = 8
    """Vehicle class embeddings."""
    n_map_types: int = 5
    """Map polyline type embeddings."""
    w_plan: float = 1.0
    """Weight of the ego plan regression (each stage)."""
    w_motion: float = 1.0
    """Weight of the other agents' motion regression."""
    w_cls: float = 1.0
    """Weight of mode classification, relative to its regression."""
    w_dist: float = 0.1
    """Weight of the distribution loss (FUMP)."""
    w_state: float = 0.5
    """Weight of the state-predictor loss."""
    ego_history: bool = False
    """Read the ego's past poses (the paper's input). False (every variant alike) keeps only
    its current pose: a planner that reads its own history copies it forward in closed loop
    (PlanTF), and STP gets no shortcut to the yaw rate through it."""
    state_dropout: float = 0.5
    """Training only: probability that a sample's ego acceleration, yaw rate and steering
    are zeroed before any module reads them (PlanTF state dropout), every variant."""
    route_decoding: bool = True
    """Ego plans as arclength, lateral offset and heading residual along the route's
    reference line (sample ``route_ref``), converted to poses; False: free-form poses."""
    route_spacing: float = 1.5
    """Spacing of ``route_ref`` points [m] (the dataset's SampleConfig.polyline_spacing)."""
    w_drivable: float = 0.0
    """Weight of the drivable-area loss on every mode of the plan that is driven (FUMP's
    refined stage; models.losses.drivable_loss); 0 leaves it out."""
    drivable_limit: float = 1.5
    """Farthest a planned footprint corner may lie from every lane centreline before the
    drivable-area loss pulls it back [m]: the maps' half lane width (1.75 m) less 0.25 m."""

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"ModelConfig.variant must be one of {VARIANTS}, got "
                             f"{self.variant!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or isinstance(v, str):
                continue
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"ModelConfig.{f.name} must be >= 0, got {v!r}")
        for name in ("d_model", "heads", "modes", "future", "history", "decoder_layers"):
            if getattr(self, name) < 1:
                raise ValueError(f"ModelConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.d_model % self.heads:
            raise ValueError(f"ModelConfig.d_model ({self.d_model}) must be a multiple of "
                             f"heads ({self.heads})")
        if not 0.0 <= self.state_dropout <= 1.0:
            raise ValueError(f"ModelConfig.state_dropout must be in [0, 1], got "
                             f"{self.state_dropout}")
        if not self.route_spacing > 0:
            raise ValueError(f"ModelConfig.route_spacing must be > 0, got {self.route_spacing}")
        if not 0.0 <= self.state_mask_p <= 1.0:
            raise ValueError(f"ModelConfig.state_mask_p must be in [0, 1], got "
                             f"{self.state_mask_p}")
        if not 0.0 < self.memory_gamma <= 1.0 or self.memory_capacity < 1:
            raise ValueError(f"ModelConfig.memory_gamma must be in (0, 1] and memory_capacity "
                             f">= 1, got {self.memory_gamma}, {self.memory_capacity}")

    @property
    def ecsa(self) -> bool:
        """Elements in their own frames, ECSA, relative attention, targets' own frames."""
        return self.variant in ("ump_ecsa", "fump")

    @property
    def shared_decoder(self) -> bool:
        """The ego's plan comes from the motion decoder (so other agents' futures train it)."""
        return self.variant in ("ump", "ump_ecsa", "fump")

    @property
    def uttd(self) -> bool:
        """Stage 2 (CPTR), memory queue, STP-conditioned plan, distribution loss."""
        return self.variant == "fump"

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def check_batch(batch: dict[str, torch.Tensor], keys: tuple[str, ...]) -> None:
    """Raise a ValueError naming the key and index of a missing or non-finite input."""
    missing = [k for k in keys if k not in batch]
    if missing:
        raise ValueError(f"batch lacks {missing}")
    for k in keys:
        v = batch[k]
        if v.is_floating_point() and not bool(torch.isfinite(v).all()):
            idx = tuple(int(i) for i in torch.nonzero(~torch.isfinite(v))[0])
            raise ValueError(f"batch[{k!r}] has a non-finite value ({v[idx].item()}) at "
                             f"index {idx}")
    hist, amask = batch["agent_hist"], batch["agent_mask"]
    if hist.dim() != 4 or hist.shape[-1] != 7:
        raise ValueError(f"batch['agent_hist'] must be (B, A, H, 7), got {tuple(hist.shape)}")
    if not bool(amask[:, 0].all()):
        raise ValueError("batch['agent_mask'][:, 0] must be True (agent 0 is the ego)")


def to_ego_frame(traj: torch.Tensor, pos: torch.Tensor, cs: torch.Tensor, local: bool
                 ) -> torch.Tensor:
    """Trajectories (B, I, K, T, 3) decoded for targets with poses (B, I, 2) -> ego frame.
    ``local``: decoded in each target's own frame; else as ego-frame offsets from it."""
    p, c = pos[:, :, None, None], cs[:, :, None, None]
    if local:
        xy = from_local(traj[..., :2], p, c)
        yaw = wrap(traj[..., 2] + torch.atan2(c[..., 1], c[..., 0]))
    else:
        xy, yaw = traj[..., :2] + p, wrap(traj[..., 2])
    return torch.cat((xy, yaw[..., None]), -1)


class FUMP(nn.Module):
    """The model (all variants)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        d, K, T, H = cfg.d_model, cfg.modes, cfg.future, cfg.history
        if cfg.variant == "ad_mlp":
            n_in = H * 7 + LANE_DIM + ROUTE_CTX_DIM
            self.ad = mlp(n_in + STATE_DIM, 4 * d, K * (3 * T + 1), layers=3)
            self.stp = mlp(n_in, 2 * d, STATE_DIM)
            return
        self.route_ctx = mlp(ROUTE_CTX_DIM, d, d)
        self.agent_enc = AgentEncoder(d, H, cfg.n_classes, local=cfg.ecsa)
        self.map_enc = MapEncoder(d, cfg.n_map_types, local=cfg.ecsa)
        if cfg.ecsa:
            self.ecsa = ECSA(d, cfg.heads, cfg.knn, cfg.egnn_layers, cfg.global_layers,
                             cfg.coord_step)
        else:
            self.scene = nn.ModuleList(RelAttention(d, cfg.heads) for _ in range(cfg.scene_layers))
        if not cfg.uttd:
            self.ego_ctx = mlp(STATE_DIM + N_COMMANDS, d, d)
        rel = REL_DIM if cfg.ecsa else None
        self.motion = JMTG(d, cfg.heads, K, T, cfg.decoder_layers, rel)
        if not cfg.shared_decoder:
            self.planner = JMTG(d, cfg.heads, K, T, cfg.decoder_layers, rel)
        if cfg.uttd:
            self.cptr = CPTR(d, cfg.heads, T, cfg.refine_layers, rel, N_COMMANDS, STATE_DIM)
            self.memory = MemoryQueue(cfg.memory_capacity, T, cfg.memory_gamma)
        self.stp = mlp(2 * d, 2 * d, STATE_DIM)

    # -- inputs -------------------------------------------------------------------------------

    def input_keys(self) -> tuple[str, ...]:
        """The sample arrays this forward pass reads (FUMP at evaluation with STP on does not
        read the true ego state)."""
        if self.cfg.uttd and not self.training and self.cfg.stp_at_eval:
            return tuple(k for k in SAMPLE_INPUTS if k != "ego_state")
        if self.cfg.variant == "ad_mlp":
            return ("agent_hist", "agent_mask", "agent_frenet", "agent_lead", "route_ref",
                    "route_speed", "route_mask", "ego_state")
        return SAMPLE_INPUTS

    def ego_inputs(self, batch: dict[str, torch.Tensor], generator: Generator
                   ) -> dict[str, torch.Tensor]:
        """The batch as the modules read it: without the ego's past poses unless
        ``ego_history``, and, in training, with state dropout (a copy; the targets and the
        STP labels stay those of ``batch``)."""
        cfg = self.cfg
        out = dict(batch)
        if not cfg.ego_history:
            hist = batch["agent_hist"].clone()
            hist[:, 0, :-1] = 0.0  # valid flag included: only the current pose remains
            out["agent_hist"] = hist
        if self.training and cfg.state_dropout > 0 and "ego_state" in batch:
            s = batch["ego_state"]
            drop = rand(generator, s.shape[0], device=s.device) < cfg.state_dropout
            keep = torch.ones_like(s)
            keep[:, list(DROPPED_STATE)] = (~drop).to(s.dtype)[:, None]
            out["ego_state"] = s * keep
        return out

    def _plan_poses(self, raw: torch.Tensor, batch: dict[str, torch.Tensor],
                    apos: torch.Tensor, acs: torch.Tensor, local: bool) -> torch.Tensor:
        """The ego's decoded plans (B, K, T, 3) -> sample-frame poses: along the route's
        reference line (``route_decoding``) or as free-form poses in the decoding frame."""
        if self.cfg.route_decoding:
            return along_route(raw, batch["route_ref"], self.cfg.route_spacing)
        return to_ego_frame(raw[:, None], apos[:, :1], acs[:, :1], local)[:, 0]

    def _route_ctx(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return route_context(batch["route_speed"], batch["route_mask"].bool(),
                             self.cfg.route_spacing)

    def _state(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        s = batch["ego_state"]
        return s / torch.tensor(STATE_SCALE, dtype=s.dtype, device=s.device)

    # -- forward ------------------------------------------------------------------------------

    def forward(self, batch: dict[str, torch.Tensor], generator: Generator = None
                ) -> dict[str, torch.Tensor]:
        """Outputs in the sample's ego frame (module docstring). ``generator`` draws the
        training-time ego-state mask."""
        check_batch(batch, self.input_keys())
        batch = self.ego_inputs(batch, generator)
        if self.cfg.variant == "ad_mlp":
            return self._ad_mlp(batch)
        cfg = self.cfg
        hist = batch["agent_hist"]
        B, A = hist.shape[:2]
        amask = batch["agent_mask"].bool()
        pts, pmask = batch["map_polylines"], batch["map_mask"].bool()
        apos, acs, avel = agent_poses(hist)
        mpos, mcs = polyline_poses(pts, pmask)
        lane = lane_features(batch["agent_frenet"], batch["agent_lead"])
        ha = self.agent_enc(hist, batch["agent_size"], batch["agent_class"].long(), apos, acs,
                            lane)
        hm = self.map_enc(pts, pmask, batch["map_type"].long(), mpos, mcs, batch["map_speed"],
                          batch["map_route"].long())
        # The route's speeds ahead join the ego's token in every variant (map context, not
        # vehicle state: FUMP's stage 1 still sees no ego kinematics).
        ego = self.route_ctx(self._route_ctx(batch))
        if not cfg.uttd:  # ego state and command through the ego's token
            onehot = F.one_hot(batch["command"].long().clamp(0, N_COMMANDS - 1), N_COMMANDS)
            ego = ego + self.ego_ctx(torch.cat((self._state(batch), onehot.to(ha.dtype)), -1))
        ha = torch.cat((ha[:, :1] + ego[:, None], ha[:, 1:]), 1)
        el = Elements(torch.cat((ha, hm), 1), torch.cat((apos, mpos), 1),
                      torch.cat((acs, mcs), 1), torch.cat((avel, torch.zeros_like(mpos)), 1),
                      torch.cat((amask, pmask.any(-1)), 1), A)
        out: dict[str, torch.Tensor] = {}
        if cfg.ecsa:
            el, extra = self.ecsa(el)
            out["ecsa_h"], out["ecsa_coords"], out["zone"] = el.h, extra["coords"], extra["zone"]
            # Every scene node seen from each real agent (R of them, batch order), the
            # decoders' relative encodings; the ego (agent 0) is the first of its sample.
            b, i = torch.nonzero(amask, as_tuple=True)
            shape = (b.shape[0], el.h.shape[1], 2)  # (R, N, 2)
            rel = relative_features(apos[b, i][:, None].expand(shape),
                                    acs[b, i][:, None].expand(shape),
                                    avel[b, i][:, None].expand(shape), el.pos[b], el.cs[b],
                                    el.vel[b])  # (R, N, REL_DIM)
            rel_ego = rel[i == 0][:, None]  # (B, 1, N, REL_DIM)
            targets = (b, i)
        else:
            h = el.h[:, None]  # (B, 1, N, D): every node queries every node
            for layer in self.scene:
                h = layer(h, h[:, 0], el.mask)
            el = Elements(h[:, 0] * el.mask[..., None], el.pos, el.cs, el.vel, el.mask, A)
            rel = rel_ego = targets = None

        # Stage 1 (JMTG): every agent, the ego included, through one decoder. With relative
        # encodings only the real agents are decoded (packed; padding gets zeros): the
        # per-pair encodings are the cost. Without, the dense layout is faster (fused
        # attention over keys shared by all receivers).
        q, traj, score = self.motion(el.h[:, :A], el.h, el.mask, rel, targets)
        motion = to_ego_frame(traj, apos, acs, cfg.ecsa)  # (B, A, K, T, 3)
        score = score.masked_fill(~amask[..., None], 0.0)
        if cfg.shared_decoder:
            q0, plan1_local, plan1_score = q[:, 0], traj[:, 0], score[:, 0]
        else:  # ego-only baseline: its own plan decoder
            q0, plan1_local, plan1_score = self.planner(
                el.h[:, :1], el.h, el.mask, rel_ego)
            q0, plan1_local, plan1_score = q0[:, 0], plan1_local[:, 0], plan1_score[:, 0]
        plan1 = self._plan_poses(plan1_local, batch, apos, acs, cfg.ecsa)
        state_pred = self.stp(torch.cat((el.h[:, 0], q0.mean(1)), -1))  # normalised
        out.update(motion=motion[..., :2], motion_full=motion, motion_scores=score,
                   plan1=plan1, plan1_scores=plan1_score, state_norm=state_pred)

        if cfg.uttd:  # Stage 2 (CPTR)
            if self.training or not cfg.stp_at_eval:
                state = self._state(batch)
                if self.training and cfg.state_mask_p > 0:
                    keep = rand(generator, B, 1, device=state.device) >= cfg.state_mask_p
                    state = state * keep.to(state.dtype)
            else:
                state = state_pred.detach()
            mem, mem_ok = self.memory.match(plan1_local.detach())
            plan_local, plan_score = self.cptr(q0, plan1_local, state, batch["command"].long(),
                                               mem, mem_ok, el.h, el.mask,
                                               rel_ego)
            plan = self._plan_poses(plan_local, batch, apos, acs, True)
        else:
            plan, plan_score = plan1, plan1_score
        scale = torch.tensor(STATE_SCALE, dtype=state_pred.dtype, device=state_pred.device)
        out.update(plan=plan, plan_scores=plan_score, state=state_pred * scale)
        return out

    def _ad_mlp(self, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """AD-MLP: the ego's history (in its own frame) and state -> K plans. Other agents
        get constant-velocity motion (it cannot see them)."""
        cfg = self.cfg
        hist = batch["agent_hist"]
        B, A, H, _ = hist.shape
        pos, cs, vel = agent_poses(hist)
        e = hist[:, 0]
        p = to_local(e[..., :2], pos[:, :1], cs[:, :1]) / POS_SCALE_LOCAL
        v = unrotate(e[..., 4:6], cs[:, :1]) / VEL_SCALE
        x = torch.cat((p, e[..., 2:4], v, e[..., 6:7]), -1) * e[..., 6:7]  # (B, H, 7)
        x = torch.cat((x.flatten(1), lane_features(batch["agent_frenet"][:, 0],
                                                   batch["agent_lead"][:, 0]),
                       self._route_ctx(batch)), -1)  # (B, H * 7 + 13)
        y = self.ad(torch.cat((x, self._state(batch)), -1)).view(B, cfg.modes, 3 * cfg.future + 1)
        local = y[..., :-1].unflatten(-1, (cfg.future, 3))  # (B, K, T, 3); y[..., -1]: scores
        local = torch.cat((local[..., :2] * TRAJ_SCALE, local[..., 2:]), -1)
        plan = self._plan_poses(local, batch, pos, cs, True)
        t = torch.arange(1, cfg.future + 1, dtype=hist.dtype, device=hist.device) * cfg.step
        cv = pos[:, :, None] + vel[:, :, None] * t[None, None, :, None]  # (B, A, T, 2)
        motion = cv[:, :, None].expand(B, A, cfg.modes, cfg.future, 2)
        yaw = torch.atan2(cs[..., 1], cs[..., 0])[:, :, None, None, None].expand(
            B, A, cfg.modes, cfg.future, 1)
        state_pred = self.stp(x)
        scale = torch.tensor(STATE_SCALE, dtype=x.dtype, device=x.device)
        return {"plan": plan, "plan_scores": y[..., -1], "plan1": plan, "plan1_scores": y[..., -1],
                "motion": motion, "motion_full": torch.cat((motion, yaw), -1),
                "motion_scores": torch.zeros(B, A, cfg.modes, device=hist.device),
                "state_norm": state_pred,
                "state": state_pred * scale}

    # -- losses -------------------------------------------------------------------------------

    def loss(self, batch: dict[str, torch.Tensor], out: dict[str, torch.Tensor],
             generator: Generator = None, update_memory: bool = True
             ) -> tuple[torch.Tensor, dict[str, float]]:
        """Total training loss and its parts (fixed names). In training, FUMP also offers
        the other agents' futures to the memory queue."""
        cfg = self.cfg
        check_batch(batch, ("agent_fut", "ego_state"))
        gt, amask = batch["agent_fut"], batch["agent_mask"].bool()
        valid = batch["agent_fut_valid"].bool() & amask[..., None]
        B, A = amask.shape
        ego_w = valid[:, 0].any(-1).to(gt.dtype)
        p1 = wta_loss(out["plan1"], out["plan1_scores"], gt[:, 0], valid[:, 0], ego_w)
        parts = {"loss_plan": p1["reg"], "loss_cls": p1["cls"]}
        total = cfg.w_plan * (p1["reg"] + cfg.w_cls * p1["cls"])
        if cfg.uttd:
            p2 = wta_loss(out["plan"], out["plan_scores"], gt[:, 0], valid[:, 0], ego_w)
            parts["loss_refine"] = p2["reg"] + cfg.w_cls * p2["cls"]
            total = total + cfg.w_plan * parts["loss_refine"]
            hist = batch["agent_hist"]
            pos, cs, vel = agent_poses(hist[:, :1])
            radius = torch.linalg.vector_norm(vel[:, 0], dim=-1) * cfg.future * cfg.step
            cand, cmask = candidate_endpoints(batch["map_polylines"], batch["map_type"].long(),
                                              batch["map_mask"].bool(), pos[:, 0], cs[:, 0],
                                              radius)
            ends = to_local(out["plan1"][:, :, -1, :2], pos[:, :1], cs[:, :1])
            parts["loss_dist"] = distribution_loss(ends, cand, cmask, radius, ego_w)
            total = total + cfg.w_dist * parts["loss_dist"]
        if cfg.w_drivable > 0:
            parts["loss_drivable"] = drivable_loss(  # on the plan that is driven (best_plan)
                out["plan"], gt[:, 0], valid[:, 0], batch["agent_size"][:, 0],
                batch["map_polylines"], batch["map_type"].long(), batch["map_mask"].bool(),
                cfg.drivable_limit)
            total = total + cfg.w_drivable * parts["loss_drivable"]
        if cfg.variant != "ad_mlp":
            others = amask.clone()
            others[:, 0] = False
            m = wta_loss(out["motion_full"], out["motion_scores"], gt, valid, others.to(gt.dtype))
            parts["loss_motion"] = m["reg"] + cfg.w_cls * m["cls"]
            total = total + cfg.w_motion * parts["loss_motion"]
            if cfg.uttd and self.training and update_memory:
                self._offer_memory(batch, m["ade"].detach(), others, valid, generator)
        parts["loss_state"] = state_loss(out["state_norm"], batch["ego_state"])
        total = total + cfg.w_state * parts["loss_state"]
        parts["loss"] = total
        return total, {k: float(v.detach()) for k, v in parts.items()}

    @torch.no_grad()
    def _offer_memory(self, batch: dict[str, torch.Tensor], ade: torch.Tensor,
                      others: torch.Tensor, valid: torch.Tensor,
                      generator: Generator) -> None:
        """Other agents with a complete future, in their own frames, with their loss. Under
        DDP every process offers the whole global batch's candidates, in batch order
        (models.parallel), so the replicated queues stay equal."""
        full = others & valid.all(-1)  # (B, A)
        pos, cs, _ = agent_poses(batch["agent_hist"])
        gt = batch["agent_fut"]
        xy = to_local(gt[..., :2], pos[:, :, None], cs[:, :, None])
        yaw = wrap(gt[..., 2] - torch.atan2(cs[..., 1], cs[..., 0])[..., None])
        traj = gather_rows(torch.cat((xy, yaw[..., None]), -1)[full])  # (n, T, 3)
        loss = gather_rows(ade[full])  # (n,)
        if traj.shape[0]:
            self.memory.update(traj, loss, base(generator))


# -- metrics and checkpoints ------------------------------------------------------------------


def best_plan(out: dict[str, torch.Tensor]) -> torch.Tensor:
    """The highest-scored plan (B, T, 3)."""
    k = out["plan_scores"].argmax(-1)
    return out["plan"][torch.arange(k.shape[0], device=k.device), k]


def ego_l2(out: dict[str, torch.Tensor], batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Per-step L2 [m] (B, T) of the highest-scored plan against the expert (NaN where the
    expert future is not valid)."""
    d = torch.linalg.vector_norm(best_plan(out)[..., :2] - batch["agent_fut"][:, 0, :, :2], dim=-1)
    return torch.where(batch["agent_fut_valid"][:, 0].bool(), d, torch.nan)


def build(cfg: ModelConfig | dict) -> FUMP:
    if isinstance(cfg, dict):
        known = {f.name for f in fields(ModelConfig)}
        unknown = sorted(set(cfg) - known)
        if unknown:
            raise ValueError(f"model config has unknown fields {unknown}")
        cfg = ModelConfig(**cfg)
    return FUMP(cfg)
