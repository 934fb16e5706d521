"""Closed loop: planner -> tracker -> low-level controller -> MuJoCo, among expert traffic.

One episode of a scene runs like this:

1. The scene's expert-driven episode (``sim.episode.run_episode``, exactly what the dataset
   logs) is the *reference run*: it sets the route goal (where the expert ego was at
   ``goal_time``) and, in log-replay mode, the other vehicles' motion.
2. The closed loop starts from the same spawns with the same driver draws. For the first
   ``warmup`` seconds (the observation history) the expert drives the ego too, so the two
   runs are identical up to the hand-over.
3. From then on, every ``1 / replan_hz`` s the ego's observation is built from the running
   10 Hz log by ``sim.perception.build_sample`` (the dataset's code) and the planner returns
   T x 3 poses; the tracker (the RTI MPC by default) turns them into (steer, accel) at
   20 Hz. The other vehicles are experts reacting to the ego (``reactive``) or replay the
   reference run (``log_replay``, non-reactive).
4. A planner that raises or returns non-finite or too-short trajectories is a *planner
   failure*: it is recorded, and the ego brakes to a comfortable stop until a later plan
   succeeds.
5. The 10 Hz log from the hand-over on is scored by ``sim.metrics.score_rollout``: the
   same code for every planner.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from mpc.model import BicycleParams
from mpc.reference import Reference
from mpc.tracking import (
    Command,
    MPCConfig,
    MPCTracker,
    PurePursuitTracker,
    StanleyTracker,
    Tracker,
    TrackerState,
)
from planners.base import (
    ExpertSnapshot,
    PlanContext,
    Planner,
    PlanningFailure,
    Trajectory,
    unprivileged,
)
from sim.episode import EpisodeLog, Recorder, make_experts, rollout, run_episode
from sim.metrics import (
    PLAN_COMFORT_HORIZON,
    Rollout,
    ahead_of,
    in_next_roadblock,
    plan_comfort,
    route_arclength,
    score_rollout,
)
from sim.perception import History, NoiseConfig, SampleConfig, build_sample, route_polyline
from sim.roads import candidate_lanes
from sim.routes import check_mode, planner_route, road_route
from sim.scenarios import CATALOGUE, Scenario, ScenarioConfig, graph_for
from sim.schema import COL
from sim.scores import EpisodeScores
from sim.vehicle import CLASS_IDS, VEHICLE_CLASSES, ActuatorFault, VehiclePerturbation
from sim.world import World

TRACKERS = ("mpc", "pure_pursuit", "stanley", "perfect")
MODES = ("reactive", "log_replay")


@dataclass(frozen=True)
class ClosedLoopConfig:
    """How a closed-loop episode runs."""

    scenario: ScenarioConfig = ScenarioConfig()
    sample: SampleConfig = SampleConfig()
    noise: NoiseConfig = NoiseConfig()
    """Perception noise on the other agents in the planner's observations."""
    replan_hz: float = 2.0
    tracker: str = "mpc"
    """mpc (RTI MPC on OSQP), pure_pursuit (+ PID speed), stanley, or perfect (no tracker:
    the ego is placed on the plan's reference at every control step, to tell planner
    errors from tracking errors)."""
    mode: str = "reactive"
    """reactive (the others are experts reacting to the ego) or log_replay (they replay the
    reference run)."""
    warmup: float = 2.0
    """The expert drives the ego this long first: the observation history [s]."""
    goal_time: float = 15.0
    """The route goal is where the expert ego was at this time of the reference run [s];
    the ego has until the end of the episode to get there (else a timeout)."""
    stop_at_goal: bool = True
    """The episode ends when the ego reaches the goal (CARLA-style route completion): a
    planner faster than the expert would otherwise drive on past the goal to the map's end,
    where no demonstration ever went."""
    ego_vehicle: VehiclePerturbation = VehiclePerturbation()
    """Physics perturbation of the ego's MuJoCo vehicle (friction, mass, actuator delay,
    steering bias), from the first step on; the trackers keep the nominal model."""
    route: str = "road"
    """What the planner is told of its route (sim.routes.ROUTE_MODES): ``road`` the
    roadblocks of the scene's route, so the planner chooses its lane; ``expert_lane`` the
    lane route that the ego's own expert keeps on the live closed-loop state (its MOBIL
    lane changes, made on every vehicle's true state, switch it): an *oracle*, labelled so
    in the tables; ``initial_lane`` the scene's initial lane route for the whole episode."""

    def __post_init__(self) -> None:
        check_mode(self.route, "ClosedLoopConfig.route")
        if self.tracker not in TRACKERS:
            raise ValueError(f"ClosedLoopConfig.tracker must be one of {TRACKERS}, got "
                             f"{self.tracker!r}")
        if self.mode not in MODES:
            raise ValueError(f"ClosedLoopConfig.mode must be one of {MODES}, got {self.mode!r}")
        dt = self.scenario.world.dt_ctrl
        per = 1.0 / (self.replan_hz * dt) if self.replan_hz > 0 else 0.0
        if not (self.replan_hz > 0 and abs(per - round(per)) < 1e-9
                and round(per) % round(1.0 / (self.scenario.log_hz * dt)) == 0):
            raise ValueError(f"ClosedLoopConfig.replan_hz ({self.replan_hz}) must divide the "
                             f"log rate ({self.scenario.log_hz:g} Hz)")
        history = self.sample.history * self.sample.step
        if not (history - 1e-9 <= self.warmup < self.scenario.duration - 1.0):
            raise ValueError(f"ClosedLoopConfig.warmup must cover the observation history "
                             f"({history:g} s) and leave time to drive, got {self.warmup}")
        if abs(self.warmup * self.scenario.log_hz - round(self.warmup * self.scenario.log_hz)
               ) > 1e-9:
            raise ValueError("ClosedLoopConfig.warmup must be a multiple of the log step")
        if not (self.warmup < self.goal_time <= self.scenario.duration):
            raise ValueError(f"ClosedLoopConfig.goal_time must be in (warmup, duration], got "
                             f"{self.goal_time}")


def make_tracker(name: str, params: BicycleParams | None = None) -> Tracker:
    """A tracker by name, with the identified vehicle parameters (mpc/params/car.json). The
    perfect tracker's stops and fallbacks are pure pursuit's (only its commands for a
    planner failure are used)."""
    params = params or BicycleParams.load("car")
    if name == "perfect":
        return PurePursuitTracker(params)
    if name == "mpc":
        return MPCTracker(params, MPCConfig())
    if name == "pure_pursuit":
        return PurePursuitTracker(params)
    if name == "stanley":
        return StanleyTracker(params)
    raise ValueError(f"unknown tracker {name!r}; known: {TRACKERS}")


@dataclass
class EpisodeResult:
    """One closed-loop episode: its scores, what went wrong, where the time went, and the
    10 Hz log (all vehicles, vehicle 0 the ego) with the plans and tracker predictions."""

    family: str
    seed: int
    planner: str
    scores: EpisodeScores
    planner_failures: list[tuple[float, str]]
    tracker_fallbacks: int
    timings: dict[str, float]
    log: EpisodeLog
    """The episode at the log rate, in the dataset's log type (sim.episode.EpisodeLog:
    states, off-road flags, contacts, lanes, routes), up to the goal; the ego is vehicle 0."""
    goal_s: float
    start_frame: int
    plans: list[tuple[float, np.ndarray]] = field(default_factory=list)
    """(time, (T + 1, 3) world poses from the current one)."""
    predictions: list[tuple[float, np.ndarray]] = field(default_factory=list)
    """(time, (N + 1, 2) the tracker's predicted positions), at the log frames."""
    plan_dt: float = math.nan
    """The step of the planner's poses [s] (plans[i] holds the current pose, then one pose
    per step)."""
    events: list[dict] = field(default_factory=list)
    """The scene's scripted events of the other vehicles: vehicle, kind, scheduled time and
    the time it fired [s] (None if it never did)."""

    @property
    def ego_routes(self) -> list[tuple[int, list[int]]]:
        """(first log frame, route) each time the planner was given another route
        (``route = "expert_lane"``), in the log's convention."""
        return self.log.ego_routes

    @property
    def time(self) -> np.ndarray:
        return self.log.time

    @property
    def states(self) -> np.ndarray:
        return self.log.states

    @property
    def size(self) -> np.ndarray:
        return self.log.size

    def summary(self) -> dict:
        """The JSON-able record of the episode (what ``eval-closed`` writes per episode)."""
        return {
            "family": self.family, "seed": self.seed, "planner": self.planner,
            "scores": self.scores.to_json(), "collisions": list(self.scores.collisions),
            "planner_failures": [{"time": t, "reason": r} for t, r in self.planner_failures],
            "tracker_fallbacks": self.tracker_fallbacks,
            "timings": {k: round(v, 4) for k, v in self.timings.items()},
            "goal_s": self.goal_s, "start_frame": self.start_frame,
            "ego_routes": [{"frame": f, "route": r} for f, r in self.ego_routes],
            "events": self.events,
            "plan_dt": None if math.isnan(self.plan_dt) else self.plan_dt,
            "log": {"time": np.round(self.time, 3).tolist(),
                    "xy": np.round(self.states[..., :2], 3).tolist(),
                    "yaw": np.round(self.states[..., COL["yaw"]], 4).tolist(),
                    "speed": np.round(self.states[..., COL["speed"]], 3).tolist(),
                    "size": self.size.tolist()},
            "plans": [{"time": t, "poses": np.round(p, 3).tolist()} for t, p in self.plans],
        }


def _check(scn: Scenario) -> str:
    """The required-manoeuvre check of the scene's family ('' for a scene outside the
    catalogue, such as a demo scene)."""
    fam = CATALOGUE.get(scn.family)
    return fam.check if fam is not None else ""


def _plan_comfort(ref: Reference, t: float, dt: float) -> float:
    """A plan's comfort (sim.metrics.plan_comfort) along the reference the tracker is handed
    (the spline from the ego's current state through the plan's poses), at the log step."""
    end = min(float(ref.times[-1]), t + PLAN_COMFORT_HORIZON)
    tt = t + dt * np.arange(int(np.floor((end - t) / dt + 1e-9)) + 1)
    s = ref.sample(tt, ascending=True)
    return plan_comfort(tt - t, s[:, :2], s[:, 2])


def _check_plan(traj: Trajectory) -> None:
    """A plan the tracker can follow: at least two poses (a cubic spline through the current
    pose and them); non-finite poses are refused by Trajectory itself."""
    if len(traj.poses) < 2:
        raise PlanningFailure(f"plan too short: {len(traj.poses)} pose(s), need at least 2")


def _replay_state(ref: EpisodeLog, t: float, idx: np.ndarray) -> tuple[np.ndarray, ...]:
    """Poses, velocities and yaw rates of vehicles ``idx`` in the reference log at time t
    (linear between the 10 Hz frames)."""
    dt = float(ref.time[1] - ref.time[0])
    f = min(t / dt, len(ref.time) - 1.0)
    i0 = int(math.floor(f))
    i1 = min(i0 + 1, len(ref.time) - 1)
    w = f - i0
    a, b = ref.states[i0, idx], ref.states[i1, idx]
    lerp = lambda c: (1 - w) * a[:, c] + w * b[:, c]  # noqa: E731
    y0, y1 = a[:, COL["yaw"]], b[:, COL["yaw"]]
    yaw = y0 + w * np.arctan2(np.sin(y1 - y0), np.cos(y1 - y0))
    vel = np.stack([lerp(COL["vx"]), lerp(COL["vy"])], 1)
    return np.stack([lerp(COL["x"]), lerp(COL["y"])], 1), yaw, vel, lerp(COL["yaw_rate"])


def _place_on(world: World, ref: Reference, t: float) -> None:
    """Perfect execution: the ego put at the reference's pose, velocity and yaw rate at time
    ``t``; the physics step that follows carries it on from there."""
    (x, y, yaw, v), (_, _, yaw1, _) = ref.sample(np.array([t, t + 0.05]))
    yaw_rate = (yaw1 - yaw) / 0.05
    world.place(np.array([0]), np.array([[x, y]]), np.array([yaw]),
                np.array([[v * np.cos(yaw), v * np.sin(yaw)]]), np.array([yaw_rate]))


@dataclass
class PlanRequest:
    """What a closed-loop episode asks of its driver at a replanning step: the observation
    (the sample) and the planner's context (pose, time and -- for the privileged planner --
    the live experts and true states). Answer with a Trajectory (tracked by the tracker), a
    :class:`Command`, or an Exception (a planner failure: the ego brakes to a stop)."""

    sample: dict
    context: PlanContext
    state: "object"
    """The true vehicle states (sim.world.VehicleStates) at this step."""
    size: np.ndarray
    """(N, 2) every vehicle's length and width [m], the ego first."""
    others: dict = field(default_factory=dict)
    """vehicle -> its observation (a sample from its own frame and route, told as the ego's
    is: closed_loop.route), for the agents other than the ego (episode_steps' ``agents``)."""


class PlannerError(RuntimeError):
    """A planner raised something other than a PlanningFailure: the run stops, naming the
    planner and the scene (a programming error is not a driving result)."""


def check_route(planner: Planner, cfg: ClosedLoopConfig) -> None:
    """A ValueError unless a learned planner's training samples were told the route the
    way this closed loop tells it (``cfg.route``): a checkpoint trained on one kind of
    route sample would otherwise be driven, silently, on inputs it never saw."""
    trained = getattr(planner, "sample_route", None)
    if trained is not None and trained != cfg.route:
        raise ValueError(f"planner {planner.name} was trained on samples with route = "
                         f"{trained!r}, the closed loop runs route = {cfg.route!r}: drive "
                         f"it with --set closed_loop.route={trained} or train it on data "
                         f"generated with --set route={cfg.route}")


def run_closed_loop(scn: Scenario, planner: Planner, cfg: ClosedLoopConfig = ClosedLoopConfig(),
                    reference: EpisodeLog | None = None,
                    reference_progress: float | None = None,
                    params: BicycleParams | None = None) -> EpisodeResult:
    """Run ``planner`` on scene ``scn`` (see the module docstring).

    Args:
        reference: the scene's expert-driven episode (computed when None).
        reference_progress: the EP reference (PDM-Closed's progress on this scene) [m].
    """
    check_route(planner, cfg)
    steps = episode_steps(scn, cfg, reference, reference_progress, params, planner.name)
    next(steps)
    planner.reset()
    answer = None
    try:
        while True:
            req = steps.send(answer)
            try:
                answer = planner.plan(req.sample, unprivileged(planner, req.context))
            except PlanningFailure as e:  # declared: the episode records it and goes on
                answer = e
            except Exception as e:  # a bug in the planner must not read as bad driving
                raise PlannerError(f"planner {planner.name} raised {type(e).__name__} on "
                                   f"scene {scn.family} (seed {scn.seed}) at t = "
                                   f"{req.context.time:.1f} s: {e}") from e
    except StopIteration as done:
        return done.value


@dataclass(frozen=True)
class PlannedIn:
    """An answer to a plan request with the seconds its planning took: what a driver that
    plans several episodes in one call (:func:`run_closed_loop_batch`) sends, so that an
    episode's planner time is its share of the call, not the time it waited for the
    others."""

    answer: object
    seconds: float


def batchable(planner: Planner) -> bool:
    """Whether a planner can plan several episodes in one call: one that reads no
    per-episode context (a learned planner) and plans by ``plan_batch``."""
    return not planner.needs_context and type(planner).plan is Planner.plan


def run_closed_loop_batch(scns: list[Scenario], planner: Planner,
                          cfg: ClosedLoopConfig = ClosedLoopConfig(),
                          references: list[EpisodeLog | None] | None = None,
                          reference_progress: list[float | None] | None = None,
                          params: BicycleParams | None = None) -> list[EpisodeResult]:
    """Run ``planner`` on the scenes in lock-step, their plan requests answered by one
    ``plan_batch`` call per replanning step (the scenes that are still driving). Each
    episode is the loop of :func:`run_closed_loop` but for the planner's numerics: torch's
    CPU kernels are not batch-invariant, so an episode depends on the scenes beside it
    (the same scenes in the same order give the same episodes). A planner that is not
    :func:`batchable` drives the scenes one at a time."""
    n = len(scns)
    references = references or [None] * n
    reference_progress = reference_progress or [None] * n
    if not batchable(planner) or n == 1:
        return [run_closed_loop(s, planner, cfg, r, p, params)
                for s, r, p in zip(scns, references, reference_progress, strict=True)]
    check_route(planner, cfg)
    steps = [episode_steps(s, cfg, r, p, params, planner.name)
             for s, r, p in zip(scns, references, reference_progress, strict=True)]
    for g in steps:
        next(g)
    planner.reset()
    results: dict[int, EpisodeResult] = {}
    asks: dict[int, PlanRequest] = {}

    def send(i: int, answer) -> None:
        try:
            asks[i] = steps[i].send(answer)
        except StopIteration as done:
            results[i] = done.value
            asks.pop(i, None)

    for i in range(n):
        send(i, None)
    while asks:
        live = sorted(asks)
        first = asks[live[0]].sample
        samples = {k: np.stack([np.asarray(asks[i].sample[k]) for i in live]) for k in first}
        t0 = time.perf_counter()
        try:
            poses = planner.plan_batch(samples)
        except Exception as e:  # a bug in the planner must not read as bad driving
            raise PlannerError(f"planner {planner.name} raised {type(e).__name__} on scenes "
                               f"{[f'{scns[i].family} (seed {scns[i].seed})' for i in live]}"
                               f" at t = {asks[live[0]].context.time:.1f} s: {e}") from e
        share = (time.perf_counter() - t0) / len(live)
        for j, i in enumerate(live):
            try:
                answer = Trajectory(poses[j], planner.dt)
            except PlanningFailure as e:  # declared: the episode records it and goes on
                answer = e
            send(i, PlannedIn(answer, share))
    return [results[i] for i in range(n)]


def _agent_controls(answer: dict, agents: tuple[int, ...]) -> dict[int, Command]:
    """The other agents' Controls of a dict answer (vehicle -> Command; the ego is key 0);
    a vehicle left out is driven by its expert this step."""
    out = {}
    for j, c in answer.items():
        if j == 0:
            continue
        if j not in agents:
            raise ValueError(f"vehicle {j} is not an agent of this episode (agents {agents})")
        if not isinstance(c, Command) or not (math.isfinite(c.steer)
                                               and math.isfinite(c.accel)):
            raise ValueError(f"vehicle {j}: an agent's action must be a finite Command, got "
                             f"{c!r}")
        out[int(j)] = c
    return out


def episode_steps(scn: Scenario, cfg: ClosedLoopConfig = ClosedLoopConfig(),
                  reference: EpisodeLog | None = None, reference_progress: float | None = None,
                  params: BicycleParams | None = None, name: str = "driver",
                  agents: tuple[int, ...] = ()):
    """One closed-loop episode, as a generator (run_closed_loop and the Gymnasium /
    PettingZoo environments drive it) over the one simulation loop, sim.episode.rollout,
    with an :class:`Episode`'s planner and tracker hooks. It first yields the planner's
    PlanContext, then a :class:`PlanRequest` at every replanning step (``replan_hz``) and
    takes the answer by ``send``; it returns the EpisodeResult (StopIteration.value), under
    the driver's ``name``. ``agents``: other vehicles driven from outside too (the
    multi-agent environment): each request then carries their observations, and a dict
    answer {0: the ego's answer, j: Command} drives them (a vehicle left out of it is driven
    by its expert for that step)."""
    ep = Episode(scn, cfg, reference, reference_progress, params, agents)
    yield ep.context()
    frames = yield from rollout(ep.world, ep.experts, ep.rec, ep.start, ep.n_steps,
                                on_frame=ep.frame, before=ep.plan, override=ep.ego_command,
                                timings=ep.timings)
    return ep.result(frames, name)


class Episode:
    """The state of one closed-loop episode between the simulation loop's hooks: the world
    and its experts, the tracker, the running 10 Hz history the observations are built
    from, the command the ego holds until the next plan, and what the result records
    (plans, MPC predictions, planner failures, timings). :func:`episode_steps` drives it."""

    def __init__(self, scn: Scenario, cfg: ClosedLoopConfig, reference: EpisodeLog | None,
                 reference_progress: float | None, params: BicycleParams | None,
                 agents: tuple[int, ...]):
        sc = cfg.scenario
        self.scn, self.cfg, self.agents = scn, cfg, agents
        self.reference = run_episode(scn, sc) if reference is None else reference
        self.reference_progress = reference_progress
        self.graph = graph = graph_for(scn.map)
        pert = cfg.ego_vehicle
        if pert.clean:
            self.world = World(graph, scn.classes, sc.world)
            self.fault = None
        else:
            nominal = [VEHICLE_CLASSES[c] for c in scn.classes]
            self.world = World(graph, scn.classes, sc.world,
                               params=[pert.built(nominal[0])] + nominal[1:],
                               controller_params=nominal)
            self.fault = ActuatorFault(pert, sc.world.dt_ctrl)
        world = self.world
        self.start = world.reset(scn.spawns)
        self.experts = make_experts(scn, world, sc, np.random.default_rng([scn.seed, 1]))
        self.noise_rng = np.random.default_rng([scn.seed, 2])
        self.tracker = make_tracker(cfg.tracker, params)
        self.route = scn.ego_route  # the planners' route (a plan_route where there is one)
        self.line = route_polyline(graph, self.route)  # navigation command, route progress
        ref_states = self.reference.states
        s_ref = route_arclength(self.line, ref_states[:, 0, :2], ref_states[:, 0, COL["yaw"]])
        f_goal = min(int(round(cfg.goal_time * sc.log_hz)), len(s_ref) - 1)
        self.check = _check(scn)
        if self.check:  # the goal lies past the manoeuvre, where the expert did it
            done = self._done(ref_states[:, :, :2], ref_states[:, :, COL["yaw"]])
            after = np.flatnonzero(done[f_goal:])
            f_goal += int(after[0]) if len(after) else 0
        self.goal_s = float(s_ref[f_goal])

        self.dt = dt = sc.world.dt_ctrl
        self.every_log = int(round(1.0 / (sc.log_hz * dt)))
        self.every_plan = int(round(1.0 / (cfg.replan_hz * dt)))
        self.n_steps = int(round(sc.duration / dt))
        self.i_warm = int(round(cfg.warmup / dt))
        self.rec = Recorder(world, self.n_steps, self.every_log)
        cls = np.array([CLASS_IDS[c] for c in scn.classes])
        self.hist = History(self.rec.states, self.rec.valid, world.size, cls,
                            self.every_log * dt)
        self.others = np.arange(1, world.n)

        self.live = list(scn.routes[0])  # the ego expert's route now (its lane changes switch it)
        self.ego_routes: list[tuple[int, list[int]]] = []
        self.reference_traj: Reference | None = None
        self.control: Command | None = None  # a low-level command, held to the next request
        self.agent_controls: dict[int, Command] = {}
        self.failures: list[tuple[float, str]] = []
        self.plans: list[tuple[float, np.ndarray]] = []
        self.plan_comforts: list[float] = []  # each plan's own comfort (NAVSIM's C)
        self.plan_dt = math.nan
        self.predictions: list[tuple[float, np.ndarray]] = []
        self.timings = dict.fromkeys(("physics", "traffic", "observation", "planner",
                                      "tracker", "scoring"), 0.0)

    def context(self) -> PlanContext:
        """The planner's context before the episode (its reset)."""
        return PlanContext(graph=self.graph, route=planner_route(self.cfg.route, self.graph,
                                                                 self.route, self.live))

    def frame(self, i: int, st) -> bool:
        """At a log frame: keep the MPC's prediction; stop once the ego reached the goal."""
        cfg, tracker = self.cfg, self.tracker
        if i > self.i_warm and isinstance(tracker, MPCTracker) and tracker.last_solution:
            self.predictions.append((i * self.dt, tracker.last_solution["x"][:, :2].copy()))
        if not (cfg.stop_at_goal and i > self.i_warm
                and route_arclength(self.line, st.xy[:1], st.yaw[:1])[0] >= self.goal_s):
            return False
        # A must-act scene ends at the goal only with its manoeuvre done (a slow vehicle
        # may still be ahead of an ego that reached the goal later than the expert).
        return not self.check or bool(self._done(st.xy[None], st.yaw[None])[0])

    def _done(self, xy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """(F,) per frame of every vehicle's poses (xy (F, N, 2), yaw (F, N)): the scene's
        required manoeuvre is done (sim.metrics: the pass check, or the ego in the route's
        next roadblock)."""
        if self.check == "pass":
            return ahead_of(self.line, xy, yaw, self.reference.size, self.scn.targets)
        return in_next_roadblock(self.graph, self.route, xy[:, 0], yaw[:, 0])

    def plan(self, i: int, st):
        """At a replanning step after the warm-up: the plan request and its answer."""
        cfg, graph, clock = self.cfg, self.graph, time.perf_counter
        if i < self.i_warm or (i - self.i_warm) % self.every_plan:
            return
        t = i * self.dt
        t0 = clock()
        routes = self.experts.paths.routes
        if cfg.route == "expert_lane" and list(routes[0]) != self.live:
            self.live = list(routes[0])
            self.ego_routes.append((i // self.every_log, list(self.live)))
        given = planner_route(cfg.route, graph, self.route, self.live)
        seen = self.hist.upto(i // self.every_log)  # what has been driven: no future
        sample = build_sample(seen, i // self.every_log, 0, graph, cfg.sample, route=given,
                              noise=cfg.noise, rng=self.noise_rng)
        t1 = clock()
        pose = np.array([st.xy[0, 0], st.xy[0, 1], st.yaw[0]])
        ctx = PlanContext(graph=graph, route=given, pose=pose, time=t,
                          privileged=ExpertSnapshot(self.experts, st))
        others_obs = {j: build_sample(seen, i // self.every_log, j, graph, cfg.sample,
                                      route=planner_route(cfg.route, graph,
                                                          self.scn.routes[j], routes[j]))
                      for j in self.agents}
        answer = yield PlanRequest(sample, ctx, st, self.world.size, others_obs)
        planned_in = None
        if isinstance(answer, PlannedIn):  # a batched driver: its share of the forward
            planned_in, answer = answer.seconds, answer.answer
        self.agent_controls = {}
        if isinstance(answer, dict):  # the ego's answer and the other agents' controls
            self.agent_controls = _agent_controls(answer, self.agents)
            answer = answer.get(0, Command(0.0, 0.0))
        self.control = None
        try:
            if isinstance(answer, Exception):
                raise answer
            if isinstance(answer, Command):
                if not (math.isfinite(answer.steer) and math.isfinite(answer.accel)):
                    raise PlanningFailure(f"non-finite control {answer}")
                self.control, self.reference_traj = answer, None
            else:
                if not isinstance(answer, Trajectory):
                    raise TypeError(f"a plan request needs a Trajectory, a Command or "
                                    f"an Exception, got {type(answer).__name__}")
                _check_plan(answer)
                self.reference_traj = Reference.from_plan(answer.poses, answer.dt, pose[:2],
                                                          float(pose[2]), t,
                                                          max(float(st.speed[0]), 0.0))
                self.plans.append((t, self.reference_traj.poses.copy()))
                self.plan_comforts.append(_plan_comfort(self.reference_traj, t,
                                                        self.every_log * self.dt))
                self.plan_dt = float(answer.dt)
        except PlanningFailure as e:  # declared: recorded and scored; anything else raises
            self.failures.append((t, f"{type(e).__name__}: {e}"))
            self.reference_traj, self.control = None, None
        self.timings["observation"] += t1 - t0
        self.timings["planner"] += clock() - t1 if planned_in is None else planned_in

    def ego_command(self, i: int, st, cmds: np.ndarray) -> np.ndarray:
        """Every vehicle's expert has run, the ego's too: its state (route progress,
        lane-change decisions) is what the privileged expert planner rolls forward. Once
        the planner drives, the tracker's command replaces the expert's for the ego."""
        cfg, tracker = self.cfg, self.tracker
        t0 = time.perf_counter()
        if i >= self.i_warm:
            t = i * self.dt
            ts = TrackerState(x=float(st.xy[0, 0]), y=float(st.xy[0, 1]), yaw=float(st.yaw[0]),
                              v=float(st.speed[0]), steer=float(st.steer[0]),
                              accel=float(st.accel_body[0, 0]))
            if self.control is not None:  # a low-level command, held until the next request
                cmd = self.control
            elif self.reference_traj is None:
                cmd, _ = tracker.stop(ts, t, "planner failure")
            elif cfg.tracker == "perfect":
                _place_on(self.world, self.reference_traj, t)
                cmd = None
            else:
                cmd, _ = tracker.command(ts, self.reference_traj, t)
            cmds[0] = (0.0, 0.0) if cmd is None else (cmd.steer, cmd.accel)
            self.timings["tracker"] += time.perf_counter() - t0
            if cfg.mode == "log_replay":
                self.world.place(self.others,
                                 *_replay_state(self.reference, t, self.others))
        for j, c in self.agent_controls.items():  # agents driven from outside (PettingZoo)
            cmds[j] = (c.steer, c.accel)
        if self.fault is not None:
            cmds[0] = self.fault(cmds[0])
        return cmds

    def result(self, frames: int, name: str) -> EpisodeResult:
        """The scored episode, from the hand-over on (``frames``: the frames logged)."""
        cfg, graph, route = self.cfg, self.graph, self.route
        t0 = time.perf_counter()
        f0 = self.i_warm // self.every_log
        log = self.rec.log(self.scn, self.experts, self.ego_routes, frames=frames)
        states, valid, times = log.states, log.valid, log.time
        r = Rollout(time=times[f0:],
                    xy=states[f0:, :, :2], yaw=states[f0:, :, COL["yaw"]],
                    speed=states[f0:, :, COL["speed"]],
                    valid=valid[f0:], size=self.world.size, route=route)
        s_end = float(route_arclength(self.line, states[-1:, 0, :2],
                                      states[-1:, 0, COL["yaw"]])[0])
        on_route = set(candidate_lanes(graph, route + self.reference.routes[0]))
        if cfg.route == "road":  # every lane of the route's roadblocks is on the route
            on_route |= road_route(graph, route).lanes
        scores = score_rollout(graph, r, reference_progress=self.reference_progress,
                               goal_s=self.goal_s, timeout=s_end < self.goal_s - 0.5,
                               route_lanes=sorted(on_route), check=self.check,
                               targets=self.scn.targets, plan_comforts=self.plan_comforts)
        timings = self.timings
        timings["scoring"] += time.perf_counter() - t0
        timings["simulated"] = float(times[-1])
        n_fallback = sum(not s.ok for _, s in self.tracker.log)
        scores = replace(scores, planner_failures=len(self.failures))
        events = [{"vehicle": e.vehicle, "kind": e.kind, "time": e.time,
                   "fired": None if math.isnan(e.fired_at) else round(float(e.fired_at), 3)}
                  for e in self.experts.events if e.vehicle != 0]
        return EpisodeResult(self.scn.family, self.scn.seed, name, scores, self.failures,
                             n_fallback, timings, log, self.goal_s, f0, self.plans,
                             self.predictions, self.plan_dt, events)
