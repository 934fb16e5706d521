"""Run a scenario with expert drivers on the MuJoCo world and log it at 10 Hz: the episode
log type (EpisodeLog) that the dataset and the closed loop share, and the expert rollout.
What each vehicle did is read from a log by sim.labels; comfort is in sim.metrics.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from sim.experts import Experts
from sim.scenarios import Scenario, ScenarioConfig, graph_for
from sim.schema import COL, LOG_FIELDS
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
