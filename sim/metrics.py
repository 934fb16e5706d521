"""Closed-loop metrics from a rollout (docs/metrics.md): NAVSIM's PDM score and its sub-scores
(NC, DAC, TTC, EP, C, and EPDMS' LK and DDC), Bench2Drive's route completion, driving score
and success. One implementation scores every planner, the expert included.

A :class:`Rollout` is what the simulator logged at 10 Hz; vehicle 0 is the ego. Everything
is computed from the *simulated* states, array-wise over frames and vehicles.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.geometry import (
    box_corners,
    boxes_overlap,
    polyline_arclength,
    polyline_project,
    project_gated,
)
from sim.perception import route_polyline
from sim.roads import LaneGraph
from sim.routes import current_lane, road_route, roadblocks
from sim.scores import EpisodeScores

# --- comfort (docs/metrics.md bounds) -------------------------------------------------------

COMFORT_BOUNDS = {"accel_long": (-4.05, 2.40), "accel_lat": 4.89, "jerk": 8.37,
                  "jerk_long": 4.13, "yaw_rate": 0.95, "yaw_accel": 1.93}


def comfort_flags(time: np.ndarray, xy: np.ndarray, yaw: np.ndarray,
                  window: float = 0.7) -> dict[str, np.ndarray]:
    """Per-frame comfort checks of trajectories (..., F), from their poses.

    Derivatives by a Savitzky-Golay filter (window ``window`` s, order 2), as nuPlan
    smooths ego states before its comfort metrics. xy (..., F, 2), yaw (..., F); returns
    {metric: (..., F) bool within bounds} and "all".
    """
    from scipy.signal import savgol_filter

    dt = float(np.median(np.diff(time)))
    n = len(time)
    w = int(round(window / dt)) | 1
    if n < w + 2:
        ok = np.ones(np.shape(yaw), dtype=bool)
        return {k: ok for k in (*COMFORT_BOUNDS, "all")}

    def deriv(x: np.ndarray, order: int) -> np.ndarray:
        return savgol_filter(x, w, 3 if order > 1 else 2, deriv=order, delta=dt, mode="interp",
                             axis=-1)

    h = np.unwrap(yaw, axis=-1)
    ax, ay = deriv(xy[..., 0], 2), deriv(xy[..., 1], 2)
    c, s = np.cos(h), np.sin(h)
    a_lon, a_lat = c * ax + s * ay, -s * ax + c * ay
    jerk_lon = np.gradient(a_lon, dt, axis=-1)
    jerk = np.hypot(np.gradient(ax, dt, axis=-1), np.gradient(ay, dt, axis=-1))
    r = deriv(h, 1)
    r_dot = deriv(h, 2)
    lo, hi = COMFORT_BOUNDS["accel_long"]
    flags = {
        "accel_long": (a_lon > lo) & (a_lon < hi),
        "accel_lat": np.abs(a_lat) < COMFORT_BOUNDS["accel_lat"],
        "jerk": jerk < COMFORT_BOUNDS["jerk"],
        "jerk_long": np.abs(jerk_lon) < COMFORT_BOUNDS["jerk_long"],
        "yaw_rate": np.abs(r) < COMFORT_BOUNDS["yaw_rate"],
        "yaw_accel": np.abs(r_dot) < COMFORT_BOUNDS["yaw_accel"],
    }
    flags["all"] = np.all(np.stack(list(flags.values())), axis=0)
    return flags


STOPPED = 0.05
"""Speed [m/s] at or below which a vehicle counts as stopped (collision fault)."""
TTC_HORIZONS = (0.3, 0.6, 0.9)
"""Constant-velocity look-ahead times of the TTC check [s]."""
TTC_MIN_SPEED = 5e-3
"""The TTC check is skipped below this ego speed [m/s]."""
PENALTY = {"vehicle_collision": 0.60, "static_collision": 0.65, "timeout": 0.70}
"""Bench2Drive infraction penalties (multiplicative)."""


@dataclass
class Rollout:
    """One episode at the log rate. Vehicle 0 is the ego.

    time (F,) [s]; xy (F, N, 2) [m]; yaw (F, N) [rad]; speed (F, N) [m/s] (signed along
    the heading); valid (F, N); size (N, 2) length, width [m]; route: the ego's route lanes;
    static (N,) True for static objects (none in our scenes: parked cars are vehicles).
    """

    time: np.ndarray
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    route: list[int]
    static: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        F, N = self.yaw.shape
        for name, shape in (("xy", (F, N, 2)), ("speed", (F, N)), ("valid", (F, N)),
                            ("time", (F,)), ("size", (N, 2))):
            if np.shape(getattr(self, name)) != shape:
                raise ValueError(f"Rollout.{name} must be {shape}, got "
                                 f"{np.shape(getattr(self, name))}")
        if not np.all(np.isfinite(self.xy[self.valid])):
            raise ValueError("Rollout.xy has non-finite values at valid frames")
        if self.static is None:
            self.static = np.zeros(N, bool)

    @property
    def dt(self) -> float:
        return float(np.median(np.diff(self.time))) if len(self.time) > 1 else 0.1

    def corners(self) -> np.ndarray:
        """(F, N, 4, 2) footprints."""
        return box_corners(self.xy, self.yaw, self.size[:, 0], self.size[:, 1])


# -- lanes ------------------------------------------------------------------------------------


def _ego_lanes(graph: LaneGraph, r: Rollout, heading: bool = True
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Lane, s and d of the ego at every frame (heading-aware projection, or the nearest
    lane either way); computed once per rollout, graph and kind."""
    cache = r.__dict__.setdefault("_lanes", {})
    key = (id(graph), heading)
    if key not in cache:
        cache[key] = graph.project(r.xy[:, 0], r.yaw[:, 0] if heading else None)
    return cache[key]


def straddling(graph: LaneGraph, r: Rollout) -> np.ndarray:
    """(F,) the ego's footprint crosses its lane's boundary (it occupies two lanes)."""
    lane, _, d = _ego_lanes(graph, r)
    width = np.array([graph.lanes[k].width if k >= 0 else 0.0 for k in lane])
    return (np.abs(d) + r.size[0, 1] / 2 > width / 2 + 0.3) | (lane < 0)


def in_junction(graph: LaneGraph, r: Rollout) -> np.ndarray:
    """(F,) the ego is on a connector lane (inside an intersection or a merge)."""
    lane, _, _ = _ego_lanes(graph, r)
    return np.array([k >= 0 and graph.lanes[k].kind == "connector" for k in lane])


def drivable_frames(graph: LaneGraph, r: Rollout) -> np.ndarray:
    """(F,) all four ego corners on the drivable area."""
    return graph.is_drivable(r.corners()[:, 0]).all(-1)


# -- PDMS sub-scores --------------------------------------------------------------------------


def _relative(r: Rollout, xy_other: np.ndarray) -> np.ndarray:
    """Positions (F, N, 2) in the ego's frame at each frame."""
    d = xy_other - r.xy[:, :1]
    c, s = np.cos(r.yaw[:, :1]), np.sin(r.yaw[:, :1])
    return np.stack((c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]), -1)


KINDS = ("front", "rear", "lateral")


def contact_frames(graph: LaneGraph, r: Rollout
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Frame-wise ego contacts: ``hit`` (F, N) the ego's box overlaps vehicle j, ``kind``
    (F, N) an index into :data:`KINDS` (by where j's centre lies around the ego's box) and
    ``at_fault`` (F, N) whether the ego would be at fault there (docs/metrics.md, NC)."""
    corners = r.corners()
    hit = boxes_overlap(corners[:, :1], corners) & r.valid & r.valid[:, :1]  # (F, N)
    hit[:, 0] = False
    rel = _relative(r, r.xy)
    hl, hw = r.size[0, 0] / 2, r.size[0, 1] / 2
    longitudinal = np.abs(rel[..., 0]) / hl > np.abs(rel[..., 1]) / hw
    kind = np.where(longitudinal, np.where(rel[..., 0] > 0, 0, 1), 2)
    if not hit.any():
        return hit, kind, np.zeros_like(hit)
    strad = straddling(graph, r) | ~drivable_frames(graph, r)
    ego_moving = np.abs(r.speed[:, :1]) > STOPPED
    other_stopped = np.abs(r.speed) <= STOPPED
    at_fault = hit & ego_moving & ((kind == 0) | other_stopped
                                   | ((kind == 2) & strad[:, None]))
    return hit, kind, at_fault


def collisions(graph: LaneGraph, r: Rollout) -> list[dict]:
    """Collision events of the ego (first frame of each contact with another vehicle), each
    with its kind (front / rear / lateral) and whether the ego is at fault (docs/metrics.md, NC)."""
    hit, kind, at_fault = contact_frames(graph, r)
    start = hit & ~np.concatenate((np.zeros_like(hit[:1]), hit[:-1]))
    return [{"frame": int(f), "time": float(r.time[f]), "other": int(j),
             "kind": KINDS[kind[f, j]], "at_fault": bool(at_fault[f, j]),
             "static": bool(r.static[j])} for f, j in zip(*np.nonzero(start), strict=True)]


COLLISION_HORIZONS = (1.0, 2.0, 3.0)
"""Horizons [s] of the adversarial collision rates (the paper's 1 / 2 / 3 s)."""


def event_onset(events: list[dict]) -> float | None:
    """When an adversarial scene's threat began [s]: the first scripted event of another
    vehicle that fired (its ``fired`` time), else the first one's scheduled time; None
    without events."""
    if not events:
        return None
    fired = [e["fired"] for e in events if e.get("fired") is not None]
    return float(min(fired)) if fired else float(min(e["time"] for e in events))


def collided_within(events: list[dict], onset: float, horizon: float) -> bool:
    """Whether an ego collision event (:func:`collisions`) began within ``horizon`` seconds
    after ``onset`` (both ends included)."""
    return any(onset - 1e-9 <= e["time"] <= onset + horizon + 1e-9 for e in events)


def plan_collisions(plans: list[tuple[float, np.ndarray]], plan_dt: float, time: np.ndarray,
                    xy: np.ndarray, yaw: np.ndarray, size: np.ndarray,
                    horizons: tuple[float, ...] = COLLISION_HORIZONS) -> np.ndarray:
    """(P, H) whether each plan, its ego box moved along the planned poses, overlaps another
    vehicle's box as it really was at that time within each horizon -- the plan collision
    rate of UniAD / SparseDrive / FUMP (docs/metrics.md), against the closed loop's realised
    futures of the others.

    Args:
        plans: (emission time [s], (T + 1, 3) world poses: the current pose, then one per
            ``plan_dt``); time (F,) log times [s] at a fixed step; xy (F, N, 2), yaw (F, N):
            every vehicle, the ego first; size (N, 2) lengths and widths [m].
    Poses later than the log's end are not checked.
    """
    out = np.zeros((len(plans), len(horizons)), bool)
    if not plans:
        return out
    dt_log = float(time[1] - time[0])
    hz = np.asarray(horizons, float)
    for p, (t0, poses) in enumerate(plans):
        k = np.arange(1, len(poses))
        tk = t0 + k * plan_dt
        f = np.rint((tk - time[0]) / dt_log).astype(int)
        keep = (k * plan_dt <= hz.max() + 1e-9) & (f < len(time))
        if not keep.any():
            continue
        k, tk, f = k[keep], tk[keep], f[keep]
        ego = box_corners(poses[k, :2], poses[k, 2], np.full(len(k), size[0, 0]),
                          np.full(len(k), size[0, 1]))
        others = box_corners(xy[f, 1:], yaw[f, 1:], size[1:, 0], size[1:, 1])
        hit = boxes_overlap(ego[:, None], others).any(axis=1)  # (K,)
        out[p] = [(hit & (k * plan_dt <= h + 1e-9)).any() for h in hz]
    return out


def no_collision(events: list[dict]) -> float:
    """NC: 0 on an at-fault collision with a vehicle, 0.5 with a static object, else 1."""
    nc = 1.0
    for e in events:
        if e["at_fault"]:
            nc = min(nc, 0.5 if e["static"] else 0.0)
    return nc


def ttc_frames(graph: LaneGraph, r: Rollout) -> np.ndarray:
    """(F,) frames where the TTC check fails: the ego, moved ahead at constant velocity by
    0.3, 0.6 or 0.9 s (the others likewise), would overlap a vehicle ahead of it -- or any
    vehicle not behind it while it straddles lanes, is off the drivable area or is in a
    junction. Vehicles it already overlaps are left to NC."""
    wide = straddling(graph, r) | ~drivable_frames(graph, r) | in_junction(graph, r)
    heading = np.stack((np.cos(r.yaw), np.sin(r.yaw)), -1)
    vel = heading * r.speed[..., None]
    now = boxes_overlap(r.corners()[:, :1], r.corners()) & r.valid
    rel = _relative(r, r.xy)
    ahead = rel[..., 0] > 0
    not_behind = rel[..., 0] > -r.size[0, 0] / 2
    relevant = np.where(wide[:, None], not_behind, ahead) & r.valid & ~now
    relevant[:, 0] = False
    relevant &= (np.abs(r.speed[:, 0]) >= TTC_MIN_SPEED)[:, None]
    bad = np.zeros(len(r.time), bool)
    for t in TTC_HORIZONS:
        c = box_corners(r.xy + vel * t, r.yaw, r.size[:, 0], r.size[:, 1])
        bad |= np.any(boxes_overlap(c[:, :1], c) & relevant, axis=1)
    return bad


def time_to_collision(graph: LaneGraph, r: Rollout) -> float:
    """TTC: 0 if the check of :func:`ttc_frames` fails at some frame, else 1."""
    return 0.0 if ttc_frames(graph, r).any() else 1.0


def route_arclength(line: np.ndarray, xy: np.ndarray, yaw: np.ndarray | None = None
                    ) -> np.ndarray:
    """Arclength along ``line`` (M, 2) of the nearest point to each of ``xy`` (F, 2); with
    headings ``yaw`` (F,) only segments within 60 deg of the heading count, so a route that
    passes close to itself (a U-turn's two legs) is never read on the wrong leg (points that
    no segment agrees with fall back to the plain nearest point)."""
    s, _ = polyline_project(line, xy)
    if yaw is None:
        return s
    seg = np.diff(line, axis=0)
    keep = np.linalg.norm(seg, axis=1) > 1e-9
    pts = np.concatenate([line[:1], line[1:][keep]])
    heading = np.arctan2(seg[keep, 1], seg[keep, 0])
    sg, _, _, ok = project_gated(pts, polyline_arclength(pts), heading, np.asarray(xy, float),
                                 np.asarray(yaw, float))
    return np.where(ok, sg, s)


CHECKS = ("", "pass", "lane")
"""The required-manoeuvre checks a scene family can carry (sim.scenarios.Family.check):
``""`` none, ``"pass"`` :func:`passed`, ``"lane"`` :func:`reached_next_roadblock`."""


def ahead_of(line: np.ndarray, xy: np.ndarray, yaw: np.ndarray, size: np.ndarray,
             targets: tuple[int, ...] | list[int]) -> np.ndarray:
    """(F,) per frame: the ego's rear bumper is ahead of every target's front bumper along
    the route centreline ``line`` (xy (F, N, 2), yaw (F, N), size (N, 2))."""
    if not len(targets):
        raise ValueError("the pass check needs at least one target vehicle")
    k = np.asarray(targets, dtype=int)
    if k.min() < 1 or k.max() >= xy.shape[1]:
        raise ValueError(f"the pass check: targets {list(k)} must be other vehicles (1..N-1)")
    idx = np.concatenate([[0], k])
    F = xy.shape[0]
    s = route_arclength(line, xy[:, idx].reshape(-1, 2), yaw[:, idx].reshape(-1)
                        ).reshape(F, len(idx))
    rear = s[:, 0] - size[0, 0] / 2
    fronts = s[:, 1:] + size[k, 0] / 2
    return np.all(rear[:, None] > fronts, axis=1)


def passed(line: np.ndarray, r: Rollout, targets: tuple[int, ...] | list[int]) -> float:
    """The ``pass`` check of a must-act family (sim.scenarios.Family.check; interPlan's
    ``ego_sorts_obstacle``): 1 if at the last frame the ego's rear bumper is ahead of every
    target's front bumper along the route centreline ``line``, else 0. Waiting behind a
    stalled vehicle, or following a slow one to the end, scores 0."""
    return float(ahead_of(line, r.xy[-1:], r.yaw[-1:], r.size, targets)[0])


def in_next_roadblock(graph: LaneGraph, route: list[int], xy: np.ndarray, yaw: np.ndarray
                      ) -> np.ndarray:
    """(F,) per frame: the ego (xy (F, 2), yaw (F,)) is in a lane of a roadblock of its
    route past the first, within half a lane width of that lane's centreline."""
    road = road_route(graph, route)
    block = roadblocks(graph)
    out = np.zeros(len(xy), dtype=bool)
    for f in range(len(xy)):
        lane = current_lane(graph, road.lanes, xy[f], float(yaw[f]))
        ln = graph.lanes[lane]
        _, d = ln.project(xy[f][None])
        out[f] = road.blocks.index(int(block[lane])) > 0 and abs(float(d[0])) <= ln.width / 2
    return out


def reached_next_roadblock(graph: LaneGraph, r: Rollout) -> float:
    """The ``lane`` check of a must-act family (interPlan's ``lane_changes_to_goal``, read
    on the route's roadblocks): 1 if at the last frame the ego is in a lane of a roadblock
    of its route past the first (the turn that only another lane of the first reaches),
    within half a lane width of its centreline, else 0. Staying in the lane it started in
    goes on elsewhere and scores 0."""
    return float(in_next_roadblock(graph, r.route, r.xy[-1:, 0], r.yaw[-1:, 0])[0])


def ego_progress(progress: float, reference: float) -> float:
    """EP: progress divided by the larger of the reference planner's and the ego's own,
    clipped to [0, 1]; 1 when that maximum is at most 5 m."""
    m = max(reference, progress)
    if m <= 5.0:
        return 1.0
    return float(np.clip(progress / m, 0.0, 1.0))


def comfort(r: Rollout) -> float:
    """The whole run's comfort (``c_run``): 1 if every comfort bound holds over the executed
    run (comfort_flags)."""
    return float(comfort_flags(r.time, r.xy[:, 0], r.yaw[:, 0])["all"].all())


PLAN_COMFORT_HORIZON = 4.0
"""NAVSIM judges a plan's comfort over its 4 s horizon [s]."""


def plan_comfort(time: np.ndarray, xy: np.ndarray, yaw: np.ndarray) -> float:
    """One plan's comfort as NAVSIM v1 judges it: 1 if every comfort bound holds along the
    plan's own trajectory (time (F,) from the plan's start, xy (F, 2), yaw (F,); sampled at
    the log rate from the current state over at most PLAN_COMFORT_HORIZON)."""
    keep = time <= time[0] + PLAN_COMFORT_HORIZON + 1e-9
    return float(comfort_flags(time[keep], xy[keep], yaw[keep])["all"].all())


def lane_keeping(graph: LaneGraph, r: Rollout) -> float:
    """LK: 0 if the ego centre stays > 0.5 m from its lane's centreline for >= 2 s outside
    junctions, else 1."""
    _, _, d = _ego_lanes(graph, r)
    off = (np.abs(d) > 0.5) & ~in_junction(graph, r)
    run, longest = 0, 0
    for o in off:
        run = run + 1 if o else 0
        longest = max(longest, run)
    return 0.0 if longest * r.dt >= 2.0 else 1.0


def driving_direction(graph: LaneGraph, r: Rollout) -> float:
    """DDC: distance driven against the direction of the nearest lane within any 1 s window:
    < 2 m -> 1, < 6 m -> 0.5, else 0."""
    lane, s, _ = _ego_lanes(graph, r, heading=False)
    h = np.array([graph.lanes[k].heading_at(np.clip(np.array([si]), 0, graph.lanes[k].length))[0]
                  for k, si in zip(lane, s, strict=True)])
    step = np.diff(r.xy[:, 0], axis=0)
    along = step[:, 0] * np.cos(h[:-1]) + step[:, 1] * np.sin(h[:-1])
    against = np.maximum(-along, 0.0)
    w = max(int(round(1.0 / r.dt)), 1)
    csum = np.concatenate(([0.0], np.cumsum(against)))
    worst = float(np.max(csum[w:] - csum[:-w])) if len(csum) > w else float(csum[-1])
    return 1.0 if worst < 2.0 else (0.5 if worst < 6.0 else 0.0)


def pdms(nc: float, dac: float, ttc: float, ep: float, c: float) -> float:
    """PDMS = NC * DAC * (5 TTC + 5 EP + 2 C) / 12."""
    return nc * dac * (5 * ttc + 5 * ep + 2 * c) / 12.0


# -- Bench2Drive ------------------------------------------------------------------------------


def driving_score(rc: float, infractions: list[str], off_route_fraction: float = 0.0) -> float:
    """DS of one route: RC [%] times the product of the infraction penalties, times
    (1 - share of the route driven off its lanes)."""
    unknown = [k for k in infractions if k not in PENALTY]
    if unknown:
        raise ValueError(f"unknown infractions {unknown}; known: {sorted(PENALTY)}")
    return rc * math.prod(PENALTY[k] for k in infractions) * (1.0 - off_route_fraction)


SUCCESS_RC = 99.0
"""Route completion [%] at or above which a route counts as completed for success
(docs/metrics.md, a stated departure from Bench2Drive's 100 %): the last 1 % of the route
(about a metre) is forgiven, as the timeout forgives the last 0.5 m."""


def score_rollout(graph: LaneGraph, r: Rollout, reference_progress: float | None = None,
                  goal_s: float | None = None, timeout: bool = False,
                  route_lanes: list[int] | None = None, check: str = "",
                  targets: tuple[int, ...] = (), plan_comforts: list[float] | None = None
                  ) -> EpisodeScores:
    """Every closed-loop metric of one rollout. ``reference_progress`` [m] is the EP reference
    (the PDM-Closed planner's progress on the same scene; the ego's own when None); ``goal_s``
    [m] the arclength along the route polyline where the route ends for RC (its last point when
    None); ``timeout`` marks a route not finished in its time; ``route_lanes`` the lanes that
    count as on the route (the route's own when None); ``check`` the scene family's
    required-manoeuvre check (:data:`CHECKS`) on the vehicles ``targets``: its result is the
    sub-score ``manoeuvre`` (None without a check), and success needs it. Returns the typed
    record (sim.scores). ``plan_comforts``: each plan's comfort (:func:`plan_comfort`); C, in
    PDMS, is their mean, and the whole run's comfort is the sub-score ``c_run``; without plans
    (a planner that answers with commands) C is the whole run's."""
    events = collisions(graph, r)
    nc = no_collision(events)
    dac = float(drivable_frames(graph, r).all())
    ttc = time_to_collision(graph, r)
    line = route_polyline(graph, r.route)
    s = route_arclength(line, r.xy[:, 0], r.yaw[:, 0])
    progress = float(s[-1] - s[0])
    ep = ego_progress(progress, progress if reference_progress is None else reference_progress)
    c_run = comfort(r)
    c = float(np.mean(plan_comforts)) if plan_comforts else c_run
    end = float(polyline_arclength(line)[-1]) if goal_s is None else float(goal_s)
    length = end - float(s[0])
    # A goal within a metre of the start leaves nothing to drive: complete.
    rc = 100.0 if length <= 1.0 else float(np.clip(progress / length, 0.0, 1.0) * 100)
    lane, _, _ = _ego_lanes(graph, r)
    on_route = np.isin(lane, r.route if route_lanes is None else route_lanes)
    # Leaving the drivable area is where a CARLA car would hit the kerb or a sidewalk
    # object: it counts as a static collision (Bench2Drive's penalty 0.65).
    infractions = ([("static_collision" if e["static"] else "vehicle_collision")
                    for e in events if e["at_fault"]] + (["static_collision"] if dac < 1 else [])
                   + (["timeout"] if timeout else []))
    ds = driving_score(rc, infractions, float(1.0 - on_route.mean()))
    if check not in CHECKS:
        raise ValueError(f"score_rollout: unknown check {check!r}; known: {CHECKS}")
    manoeuvre = (passed(line, r, targets) if check == "pass" else
                 reached_next_roadblock(graph, r) if check == "lane" else None)
    ok = rc >= SUCCESS_RC and not infractions and manoeuvre in (None, 1.0)
    return EpisodeScores(
        pdms=pdms(nc, dac, ttc, ep, c), no_collision=nc, drivable_area=dac,
        time_to_collision=ttc, ego_progress=ep, comfort=c, comfort_run=c_run,
        lane_keeping=lane_keeping(graph, r), driving_direction=driving_direction(graph, r),
        progress=progress, route_completion=rc, driving_score=ds,
        infractions=tuple(infractions), manoeuvre=manoeuvre, success=bool(ok),
        collisions=tuple(events))
