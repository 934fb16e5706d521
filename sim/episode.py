"""The one simulation loop and the one log: :func:`rollout` (experts command every vehicle,
the world steps, hooks let the closed loop plan and override the ego), :class:`Recorder`
(writes the :class:`EpisodeLog` at 10 Hz, the log type the dataset and the closed loop
share) and :func:`run_episode`, the expert rollout the dataset logs. What each vehicle did
is read from a log by sim.labels; comfort is in sim.metrics.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Generator
from dataclasses import dataclass
from typing import Any

import numpy as np

from sim.experts import Experts
from sim.scenarios import Scenario, ScenarioConfig, graph_for
from sim.schema import COL, LOG_FIELDS
from sim.vehicle import CLASS_IDS
from sim.world import VehicleStates, World


@dataclass(frozen=True)
class EpisodeLog:
    """What happened in one episode, at the log rate (frozen: a log is a record).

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


class Recorder:
    """Writes the :class:`EpisodeLog` of a world as it runs: a row per log frame (every
    vehicle's state, off-road flag and the lane its expert follows) and the vehicle-vehicle
    contacts of every control step, each attributed to the next log frame.

    Args:
        world: the running world; n_steps: control steps of the episode; every: control
            steps per log frame.
    """

    def __init__(self, world: World, n_steps: int, every: int) -> None:
        self.every, self.dt = every, world.config.dt_ctrl
        frames = n_steps // every + 1
        self.states = np.zeros((frames, world.n, len(LOG_FIELDS)))
        self.valid = np.ones((frames, world.n), bool)
        self.offroad = np.zeros((frames, world.n), bool)
        self.lanes = np.zeros((frames, world.n), int)
        self.contacts: list[tuple[int, int, int]] = []
        self.size = world.size.copy()

    def record(self, f: int, st: VehicleStates, world: World, experts: Experts) -> None:
        """Log frame ``f`` from the states ``st``."""
        self.states[f] = state_row(st)
        self.offroad[f] = world.offroad(st)
        self.lanes[f] = experts.paths.current_lane()

    def step(self, world: World, cmds: np.ndarray, i: int) -> VehicleStates:
        """Control step ``i``: apply ``cmds``, note the contacts it made, return the states."""
        world.step(cmds)
        for a, b in world.vehicle_contacts():  # seen at this step: the next log frame's
            self.contacts.append(((i + self.every) // self.every, int(a), int(b)))
        return world.state()

    def log(self, scn: Scenario, experts: Experts, ego_routes: list[tuple[int, list[int]]],
            frames: int | None = None, disturbed: np.ndarray | None = None) -> EpisodeLog:
        """The log of the episode, its first ``frames`` frames if given (an episode that
        stopped early; later contacts dropped)."""
        n = len(self.states) if frames is None else frames
        contacts = self.contacts if frames is None else [c for c in self.contacts if c[0] < n]
        return EpisodeLog(
            scenario=scn, time=np.arange(n) * self.every * self.dt, states=self.states[:n],
            size=self.size.copy(), cls=np.array([CLASS_IDS[c] for c in scn.classes]),
            valid=self.valid[:n], offroad=self.offroad[:n],
            contacts=np.array(contacts, dtype=int).reshape(-1, 3), lanes=self.lanes[:n],
            routes=[list(r) for r in experts.paths.routes],
            lane_changes=experts.lane_changes.copy(),
            events=[(e.vehicle, e.kind, e.fired_at) for e in experts.events],
            ego_routes=ego_routes, disturbed=disturbed)


def rollout(world: World, experts: Experts, rec: Recorder, st: VehicleStates, n_steps: int,
            on_frame: Callable[[int, VehicleStates], bool | None] | None = None,
            before: Callable[[int, VehicleStates], Generator] | None = None,
            override: Callable[[int, VehicleStates, np.ndarray], np.ndarray] | None = None,
            timings: dict[str, float] | None = None) -> Generator[Any, Any, int]:
    """The one simulation loop: every control step the experts command every vehicle and
    the world steps; ``rec`` logs a frame every ``rec.every`` steps. A generator (iterate it
    to the end, or ``yield from`` it); it returns the number of frames logged.

    Hooks, at control step i with the states st:

    - ``on_frame(i, st)`` after a frame is logged; True stops the episode there;
    - ``before(i, st)``, a generator run before the experts' commands (the closed loop
      plans there and yields its plan requests; anything it yields passes through);
    - ``override(i, st, cmds)`` returns the commands applied (the ego's tracker, agents
      driven from outside, disturbances, actuator faults);
    - ``timings`` gets the seconds spent in the experts ("traffic") and in physics and
      contact logging ("physics") added.
    """
    clock = time.perf_counter
    every = rec.every
    for i in range(n_steps + 1):
        if i % every == 0:
            rec.record(i // every, st, world, experts)
            if on_frame is not None and on_frame(i, st):
                return i // every + 1
        if i == n_steps:
            break
        if before is not None:
            yield from before(i, st)
        t0 = clock()
        cmds = experts.commands(st)
        t1 = clock()
        if override is not None:
            cmds = override(i, st, cmds)
        t2 = clock()
        st = rec.step(world, cmds, i)
        if timings is not None:
            timings["traffic"] += t1 - t0
            timings["physics"] += clock() - t2
    return n_steps // every + 1


def finish(steps: Generator[Any, Any, Any]) -> Any:
    """Run a generator that yields nothing to its end and return its value."""
    try:
        next(steps)
    except StopIteration as done:
        return done.value
    raise RuntimeError("finish: the generator yielded; drive it with its own loop")


def run_episode(scn: Scenario, cfg: ScenarioConfig, disturbances: Disturbances | None = None,
                on_frame: Callable[[int, VehicleStates], None] | None = None) -> EpisodeLog:
    """Simulate ``scn`` for ``cfg.duration`` seconds with experts driving every vehicle,
    their executed commands disturbed by ``disturbances`` if given (seeded by the scene).
    ``on_frame(i, st)`` sees the states at every log frame (i: the control step)."""
    graph = graph_for(scn.map)
    world = World(graph, scn.classes, cfg.world)
    st = world.reset(scn.spawns)
    rng = np.random.default_rng([scn.seed, 1])
    experts = make_experts(scn, world, cfg, rng)
    every = int(round(1.0 / (cfg.log_hz * cfg.world.dt_ctrl)))
    n_steps = int(round(cfg.duration / cfg.world.dt_ctrl))
    rec = Recorder(world, n_steps, every)
    frames = len(rec.states)
    ego_routes: list[tuple[int, list[int]]] = []
    disturbed = np.zeros((frames, world.n), bool)

    def frame(i: int, st: VehicleStates) -> None:
        if not ego_routes or ego_routes[-1][1] != experts.paths.routes[0]:
            ego_routes.append((i // every, list(experts.paths.routes[0])))
        if on_frame is not None:
            on_frame(i, st)

    override = None
    dist = disturbances if disturbances is not None and disturbances.on else None
    if dist is not None:
        drng = np.random.default_rng([scn.seed, 3])
        left = np.zeros(world.n)  # seconds of the current burst still to run
        offset = np.zeros((world.n, 2))
        dt = cfg.world.dt_ctrl

        def override(i: int, st: VehicleStates, cmds: np.ndarray) -> np.ndarray:
            nonlocal left
            start = (left <= 0) & (drng.random(world.n) < dist.rate * dt)
            k = int(start.sum())
            if k:
                left[start] = drng.uniform(*dist.duration, k)
                offset[start] = np.stack([drng.uniform(-dist.steer, dist.steer, k),
                                          drng.normal(0.0, dist.accel, k)], 1)
            active = left > 0
            left = np.maximum(left - dt, 0.0)
            disturbed[min((i + every) // every, frames - 1)] |= active
            return cmds + np.where(active[:, None], offset, 0.0)

    finish(rollout(world, experts, rec, st, n_steps, on_frame=frame, override=override))
    return rec.log(scn, experts, ego_routes, disturbed=disturbed)


def state_row(st) -> np.ndarray:
    """(N, len(LOG_FIELDS)) the log row of every vehicle (a dataset episode's or a closed
    loop's)."""
    return np.concatenate([st.xy, st.yaw[:, None], st.vel, st.speed[:, None], st.accel_body,
                           st.yaw_rate[:, None], st.steer[:, None]], axis=1)
