"""Run a scenario with expert drivers on the MuJoCo world and log it at 10 Hz; classify what
each vehicle actually did from the logged geometry; check comfort.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sim.experts import Experts
from sim.roads import LaneGraph, candidate_lanes  # noqa: F401 (re-exported)
from sim.scenarios import CATALOGUE, Scenario, ScenarioConfig, graph_for
from sim.schema import COL, LOG_FIELDS  # noqa: F401 (re-exported)
from sim.vehicle import CLASS_IDS
from sim.world import World


@dataclass
class EpisodeLog:
    """What happened in one episode, at the log rate.

    states: (F, N, len(LOG_FIELDS)) float64; time: (F,); size: (N, 2); cls: (N,) class ids;
    valid: (F, N) bool; offroad: (F, N) bool; contacts: (K, 3) int rows (frame, i, j) of
    vehicle-vehicle contacts seen at any control step (attributed to the next frame);
    lanes: (F, N) lane id each vehicle's expert was following; routes: lane ids per vehicle;
    lane_changes: (N, 2) executed left / right lane changes (what the experts did);
    events: the scripted events as (vehicle, kind, time fired or NaN);
    ego_routes: (first frame, route) each time the ego's expert took another route (a lane
    change switches the route onto the neighbour lane), starting with frame 0;
    disturbed: (F, N) bool, the vehicle's executed command carried a disturbance burst at
    some control step since the previous frame (Disturbances; all False without them).
    """

    scenario: Scenario
    time: np.ndarray
    states: np.ndarray
    size: np.ndarray
    cls: np.ndarray
    valid: np.ndarray
    offroad: np.ndarray
    contacts: np.ndarray
    lanes: np.ndarray
    routes: list[list[int]]
    lane_changes: np.ndarray
    events: list[tuple[int, str, float]] = dataclasses.field(default_factory=list)
    ego_routes: list[tuple[int, list[int]]] = dataclasses.field(default_factory=list)
    disturbed: np.ndarray | None = None
    lanes_geo: dict[int, tuple[np.ndarray, np.ndarray]] = dataclasses.field(
        default_factory=dict, repr=False)
    """Cache of :func:`vehicle_lanes` per frame stride."""

    @property
    def n(self) -> int:
        return self.states.shape[1]

    def col(self, name: str) -> np.ndarray:
        return self.states[..., COL[name]]

    def ego_route_at(self, frame: int) -> list[int]:
        """The route the ego's expert followed at ``frame`` (the scenario's initial route
        before the first record; closed-loop logs record the routes their planner got)."""
        route = list(self.scenario.routes[0])
        for f, r in self.ego_routes:
            if f > frame:
                break
            route = list(r)
        return route


def make_experts(scn: Scenario, world: World, cfg: ScenarioConfig,
                 rng: np.random.Generator) -> Experts:
    drivers = cfg.drivers.sample(world.n, rng)
    for i, ov in scn.overrides.items():
        for k, v in ov.items():
            if not hasattr(drivers, k):
                raise ValueError(f"scenario override for vehicle {i}: unknown driver field {k!r}")
            getattr(drivers, k)[i] = v
    events = [dataclasses.replace(e) for e in scn.events]
    return Experts(world.graph, scn.routes, world.size,
                   np.array([p.wheelbase for p in world.params]), drivers,
                   world.config.dt_ctrl, cfg.experts, events,
                   route_pad=cfg.duration * 20.0)


@dataclass(frozen=True)
class Disturbances:
    """DART-style noise bursts on the experts' *executed* commands (every vehicle alike), so
    the logs hold real MuJoCo recoveries by the expert controllers. A burst starts with
    probability ``rate`` per second per vehicle, lasts U(``duration``) s and adds a constant
    steering offset U(+-``steer``) and an acceleration offset N(0, ``accel``); the expert
    keeps computing its commands from the true state, so it recovers once the burst ends.
    All zero (rate 0): no disturbance, the RNG stream of the episode untouched."""

    rate: float = 0.0
    """Bursts per vehicle and second [1/s]."""
    steer: float = 0.05
    """Largest steering offset [rad]."""
    accel: float = 0.5
    """Standard deviation of the acceleration offset [m/s^2]."""
    duration: tuple[float, float] = (0.3, 0.8)
    """Range of burst lengths [s]."""

    def __post_init__(self) -> None:
        for name in ("rate", "steer", "accel"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"Disturbances.{name} must be >= 0, got {v!r}")
        lo, hi = self.duration
        if not 0 < lo <= hi:
            raise ValueError(f"Disturbances.duration must be 0 < lo <= hi, got {self.duration}")

    @property
    def on(self) -> bool:
        return self.rate > 0 and (self.steer > 0 or self.accel > 0)


def run_episode(scn: Scenario, cfg: ScenarioConfig, disturbances: Disturbances | None = None
                ) -> EpisodeLog:
    """Simulate ``scn`` for ``cfg.duration`` seconds with experts driving every vehicle,
    their executed commands disturbed by ``disturbances`` if given (seeded by the scene)."""
    graph = graph_for(scn.map)
    world = World(graph, scn.classes, cfg.world)
    st = world.reset(scn.spawns)
    rng = np.random.default_rng([scn.seed, 1])
    experts = make_experts(scn, world, cfg, rng)
    dist = disturbances if disturbances is not None and disturbances.on else None
    if dist is not None:
        drng = np.random.default_rng([scn.seed, 3])
        left = np.zeros(world.n)  # seconds of the current burst still to run
        offset = np.zeros((world.n, 2))

    every = int(round(1.0 / (cfg.log_hz * cfg.world.dt_ctrl)))
    n_steps = int(round(cfg.duration / cfg.world.dt_ctrl))
    frames = n_steps // every + 1
    states = np.zeros((frames, world.n, len(LOG_FIELDS)))
    offroad = np.zeros((frames, world.n), dtype=bool)
    lanes = np.zeros((frames, world.n), dtype=int)
    contacts: list[tuple[int, int, int]] = []
    ego_routes: list[tuple[int, list[int]]] = []
    disturbed = np.zeros((frames, world.n), bool)
    for step in range(n_steps + 1):
        if step % every == 0:
            f = step // every
            states[f] = state_row(st)
            offroad[f] = world.offroad(st)
            lanes[f] = experts.paths.current_lane()
            if not ego_routes or ego_routes[-1][1] != experts.paths.routes[0]:
                ego_routes.append((f, list(experts.paths.routes[0])))
        if step == n_steps:
            break
        cmds = experts.commands(st)
        if dist is not None:
            dt = cfg.world.dt_ctrl
            start = (left <= 0) & (drng.random(world.n) < dist.rate * dt)
            k = int(start.sum())
            if k:
                left[start] = drng.uniform(*dist.duration, k)
                offset[start] = np.stack([drng.uniform(-dist.steer, dist.steer, k),
                                          drng.normal(0.0, dist.accel, k)], 1)
            active = left > 0
            cmds = cmds + np.where(active[:, None], offset, 0.0)
            left = np.maximum(left - dt, 0.0)
            disturbed[min((step + every) // every, frames - 1)] |= active
        world.step(cmds)
        pairs = world.vehicle_contacts()
        for i, j in pairs:
            contacts.append(((step + 1 + every - 1) // every, int(i), int(j)))
        st = world.state()
    return EpisodeLog(
        scenario=scn, time=np.arange(frames) * every * cfg.world.dt_ctrl, states=states,
        size=world.size.copy(), cls=np.array([CLASS_IDS[c] for c in scn.classes]),
        valid=np.ones((frames, world.n), dtype=bool), offroad=offroad,
        contacts=np.array(contacts, dtype=int).reshape(-1, 3), lanes=lanes,
        routes=[list(r) for r in experts.paths.routes], lane_changes=experts.lane_changes.copy(),
        events=[(e.vehicle, e.kind, e.fired_at) for e in experts.events], ego_routes=ego_routes,
        disturbed=disturbed)


def state_row(st) -> np.ndarray:
    """(N, len(LOG_FIELDS)) the log row of every vehicle (a dataset episode's or a closed
    loop's)."""
    return np.concatenate([st.xy, st.yaw[:, None], st.vel, st.speed[:, None], st.accel_body,
                           st.yaw_rate[:, None], st.steer[:, None]], axis=1)


# --- what each vehicle did -------------------------------------------------------------------


def geometric_lanes(graph: LaneGraph, xy: np.ndarray, yaw: np.ndarray,
                    candidates: list[int]) -> np.ndarray:
    """(F,) lane each pose lies on, by projection onto ``candidates`` with heading agreement
    (-1 where none fits)."""
    lane, s, d = graph.project(xy, yaw, max_heading_error=math.radians(60), lanes=candidates)
    widths = np.array([graph.lanes[max(i, 0)].width for i in lane])
    lengths = np.array([graph.lanes[max(i, 0)].length for i in lane])
    on = (np.abs(d) <= widths / 2 + 0.3) & (s >= -1.0) & (s <= lengths + 1.0)
    return np.where(on & (lane >= 0), lane, -1)


def classify(graph: LaneGraph, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray,
             lanes: np.ndarray, turn_threshold: float = math.radians(60)) -> str:
    """The manoeuvre of one vehicle over a stretch of log, from its geometry.

    Args:
        xy (F, 2), yaw (F,), speed (F,): logged poses and speeds.
        lanes (F,): the lane it was geometrically on at each pose (-1 none), see
            :func:`geometric_lanes`.
        turn_threshold: net heading change that makes a turn.
    """
    path = float(np.sum(np.linalg.norm(np.diff(xy, axis=0), axis=1)))
    if path < 2.0:
        return "stationary"
    dpsi = float(np.unwrap(yaw)[-1] - np.unwrap(yaw)[0])
    on = lanes[lanes >= 0]
    kinds = {graph.lanes[i].kind for i in on}
    turns = {graph.lanes[i].turn for i in on}
    if "ring" in kinds:
        return "roundabout"
    if "uturn" in turns or abs(dpsi) > math.radians(150):
        return "uturn"
    if dpsi > turn_threshold:
        return "turn_left"
    if dpsi < -turn_threshold:
        return "turn_right"
    merging = [int(i) for i in on if _merge_lane(graph, int(i))]
    if merging and any(not _merge_lane(graph, int(i)) for i in on[on != -1]
                       if graph.lanes[int(i)].kind == "road"):
        return "merge"  # from the ramp side onto the main road within this stretch
    sides = []
    seq = [int(i) for i in on]
    for a, b in zip(seq[:-1], seq[1:], strict=False):
        if b == graph.lanes[a].left:
            sides.append(1)
        elif b == graph.lanes[a].right:
            sides.append(-1)
    if 1 in sides and -1 in sides and sides.index(1) < len(sides) - 1 - sides[::-1].index(-1):
        return "overtake"
    if sides:
        return "lane_change"
    if speed.max() - speed.min() > 3.0 and speed.min() < 0.35 * speed.max():
        return "stop_and_go"
    return "cruise"


def _merge_lane(graph: LaneGraph, lane: int) -> bool:
    """An on-ramp, its acceleration lane or its taper."""
    ln = graph.lanes[lane]
    return ln.kind == "ramp" or ln.turn == "merge" or any(
        graph.lanes[p].kind == "ramp" for p in ln.predecessors)


def vehicle_lanes(log: EpisodeLog, every: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """Geometric lane of every vehicle at every ``every``-th frame: (frames idx, (F', N)).

    Computed once per log and rate (labels, intent checks and samples all read it).
    """
    if every in log.lanes_geo:
        return log.lanes_geo[every]
    graph = graph_for(log.scenario.map)
    idx = np.arange(0, len(log.time), every)
    out = np.full((len(idx), log.n), -1)
    for i in range(log.n):
        cand = candidate_lanes(graph, log.scenario.routes[i] + log.routes[i])
        out[:, i] = geometric_lanes(graph, log.states[idx, i, :2],
                                    log.states[idx, i, COL["yaw"]], cand)
    log.lanes_geo[every] = (idx, out)
    return idx, out


def episode_labels(log: EpisodeLog) -> list[str]:
    """Each vehicle's manoeuvre over the whole episode."""
    graph = graph_for(log.scenario.map)
    idx, lanes = vehicle_lanes(log)
    return [classify(graph, log.states[idx, i, :2], log.states[idx, i, COL["yaw"]],
                     log.states[idx, i, COL["speed"]], lanes[:, i]) for i in range(log.n)]


# --- comfort (METRICS.md bounds) ---------------------------------------------------------------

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


def episode_quality(log: EpisodeLog) -> dict:
    """Collisions, off-road and comfort of every vehicle of an episode."""
    comfort = comfort_flags(log.time, log.states[..., :2].transpose(1, 0, 2),
                            log.states[..., COL["yaw"]].T)["all"].T  # (F, N)
    return {
        "collision": bool(len(log.contacts) > 0),
        "collision_pairs": sorted({(int(i), int(j)) for _, i, j in log.contacts}),
        "offroad_vehicles": [int(i) for i in np.flatnonzero(log.offroad.any(axis=0))],
        "comfort_fraction": float(comfort.mean()),
        "comfort_fraction_ego": float(comfort[:, 0].mean()),
    }


# --- did the family produce its manoeuvre? ---------------------------------------------------


def check_intent(log: EpisodeLog) -> dict:
    """Whether the ego did what its family is built for, measured from the logged geometry.

    Returns {"ok": bool, "label": episode label, "heading_change": rad, ...} with the
    quantity each family is judged by, as its catalogue entry states it (sim.scenarios.Intent):
    turns about +-90 deg, U-turns about 180 deg, a lane change about one lane width across,
    a roundabout entered and left on the intended arms.
    """
    scn = log.scenario
    graph = graph_for(scn.map)
    idx, lanes = vehicle_lanes(log)
    xy, yaw = log.states[idx, 0, :2], log.states[idx, 0, COL["yaw"]]
    label = classify(graph, xy, yaw, log.states[idx, 0, COL["speed"]], lanes[:, 0])
    dpsi = float(np.unwrap(yaw)[-1] - np.unwrap(yaw)[0])
    out: dict = {"family": scn.family, "label": label, "heading_change": dpsi}
    want = CATALOGUE[scn.family].intent
    if want is None:  # adversarial families are judged by collisions, not by a manoeuvre
        out["ok"] = True
        return out
    ok = label in want.labels
    if want.heading is not None:
        turned = abs(dpsi) if want.abs_heading else dpsi
        ok = ok and abs(turned - want.heading) < want.tolerance
    if want.measure == "lane_shift":
        lane0 = graph.lanes[scn.spawns[0].lane]
        _, d = lane0.project(xy[[0, -1]])
        out["lateral_shift"] = float(d[-1] - d[0])
        ok = ok and abs(abs(d[-1] - d[0]) - lane0.width) < 0.5
    elif want.measure == "arms":
        on = [int(k) for k in lanes[:, 0] if k >= 0 and graph.lanes[int(k)].kind == "road"]
        arms = (graph.lanes[on[0]].arm, graph.lanes[on[-1]].arm) if on else (-1, -1)
        out["arms"], out["intended_arms"] = list(arms), list(scn.arms)
        ok = ok and tuple(arms) == tuple(scn.arms)
    out["ok"] = bool(ok)
    return out
