"""Rule-based planners for closed loop: the IDM lane follower, a PDM-Closed-style planner and
the privileged expert. Each needs the episode's :class:`~planners.base.PlanContext` (map,
route, ego pose); they plan in the ego frame of the sample like every other planner.

PDM-Closed (Dauner et al., "Parting with Misconceptions about Learning-based Vehicle Motion
Planning", 2023) follows the route centreline and ±1 m offsets of it, each with IDM at
five target speeds (15 proposals), forecasts the other agents at constant velocity over
4 s, scores every proposal with the PDM formula and executes the best one. As in
tuplan_garage, the centreline is found once, at the episode's first plan, by a lane-graph
search over the route's roadblocks from the ego's lane (sim.routes.centreline_lanes:
successors only), so PDM-Closed changes lanes only by its ±1 m offsets. ``pdm_closed_all_
lanes`` is this project's earlier variant: given a road-level route it proposes along the
centreline of every lane of the ego's roadblock at every plan, so it chooses its own lane
changes. The lane follower is the same code with one proposal (no offset, the full target
speed) and no scoring. A path along a lane that ends (a lane drop, sim.roads.is_lane_drop)
has speed limit 0 from half the ego's length and a metre before the end: IDM stops there,
as a lane follower with no lane beyond it would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from planners.base import PlanContext, Planner, Trajectory, require_context
from sim.experts import RoutePaths
from sim.geometry import from_frame, polyline_project, to_frame, wrap_angle
from sim.idm import idm
from sim.metrics import (
    Rollout,
    comfort_flags,
    contact_frames,
    drivable_frames,
    ego_progress,
    pdms,
    ttc_frames,
)
from sim.roads import is_lane_drop
from sim.routes import RoadRoute, centreline_lanes, current_lane, reference_lanes, roadblocks
from sim.vehicle import CLASS_NAMES, VEHICLE_CLASSES, rear_to_centre


@dataclass(frozen=True)
class IDMParams:
    """Longitudinal driver of the rule-based planners (the standard IDM, sim.idm.idm)."""

    max_accel: float = 1.5
    comfort_decel: float = 2.0
    """IDM's comfortable deceleration b, also the braking before curves [m/s^2]."""
    max_decel: float = 6.0
    time_headway: float = 1.5
    min_gap: float = 2.5
    lat_accel: float = 2.0
    """Lateral acceleration that sets the speed in curves [m/s^2]."""
    lateral_length: float = 12.0
    """Distance over which a lateral offset from the target path decays (1/e) [m]."""


AHEAD = 150.0
"""Length of route taken ahead of the ego [m]."""


class _Path:
    """The route ahead in the ego frame: points, arclength from the ego's projection,
    heading, signed curvature, and the speed each point allows (limit, curves, braking)."""

    def __init__(self, pts: np.ndarray, limit: np.ndarray, p: IDMParams, lr: float) -> None:
        self.lr = lr
        """Rear axle to footprint centre [m]: the slip angle asin(l_r kappa) between the body
        heading and the path of the centre (the yaw the trackers expect)."""
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
        s0, d0 = polyline_project(pts, np.zeros(2), s)
        self.pts, self.s, self.d0 = pts, s - float(s0), float(d0)
        tan = np.diff(pts, axis=0)
        h = np.unwrap(np.arctan2(tan[:, 1], tan[:, 0]))
        self.h = np.concatenate([h, h[-1:]])
        w = 4  # +-2 m at the map's 0.5 m spacing
        kappa = np.zeros(len(s))
        kappa[w:-w] = (self.h[2 * w:] - self.h[:-2 * w]) / np.maximum(s[2 * w:] - s[:-2 * w], 1e-6)
        self.kappa = kappa
        v_here = np.minimum(limit, np.sqrt(p.lat_accel / np.maximum(np.abs(kappa), 1e-4)))
        v_allow = v_here.copy()
        ds = np.diff(s)
        for i in range(len(s) - 2, -1, -1):  # comfortable braking reaches the next speed
            v_allow[i] = min(v_here[i], math.sqrt(v_allow[i + 1] ** 2
                                                  + 2 * p.comfort_decel * ds[i]))
        self.v_allow = v_allow

    def offset(self, d: float) -> np.ndarray:
        """The path shifted by d to the left."""
        n = np.stack([-np.sin(self.h), np.cos(self.h)], -1)
        return self.pts + d * n

    def at(self, s: np.ndarray, d: np.ndarray, dd_ds: np.ndarray) -> np.ndarray:
        """Poses (..., 3) at arclength s and lateral offset d with lateral slope dd/ds."""
        x = np.interp(s, self.s, self.pts[:, 0])
        y = np.interp(s, self.s, self.pts[:, 1])
        h = np.interp(s, self.s, self.h)
        k = np.interp(s, self.s, self.kappa)
        xy = np.stack([x - d * np.sin(h), y + d * np.cos(h)], -1)
        yaw = h + np.arctan(dd_ds) - np.arcsin(np.clip(self.lr * k, -0.9, 0.9))
        return np.concatenate([xy, yaw[..., None]], -1)


class PDMClosed(Planner):
    """Centreline offsets x IDM target speeds, others at constant velocity, PDM-scored.

    Args:
        offsets: lateral offsets of the proposals' paths from the route centreline [m].
        speed_factors: IDM target speeds as fractions of the allowed speed.
        horizon: simulated horizon of each proposal [s] (PDM-Closed uses 4 s); the plan
            returned is its first ``future`` steps of ``dt``.
        score: False runs the first proposal unscored (the lane follower).
        lane_change_cost: subtracted from the PDM score of every proposal on another lane
            than the ego's (``all_lanes``, where the proposals follow every lane of the
            ego's roadblock): a lane change must gain that much; twice that from every
            proposal on a lane that ends ahead (:meth:`lane_costs`).
        all_lanes: with a road-level route, propose along every lane of the ego's
            roadblock at every plan (``pdm_closed_all_lanes``); else along the one
            centreline found at the first plan (tuplan_garage's PDM-Closed).
    """

    name = "pdm_closed"
    needs_context = True

    def __init__(self, offsets: tuple[float, ...] = (0.0, -1.0, 1.0),
                 speed_factors: tuple[float, ...] = (1.0, 0.8, 0.6, 0.4, 0.2),
                 horizon: float = 4.0, sim_dt: float = 0.1, future: int = 6, dt: float = 0.5,
                 idm: IDMParams = IDMParams(), score: bool = True,
                 score_every: int = 2, lane_change_cost: float = 0.1,
                 all_lanes: bool = False) -> None:
        if future * dt > horizon + 1e-9:
            raise ValueError("PDMClosed: the horizon must cover future * dt")
        self.offsets, self.factors = tuple(offsets), tuple(speed_factors)
        self.horizon, self.sim_dt, self.future, self.dt = horizon, sim_dt, future, dt
        self.idm, self.score, self.score_every = idm, score, score_every
        self.lane_change_cost, self.all_lanes = lane_change_cost, all_lanes
        self._centreline: list[int] | None = None
        """The lanes of the centreline, found at the episode's first plan."""
        self._paths: RoutePaths | None = None
        self._target: int | None = None
        """The lane a lane change under way is bound for (road-level routes)."""
        self.last_scores: np.ndarray | None = None

    def reset(self) -> None:
        self._paths = None
        self._target = None
        self._centreline = None

    def lane_routes(self, ctx: PlanContext) -> list[list[int]]:
        """The lane sequences the proposals follow, the ego's current lane first: the lane
        route itself, or with a road-level route (sim.routes.RoadRoute) the lanes of the
        ego's roadblock within one lane change of it (their centrelines less than 1.5 lane
        widths away), nearest first, each continued along the roadblocks; without
        ``all_lanes`` the one centreline found at the episode's first plan."""
        if not isinstance(ctx.route, RoadRoute):
            return [list(ctx.route)]
        g, road, pose = ctx.graph, ctx.route, np.asarray(ctx.pose, float)
        cur = current_lane(g, road.lanes, pose[:2], float(pose[2]))
        if not self.all_lanes:
            if self._centreline is None:
                self._centreline = centreline_lanes(g, road, cur)
            return [self._centreline]
        block = roadblocks(g)
        near = {}
        for k in sorted(road.lanes):
            if block[k] == block[cur]:
                d = float(abs(g.lanes[k].project(pose[None, :2])[1][0]))
                if k == cur or d < 1.5 * g.lanes[k].width:
                    near[k] = d
        order = sorted(near, key=lambda k: (k != cur, near[k], k))
        return [reference_lanes(g, road, k) for k in order]

    def lane_costs(self, ctx: PlanContext | None) -> np.ndarray:
        """What each of :meth:`lane_routes` costs in score: ``lane_change_cost`` for every
        lane but the preferred one (the ego's, or the lane a change under way is bound
        for: a change once begun is kept, not dithered), and twice that more for a lane
        that ends ahead (it merges into another through a taper, or a lane drop), so a gap
        on a lane that goes on is taken early, as MOBIL would, not waited for at the end."""
        routes = self._paths.routes if self._paths is not None else [[]]
        if len(routes) == 1:
            return np.zeros(1)
        g = require_context(self, ctx).graph
        firsts = [r[0] for r in routes]
        pref = firsts.index(self._target) if self._target in firsts else 0
        ends = np.array([any(g.lanes[k].turn == "merge" for k in r) or is_lane_drop(g, r[-1])
                         for r in routes])
        return self.lane_change_cost * ((np.arange(len(routes)) != pref) + 2.0 * ends)

    def _paths_ahead(self, sample: dict, ctx: PlanContext | None
                     ) -> tuple[list[_Path], np.ndarray]:
        """The :class:`_Path` of each of :meth:`lane_routes` (the current lane's first) and
        the ego's pose."""
        ctx = require_context(self, ctx)
        pose = np.asarray(ctx.pose, float)
        routes = self.lane_routes(ctx)
        at = np.repeat(pose[None, :2], len(routes), 0)
        if self._paths is None or self._paths.routes != routes:  # new or switched
            self._paths = RoutePaths(ctx.graph, routes, pad_to=AHEAD + 50.0)
            self._paths.locate_global(at)
        p = self._paths
        p.locate(at)
        sp = ctx.graph.config.spacing
        idx = p.window(np.arange(-int(10 / sp), int(AHEAD / sp)))
        ego = VEHICLE_CLASSES[CLASS_NAMES[int(np.asarray(sample["agent_class"])[0])]]
        lr = rear_to_centre(ego.wheelbase)
        ego_len = float(np.asarray(sample["agent_size"])[0, 0])
        out = []
        for i, route in enumerate(routes):
            limit = p.limit[i, idx[i]]
            if is_lane_drop(ctx.graph, route[-1]):  # a lane that ends: stop before its end
                limit = np.where(p.s[i, idx[i]] > p.end[i] - ego_len / 2 - 1.0, 0.0, limit)
            out.append(_Path(to_frame(p.points[i, idx[i]], pose[:2], float(pose[2])), limit,
                             self.idm, lr))
        return out, pose

    def proposals(self, sample: dict, context: PlanContext | None
                  ) -> tuple[np.ndarray, dict]:
        """(P, n + 1, 3) proposal poses at sim_dt in the ego frame and what scoring needs
        (``lane``: the index in :meth:`lane_routes` of each proposal's lane)."""
        paths, pose = self._paths_ahead(sample, context)
        n = int(round(self.horizon / self.sim_dt))
        t = np.arange(n + 1) * self.sim_dt
        info = self._forecast(sample, t, pose)
        combos = [(o, f) for o in self.offsets for f in self.factors]
        if not self.score:
            combos, paths = combos[:1], paths[:1]
        parts = [self._simulate(path, combos, sample, info, n) for path in paths]
        poses = np.concatenate([x[0] for x in parts])
        info.update(speed=np.concatenate([x[1] for x in parts]),
                    progress=np.concatenate([x[2] for x in parts]),
                    lane=np.repeat(np.arange(len(paths)), len(combos)))
        return poses, info

    def _simulate(self, path: _Path, combos: list[tuple[float, float]], sample: dict,
                  info: dict, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """IDM along ``path`` at each (offset, speed factor): poses (P, n + 1, 3), speeds
        (P, n + 1) and progress (P,). The ego moves onto the path with an exponential
        lateral decay (IDMParams.lateral_length); IDM's leads are the others in the ego's
        lateral band at each step, so a change to another lane keeps its gap to the vehicle
        ahead until it has moved clear of it."""
        p = self.idm
        size = np.asarray(sample["agent_size"], float)
        v_ego = max(float(np.asarray(sample["ego_state"])[0]), 0.0)
        others, o_size, cur = info["others"], info["o_size"], info["cur"]
        P = len(combos)
        off = np.array([c[0] for c in combos])
        fac = np.array([c[1] for c in combos])
        # Others on each offset path: arclength, lateral, speed along the path (n+1, a).
        lead_s = np.full((P, n + 1, len(o_size)), np.inf)
        lead_v = np.zeros((P, n + 1, len(o_size)))
        lead_d = np.zeros((P, n + 1, len(o_size)))
        for o in sorted(set(off)):
            line = path.offset(o)
            if len(o_size):
                s_a, d_a = polyline_project(line, others.transpose(1, 0, 2), path.s)
                h_a = np.interp(s_a, path.s, path.h)
                v_a = cur[:, 4] * np.cos(h_a) + cur[:, 5] * np.sin(h_a)
                rows = off == o
                lead_s[rows], lead_v[rows], lead_d[rows] = s_a, v_a, d_a
        s = np.zeros(P)
        v = np.full(P, v_ego)
        d_own = path.d0 - off  # the ego's offset from each proposal's path
        L, W = float(size[0, 0]), float(size[0, 1])
        S, V = [s.copy()], [v.copy()]
        for k in range(n):
            v0 = fac * np.interp(s, path.s, path.v_allow)
            dk = d_own * np.exp(-s / p.lateral_length)
            band = np.abs(lead_d[:, k] - dk[:, None]) < (W + o_size[None, :, 1]) / 2 + 0.3
            gap = lead_s[:, k] - s[:, None] - (L + o_size[None, :, 0]) / 2
            cand = band & (lead_s[:, k] > s[:, None])
            gap = np.where(cand, gap, np.inf)
            j = np.argmin(gap, axis=1) if gap.shape[1] else np.zeros(P, int)
            g = gap[np.arange(P), j] if gap.shape[1] else np.full(P, np.inf)
            dv = v - (lead_v[np.arange(P), k, j] if gap.shape[1] else 0.0)
            a = idm(v, v0, g, dv, p.max_accel, p.comfort_decel, p.time_headway, p.min_gap)
            a = np.where(v0 < 0.1, np.minimum(a, -p.comfort_decel), a)
            a = np.clip(a, -p.max_decel, p.max_accel)
            v = np.maximum(v + a * self.sim_dt, 0.0)
            s = s + v * self.sim_dt
            S.append(s.copy())
            V.append(v.copy())
        S, V = np.stack(S, 1), np.stack(V, 1)  # (P, n+1)
        d = off[:, None] + d_own[:, None] * np.exp(-S / p.lateral_length)
        dd = -d_own[:, None] / p.lateral_length * np.exp(-S / p.lateral_length)
        poses = path.at(S, d, dd)
        poses[:, 0] = [0.0, 0.0, 0.0]
        return poses, V, S[:, -1]

    @staticmethod
    def _forecast(sample: dict, t: np.ndarray, pose: np.ndarray) -> dict:
        """The other agents of the sample at times t, at constant velocity (ego frame)."""
        hist = np.asarray(sample["agent_hist"])
        mask = np.asarray(sample["agent_mask"]).astype(bool).copy()
        mask[0] = False
        cur = hist[:, -1]  # (A, 7) x, y, cos, sin, vx, vy, valid
        mask &= cur[:, 6] > 0.5
        cur = cur[mask]
        size = np.asarray(sample["agent_size"], float)
        return dict(t=t, others=cur[:, None, :2] + cur[:, None, 4:6] * t[None, :, None],
                    o_yaw=np.arctan2(cur[:, 3], cur[:, 2]), o_speed=np.hypot(cur[:, 4],
                                                                             cur[:, 5]),
                    o_size=size[mask], size=size[0], pose=pose, cur=cur)

    def score_plans(self, sample: dict, plans: np.ndarray, dt: float,
                    context: PlanContext | None) -> np.ndarray:
        """PDM scores of given plans (K, T, 3) at step dt in the ego frame (e.g. a learned
        planner's modes): resampled at sim_dt from the current pose, progress along the
        route, the others forecast at constant velocity -- the same scoring as the
        proposals'."""
        paths, pose = self._paths_ahead(sample, context)
        path = paths[0]  # progress along the ego's own lane
        K, T = plans.shape[:2]
        tk = np.arange(T + 1) * dt
        t = np.arange(int(round(T * dt / self.sim_dt)) + 1) * self.sim_dt
        full = np.concatenate([np.zeros((K, 1, 3)), plans], 1)
        poses = np.stack([np.stack([np.interp(t, tk, full[k, :, j]) for j in range(3)], -1)
                          for k in range(K)])
        speed = np.linalg.norm(np.gradient(poses[..., :2], self.sim_dt, axis=1), axis=-1)
        s_end, _ = polyline_project(path.pts, poses[:, -1, :2], path.s)
        info = self._forecast(sample, t, pose)
        info.update(speed=speed, progress=np.maximum(s_end, 0.0))
        return self.scores(poses, info, context)

    def scores(self, poses: np.ndarray, info: dict, context: PlanContext | None
               ) -> np.ndarray:
        """PDM score of every proposal, by the closed-loop metric code (sim.metrics): NC,
        DAC and TTC on every ``score_every``-th simulated step, comfort on all of them."""
        P = poses.shape[0]
        a = len(info["o_size"])
        pose = info["pose"]
        k = np.arange(0, poses.shape[1], self.score_every)
        F = len(k)
        xy = np.zeros((P, F, 1 + a, 2))
        xy[:, :, 0] = from_frame(poses[:, k, :2], pose[:2], float(pose[2]))
        xy[:, :, 1:] = from_frame(info["others"][:, k], pose[:2], float(pose[2])
                                  ).transpose(1, 0, 2)
        yaw = np.zeros((P, F, 1 + a))
        yaw[:, :, 0] = wrap_angle(poses[:, k, 2] + pose[2])
        yaw[:, :, 1:] = wrap_angle(info["o_yaw"] + pose[2])
        speed = np.zeros((P, F, 1 + a))
        speed[:, :, 0] = info["speed"][:, k]
        speed[:, :, 1:] = info["o_speed"]
        r = Rollout(time=np.tile(info["t"][k], P), xy=xy.reshape(P * F, 1 + a, 2),
                    yaw=yaw.reshape(P * F, 1 + a), speed=speed.reshape(P * F, 1 + a),
                    valid=np.ones((P * F, 1 + a), bool),
                    size=np.concatenate([info["size"][None], info["o_size"]]), route=[])
        graph = require_context(self, context).graph
        _, _, fault = contact_frames(graph, r)
        nc = (~fault.any(-1)).reshape(P, F).all(-1).astype(float)
        dac = drivable_frames(graph, r).reshape(P, F).all(-1).astype(float)
        ttc = (~ttc_frames(graph, r)).reshape(P, F).all(-1).astype(float)
        best = float(info["progress"].max())
        ep = np.array([ego_progress(float(x), best) for x in info["progress"]])
        world = from_frame(poses[..., :2], pose[:2], float(pose[2]))
        c = comfort_flags(info["t"], world, poses[..., 2])["all"].all(-1).astype(float)
        return np.array([pdms(*x) for x in zip(nc, dac, ttc, ep, c, strict=True)])

    def plan(self, sample: dict, context: PlanContext | None = None) -> Trajectory:
        poses, info = self.proposals(sample, context)
        if self.score and len(poses) > 1:
            sc = self.scores(poses, info, context) - self.lane_costs(context)[info["lane"]]
            self.last_scores = sc
            best = int(np.argmax(sc))
            lane = self._paths.routes[int(info["lane"][best])][0]
            # A change under way keeps its target lane until the ego is in it.
            self._target = None if lane == self._paths.routes[0][0] else lane
        else:
            best = 0
        every = int(round(self.dt / self.sim_dt))
        return Trajectory(poses[best, every::every][:self.future], self.dt)


class PDMClosedAllLanes(PDMClosed):
    """PDM-Closed proposing along every lane of the ego's roadblock at every plan (this
    project's variant before the tuplan_garage centreline; it changes lanes itself)."""

    name = "pdm_closed_all_lanes"

    def __init__(self, **kw) -> None:
        super().__init__(all_lanes=True, **kw)


class LaneFollower(PDMClosed):
    """IDM along the ego's current lane, continued along the route's roadblocks, at the
    allowed speed: PDM-Closed's first proposal alone."""

    name = "idm"

    def __init__(self, **kw) -> None:
        super().__init__(offsets=(0.0,), speed_factors=(1.0,), score=False, all_lanes=True,
                         **kw)


class ExpertPlanner(Planner):
    """The privileged expert: the scene's own rule-based driver for the ego (sim.experts),
    rolled forward with every other expert on a kinematic bicycle from the *true* states.
    Its plan goes through the same tracker as any other planner's; it is the reference
    the others are read against."""

    name = "expert"
    needs_context = True
    privileged = True

    def __init__(self, future: int = 6, dt: float = 0.5) -> None:
        self.future, self.dt = future, dt

    def plan(self, sample: dict, context: PlanContext | None = None) -> Trajectory:
        ctx = require_context(self, context)
        if ctx.privileged is None:
            raise ValueError("expert planner needs the privileged context (live experts)")
        experts, st = ctx.privileged.experts, ctx.privileged.states
        every = int(round(self.dt / experts.dt))
        xy, yaw = experts.predict(st, self.future * every, every)
        pose = np.asarray(ctx.pose, float)
        pts = to_frame(xy[:, 0], pose[:2], float(pose[2]))
        yaws = wrap_angle(yaw[:, 0] - pose[2])
        return Trajectory(np.c_[pts, yaws], self.dt)
