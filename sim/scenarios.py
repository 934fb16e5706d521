"""The scenario catalogue: registered families, each one function from (rng, config) to a
:class:`Scenario` (map, vehicles, spawns, routes, driver overrides, scripted events), and a
seeded sampler over them whose *ego* mix is long-tailed.

Vehicle 0 is always the ego. Its family decides the map and the ego's intended manoeuvre;
the other vehicles get random routes over the whole map, so at intersections, roundabouts,
merges and U-turns they turn, merge and U-turn whatever the ego does. Rare ego manoeuvres
are therefore common among the other vehicles, which is what FUMP learns from.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Callable

import numpy as np

from sim.experts import DriverDistribution, Event, ExpertConfig, oncoming_lanes, random_route
from sim.metrics import CHECKS
from sim.roads import LaneGraph, MapConfig, build_map, is_lane_drop
from sim.vehicle import VEHICLE_CLASSES
from sim.world import Spawn, WorldConfig

MANOEUVRES = ("stationary", "cruise", "stop_and_go", "lane_change", "overtake", "merge",
              "turn_left", "turn_right", "uturn", "roundabout")
"""Manoeuvre labels, as classified from logged geometry (see sim.labels.classify)."""
RARE_MANOEUVRES = ("overtake", "merge", "turn_left", "turn_right", "uturn", "roundabout")

def _default_mix() -> dict[str, float]:
    return dict(DEFAULT_EGO_MIX)  # derived from the catalogue below


@dataclass(frozen=True)
class ScenarioConfig:
    """How scenes are sampled and run."""

    duration: float = 20.0
    """Episode length [s]."""
    log_hz: float = 10.0
    """Logging rate [Hz]; a divisor of the control rate."""
    vehicles: tuple[int, int] = (11, 15)
    """Range of the number of vehicles in a scene, ego included."""
    van_fraction: float = 0.15
    """Share of vans among the other vehicles."""
    truck_fraction: float = 0.1
    """Share of trucks among the other vehicles (intersection, roundabout and U-turn maps,
    whose turns are too tight for vans and trucks, get cars only)."""
    ego_mix: dict[str, float] = field(default_factory=_default_mix)
    """Weight of each family for the ego (normalised); families left out are never drawn."""
    drivers: DriverDistribution = DriverDistribution()
    experts: ExpertConfig = ExpertConfig()
    world: WorldConfig = WorldConfig(markings=False)

    def __post_init__(self) -> None:
        if not (5.0 <= self.duration <= 600.0):
            raise ValueError(f"ScenarioConfig.duration must be in [5, 600] s, got "
                             f"{self.duration}")
        ratio = 1.0 / (self.log_hz * self.world.dt_ctrl)
        if self.log_hz <= 0 or abs(ratio - round(ratio)) > 1e-9:
            raise ValueError(f"ScenarioConfig.log_hz ({self.log_hz}) must divide the control "
                             f"rate ({1 / self.world.dt_ctrl:g} Hz)")
        lo, hi = self.vehicles
        if not (2 <= lo <= hi <= 40):
            raise ValueError(f"ScenarioConfig.vehicles must be 2 <= low <= high <= 40, got "
                             f"{self.vehicles}")
        for name in ("van_fraction", "truck_fraction"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"ScenarioConfig.{name} must be in [0, 1]")
        if self.van_fraction + self.truck_fraction > 1.0:
            raise ValueError("ScenarioConfig: van_fraction + truck_fraction must be <= 1")
        if not isinstance(self.ego_mix, dict) or not self.ego_mix:
            raise ValueError("ScenarioConfig.ego_mix must be a non-empty table family = weight")
        for k, w in self.ego_mix.items():
            if k not in FAMILIES:
                raise ValueError(f"ScenarioConfig.ego_mix: unknown family {k!r}; known: "
                                 f"{sorted(FAMILIES)}")
            if not (isinstance(w, (int, float)) and math.isfinite(w) and w >= 0):
                raise ValueError(f"ScenarioConfig.ego_mix.{k} must be a weight >= 0, got {w!r}")
        if sum(self.ego_mix.values()) <= 0:
            raise ValueError("ScenarioConfig.ego_mix: the weights sum to zero")

    def __hash__(self) -> int:  # the mix dict would make the generated hash fail
        return hash(tuple((f.name, str(getattr(self, f.name))) for f in fields(self)))

    def mix(self) -> tuple[list[str], np.ndarray]:
        names = sorted(self.ego_mix)
        w = np.array([float(self.ego_mix[k]) for k in names])
        return names, w / w.sum()


@dataclass
class Scenario:
    """One scene to simulate; vehicle 0 is the ego."""

    family: str
    intent: str
    """The ego manoeuvre the family is built to produce (a :data:`MANOEUVRES` label)."""
    map: MapConfig
    classes: list[str]
    spawns: list[Spawn]
    routes: list[list[int]]
    events: list[Event] = field(default_factory=list)
    overrides: dict[int, dict[str, float]] = field(default_factory=dict)
    """Driver parameters fixed for some vehicles: {vehicle: {field: value}}."""
    arms: tuple[int, int] = (-1, -1)
    """Entry and exit arm of the ego (intersections and roundabouts), else -1."""
    seed: int = 0
    targets: tuple[int, ...] = ()
    """The vehicles the ego must end up ahead of (the ``pass`` check of a must-act family,
    sim.metrics.passed): a stalled obstacle, a slow vehicle to overtake."""
    plan_route: tuple[int, ...] = ()
    """The ego's route as the planners are told it and as it is scored, where it differs
    from the lane route its expert starts on (``routes[0]``): a turn that only another lane
    reaches (route_lane_change; the expert's scripted lane change takes it). Empty: the
    expert's own route."""

    @property
    def ego_route(self) -> list[int]:
        """The ego's route for the planners and the scores (plan_route, else routes[0])."""
        return list(self.plan_route or self.routes[0])

    def to_dict(self) -> dict:
        extra = {"targets": list(self.targets)} if self.targets else {}
        if self.plan_route:
            extra["plan_route"] = list(self.plan_route)
        return extra | {
            "family": self.family, "intent": self.intent, "seed": self.seed,
            "map": {f.name: getattr(self.map, f.name) for f in fields(self.map)},
            "classes": list(self.classes),
            "spawns": [[sp.lane, sp.s, sp.speed, sp.d] for sp in self.spawns],
            "routes": [list(map(int, r)) for r in self.routes],
            "events": [_event_dict(e) for e in self.events],
            "overrides": {str(k): v for k, v in self.overrides.items()},
            "arms": list(self.arms),
        }


def _event_dict(e: Event) -> dict:
    """An event's fields for the scene record (its run state left out, and its ``route``
    only where it has one, so records of events without one are as before)."""
    out = {f.name: getattr(e, f.name) for f in fields(e) if f.name not in ("done", "fired_at")}
    if out["route"]:
        out["route"] = list(out["route"])
    else:
        del out["route"]
    return out


_GRAPHS: dict[MapConfig, LaneGraph] = {}


def graph_for(cfg: MapConfig) -> LaneGraph:
    """The lane graph of ``cfg``, built once per process (maps are pure functions of cfg)."""
    g = _GRAPHS.get(cfg)
    if g is None:
        if len(_GRAPHS) > 64:
            _GRAPHS.clear()
        g = _GRAPHS[cfg] = build_map(cfg)
    return g


# --- building scenes -----------------------------------------------------------------------


class _Scene:
    """Accumulates vehicles, keeping footprints (plus a gap) apart."""

    def __init__(self, family: str, intent: str, mcfg: MapConfig, rng: np.random.Generator,
                 cfg: ScenarioConfig) -> None:
        self.family, self.intent, self.mcfg, self.rng, self.cfg = family, intent, mcfg, rng, cfg
        self.graph = graph_for(mcfg)
        self.classes: list[str] = []
        self.spawns: list[Spawn] = []
        self.routes: list[list[int]] = []
        self.events: list[Event] = []
        self.overrides: dict[int, dict[str, float]] = {}
        self.arms = (-1, -1)
        self.targets: tuple[int, ...] = ()
        self.plan_route: tuple[int, ...] = ()
        self._placed: list[tuple[np.ndarray, float, float, float]] = []
        self.n_target = int(rng.integers(cfg.vehicles[0], cfg.vehicles[1] + 1))

    def _free(self, xy: np.ndarray, yaw: float, half: float, half_w: float) -> bool:
        for pxy, pyaw, ph, pw in self._placed:
            c, s = math.cos(pyaw), math.sin(pyaw)
            d = xy - pxy
            along, side = c * d[0] + s * d[1], -s * d[0] + c * d[1]
            if abs(along) < half + ph and abs(side) < half_w + pw:
                return False
        return True

    def put(self, lane: int, s: float, cls: str = "car", speed: float | None = None,
            route: list[int] | None = None, gap: float = 6.0) -> int | None:
        """Add a vehicle at (lane, s) if it is free; returns its index or None."""
        ln = self.graph.lanes[lane]
        p = VEHICLE_CLASSES[cls]
        if not (p.length / 2 <= s <= ln.length - p.length / 2):
            return None
        xy = ln.to_xy(np.array(s))
        yaw = float(ln.heading_at(np.array(s)))
        half, half_w = p.length / 2 + gap / 2, p.width / 2 + 0.3
        if not self._free(xy, yaw, half, half_w):
            return None
        self._placed.append((xy, yaw, half, half_w))
        if speed is None:
            speed = float(self.rng.uniform(0.6, 0.9) * ln.speed_limit)
        if route is None:
            route = self.random_route(lane, s)
            left = sum(self.graph.lanes[k].length for k in route) - s
            if left < speed ** 2 / 3.0 + 30.0:  # it could not stop comfortably before the end
                self._placed.pop()
                return None
        self.classes.append(cls)
        self.spawns.append(Spawn(lane=lane, s=float(s), speed=float(speed)))
        self.routes.append(route)
        return len(self.classes) - 1

    def random_route(self, lane: int, s: float) -> list[int]:
        """Random successors from ``lane`` until the route outlasts the episode."""
        # Turns are twice as likely as going straight on: the other vehicles' manoeuvres
        # should be diverse.
        return random_route(self.graph, lane, self.rng, self.cfg.duration * 16.0 + 40.0 + s,
                            turn_weight=2.0)

    def other_class(self) -> str:
        u = self.rng.uniform()
        if self.mcfg.family in ("roundabout", "uturn", "intersection"):
            return "car"
        if u < self.cfg.truck_fraction:
            return "truck"
        if u < self.cfg.truck_fraction + self.cfg.van_fraction:
            return "van"
        return "car"

    def fill(self, lanes: list[int], margin_end: float = 25.0, margin_start: float = 5.0,
             keep_clear: Callable[[int, float], bool] | None = None,
             near: float = 70.0, share: float = 1.0) -> None:
        """Add random other vehicles on ``lanes`` within ``near`` metres of the ego's start
        (so that they appear in its samples): ``share`` of the places still open in the
        scene's vehicle count."""
        upto = len(self.classes) + int(share * (self.n_target - len(self.classes)))
        ego = self.graph.lanes[self.spawns[0].lane].to_xy(np.array(self.spawns[0].s))
        # Only the stretches of the lanes near the ego: sample s on them.
        spans = []
        for i in lanes:
            ln = self.graph.lanes[i]
            close = np.flatnonzero(np.linalg.norm(ln.centerline - ego, axis=1) < near)
            lo = max(ln.s[close[0]] if len(close) else np.inf, margin_start + 3.0)
            hi = min(ln.s[close[-1]] if len(close) else -np.inf, ln.length - margin_end)
            if hi > lo:
                spans.append((i, lo, hi))
        if not spans:
            return
        weights = np.array([hi - lo for _, lo, hi in spans])
        tries = 0
        while len(self.classes) < upto and tries < 400:
            tries += 1
            lane, lo, hi = spans[int(self.rng.choice(len(spans), p=weights / weights.sum()))]
            s = float(self.rng.uniform(lo, hi))
            if keep_clear is not None and keep_clear(lane, s):
                continue
            self.put(lane, s, self.other_class())

    def no_lane_change(self, i: int) -> None:
        self.overrides.setdefault(i, {})["lane_change_threshold"] = 99.0

    def build(self, seed: int) -> Scenario:
        return Scenario(self.family, self.intent, self.mcfg, self.classes, self.spawns,
                        self.routes, self.events, self.overrides, self.arms, seed,
                        tuple(self.targets), tuple(self.plan_route))


class SceneDrawError(Exception):
    """A draw of a family's scene cannot hold one of its key vehicles or lanes; the sampler
    draws again (an explicit exception, not an assert: ``python -O`` keeps the check)."""


def _need(value, what: str):
    """``value``, or SceneDrawError when the scene could not place ``what``."""
    if value is None:
        raise SceneDrawError(f"could not place the {what}")
    return value


def _road_lanes(g: LaneGraph, kinds: tuple[str, ...] = ("road",)) -> list[int]:
    return [ln.id for ln in g.lanes if ln.kind in kinds]


def _forward(g: LaneGraph) -> list[int]:
    """Lanes heading +x at their start (the forward direction of straight-ish maps)."""
    return [ln.id for ln in g.lanes if ln.kind == "road" and math.cos(ln.headings[0]) > 0.5]


def _highway(rng: np.random.Generator, lanes: tuple[int, int] = (2, 3),
             curve: bool | None = None) -> MapConfig:
    # Parameters come from short lists so that a worker meets the same maps again (a map is
    # built once per process).
    n = int(rng.integers(lanes[0], lanes[1] + 1))
    limit = float(rng.choice([12.0, 13.0, 14.0, 15.0, 16.0]))
    if curve is None:
        curve = bool(rng.uniform() < 0.4)
    if curve:
        return MapConfig(family="curve", lanes_per_direction=n, length=600.0,
                         radius=float(rng.choice([80.0, 110.0, 140.0])),
                         angle=float(rng.choice([-1, 1]) * rng.choice([0.4, 0.6, 0.8])),
                         speed_limit=limit)
    return MapConfig(family="straight", lanes_per_direction=n, length=500.0,
                     speed_limit=limit)


def _ego_on(scene: _Scene, lane: int, s: float, speed_frac: float = 0.85,
            route: list[int] | None = None) -> int:
    ln = scene.graph.lanes[lane]
    i = scene.put(lane, s, "car", speed=speed_frac * ln.speed_limit, route=route)
    if i != 0:
        raise SceneDrawError("the ego's start is not free")
    return i


ABILITY_NAMES = ("merging", "overtaking", "emergency_brake", "give_way", "roundabout", "uturn")
"""Bench2Drive's abilities (and ours: roundabout, U-turn) that a family can test."""


@dataclass(frozen=True)
class Intent:
    """What an episode of a family must show, measured from its logged geometry
    (sim.labels.check_intent): the ego's episode label is one of ``labels``; with
    ``heading`` set, the heading change is within ``tolerance`` of it [rad] (its magnitude
    with ``abs_heading``); ``measure`` adds one geometric check: ``"lane_shift"`` (moved
    about one lane width across) or ``"arms"`` (left a roundabout on the intended arms)."""

    labels: tuple[str, ...]
    heading: float | None = None
    tolerance: float = 0.0
    abs_heading: bool = False
    measure: str = ""

    def __post_init__(self) -> None:
        if self.measure not in ("", "lane_shift", "arms"):
            raise ValueError(f"Intent.measure must be '', 'lane_shift' or 'arms', got "
                             f"{self.measure!r}")


@dataclass(frozen=True)
class Family:
    """A scenario family, registered once: everything else (the default ego mix, the
    adversarial and long-tail splits, the abilities, the intent check) is derived from
    these."""

    build: Callable[[np.random.Generator, ScenarioConfig], _Scene]
    weight: float
    """Default weight in the ego's family mix; 0: a test-only family, never trained on."""
    adversarial: bool = False
    """Another vehicle is scripted to threaten the ego (the adversarial split)."""
    long_tail: bool = False
    """A rare ego manoeuvre (the closed-loop long-tail split)."""
    abilities: tuple[str, ...] = ()
    """The abilities (ABILITY_NAMES) it tests."""
    intent: Intent | None = None
    """What its episodes must show; None: judged by collisions, not by a manoeuvre (the
    adversarial families)."""
    check: str = ""
    """The required-manoeuvre check inside closed-loop success (CHECKS): ``"pass"`` the
    ego ends ahead of the scene's targets (interPlan's ``ego_sorts_obstacle``); ``""`` none
    (staying in lane can succeed). A family with a check is a *must-act* family."""


class SceneSpecError(ValueError):
    """A family's drawn parameters cannot make a valid scene (no neighbour lane, an
    obstacle beyond the route's end): refused, never replaced by an easier scene."""

    def __init__(self, family: str, name: str, why: str) -> None:
        super().__init__(f"family {family}: {name}: {why}")


CATALOGUE: dict[str, Family] = {}
FAMILIES: dict[str, Callable[[np.random.Generator, ScenarioConfig], _Scene]] = {}
"""Family name -> scene builder (CATALOGUE's builders)."""


def register(name: str, weight: float, *, adversarial: bool = False, long_tail: bool = False,
             abilities: tuple[str, ...] = (), intent: Intent | None = None,
             check: str = "") -> Callable:
    """Register a family's scene builder with its properties (see Family)."""
    unknown = [a for a in abilities if a not in ABILITY_NAMES]
    if (unknown or weight < 0 or name in CATALOGUE or (intent is None) != adversarial
            or check not in CHECKS):
        raise ValueError(f"register({name!r}): unknown abilities {unknown}, a negative "
                         f"weight, a second registration, a check not in {CHECKS}, or an "
                         f"intent missing (every non-adversarial family needs one) or "
                         f"given to an adversarial one")

    def deco(fn: Callable[[np.random.Generator, ScenarioConfig], _Scene]) -> Callable:
        CATALOGUE[name] = Family(fn, weight, adversarial, long_tail, tuple(abilities), intent,
                                 check)
        FAMILIES[name] = fn
        return fn
    return deco


# --- families --------------------------------------------------------------------------------


@register("cruise", 0.21, intent=Intent(("cruise",)))
def cruise(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego drives on along its lane; the map may be a highway, an intersection (ego
    straight through), a merge (ego on the main road), a lane drop (the ego beside the lane
    that ends, the others changing out of it), a road with one lane per direction (the
    others passing a stalled vehicle through the ego's lane once it has gone by), or a
    U-turn road or a roundabout that the ego leaves slowly behind a slow leader while the
    others turn round behind it."""
    kind = rng.choice(["highway", "highway", "intersection", "merge", "uturn", "uturn",
                       "roundabout", "lane_drop", "two_lane", "two_lane"])
    if kind == "highway":
        scene = _Scene("cruise", "cruise", _highway(rng), rng, cfg)
        g = scene.graph
        lane = int(rng.choice(_forward(g)))
        _ego_on(scene, lane, float(rng.uniform(20, 80)))
        ego_lane = lane

        def clear(ln: int, s: float) -> bool:  # nobody just ahead in the ego's lane
            return ln == ego_lane and 0 < s - scene.spawns[0].s < 50
        _others_meet(scene, ego_lane)
        scene.fill(_road_lanes(g), keep_clear=clear)
    elif kind == "intersection":
        scene = _intersection_scene("cruise", "cruise", "straight", rng, cfg)
    elif kind == "merge":
        scene = _Scene("cruise", "cruise", MapConfig(family="merge", length=500.0,
                                                     lanes_per_direction=2), rng, cfg)
        g = scene.graph
        main = [ln.id for ln in g.lanes if ln.kind == "road" and ln.centerline[0, 0] < 1.0
                and math.cos(ln.headings[0]) > 0.5]
        _ego_on(scene, int(rng.choice(main)), float(rng.uniform(30, 100)))
        _merge_others(scene)
    elif kind == "lane_drop":  # the others change out of the lane beside the ego's
        scene, fwd, bwd = _lane_drop_scene("cruise", "cruise", rng, cfg)
        beside = scene.graph.lanes[fwd].left
        s0 = scene.graph.lanes[beside].length - float(rng.uniform(*LANE_DROP_DISTANCE))
        _ego_on(scene, beside, s0)
        _drop_traffic(scene, fwd, bwd, s0, (-30.0, 50.0))
    elif kind == "two_lane":  # the others pass a stalled vehicle through the ego's lane
        scene = _Scene("cruise", "cruise", _two_lane(rng), rng, cfg)
        lane = _forward(scene.graph)[0]
        _ego_on(scene, lane, float(rng.uniform(40, 80)))
        _oncoming_others(scene, lane)
        s_ego = scene.spawns[0].s  # nobody behind the ego in its lane, nobody just ahead
        scene.fill([lane], share=0.5, keep_clear=lambda la, s: s - s_ego < 50)
    elif kind == "uturn":
        scene = _Scene("cruise", "cruise", MapConfig(family="uturn", length=250.0,
                                                     lanes_per_direction=2), rng, cfg)
        g = scene.graph
        back = [ln.id for ln in g.lanes if ln.kind == "road" and math.cos(ln.headings[0]) < -0.5]
        lane = int(rng.choice(back))
        _slow_leader(scene, lane, float(rng.uniform(5, 15)))
        _uturn_others(scene)
    else:
        scene = _Scene("cruise", "cruise", MapConfig(family="roundabout", length=160.0,
                                                     speed_limit=11.0), rng, cfg)
        lane = _arm_lanes(scene.graph, int(rng.integers(4)), incoming=False)[0]
        _slow_leader(scene, lane, float(rng.uniform(5, 15)))
        _roundabout_others(scene)
    scene.no_lane_change(0)
    return scene


def _slow_leader(scene: _Scene, lane: int, s0: float) -> None:
    """The ego at (lane, s0) behind a leader that keeps to a third of the speed limit."""
    v = float(scene.rng.uniform(0.3, 0.4)) * scene.graph.lanes[lane].speed_limit
    _ego_on(scene, lane, s0, speed_frac=v / scene.graph.lanes[lane].speed_limit)
    lead = scene.put(lane, s0 + float(scene.rng.uniform(15, 25)), "car", speed=v)
    _need(lead, "lead")
    scene.events.append(Event(time=0.0, vehicle=lead, kind="speed", speed=v))
    scene.no_lane_change(lead)


def _held(scene: _Scene, lane: int, s: float, stalled: bool, behind: tuple[float, float],
          followers: int) -> None:
    """A stalled vehicle, or a slow one (0.35-0.5 of the limit, no lane changes), at
    (lane, s) with ``followers`` cars U(``behind``) metres behind it in its lane."""
    rng, limit = scene.rng, scene.graph.lanes[lane].speed_limit
    v = 0.0 if stalled else float(rng.uniform(0.35, 0.5)) * limit
    cls = str(rng.choice(["car", "van"] if stalled else ["car", "van", "truck"]))
    j = scene.put(lane, s, cls, speed=v, route=[lane] if stalled else None, gap=2.0)
    if j is None:
        return
    scene.events.append(Event(time=0.0, vehicle=j, kind="stall") if stalled else
                        Event(time=0.0, vehicle=j, kind="speed", speed=v))
    scene.no_lane_change(j)
    for _ in range(followers):
        scene.put(lane, s - float(rng.uniform(*behind)), "car")


def _others_meet(scene: _Scene, ego_lane: int) -> None:
    """The situations of the must-act families for the other vehicles of a highway scene,
    so their demonstrations of those manoeuvres outnumber the ego's (the counts:
    sim.labels.passes, ``fump data stats``), each with probability 1/2 and 1-3 cars behind
    the held vehicle: a stalled vehicle on an oncoming lane 60-110 m ahead of the ego (its
    followers 35-80 m behind it, room to brake), a slow vehicle on an oncoming lane 60-100 m
    ahead (followers 20-45 m behind), and a slow vehicle on a same-direction lane beside the
    ego's, 25-50 m ahead (followers 15-40 m behind), and a vehicle parked on the kerb of the
    oncoming direction reaching into its lane (parked_nudge's), 60-100 m ahead (followers
    25-70 m behind); each on a lane of its own, so no follower meets two. Placed before
    the random fill, so the fill keeps clear of them. Oncoming lanes run the other way:
    "ahead of the ego" is lower s on them."""
    g, rng = scene.graph, scene.rng
    ego_xy = g.lanes[ego_lane].to_xy(np.array(scene.spawns[0].s))
    oncoming = [ln.id for ln in g.lanes if ln.kind == "road" and ln.id != ego_lane
                and math.cos(ln.headings[0]) < -0.5 and (ln.left >= 0 or ln.right >= 0)]
    taken: set[int] = set()  # one held situation per lane (a follower must not meet two)
    for stalled, ahead, behind in ((True, (60, 110), (35, 80)), (False, (60, 100), (20, 45))):
        if oncoming and rng.uniform() < 0.5:
            lane = int(rng.choice(oncoming))
            if lane in taken:
                continue
            taken.add(lane)
            s_here = float(g.lanes[lane].project(ego_xy[None])[0][0])
            _held(scene, lane, s_here - float(rng.uniform(*ahead)), stalled, behind,
                  int(rng.integers(1, 4)))
    beside = [nb for _, nb in _adjacent(g, ego_lane)]
    if beside and rng.uniform() < 0.5:
        _held(scene, int(rng.choice(beside)), scene.spawns[0].s + float(rng.uniform(25, 50)),
              False, (15, 40), int(rng.integers(1, 4)))
    kerb = [i for i in oncoming if g.lanes[i].right < 0 and i not in taken]
    if kerb and rng.uniform() < 0.5:
        lane = kerb[0]
        s_here = float(g.lanes[lane].project(ego_xy[None])[0][0])
        s = s_here - float(rng.uniform(60, 100))
        if _parked(scene, lane, s, float(rng.uniform(*NUDGE_REACH))) is not None:
            for _ in range(int(rng.integers(1, 4))):
                scene.put(lane, s - float(rng.uniform(25, 70)), "car")


@register("follow", 0.20, intent=Intent(("stop_and_go",)))
def follow(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """Car following in stop-and-go traffic: the leader stops and goes on twice."""
    scene = _Scene("follow", "stop_and_go", _highway(rng, curve=False), rng, cfg)
    g = scene.graph
    lane = int(rng.choice(_forward(g)))
    s0 = float(rng.uniform(20, 60))
    _ego_on(scene, lane, s0, speed_frac=0.6)
    lead = scene.put(lane, s0 + float(rng.uniform(18, 28)), "car",
                     speed=0.6 * g.lanes[lane].speed_limit)
    _need(lead, "lead")
    t1 = float(rng.uniform(1.0, 3.0))
    t2 = t1 + float(rng.uniform(6.0, 8.0))
    t3 = t2 + float(rng.uniform(4.0, 5.0))
    scene.events += [Event(time=t1, vehicle=lead, kind="speed", speed=0.0),
                     Event(time=t2, vehicle=lead, kind="speed", speed=g.lanes[lane].speed_limit),
                     Event(time=t3, vehicle=lead, kind="speed", speed=float(rng.uniform(0, 2)))]
    scene.no_lane_change(0)
    scene.no_lane_change(lead)
    _others_meet(scene, lane)
    scene.fill(_road_lanes(g), keep_clear=lambda ln, s: ln == lane)
    return scene


@register("lane_change", 0.07, abilities=("overtaking",),
          intent=Intent(("lane_change",), measure="lane_shift"))
def lane_change(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego changes to a neighbour lane when the gap allows (a navigation demand)."""
    scene = _Scene("lane_change", "lane_change", _highway(rng), rng, cfg)
    g = scene.graph
    lane = int(rng.choice(_forward(g)))
    ln = g.lanes[lane]
    sides = [s for s, nb in ((1, ln.left), (-1, ln.right)) if nb >= 0]
    side = int(rng.choice(sides))
    _ego_on(scene, lane, float(rng.uniform(20, 80)))
    scene.no_lane_change(0)
    scene.events.append(Event(time=float(rng.uniform(3.0, 7.0)), vehicle=0, kind="lane_change",
                              side=side))
    target = ln.left if side > 0 else ln.right
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la == target and abs(
        s - scene.spawns[0].s) < 35)
    return scene


@register("overtake", 0.03, long_tail=True, abilities=("overtaking",),
          intent=Intent(("overtake", "lane_change")), check="pass")
def overtake(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """A slow truck or van ahead in the ego's lane keeps its lane and its speed (a third
    to a half of the limit) to the scene's end; the left lane is free. The ego, far enough
    behind that no pass starts before the hand-over, must end ahead of it (check
    ``pass``): following it all the way falls short of the goal."""
    mcfg = MapConfig(family="straight", lanes_per_direction=2, length=600.0,
                     speed_limit=float(rng.choice([14.0, 15.0, 16.0])))
    scene = _Scene("overtake", "overtake", mcfg, rng, cfg)
    g = scene.graph
    fwd = _forward(g)
    right = next(i for i in fwd if g.lanes[i].right < 0)
    left = g.lanes[right].left
    s0 = float(rng.uniform(20, 40))
    _ego_on(scene, right, s0, speed_frac=0.9)
    # The ego's expert passes when its leader holds it up (an eager MOBIL), but not before
    # the hand-over: the slow vehicle starts beyond its sensing range.
    scene.overrides[0] = {"lane_change_threshold": 0.05, "politeness": 0.1,
                          "speed_factor": 1.0, "lane_change_duration": 3.5}
    v_slow = float(rng.uniform(0.35, 0.5)) * mcfg.speed_limit
    slow = scene.put(right, s0 + float(rng.uniform(75, 90)), str(rng.choice(["truck", "van"])),
                     speed=v_slow)
    _need(slow, "slow")
    scene.events.append(Event(time=0.0, vehicle=slow, kind="speed", speed=v_slow))
    scene.no_lane_change(slow)
    scene.targets = (slow,)
    # Others behind in the ego's lane meet the same slow vehicle and pass it too.
    for _ in range(int(rng.integers(1, 4))):
        scene.put(right, s0 - float(rng.uniform(15, 60)), "car")
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la in (left, right) and
               -70 < s - s0 < 300)
    return scene


DENSITIES = {"low": (0, 1), "medium": (2, 3), "high": (3, 4)}
"""Vehicles in each neighbour lane over the 190 m from 150 m behind a blocked stretch to
40 m past it, per drawn density (interPlan's low / medium / high)."""


def _ego_before_obstacle(scene: _Scene, lane: int, what: str,
                         start: tuple[float, float] = (20.0, 60.0)) -> tuple[float, float]:
    """The ego on ``lane`` at s0 ~ U(``start``), 0.8 of the limit, kept in its lane, and
    the place s0 + U(45, 80) of the obstacle ahead: (s0, s_obs). An obstacle less than
    40 m before the ego route's end is refused (SceneSpecError naming the family)."""
    rng, g = scene.rng, scene.graph
    s0 = float(rng.uniform(*start))
    s_obs = s0 + float(rng.uniform(45, 80))
    route = scene.random_route(lane, s0)
    if s_obs + 40.0 > sum(g.lanes[k].length for k in route):
        raise SceneSpecError(scene.family, "obstacle s",
                             f"the {what} at {s_obs:.0f} m lies beyond the route's end")
    _ego_on(scene, lane, s0, speed_frac=0.8, route=route)
    scene.no_lane_change(0)
    return s0, s_obs


def _traffic_round_obstacle(scene: _Scene, lane: int, s0: float, s_obs: float) -> None:
    """Each neighbour lane of ``lane`` at a drawn density (DENSITIES) over 150 m behind to
    40 m past the obstacle at s_obs, 1-3 cars behind the ego (at s0) that meet the same
    obstacle, and the random fill kept clear of both stretches."""
    rng = scene.rng
    lo, hi = DENSITIES[str(rng.choice(list(DENSITIES)))]
    for _side, nb in _adjacent(scene.graph, lane):
        for _ in range(int(rng.integers(lo, hi + 1))):
            scene.put(nb, s_obs + float(rng.uniform(-150, 40)), scene.other_class())
    for _ in range(int(rng.integers(1, 4))):
        scene.put(lane, s0 - float(rng.uniform(15, 60)), "car")
    scene.fill(_road_lanes(scene.graph),
               keep_clear=lambda la, s: (la == lane and -20 < s - s0 < 150)
               or (la != lane and -160 < s - s_obs < 50))


def _stalled(scene: _Scene, lane: int, s: float, accident: bool) -> list[int]:
    """A stalled car, van or truck at (lane, s), or an accident: two cars, the second
    nose-to-tail 1.3 m behind the first and pushed 0.4 m aside. Returns their indices."""
    rng = scene.rng
    if not accident:
        j = _need(scene.put(lane, s, str(rng.choice(["car", "van", "truck"])), speed=0.0,
                            route=[lane], gap=2.0), "stalled vehicle")
        out = [j]
    else:
        a = _need(scene.put(lane, s, "car", speed=0.0, route=[lane], gap=0.6), "accident")
        b = _need(scene.put(lane, s - VEHICLE_CLASSES["car"].length - 1.3, "car", speed=0.0,
                            route=[lane], gap=0.6), "accident")
        scene.spawns[b] = Spawn(lane=lane, s=scene.spawns[b].s, speed=0.0,
                                d=float(rng.choice([-0.4, 0.4])))
        out = [a, b]
    for j in out:
        scene.events.append(Event(time=0.0, vehicle=j, kind="stall"))
        scene.no_lane_change(j)
    return out


@register("blocked_lane", 0.03, long_tail=True, abilities=("overtaking",),
          intent=Intent(("lane_change", "overtake"), measure="lane_shift"), check="pass")
def blocked_lane(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """A stalled vehicle or an accident (two cars) blocks the ego's lane 45-80 m ahead,
    with traffic in the neighbour lane at a drawn density (DENSITIES); the ego must get
    past it (check ``pass``: interPlan's accident and stalled-vehicle scenes). Vehicles
    behind the ego in its lane meet the same obstacle."""
    scene = _Scene("blocked_lane", "lane_change", _highway(rng), rng, cfg)
    g = scene.graph
    lane = int(rng.choice(_forward(g)))
    ln = g.lanes[lane]
    if ln.left < 0 and ln.right < 0:
        raise SceneSpecError("blocked_lane", "map.lanes_per_direction",
                             "the ego's lane has no neighbour lane to pass in")
    # The ego's expert keeps its lane through the hand-over (no keep-right change before
    # it), then changes to a neighbour lane as soon as MOBIL's safety criterion allows.
    s0, s_obs = _ego_before_obstacle(scene, lane, "obstacle")
    side = -1 if ln.right >= 0 else 1
    scene.events.append(Event(time=float(rng.uniform(2.5, 4.0)), vehicle=0, kind="lane_change",
                              side=side))
    scene.targets = tuple(_stalled(scene, lane, s_obs, accident=bool(rng.uniform() < 0.3)))
    _traffic_round_obstacle(scene, lane, s0, s_obs)
    return scene


def _two_lane(rng: np.random.Generator) -> MapConfig:
    """A straight road with one lane per direction (oncoming_overtake's)."""
    return MapConfig(family="straight", lanes_per_direction=1, length=600.0,
                     speed_limit=float(rng.choice([12.0, 13.0, 14.0])))


ONCOMING_DENSITIES = {"low": (0, 1), "medium": (2, 2), "high": (3, 4)}
"""Oncoming vehicles of oncoming_overtake that reach the ego's obstacle before the gap
(within 60 m beyond it when the ego starts), per drawn density; after the gap (260-400 m
beyond) come 0, 1 and 2 more."""


@register("oncoming_overtake", 0.02, long_tail=True, abilities=("overtaking",),
          intent=Intent(("cruise", "stop_and_go", "lane_change", "overtake")), check="pass")
def oncoming_overtake(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """A stalled vehicle or an accident blocks the ego's lane 45-80 m ahead on a road with
    one lane per direction: the ego must get past it (check ``pass``) through the oncoming
    lane, when the gap in the oncoming traffic allows (interPlan's overtakes with oncoming
    traffic; driving-direction compliance is waived, docs/metrics.md). The oncoming traffic
    at a drawn density (ONCOMING_DENSITIES) reaches the obstacle before one gap long
    enough for the pass, and more comes after it. The others meet the same: the oncoming
    traffic a vehicle stalled in its lane 70-90 m behind the ego's obstacle, passed
    through the ego's lane behind the ego's queue, and 2-3 cars behind the ego the ego's
    obstacle. Every expert passes by the same rule (Experts._oncoming_pass)."""
    scene = _Scene("oncoming_overtake", "overtake", _two_lane(rng), rng, cfg)
    g = scene.graph
    lane = _forward(g)[0]
    back = int(oncoming_lanes(g)[lane])
    s0, s_obs = _ego_before_obstacle(scene, lane, "obstacle", start=(100.0, 140.0))
    scene.targets = tuple(_stalled(scene, lane, s_obs, accident=bool(rng.uniform() < 0.3)))
    x_obs = float(g.lanes[lane].to_xy(np.array(s_obs))[0])
    s_back = g.lanes[back].length - x_obs  # the backward lane's s level with the obstacle
    density = str(rng.choice(list(ONCOMING_DENSITIES)))
    lo, hi = ONCOMING_DENSITIES[density]
    for _ in range(int(rng.integers(lo, hi + 1))):
        scene.put(back, s_back - float(rng.uniform(-20, 60)), "car")
    for _ in range(list(ONCOMING_DENSITIES).index(density)):
        scene.put(back, s_back - float(rng.uniform(260, 400)), scene.other_class())
    _stalled(scene, back, s_back + float(rng.uniform(70, 90)), accident=False)
    for _ in range(int(rng.integers(2, 4))):
        scene.put(lane, s0 - float(rng.uniform(15, 50)), "car")
    return scene


def _oncoming_others(scene: _Scene, ego_lane: int) -> None:
    """oncoming_overtake's situation for the others on a road with one lane per direction:
    a vehicle stalled in the oncoming lane D ~ U(50, 90) m ahead of the ego with 2-4 cars
    behind it, D + U(0, 40) m back, so that they reach it about when the ego has gone by
    and pass it through the ego's lane (kept empty behind the ego by the caller) close
    behind the ego."""
    g, rng = scene.graph, scene.rng
    back = int(oncoming_lanes(g)[ego_lane])
    x0 = float(g.lanes[ego_lane].to_xy(np.array(scene.spawns[0].s))[0])
    ahead = float(rng.uniform(50, 90))
    s = g.lanes[back].length - x0 - ahead
    _stalled(scene, back, s, accident=False)
    for _ in range(int(rng.integers(2, 5))):
        scene.put(back, s - ahead - float(rng.uniform(0, 40)), "car")


def _parked(scene: _Scene, lane: int, s: float, reach: float) -> int | None:
    """A parked car or van at (lane, s) on the lane's right edge, reaching ``reach`` metres
    into the lane (the rest of it on the shoulder); a stalled vehicle that a nudge gets
    round. Returns its index (None where the place is taken)."""
    cls = str(scene.rng.choice(["car", "car", "van"]))
    w = scene.graph.lanes[lane].width
    j = scene.put(lane, s, cls, speed=0.0, route=[lane], gap=2.0)
    if j is None:
        return None
    # Its centre stays on the lane (a van reaches at least 1.08 m in, not 1.0 m).
    d = max(-(w / 2 + VEHICLE_CLASSES[cls].width / 2 - reach), -(w / 2 - 0.05))
    scene.spawns[j] = Spawn(lane=lane, s=scene.spawns[j].s, speed=0.0, d=float(d))
    scene.events.append(Event(time=0.0, vehicle=j, kind="stall"))
    scene.no_lane_change(j)
    return j


NUDGE_REACH = (1.0, 1.5)
"""How far a parked vehicle of ``parked_nudge`` reaches into the lane [m] (a van, whose
centre must stay on the lane, at least 1.08 m): from 1.0 m a
vehicle keeping the lane's centre hits it or stops (a car's half-width plus IDM's band
margin is 1.18 m from the centre, the edge 1.75 m), up to 1.5 m the expert's nudge clears
it (ExpertConfig.max_nudge)."""


@register("parked_nudge", 0.03, long_tail=True, abilities=("overtaking",),
          intent=Intent(("cruise", "stop_and_go", "lane_change", "overtake")), check="pass")
def parked_nudge(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """One or two parked vehicles on the right edge of the ego's lane, 45-80 m ahead, reach
    1.0-1.5 m into it (NUDGE_REACH); the ego must get past them (check ``pass``) with a
    sideways shift, within its lane or across the marking (interPlan's nudge scenes).
    Traffic in the neighbour lane at a drawn density; cars behind the ego meet the same
    parked vehicles."""
    scene = _Scene("parked_nudge", "cruise", _highway(rng), rng, cfg)
    g = scene.graph
    lane = next(i for i in _forward(g) if g.lanes[i].right < 0)
    s0, s_obs = _ego_before_obstacle(scene, lane, "parked vehicle")  # the nudge, no change
    first = _need(_parked(scene, lane, s_obs, float(rng.uniform(*NUDGE_REACH))),
                  "parked vehicle")
    targets = [first]
    if rng.uniform() < 0.3:  # a second one further on
        j = _parked(scene, lane, s_obs + float(rng.uniform(12, 25)),
                    float(rng.uniform(*NUDGE_REACH)))
        targets += [j] if j is not None else []
    scene.targets = tuple(targets)
    _traffic_round_obstacle(scene, lane, s0, s_obs)
    return scene


def _merge_others(scene: _Scene) -> None:
    g = scene.graph
    ramp = next(ln.id for ln in g.lanes if ln.kind == "ramp")
    for _ in range(int(scene.rng.integers(2, 5))):
        scene.put(ramp, float(scene.rng.uniform(5, g.lanes[ramp].length - 5)), "car")
    scene.fill(_road_lanes(g))


@register("merge", 0.03, long_tail=True, abilities=("merging",), intent=Intent(("merge",)))
def merge(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego joins the main road from the on-ramp."""
    scene = _Scene("merge", "merge", MapConfig(family="merge", length=500.0,
                                               lanes_per_direction=int(rng.integers(1, 3))),
                   rng, cfg)
    g = scene.graph
    ramp = next(ln.id for ln in g.lanes if ln.kind == "ramp")
    _ego_on(scene, ramp, g.lanes[ramp].length - float(rng.uniform(10, 35)), speed_frac=0.8)
    scene.no_lane_change(0)
    # Onto the main road as soon as a gap allows; else along the taper at the lane's end.
    scene.events.append(Event(time=float(rng.uniform(2.5, 4.0)), vehicle=0, kind="lane_change",
                              side=1))
    _merge_others(scene)
    return scene


def _arm_lanes(g: LaneGraph, arm: int, incoming: bool) -> list[int]:
    out = []
    for ln in g.lanes:
        if ln.kind != "road" or ln.arm != arm:
            continue
        into = any(g.lanes[s].kind == "connector" and g.lanes[s].turn != "exit"
                   for s in ln.successors)
        if into == incoming:
            out.append(ln.id)
    return out


def _intersection_scene(family: str, intent: str, turn: str, rng: np.random.Generator,
                        cfg: ScenarioConfig) -> _Scene:
    mcfg = MapConfig(family="intersection", lanes_per_direction=int(rng.integers(1, 3)),
                     length=200.0, speed_limit=float(rng.choice([10.0, 11.0, 12.0, 13.0])))
    scene = _Scene(family, intent, mcfg, rng, cfg)
    g = scene.graph
    arm = int(rng.integers(4))
    cands = []
    for lid in _arm_lanes(g, arm, incoming=True):
        for c in g.lanes[lid].successors:
            if g.lanes[c].turn == turn:
                cands.append((lid, c))
    lid, conn = cands[int(rng.integers(len(cands)))]
    route = [lid, conn] + scene.random_route(g.lanes[conn].successors[0], 0.0)
    ln = g.lanes[lid]
    v0 = 0.8 * ln.speed_limit
    dist = v0 * float(rng.uniform(4.0, 8.0))
    _ego_on(scene, lid, max(ln.length - dist, 5.0), speed_frac=0.8, route=route)
    scene.arms = (arm, g.lanes[conn].arm)
    scene.no_lane_change(0)
    if mcfg.lanes_per_direction == 2:  # the others meet route_lane_change's situation
        _route_changers(scene, int(rng.integers(3, 5)))
    incoming = [i for k in range(4) for i in _arm_lanes(g, k, True)]
    outgoing = [i for k in range(4) for i in _arm_lanes(g, k, False)]
    # Most others come towards the junction.
    scene.fill(incoming, margin_end=20.0, margin_start=15.0, share=0.75)
    scene.fill(outgoing, margin_end=20.0, margin_start=15.0)
    return scene


def _turn_lanes(g: LaneGraph, arm: int, turn: str) -> tuple[int, int, int, int] | None:
    """On a two-lane approach of ``arm``: the lane with the ``turn``, its turn connector,
    the lane beside it that lacks the turn, and that lane's straight connector; None
    where the approach has no such pair."""
    def conn(lane: int, kind: str) -> int | None:
        return next((s for s in g.lanes[lane].successors if g.lanes[s].turn == kind), None)
    goal = next((k for k in _arm_lanes(g, arm, incoming=True) if conn(k, turn) is not None),
                None)
    if goal is None:
        return None
    start = g.lanes[goal].right if turn == "left" else g.lanes[goal].left
    if start < 0 or conn(start, turn) is not None or conn(start, "straight") is None:
        return None
    return goal, int(conn(goal, turn)), start, int(conn(start, "straight"))


def _route_changers(scene: _Scene, n: int) -> None:
    """Up to ``n`` other vehicles whose route turns where only the neighbour lane has the
    turn (route_lane_change's manoeuvre, for the others): each 60-110 m before the junction
    on a random approach, in the lane without the turn, with a scripted change onto the
    turning route 0.5-3 s in (Event.route); counted by sim.labels.route_changes."""
    g, rng = scene.graph, scene.rng
    for _ in range(n):
        arm, turn = int(rng.integers(4)), str(rng.choice(["left", "right"]))
        dist, t0 = float(rng.uniform(60, 110)), float(rng.uniform(0.5, 3.0))
        lanes = _turn_lanes(g, arm, turn)
        if lanes is None:
            continue
        goal, turning, start, straight = lanes
        plan = [goal, turning] + scene.random_route(g.lanes[turning].successors[0], 0.0)
        j = scene.put(start, g.lanes[start].length - dist, "car", speed=0.7 * g.lanes[
            start].speed_limit, route=[start, straight] + scene.random_route(
            g.lanes[straight].successors[0], 0.0))
        if j is None:
            continue
        side = 1 if goal == g.lanes[start].left else -1
        scene.events.append(Event(time=t0, vehicle=j, kind="lane_change", side=side,
                                  route=tuple(plan)))
        scene.no_lane_change(j)


ROUTE_CHANGE_DISTANCE = (80.0, 130.0)
"""How far before the junction route_lane_change's ego starts [m] (the drawn distance
within which the lane change must be made)."""


@register("route_lane_change", 0.03, long_tail=True, abilities=("give_way",),
          intent=Intent(("turn_left", "turn_right", "lane_change")), check="lane")
def route_lane_change(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The route turns at the junction ahead, and only the neighbour lane has the turn
    (a two-lane approach: the left lane turns left or goes straight on, the right lane
    turns right or goes straight on): the ego, 80-130 m before the junction in the other
    lane, must change lanes to make the turn (check ``lane``: it ends in a lane of the
    route's next roadblock; interPlan's lane changes to a goal lane). The neighbour lane's
    traffic at a drawn density (DENSITIES). The ego's expert keeps its lane through the
    hand-over, then changes as soon as MOBIL's safety criterion allows, onto the turning
    route (Event.route); the planners are told that route (Scenario.plan_route)."""
    mcfg = MapConfig(family="intersection", lanes_per_direction=2, length=200.0,
                     speed_limit=float(rng.choice([11.0, 12.0, 13.0])))
    scene = _Scene("route_lane_change", "lane_change", mcfg, rng, cfg)
    g = scene.graph
    arm = int(rng.integers(4))
    turn = str(rng.choice(["left", "right"]))
    lanes = _turn_lanes(g, arm, turn)
    if lanes is None:
        raise SceneSpecError("route_lane_change", "map.lanes_per_direction",
                             f"no lane beside the {turn}-turn lane of arm {arm} that lacks it")
    goal, turning, start, straight = lanes
    plan = [goal, turning] + scene.random_route(g.lanes[turning].successors[0], 0.0)
    ln = g.lanes[start]
    s0 = ln.length - float(rng.uniform(*ROUTE_CHANGE_DISTANCE))
    _ego_on(scene, start, s0, speed_frac=0.8,
            route=[start, straight] + scene.random_route(g.lanes[straight].successors[0], 0.0))
    scene.plan_route = tuple(plan)
    scene.arms = (arm, g.lanes[turning].arm)
    scene.no_lane_change(0)
    scene.events.append(Event(time=float(rng.uniform(2.2, 3.0)), vehicle=0, kind="lane_change",
                              side=1 if goal == ln.left else -1, route=tuple(plan)))
    lo, hi = DENSITIES[str(rng.choice(list(DENSITIES)))]
    for _ in range(int(rng.integers(lo, hi + 1))):
        scene.put(goal, s0 + float(rng.uniform(-60, 60)), "car")
    incoming = [i for k in range(4) for i in _arm_lanes(g, k, True)]
    outgoing = [i for k in range(4) for i in _arm_lanes(g, k, False)]
    scene.fill(incoming, margin_end=20.0, margin_start=15.0, share=0.75,
               keep_clear=lambda la, s: la in (start, goal) and -70 < s - s0 < 80)
    scene.fill(outgoing, margin_end=20.0, margin_start=15.0)
    return scene


LANE_DROP_DISTANCE = (60.0, 110.0)
"""How far before its lane's end lane_drop's ego starts [m]."""


def _dropper(scene: _Scene, lane: int, s: float, t0: float, ego: bool = False) -> int | None:
    """A vehicle at (lane, s) on a lane that ends, with a scripted change ``t0`` s in onto
    the lane beside it and on (Event.route; the change waits for a gap, dropping back, and
    before the lane's end); counted by sim.labels.route_changes as LANE_DROP. Returns its
    index (None where the place is taken)."""
    g = scene.graph
    plan = scene.random_route(g.lanes[lane].left, s)
    if ego:
        j = _ego_on(scene, lane, s, speed_frac=0.8, route=[lane])
        scene.plan_route = tuple(plan)
    else:
        j = scene.put(lane, s, "car", route=[lane])
        if j is None:
            return None
    scene.events.append(Event(time=t0, vehicle=j, kind="lane_change", side=1,
                              route=tuple(plan)))
    scene.no_lane_change(j)
    return j


def _lane_drop_scene(family: str, intent: str, rng: np.random.Generator,
                     cfg: ScenarioConfig) -> tuple[_Scene, int, int]:
    """A scene on a lane-drop map (2-3 lanes per direction, 400 m): the scene, and the lane
    that ends in the forward and in the backward direction."""
    mcfg = MapConfig(family="lane_drop", lanes_per_direction=int(rng.integers(2, 4)),
                     length=400.0, speed_limit=float(rng.choice([12.0, 13.0, 14.0, 15.0])))
    scene = _Scene(family, intent, mcfg, rng, cfg)
    g = scene.graph
    drops = [ln.id for ln in g.lanes if is_lane_drop(g, ln.id)]  # each direction's outer lane
    fwd, bwd = sorted(drops, key=lambda i: -math.cos(g.lanes[i].headings[0]))
    return scene, fwd, bwd


def _drop_traffic(scene: _Scene, fwd: int, bwd: int, s0: float,
                  droppers: tuple[float, float]) -> None:
    """Traffic round both lane drops of a lane-drop scene whose ego is at s0 (forward lanes
    share their arclength): each lane beside a drop at a drawn density (DENSITIES) over the
    150 m before its end; 2-4 cars on the forward drop U(``droppers``) metres from the ego
    (at most 45 m before its end) and 3-4 on the backward drop 40-110 m before its end,
    each changing out of it (_dropper); the random fill kept off both drops."""
    g, rng = scene.graph, scene.rng
    lo, hi = DENSITIES[str(rng.choice(list(DENSITIES)))]
    for drop in (fwd, bwd):
        end = g.lanes[drop].length
        for _ in range(int(rng.integers(lo, hi + 1))):
            scene.put(g.lanes[drop].left, end - float(rng.uniform(5, 150)), scene.other_class())
    end = g.lanes[fwd].length
    for _ in range(int(rng.integers(2, 5))):
        s = s0 + float(rng.uniform(*droppers))
        if s < end - 45.0:
            _dropper(scene, fwd, s, float(rng.uniform(0.5, 3.0)))
    b_end = g.lanes[bwd].length
    for _ in range(int(rng.integers(3, 5))):
        _dropper(scene, bwd, b_end - float(rng.uniform(40, 110)), float(rng.uniform(0.5, 3.0)))
    beside = g.lanes[fwd].left
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la in (fwd, bwd) or (
        la == beside and abs(s - s0) < 20))


@register("lane_drop", 0.03, long_tail=True, abilities=("merging",),
          intent=Intent(("lane_change",), measure="lane_shift"), check="lane")
def lane_drop(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego's lane ends (a lane drop, map family ``lane_drop``) 60-110 m ahead
    (LANE_DROP_DISTANCE): it must change into the lane beside it, whose traffic is at a
    drawn density (DENSITIES), before the end (check ``lane``: it ends in a lane of the
    roadblock past the drop). Staying in lane stops at the end. The ego's expert keeps
    its lane through the hand-over, then changes as soon as MOBIL's safety criterion
    allows (Event.route); the planners are told the route beside it (Scenario.plan_route).
    The others meet the same drops (_drop_traffic: cars behind and ahead of the ego in its
    lane, and on the oncoming direction's lane that ends at the same place)."""
    scene, fwd, bwd = _lane_drop_scene("lane_drop", "lane_change", rng, cfg)
    s0 = scene.graph.lanes[fwd].length - float(rng.uniform(*LANE_DROP_DISTANCE))
    _dropper(scene, fwd, s0, float(rng.uniform(2.2, 3.0)), ego=True)
    _drop_traffic(scene, fwd, bwd, s0, (-60.0, 40.0))
    return scene


@register("intersection_left", 0.035, long_tail=True, abilities=("give_way",),
          intent=Intent(("turn_left",), math.pi / 2, math.radians(20)))
def intersection_left(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego turns left at an uncontrolled four-way intersection, giving way."""
    return _intersection_scene("intersection_left", "turn_left", "left", rng, cfg)


@register("intersection_right", 0.035, long_tail=True, abilities=("give_way",),
          intent=Intent(("turn_right",), -math.pi / 2, math.radians(20)))
def intersection_right(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego turns right at an uncontrolled four-way intersection."""
    return _intersection_scene("intersection_right", "turn_right", "right", rng, cfg)


@register("intersection_straight", 0.06, abilities=("give_way",),
          intent=Intent(("cruise", "stop_and_go"), 0.0, math.radians(15)))
def intersection_straight(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego crosses an uncontrolled four-way intersection straight on."""
    return _intersection_scene("intersection_straight", "cruise", "straight", rng, cfg)


@register("roundabout", 0.03, long_tail=True, abilities=("roundabout",),
          intent=Intent(("roundabout",), measure="arms"))
def roundabout(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego enters a roundabout, gives way to the ring, and leaves at another arm."""
    mcfg = MapConfig(family="roundabout", length=160.0,
                     speed_limit=float(rng.choice([10.0, 11.0, 12.0])))
    scene = _Scene("roundabout", "roundabout", mcfg, rng, cfg)
    g = scene.graph
    arm = int(rng.integers(4))
    exit_arm = (arm + int(rng.choice([1, 2, 3], p=[0.45, 0.45, 0.1]))) % 4  # 3: 3/4 round
    start = _arm_lanes(g, arm, incoming=True)[0]
    goal = _arm_lanes(g, exit_arm, incoming=False)[0]
    route = g.route(start, goal)
    _need(route, "route")
    ln = g.lanes[start]
    dist = 0.8 * ln.speed_limit * float(rng.uniform(1.5, 3.0))
    _ego_on(scene, start, max(ln.length - dist, 5.0), speed_frac=0.8, route=route)
    scene.arms = (arm, exit_arm)
    scene.no_lane_change(0)
    _roundabout_others(scene)
    return scene


def _roundabout_others(scene: _Scene) -> None:
    g, rng = scene.graph, scene.rng
    ring = [ln.id for ln in g.lanes if ln.kind == "ring"]
    for _ in range(int(rng.integers(2, 5))):
        lane = int(rng.choice(ring))
        scene.put(lane, float(rng.uniform(3, g.lanes[lane].length - 3)), "car")
    # Most others come towards the ring, close to it: they drive through it too.
    incoming = [i for k in range(4) for i in _arm_lanes(g, k, True)]
    outgoing = [i for k in range(4) for i in _arm_lanes(g, k, False)]
    scene.fill(incoming, margin_end=10.0, margin_start=15.0, near=60.0, share=0.8)
    scene.fill(outgoing, margin_end=20.0, margin_start=15.0, near=60.0)


def _uturn_others(scene: _Scene) -> None:
    g = scene.graph
    inner = next(ln.id for ln in g.lanes if ln.successors and any(
        g.lanes[s].turn == "uturn" for s in ln.successors))
    L = g.lanes[inner].length
    # These U-turn at the bulb; close enough (<= 90 m) that they reach it within an episode.
    for _ in range(int(scene.rng.integers(8, 12))):  # tries: a taken spot is skipped
        s = float(scene.rng.uniform(L - 90, L - 10))
        # No faster than comfortable braking (1.5 m/s^2) down to the bulb's 4 m/s allows.
        v = min(0.8 * g.lanes[inner].speed_limit, math.sqrt(16.0 + 3.0 * max(L - s - 5, 0)))
        scene.put(inner, s, "car", speed=v)
    bulb = g.lanes[next(k for k in g.lanes[inner].successors if g.lanes[k].turn == "uturn")]
    for _ in range(int(scene.rng.integers(2, 4))):  # already turning round
        scene.put(bulb.id, float(scene.rng.uniform(3.0, bulb.length - 8.0)), "car",
                  speed=min(3.5, bulb.speed_limit))
    scene.fill(_road_lanes(g), margin_end=60.0)


@register("uturn", 0.02, long_tail=True, abilities=("uturn",),
          intent=Intent(("uturn",), math.pi, math.radians(25), abs_heading=True))
def uturn(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The ego turns back at the road's end through the U-turn bulb."""
    mcfg = MapConfig(family="uturn", length=250.0, lanes_per_direction=2)
    scene = _Scene("uturn", "uturn", mcfg, rng, cfg)
    g = scene.graph
    inner = next(ln.id for ln in g.lanes if ln.successors and any(
        g.lanes[s].turn == "uturn" for s in ln.successors))
    ln = g.lanes[inner]
    # The bulb is ~55 m long at ~4 m/s: the ego starts just before it, slowly.
    _ego_on(scene, inner, ln.length - float(rng.uniform(12.0, 25.0)), speed_frac=0.4)
    scene.no_lane_change(0)
    _uturn_others(scene)
    return scene


def _adjacent(g: LaneGraph, lane: int) -> list[tuple[int, int]]:
    ln = g.lanes[lane]
    return [(side, nb) for side, nb in ((1, ln.left), (-1, ln.right)) if nb >= 0]


def _ego_and_neighbour(scene: _Scene, rng: np.random.Generator, s_range: tuple[float, float],
                       ego_frac: float, gap: tuple[float, float], speed_frac: float,
                       what: str, ahead: bool = True) -> tuple[int, float, int, int, int]:
    """The ego on a forward lane at s0 ~ U(s_range), and a car on a random neighbour lane
    U(gap) metres ahead of it (behind with ``ahead`` False): (lane, s0, side of the
    neighbour, neighbour lane, the car's index). The adversary of the lane-change families."""
    g = scene.graph
    lane = int(rng.choice(_forward(g)))
    s0 = float(rng.uniform(*s_range))
    _ego_on(scene, lane, s0, speed_frac=ego_frac)
    adjacent = _adjacent(g, lane)
    side, nb = adjacent[int(rng.integers(len(adjacent)))]
    d = float(rng.uniform(*gap))
    j = scene.put(nb, s0 + d if ahead else s0 - d, "car",
                  speed=speed_frac * g.lanes[nb].speed_limit)
    return lane, s0, side, nb, _need(j, what)


@register("cut_in", 0.05, adversarial=True, abilities=("emergency_brake",))
def cut_in(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """A vehicle in the next lane, slightly ahead, cuts in front of the ego (short gap, fast
    lane change); the ego must brake."""
    scene = _Scene("cut_in", "cruise", _highway(rng), rng, cfg)
    g = scene.graph
    lane, s0, side, nb, cutter = _ego_and_neighbour(scene, rng, (20, 50), 0.85, (10, 16), 0.85,
                                                    "cutter")
    scene.overrides[cutter] = {"speed_factor": 0.9}  # a little faster: it pulls ahead
    scene.overrides[0] = {"speed_factor": 0.85}
    scene.events.append(Event(time=float(rng.uniform(1.5, 4.0)), vehicle=cutter,
                              kind="lane_change", side=-side, force=True,
                              duration=float(rng.uniform(2.0, 2.8)), min_gap_to=0,
                              min_gap=float(rng.uniform(6.0, 10.0))))
    scene.no_lane_change(0)
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la in (lane, nb) and -30 < s - s0 < 70)
    return scene


@register("hard_brake", 0.05, adversarial=True, abilities=("emergency_brake",))
def hard_brake(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """The vehicle ahead of the ego brakes hard, to a stop or to a crawl."""
    scene = _Scene("hard_brake", "stop_and_go", _highway(rng, curve=False), rng, cfg)
    g = scene.graph
    lane = int(rng.choice(_forward(g)))
    s0 = float(rng.uniform(20, 60))
    v = 0.8 * g.lanes[lane].speed_limit
    _ego_on(scene, lane, s0, speed_frac=0.8)
    lead = scene.put(lane, s0 + max(v * float(rng.uniform(1.6, 2.2)), 15.0), "car", speed=v)
    _need(lead, "lead")
    scene.events.append(Event(time=float(rng.uniform(3.0, 8.0)), vehicle=lead, kind="brake",
                              decel=float(rng.uniform(4.5, 6.0)),
                              speed=float(rng.choice([0.0, 2.0]))))
    scene.no_lane_change(0)
    scene.no_lane_change(lead)
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la == lane and -30 < s - s0 < 100)
    return scene


@register("blind_spot", 0.04, adversarial=True, abilities=("give_way",))
def blind_spot(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """A faster vehicle comes from the ego's blind spot in the next lane and squeezes in just
    ahead of it."""
    scene = _Scene("blind_spot", "cruise", _highway(rng), rng, cfg)
    g = scene.graph
    lane, s0, side, nb, intruder = _ego_and_neighbour(scene, rng, (40, 70), 0.75, (8, 14),
                                                      0.95, "intruder", ahead=False)
    scene.overrides[intruder] = {"speed_factor": 1.1}
    scene.overrides[0] = {"speed_factor": 0.8}
    scene.events.append(Event(time=0.5, vehicle=intruder, kind="lane_change", side=-side,
                              force=True, duration=float(rng.uniform(2.5, 3.0)), min_gap_to=0,
                              min_gap=float(rng.uniform(5.0, 8.0))))
    scene.no_lane_change(0)
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la in (lane, nb) and -40 < s - s0 < 70)
    return scene


@register("lane_weave", 0.0, adversarial=True, abilities=("emergency_brake",))
def lane_weave(rng: np.random.Generator, cfg: ScenarioConfig) -> _Scene:
    """A vehicle just ahead in the next lane weaves: it cuts in front of the ego, swerves back
    to its lane and cuts in again, each change short and forced (no safety check)."""
    scene = _Scene("lane_weave", "cruise", _highway(rng), rng, cfg)
    g = scene.graph
    lane, s0, side, nb, weaver = _ego_and_neighbour(scene, rng, (20, 50), 0.8, (10, 16), 0.85,
                                                    "weaver")
    scene.overrides[weaver] = {"speed_factor": 0.9}
    scene.overrides[0] = {"speed_factor": 0.8}
    t = float(rng.uniform(1.5, 3.0))
    for k, toward in enumerate((-side, side, -side)):  # in, out, in again
        dur = float(rng.uniform(1.8, 2.4))
        # Each change waits for the previous one to end; the cut-ins wait for a short gap.
        scene.events.append(Event(time=t, vehicle=weaver, kind="lane_change", side=toward,
                                  force=True, duration=dur,
                                  min_gap_to=0 if k != 1 else -1,
                                  min_gap=float(rng.uniform(6.0, 9.0)) if k != 1 else 0.0))
        t += dur + float(rng.uniform(0.5, 1.5))
    scene.no_lane_change(0)
    scene.no_lane_change(weaver)
    scene.fill(_road_lanes(g), keep_clear=lambda la, s: la in (lane, nb) and -30 < s - s0 < 70)
    return scene


DEFAULT_EGO_MIX = {n: f.weight for n, f in sorted(CATALOGUE.items(), key=lambda x: -x[1].weight)
                   if f.weight > 0}
"""The default weights of the ego's scenario family (long-tailed), from the catalogue."""
ADVERSARIAL = tuple(n for n, f in CATALOGUE.items() if f.adversarial)
"""The adversarial families. ``lane_weave`` is test-only (weight 0): no model has seen it
as the ego's scene in training."""
LONG_TAIL = tuple(n for n, f in CATALOGUE.items() if f.long_tail)
"""The families of rare ego manoeuvres (the closed-loop long-tail split)."""
MUST_ACT = tuple(n for n, f in CATALOGUE.items() if f.check)
"""The must-act families: success needs the manoeuvre (Family.check), so staying in lane
fails them."""
ABILITIES = {a: tuple(n for n, f in CATALOGUE.items() if a in f.abilities)
             for a in ABILITY_NAMES}
"""Ability -> the families that test it."""

FAMILY_NAMES = ("blind_spot", "cruise", "cut_in", "follow", "hard_brake", "intersection_left",
                "intersection_right", "intersection_straight", "lane_change", "merge",
                "overtake", "roundabout", "uturn", "lane_weave", "blocked_lane",
                "parked_nudge", "route_lane_change", "lane_drop", "oncoming_overtake")
"""Every family in a fixed order: a family's index here is a sample's ``family`` field and
part of eval-closed's test-scene seeds. A new family is appended, never inserted, so stored
datasets and test scenes keep their meaning (the first 13 are the sorted names of format
v2's families)."""
if set(FAMILY_NAMES) != set(FAMILIES):
    raise RuntimeError(f"FAMILY_NAMES and the registered families differ: "
                       f"{sorted(set(FAMILY_NAMES) ^ set(FAMILIES))}")


# --- the sampler -------------------------------------------------------------------------------


def scene_seed(root: int, index: int) -> int:
    """The seed of scene ``index`` of a dataset with root seed ``root`` (order-free)."""
    return int(np.random.SeedSequence([int(root), int(index)]).generate_state(1, np.uint64)[0])


def sample_family(cfg: ScenarioConfig, rng: np.random.Generator) -> str:
    """The ego's family, drawn from the mix."""
    names, w = cfg.mix()
    return names[int(rng.choice(len(names), p=w))]


def sample_scenario(cfg: ScenarioConfig, seed: int, family: str | None = None) -> Scenario:
    """Draw one scene: its family from the ego mix (unless given), then the family's scene."""
    rng = np.random.default_rng(seed)
    if family is None:
        family = sample_family(cfg, rng)
    if family not in FAMILIES:
        raise ValueError(f"unknown scenario family {family!r}; known: {sorted(FAMILIES)}")
    for _ in range(20):  # a draw that cannot hold its key vehicles is redrawn
        try:
            return FAMILIES[family](rng, cfg).build(seed)
        except (SceneDrawError, StopIteration):  # this draw cannot hold its key vehicles
            continue
    raise RuntimeError(f"family {family}: could not build a scene for seed {seed}")
