"""Rule-based expert drivers for every vehicle of a scene, vectorised over vehicles.

One :class:`Experts` object drives all N vehicles of a world. Each step it computes, with
array operations over vehicles and vehicle pairs (no per-vehicle Python loop on the hot path):

- **route following**: pure pursuit on the vehicle's route polyline (a lane sequence), with a
  smoothly decaying lateral offset while a lane change is under way;
- **speed**: the lane speed limit times a per-driver factor, capped ahead of curves by the
  speed from which comfortable braking reaches the curve speed ``sqrt(a_lat / kappa)``;
- **car following**: IDM+ (sim.idm) on the nearest vehicle whose footprint (now, or
  predicted 1 s ahead from its lateral velocity) overlaps the band the vehicle sweeps along
  its path;
- **right of way**: a static conflict table of the map's lanes (crossing and merging
  lanes); at each conflict one vehicle of the pair yields, decided by a strict order
  (committed, lane rank, arrival time, index) so that no pair waits for each other; the
  yielding vehicle stops before the conflict zone unless the other arrives later than its
  critical gap;
- **lane changes**: MOBIL (incentive with politeness and keep-right bias, safety criterion
  on the new follower), executed by switching the route onto the neighbour lane;
- **scripted events** for the scenario catalogue: forced lane changes (cut-ins), hard
  brakes, target-speed changes (stop-and-go) and stalled vehicles;
- **obstacles** (stalled vehicles, sim.scenarios' must-act families): a vehicle blocked
  by one stops ``ExpertConfig.pass_room`` further back than behind a moving leader, may
  start a lane change at any speed (MOBIL's safety criterion still holds), and while the
  change is under way may creep up to 0.5 m behind the obstacle, steering out of its band;
  an obstacle reaching only partly into the lane (a parked vehicle) is *nudged* round
  instead: the vehicle shifts its path sideways just enough to clear it by
  ``ExpertConfig.nudge_margin`` (at most ``max_nudge``, within the lane or across its
  marking), and the obstacle stops being its leader once its footprint is clear. On a
  road with one lane per direction a stalled vehicle that no nudge clears is passed
  through the oncoming lane once the gap to the oncoming traffic allows
  (``Experts._oncoming_pass``). Without an obstacle in the scene none of this acts;
- **lane drops** (sim.roads.is_lane_drop): a vehicle beside a lane that ends lets in the
  nearest vehicle of that lane near its end (``Experts._zipper``), and MOBIL never changes
  into such a lane by choice; elsewhere neither acts.

Commands are ``(steer, accel)`` for :class:`sim.vehicle.LowLevelController`; what the
vehicles do is what MuJoCo makes of them.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, fields

import numpy as np

from sim.geometry import polyline_arclength
from sim.idm import idm_plus, interaction
from sim.roads import LaneGraph, is_lane_drop
from sim.vehicle import bicycle_step, rear_to_centre
from sim.world import VehicleStates

# --- driver parameters ---------------------------------------------------------------------


@dataclass(frozen=True)
class DriverDistribution:
    """Ranges [low, high] from which each vehicle's driver parameters are drawn uniformly."""

    speed_factor: tuple[float, float] = (0.85, 1.05)
    """Desired speed as a fraction of the lane speed limit."""
    time_headway: tuple[float, float] = (1.2, 2.0)
    """IDM desired time headway [s]."""
    min_gap: tuple[float, float] = (2.0, 3.5)
    """IDM jam distance [m]."""
    max_accel: tuple[float, float] = (1.0, 1.8)
    """IDM maximum acceleration [m/s^2]."""
    comfort_decel: tuple[float, float] = (1.5, 2.5)
    """IDM comfortable deceleration [m/s^2]."""
    lat_accel: tuple[float, float] = (1.5, 2.2)
    """Lateral acceleration the driver accepts in curves [m/s^2]."""
    politeness: tuple[float, float] = (0.0, 0.5)
    """MOBIL politeness factor."""
    lane_change_threshold: tuple[float, float] = (0.15, 0.4)
    """MOBIL incentive threshold [m/s^2]."""
    lane_change_duration: tuple[float, float] = (3.5, 5.0)
    """Duration of a lane change [s]."""
    critical_gap: tuple[float, float] = (2.0, 3.0)
    """Gap in arrival time a yielding driver needs before a prioritised vehicle [s]."""

    def __post_init__(self) -> None:
        for f in fields(self):
            lo, hi = getattr(self, f.name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"DriverDistribution.{f.name} must be 0 <= low <= high, "
                                 f"got ({lo}, {hi})")
        if self.speed_factor[0] <= 0 or self.max_accel[0] <= 0 or self.comfort_decel[0] <= 0:
            raise ValueError("DriverDistribution: speed_factor, max_accel and comfort_decel "
                             "must be positive")

    def sample(self, n: int, rng: np.random.Generator) -> DriverParams:
        """Draw the parameters of ``n`` drivers."""
        vals = {f.name: rng.uniform(*getattr(self, f.name), size=n) for f in fields(self)}
        return DriverParams(**vals)


@dataclass
class DriverParams:
    """Per-vehicle driver parameters, one array (N,) per field (see DriverDistribution)."""

    speed_factor: np.ndarray
    time_headway: np.ndarray
    min_gap: np.ndarray
    max_accel: np.ndarray
    comfort_decel: np.ndarray
    lat_accel: np.ndarray
    politeness: np.ndarray
    lane_change_threshold: np.ndarray
    lane_change_duration: np.ndarray
    critical_gap: np.ndarray

    def to_dict(self) -> dict[str, list[float]]:
        return {f.name: [float(x) for x in getattr(self, f.name)] for f in fields(self)}


@dataclass(frozen=True)
class ExpertConfig:
    """Fixed settings of the expert drivers (per-driver values come from DriverDistribution)."""

    lookahead_time: float = 0.9
    """Pure-pursuit look-ahead per m/s of speed [s]."""
    min_lookahead: float = 4.5
    """Smallest pure-pursuit look-ahead [m]."""
    max_decel: float = 6.0
    """Strongest braking an expert commands [m/s^2]."""
    keep_right_bias: float = 0.2
    """MOBIL bias towards the right lane [m/s^2]."""
    safe_decel: float = 3.0
    """MOBIL safety: the new follower must not need to brake harder than this [m/s^2]."""
    lane_change_cooldown: float = 4.0
    """Time after a lane change before MOBIL considers another [s]."""
    mobil_period: int = 5
    """Evaluate MOBIL every this many control steps."""
    sense_behind: float = 30.0
    """How far behind along its path a vehicle looks for followers [m]."""
    sense_ahead: float = 70.0
    """How far ahead along its path a vehicle looks for leaders and curves [m]."""
    stuck_time: float = 8.0
    """A vehicle yielding at standstill this long takes the right of way [s]."""
    pass_room: float = 6.0
    """Extra gap a vehicle keeps behind a stalled vehicle, room to steer round it [m]."""
    blocked_within: float = 40.0
    """A stalled vehicle this close ahead (bumper gap) blocks a vehicle: it may then
    change lanes from any speed [m]."""
    nudge_within: float = 35.0
    """A vehicle starts nudging round a stalled vehicle that reaches into its lane this far
    ahead (bumper gap) [m]."""
    nudge_margin: float = 0.5
    """Lateral clearance a nudge leaves between the two footprints [m]."""
    max_nudge: float = 1.2
    """Largest sideways shift of a nudge from the lane's centreline [m]: an obstacle that
    needs more blocks the lane (a lane change, or a stop)."""
    nudge_rate: float = 0.8
    """Speed at which the nudge's offset moves out and back [m/s]."""
    pass_within: float = 30.0
    """On a road with one lane per direction, a vehicle held by a stalled vehicle this close
    ahead (bumper gap) that no nudge clears passes it through the oncoming lane once the
    gap to the oncoming traffic allows (Experts._oncoming_pass) [m]."""
    pass_margin: float = 25.0
    """The gap acceptance of such a pass: every oncoming vehicle is at least this much
    further away than the pass's length plus what it covers meanwhile [m]."""
    oncoming_room: float = 6.0
    """What such a vehicle waits further back than ``pass_room`` [m]."""
    pass_rate: float = 1.5
    """Speed at which the sideways shift of such a pass moves out and back [m/s]."""
    zipper_within: float = 40.0
    """Beside a lane that ends, a vehicle lets in the vehicles of that lane within this
    distance of its end [m] (a zipper merge, Experts._zipper)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"ExpertConfig.{f.name} must be positive, got {v!r}")


@dataclass
class Event:
    """A scripted action of one vehicle, for the scenario catalogue.

    kinds:
        ``lane_change``: change to the ``side`` (+1 left, -1 right) neighbour lane; with
        ``force`` the MOBIL safety check is skipped (cut-ins), ``duration`` overrides the
        driver's lane-change duration, and ``min_gap_to`` / ``min_gap`` make it wait until
        the vehicle is at least ``min_gap`` metres (bumper to bumper) ahead of vehicle
        ``min_gap_to`` along that vehicle's path; ``route`` is the lane route taken after
        the change (it must start on that neighbour lane; empty: the old route's movement
        continued from the neighbour lane), for a change that a turn ahead needs.
        ``brake``: brake at ``decel`` until the speed is at most ``speed``, then hold it.
        ``speed``: set the desired speed to ``speed`` (comfortable IDM acceleration).
        ``stall``: the vehicle stands still for the whole scene, braked (a stalled or parked
        vehicle, or one of an accident): an obstacle that the other experts pass (see
        :class:`Experts`, "obstacles"); ``time`` must be 0.

    The events of one vehicle fire in their list order: each waits for the one before it.
    """

    time: float
    vehicle: int
    kind: str
    side: int = 0
    force: bool = False
    duration: float = 0.0
    decel: float = 0.0
    speed: float = 0.0
    min_gap_to: int = -1
    min_gap: float = 0.0
    route: tuple[int, ...] = ()
    done: bool = field(default=False, compare=False)
    fired_at: float = field(default=math.nan, compare=False)

    KINDS = ("lane_change", "brake", "speed", "stall")

    def __post_init__(self) -> None:
        if self.kind not in self.KINDS:
            raise ValueError(f"Event.kind must be one of {self.KINDS}, got {self.kind!r}")
        if self.kind == "lane_change" and self.side not in (-1, 1):
            raise ValueError(f"Event.side must be +1 or -1 for a lane change, got {self.side}")
        if self.kind == "brake" and not 0 < self.decel <= 8.0:
            raise ValueError(f"Event.decel must be in (0, 8] m/s^2, got {self.decel}")
        if self.time < 0 or self.speed < 0 or self.duration < 0:
            raise ValueError("Event.time, speed and duration must be non-negative")
        if self.kind == "stall" and self.time != 0:
            raise ValueError(f"Event.time must be 0 for a stall (an obstacle for the whole "
                             f"scene), got {self.time}")


# --- the map's conflicts -------------------------------------------------------------------


@dataclass
class ConflictTable:
    """Which lanes of a map conflict (cross or merge) and where.

    Attributes:
        has: (L, L) bool; s_in[a, b], s_out[a, b]: arclength on lane a where it comes within
        ``threshold`` of lane b, and where it leaves it; capable: (L,) lanes in any conflict;
        rank: (L,) right-of-way rank of each lane (2 main road or ring, 1 straight or right
        connector, 0 left turn, U-turn, roundabout entry, merge).
    """

    has: np.ndarray
    s_in: np.ndarray
    s_out: np.ndarray
    capable: np.ndarray
    rank: np.ndarray


_RANK = {"": 2, "straight": 1, "right": 1, "left": 0, "uturn": 0, "entry": 0, "exit": 1,
         "merge": 0}


def conflict_table(graph: LaneGraph, threshold: float = 2.6) -> ConflictTable:
    """The conflict table of ``graph``, computed once per threshold and kept in the
    graph's cache of derived tables (LaneGraph.derived)."""
    key = ("conflicts", float(threshold))
    if key in graph.derived:
        return graph.derived[key]
    n = len(graph.lanes)
    has = np.zeros((n, n), dtype=bool)
    s_in, s_out = np.zeros((n, n)), np.zeros((n, n))
    succ_of = {ln.id: set(ln.successors) for ln in graph.lanes}
    pred_of = {ln.id: set(ln.predecessors) for ln in graph.lanes}
    shares_succ = {ln.id for ln in graph.lanes for other in graph.lanes
                   if other.id != ln.id and succ_of[ln.id] & succ_of[other.id]}
    cand = [ln for ln in graph.lanes if ln.kind != "road" or ln.id in shares_succ]
    for a in cand:
        pa, sa = a.centerline[::2], a.s[::2]
        for b in cand:
            if a.id == b.id or b.id in succ_of[a.id] or a.id in succ_of[b.id]:
                continue
            if pred_of[a.id] & pred_of[b.id]:
                continue  # diverging from one lane: the vehicles meet as leader and follower
            if a.left == b.id or a.right == b.id:
                continue
            pb = b.centerline[::2]
            d = np.min(np.linalg.norm(pa[:, None] - pb[None], axis=2), axis=1)
            close = np.flatnonzero(d < threshold)
            if len(close):
                has[a.id, b.id] = True
                s_in[a.id, b.id], s_out[a.id, b.id] = sa[close[0]], sa[close[-1]]
    rank = np.array([_RANK.get(ln.turn, 2) if ln.kind != "ramp" else 0 for ln in graph.lanes])
    table = ConflictTable(has, s_in, s_out, has.any(axis=1), rank)
    graph.derived[key] = table
    return table


# --- routes --------------------------------------------------------------------------------


def oncoming_lanes(graph: LaneGraph) -> np.ndarray:
    """(L,) for each road lane without a same-direction neighbour, the lane of the other
    direction along its left edge (one lane width to its left, heading the other way),
    else -1: the lanes of roads with one lane per direction, where a stalled vehicle is
    passed through the oncoming lane. Computed once per graph (``graph.derived``)."""
    key = ("oncoming",)
    if key in graph.derived:
        return graph.derived[key]  # type: ignore[return-value]
    out = np.full(len(graph.lanes), -1)
    for ln in graph.lanes:
        if ln.kind != "road" or ln.left >= 0 or ln.right >= 0:
            continue
        mid = ln.to_xy(np.array([ln.length / 2]), ln.width)  # one lane width to the left
        for other in graph.lanes:
            if other.kind != "road" or other.id == ln.id:
                continue
            s, dd = other.project(mid)
            if not (0.0 < s[0] < other.length and abs(dd[0]) < 0.3):
                continue
            if math.cos(float(other.heading_at(s)[0] - ln.heading_at(
                    np.array([ln.length / 2]))[0])) < -0.5:
                out[ln.id] = other.id
    out.flags.writeable = False
    graph.derived[key] = out
    return out


def random_route(graph: LaneGraph, start: int, rng: np.random.Generator,
                 min_length: float = 400.0, turn_weight: float = 1.0) -> list[int]:
    """A lane sequence from ``start`` choosing random successors until ``min_length``;
    turning successors are ``turn_weight`` times as likely as straight ones."""
    route, length = [start], graph.lanes[start].length
    while length < min_length:
        succ = graph.lanes[route[-1]].successors
        if not succ:
            break
        w = np.array([1.0 if graph.lanes[k].turn in ("", "straight") else turn_weight
                      for k in succ])
        route.append(int(succ[rng.choice(len(succ), p=w / w.sum())]))
        length += graph.lanes[route[-1]].length
    return route


def parallel_route(graph: LaneGraph, start: int, rest: list[int]) -> list[int] | None:
    """The route that continues from lane ``start`` alongside ``rest`` (the old route's
    remaining lanes after the current one), taking at each branch the successor with the
    same movement; None where the new lane cannot make the old route's movement."""
    route = [start]
    for old in rest:
        succ = graph.lanes[route[-1]].successors
        if not succ:
            break
        if old in succ:
            route.append(old)
            continue
        want = graph.lanes[old].turn
        ok = {want} | ({"", "merge"} if want in ("", "merge") else set())
        cand = [s for s in succ if graph.lanes[s].turn in ok and graph.lanes[s].kind != "ramp"]
        if not cand:
            return None
        route.append(cand[0])
    return route


class RoutePaths:
    """Every vehicle's route as one row of padded arrays (P points at the map spacing).

    Attributes (N vehicles, P points): points (N, P, 2), tangent (N, P, 2), s (N, P),
    kappa (N, P) curvature magnitude, limit (N, P) speed limit, lane_of (N, P), end (N,)
    arclength where the route ends, index (N,) the progress index of each vehicle.
    """

    def __init__(self, graph: LaneGraph, routes: list[list[int]], pad_to: float = 0.0) -> None:
        self.graph = graph
        self.n = len(routes)
        rows = [self._row(r) for r in routes]
        spacing = graph.config.spacing
        self.size = max(max(len(r[0]) for r in rows), int(pad_to / spacing)) + 200
        p = self.size
        self.points = np.zeros((self.n, p, 2))
        self.tangent = np.zeros((self.n, p, 2))
        self.s = np.zeros((self.n, p))
        self.kappa = np.zeros((self.n, p))
        self.limit = np.zeros((self.n, p))
        self.lane_of = np.zeros((self.n, p), dtype=int)
        self.end = np.zeros(self.n)
        self.index = np.zeros(self.n, dtype=int)
        self.routes: list[list[int]] = [[] for _ in routes]
        # The route's lanes as padded rows: id (-1 pad), start and end arclength (inf pad).
        r = max(len(x) for x in routes)
        self.lanes = np.full((self.n, r), -1)
        self.lane_s0 = np.full((self.n, r), np.inf)
        self.lane_s1 = np.full((self.n, r), np.inf)
        self._rows = np.arange(self.n)
        for i, (r, row) in enumerate(zip(routes, rows, strict=True)):
            self._fill(i, r, row)

    def _row(self, route: list[int]) -> tuple[np.ndarray, ...]:
        if not route:
            raise ValueError("RoutePaths: a route needs at least one lane")
        pts, lim, lane_of, starts = [], [], [], []
        length = 0.0
        for k, lid in enumerate(route):
            if k and lid not in self.graph.lanes[route[k - 1]].successors:
                raise ValueError(f"route {route}: lane {lid} does not follow {route[k - 1]}")
            lane = self.graph.lanes[lid]
            c = lane.centerline if k == 0 else lane.centerline[1:]
            starts.append(length)
            length += lane.length
            pts.append(c)
            lim.append(np.full(len(c), lane.speed_limit))
            lane_of.append(np.full(len(c), lid))
        return (np.concatenate(pts), np.concatenate(lim), np.concatenate(lane_of),
                np.array(starts))

    def _fill(self, i: int, route: list[int], row: tuple[np.ndarray, ...]) -> None:
        p, lim, ln, starts = row
        k, size = len(p), self.size
        if k + 20 > size:
            raise ValueError(f"route {i} has {k} points, more than the {size} allocated")
        s = polyline_arclength(p)
        direction = (p[-1] - p[-2]) / np.linalg.norm(p[-1] - p[-2])
        extra = np.arange(1, size - k + 1) * self.graph.config.spacing
        self.points[i, :k], self.points[i, k:] = p, p[-1] + extra[:, None] * direction
        self.s[i, :k], self.s[i, k:] = s, s[-1] + extra
        self.limit[i, :k], self.limit[i, k:] = lim, lim[-1]
        self.lane_of[i, :k], self.lane_of[i, k:] = ln, ln[-1]
        seg = np.diff(self.points[i], axis=0)
        seg /= np.maximum(np.linalg.norm(seg, axis=1, keepdims=True), 1e-12)
        self.tangent[i, :-1], self.tangent[i, -1] = seg, seg[-1]
        # Curvature from the heading change over +-2 m, robust to the joins between lanes.
        h = np.unwrap(np.arctan2(self.tangent[i, :, 1], self.tangent[i, :, 0]))
        w = max(int(round(2.0 / self.graph.config.spacing)), 1)
        dh = np.zeros(size)
        dh[w:-w] = (h[2 * w:] - h[:-2 * w]) / (self.s[i, 2 * w:] - self.s[i, :-2 * w])
        self.kappa[i] = np.abs(dh)
        self.end[i] = s[-1]
        self.routes[i] = list(route)
        if len(route) > self.lanes.shape[1]:
            grow = ((0, 0), (0, len(route) - self.lanes.shape[1]))
            self.lanes = np.pad(self.lanes, grow, constant_values=-1)
            self.lane_s0 = np.pad(self.lane_s0, grow, constant_values=np.inf)
            self.lane_s1 = np.pad(self.lane_s1, grow, constant_values=np.inf)
        m = len(route)
        self.lanes[i], self.lane_s0[i], self.lane_s1[i] = -1, np.inf, np.inf
        self.lanes[i, :m] = route
        self.lane_s0[i, :m] = starts
        self.lane_s1[i, :m] = starts + np.array([self.graph.lanes[k].length for k in route])

    def set_route(self, i: int, route: list[int], xy: np.ndarray) -> None:
        """Replace vehicle i's route and put its progress at the point nearest ``xy``."""
        self._fill(i, route, self._row(route))
        k = int(np.searchsorted(self.s[i], self.end[i]))  # search the route, not the padding
        d2 = np.sum((self.points[i, :k + 1] - xy) ** 2, axis=1)
        self.index[i] = int(np.argmin(d2))

    def locate_global(self, xy: np.ndarray) -> np.ndarray:
        """Put each vehicle's progress index at its nearest point on the whole route."""
        d2 = np.sum((self.points - xy[:, None]) ** 2, axis=2)
        d2[self.s > self.end[:, None] + 1e-9] = np.inf  # not on the padding
        self.index = np.argmin(d2, axis=1)
        return self.index

    def locate(self, xy: np.ndarray, window: int = 40) -> np.ndarray:
        """Advance each vehicle's progress index to its nearest point near the last one."""
        offs = np.arange(-4, window)
        idx = np.clip(self.index[:, None] + offs[None], 0, self.size - 1)
        d2 = np.sum((self.points[self._rows[:, None], idx] - xy[:, None]) ** 2, axis=2)
        self.index = idx[self._rows, np.argmin(d2, axis=1)]
        return self.index

    def progress(self) -> np.ndarray:
        """(N,) arclength along each route at the progress index [m]."""
        return self.s[self._rows, self.index]

    def current_lane(self) -> np.ndarray:
        return self.lane_of[self._rows, self.index]

    def window(self, offsets: np.ndarray) -> np.ndarray:
        """(N, W) clipped point indices at ``offsets`` from each progress index."""
        return np.clip(self.index[:, None] + offsets[None], 0, self.size - 1)

    def point_at(self, s_query: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 2) points and (N, 2) tangents at arclengths (N,), linear interpolation."""
        win = self.window(np.arange(0, 160))
        j = self.index + np.sum(self.s[self._rows[:, None], win] < s_query[:, None], axis=1)
        j = np.clip(j, 1, self.size - 1)
        s0, s1 = self.s[self._rows, j - 1], self.s[self._rows, j]
        t = np.clip((s_query - s0) / np.maximum(s1 - s0, 1e-9), 0.0, 1.0)[:, None]
        pts = self.points[self._rows, j - 1] * (1 - t) + self.points[self._rows, j] * t
        return pts, self.tangent[self._rows, j - 1]


# --- the experts ---------------------------------------------------------------------------


@dataclass
class Relations:
    """Pairwise relations along every vehicle's path, [i, j] = vehicle j seen from i's path."""

    along: np.ndarray  # (N, N) arclength of j's nearest path point minus i's progress [m]
    lat: np.ndarray  # (N, N) signed offset of j to the left of i's path [m]
    v_along: np.ndarray  # (N, N) j's velocity along i's path tangent [m/s]
    v_lat: np.ndarray  # (N, N) j's velocity to the left of i's path [m/s]
    same_dir: np.ndarray  # (N, N) j heads along i's path
    in_window: np.ndarray  # (N, N) j projects inside i's sensing window


class Experts:
    """Expert drivers for all vehicles of one world.

    Args:
        graph: the map; routes: a lane sequence per vehicle (consecutive successors).
        size: (N, 2) length and width; wheelbase: (N,).
        drivers: per-vehicle parameters; config: fixed settings; events: scripted actions.
        dt: control period [s].
    """

    def __init__(self, graph: LaneGraph, routes: list[list[int]], size: np.ndarray,
                 wheelbase: np.ndarray, drivers: DriverParams, dt: float,
                 config: ExpertConfig = ExpertConfig(), events: list[Event] | None = None,
                 route_pad: float = 0.0) -> None:
        self.graph, self.cfg, self.d, self.dt = graph, config, drivers, dt
        self.n = len(routes)
        for f in fields(drivers):
            if len(getattr(drivers, f.name)) != self.n:
                raise ValueError(f"DriverParams.{f.name} has {len(getattr(drivers, f.name))} "
                                 f"values for {self.n} vehicles")
        self.length, self.width = np.asarray(size)[:, 0], np.asarray(size)[:, 1]
        self.wheelbase = np.asarray(wheelbase, dtype=float)
        self.paths = RoutePaths(graph, routes, pad_to=route_pad)
        self.conf = conflict_table(graph)
        self.events = list(events or [])
        for e in self.events:
            if not 0 <= e.vehicle < self.n:
                raise ValueError(f"Event for vehicle {e.vehicle}, the scene has {self.n}")
        sp = graph.config.spacing
        self._rel_offsets = np.arange(-int(config.sense_behind / sp),
                                      int(config.sense_ahead / sp), 3)
        self._ahead_offsets = np.arange(0, int(config.sense_ahead / sp), 2)
        self._rows = np.arange(self.n)
        self._eye = np.eye(self.n, dtype=bool)
        self.steps = 0
        self.time = 0.0
        # Lane-change state: start time, duration, initial offset of the new path.
        self.lc_t0 = np.full(self.n, -1e9)
        self.lc_T = np.ones(self.n)
        self.lc_o0 = np.zeros(self.n)
        self.lane_changes = np.zeros((self.n, 2), dtype=int)  # executed, [left, right]
        self.v_override = np.full(self.n, np.nan)  # desired speed set by events
        self.brake_to = np.full(self.n, np.nan)  # speed a hard brake ends at
        self.brake_decel = np.zeros(self.n)
        self.waiting = np.zeros(self.n)  # time spent yielding at standstill [s]
        self.forced_lc: dict[int, Event] = {}
        self._mobil_now = False
        self.yielding = np.zeros(self.n, dtype=bool)
        self.static = np.zeros(self.n, dtype=bool)  # stalled vehicles: obstacles
        for e in self.events:
            if e.kind == "stall":
                self.static[e.vehicle] = True
                self.v_override[e.vehicle] = 0.0
                e.done, e.fired_at = True, 0.0
        self.any_static = bool(self.static.any())
        self.blocked = np.zeros(self.n, dtype=bool)  # a stalled vehicle just ahead
        self.nudge = np.zeros(self.n)  # sideways shift of the path now [m, + left]
        self.nudge_j = np.full(self.n, -1)  # the obstacle being nudged round, else -1
        self.nudgeable = np.zeros((self.n, self.n), dtype=bool)  # [i, j]: i can nudge j
        # Lane drops: +1 / -1 where a lane's left / right neighbour ends (is_lane_drop).
        self.drop_side = np.array([(1 if ln.left >= 0 and is_lane_drop(graph, ln.left) else
                                    -1 if ln.right >= 0 and is_lane_drop(graph, ln.right)
                                    else 0) for ln in graph.lanes])
        self.any_drop = bool(self.drop_side.any())
        # Roads with one lane per direction: the oncoming lane beside each lane, else -1.
        self.oncoming = oncoming_lanes(graph)
        self.passing = np.full(self.n, -1)  # the stalled vehicle passed through it, else -1

    def predict(self, st: VehicleStates, steps: int, every: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
        """Every vehicle's future if all of them keep driving by these rules from the states
        ``st``: a copy of the experts (this one is not advanced) drives a kinematic bicycle
        per vehicle (sim.vehicle.bicycle_step) for ``steps`` control periods. Returns the
        poses after every ``every``-th period: xy (steps // every, N, 2), yaw (.., N)."""
        ex = copy.deepcopy(self, memo={id(self.graph): self.graph, id(self.conf): self.conf})
        xy, yaw = st.xy.copy(), st.yaw.copy()
        v = np.maximum(st.speed, 0.0)
        n = len(v)
        zeros = np.zeros(n)
        out_xy, out_yaw = [], []
        for k in range(1, steps + 1):
            c, s = np.cos(yaw), np.sin(yaw)
            now = VehicleStates(time=st.time + (k - 1) * self.dt, xy=xy, yaw=yaw, z=zeros,
                                up=zeros + 1, vel=np.stack([c * v, s * v], 1),
                                vel_body=np.stack([v, zeros], 1), accel_body=np.zeros((n, 2)),
                                yaw_rate=zeros, steer=zeros, wheel_omega=np.zeros((n, 4)))
            cmd = ex.commands(now)
            xy, yaw, v = bicycle_step(xy, yaw, v, cmd[:, 0], cmd[:, 1], self.dt, ex.wheelbase)
            if k % every == 0:
                out_xy.append(xy.copy())
                out_yaw.append(yaw.copy())
        return np.stack(out_xy), np.stack(out_yaw)

    # --- per step ---------------------------------------------------------------------------
    def commands(self, st: VehicleStates) -> np.ndarray:
        """(N, 2) steer [rad] and accel [m/s^2] commands for the current states."""
        self.time = st.time
        self._xy, self._yaw, self._speed = st.xy, st.yaw, st.speed
        if self.steps == 0:
            self.paths.locate_global(st.xy)
        self.paths.locate(st.xy)
        rel = self.relations(st)
        self._fire_events(st, rel)
        if self.any_static:
            self._nudge(rel)
        if self._mobil_now or self.steps % self.cfg.mobil_period == 0:
            self._mobil(st, rel)
            self._mobil_now = False
        steer = self._steer(st)
        accel = self._accel(st, rel)
        self.steps += 1
        return np.stack([steer, accel], 1)

    def relations(self, st: VehicleStates) -> Relations:
        """Every vehicle's position and velocity relative to every vehicle's path."""
        p = self.paths
        idx = p.window(self._rel_offsets)  # (N, W)
        pts = p.points[self._rows[:, None], idx]  # (N, W, 2)
        tan = p.tangent[self._rows[:, None], idx]
        s_rel = p.s[self._rows[:, None], idx] - p.progress()[:, None]
        diff = st.xy[None, :, None, :] - pts[:, None, :, :]  # (N, N, W, 2)
        k = np.argmin(np.einsum("ijwk,ijwk->ijw", diff, diff), axis=2)  # (N, N)
        ii = self._rows[:, None]
        t = tan[ii, k]  # (N, N, 2)
        r = diff[ii, self._rows[None, :], k]  # (N, N, 2)
        along = s_rel[ii, k] + np.einsum("ijk,ijk->ij", r, t)
        lat = t[..., 0] * r[..., 1] - t[..., 1] * r[..., 0]
        vel = st.vel[None, :, :]
        v_along = np.einsum("ijk,ijk->ij", np.broadcast_to(vel, t.shape), t)
        v_lat = t[..., 0] * vel[..., 1] - t[..., 1] * vel[..., 0]
        heading = np.stack([np.cos(st.yaw), np.sin(st.yaw)], 1)[None]
        same_dir = np.einsum("ijk,ijk->ij", np.broadcast_to(heading, t.shape), t) > 0.5
        in_window = (k > 0) & (k < idx.shape[1] - 1)
        return Relations(along, lat, v_along, v_lat, same_dir, in_window)

    def _offset(self, t: np.ndarray) -> np.ndarray:
        """Lateral offset of the pursuit target from the path at time t during lane changes."""
        x = np.clip((t - self.lc_t0) / self.lc_T, 0.0, 1.0)
        smooth = x ** 3 * (10 - 15 * x + 6 * x ** 2)
        return self.lc_o0 * (1 - smooth)

    def _steer(self, st: VehicleStates) -> np.ndarray:
        p, c = self.paths, self.cfg
        heading = np.stack([np.cos(st.yaw), np.sin(st.yaw)], 1)
        rear = st.xy - rear_to_centre(self.wheelbase)[:, None] * heading
        speed = np.maximum(st.speed, 0.0)
        look = np.maximum(c.min_lookahead, c.lookahead_time * speed)
        target, tan = p.point_at(p.progress() + look)
        off = self._offset(self.time + look / np.maximum(speed, 2.0)) + self.nudge
        target = target + off[:, None] * np.stack([-tan[:, 1], tan[:, 0]], 1)
        d = target - rear
        x = heading[:, 0] * d[:, 0] + heading[:, 1] * d[:, 1]
        y = -heading[:, 1] * d[:, 0] + heading[:, 0] * d[:, 1]
        alpha = np.arctan2(y, x)
        dist = np.maximum(np.hypot(x, y), 1e-3)
        return np.arctan(2 * self.wheelbase * np.sin(alpha) / dist)

    def desired_speed(self, st: VehicleStates) -> np.ndarray:
        """(N,) the speed each driver aims for now: limits, curves ahead, events."""
        p, d = self.paths, self.d
        idx = p.window(self._ahead_offsets)
        rows = self._rows[:, None]
        ds = np.maximum(p.s[rows, idx] - p.progress()[:, None] - self.length[:, None] / 2, 0.0)
        v_curve = np.sqrt(d.lat_accel[:, None] / np.maximum(p.kappa[rows, idx], 1e-4))
        v_here = np.minimum(p.limit[rows, idx] * d.speed_factor[:, None], v_curve)
        # The speed from which comfortable braking reaches each point's speed.
        v_allow = np.sqrt(v_here ** 2 + 2 * 0.8 * d.comfort_decel[:, None] * ds)
        v0 = v_allow.min(axis=1)
        return np.where(np.isnan(self.v_override), v0, np.minimum(v0, self.v_override))

    def _accel(self, st: VehicleStates, rel: Relations) -> np.ndarray:
        d, c = self.d, self.cfg
        v = np.maximum(st.speed, 0.0)
        v0 = np.maximum(self.desired_speed(st), 0.0)
        for i, ev in self.forced_lc.items():  # waiting for a gap: drop back to make one
            waited = self.time - ev.time
            if waited > 1.5:  # and further after 3 s (a follower level with it goes by)
                v0[i] *= 0.75 if waited <= 3.0 else 0.5
        gap, dv, lead = self._leader(rel, v)
        if self.any_drop:
            self._zipper(rel, v, gap, dv)
        waiting = [i for i, ev in self.forced_lc.items() if ev.route]
        if waiting:  # a turn ahead needs the change: wait for a gap before the lane's end
            i = np.array(waiting)  # rather than drive on past the turn
            stop = self._lane_end()[i] - (self.length[i] / 2 + 2.0)
            near = stop < gap[i]  # a stopped leader there
            gap[i[near]], dv[i[near]] = stop[near], v[i[near]]
        if self.any_static:  # room to steer round a stalled vehicle, used once steering
            passing = (self.passing >= 0) & (lead == self.passing)
            behind_static = (self.static[lead] & (gap < 1e4)
                             & (~self.nudgeable[self._rows, lead] | passing))
            self.blocked = behind_static & (gap < c.blocked_within)
            changing = self._changing() | passing
            # On a road with one lane per direction it waits further back: room to steer
            # out into the oncoming lane from a standstill.
            room = c.pass_room + c.oncoming_room * (self.oncoming[self.paths.current_lane()]
                                                    >= 0)
            # Steering out, it may creep up to 0.5 m behind (its jam gap): each metre it
            # rolls turns it further out of the obstacle's band.
            gap = np.where(behind_static, np.where(changing, gap + d.min_gap - 0.5,
                                                   gap - room), gap)
        # The route end and the yield points act as stopped leaders.
        end_gap = self.paths.end - self.paths.progress() - self.length / 2
        y_gap = self._yield_gap(st, v)
        self.yielding = y_gap < gap
        stop_gap = np.minimum(end_gap, y_gap)
        use_stop = stop_gap < gap
        gap = np.where(use_stop, stop_gap, gap)
        dv = np.where(use_stop, v, dv)
        accel = idm_plus(v, v0, gap, dv, d.max_accel, d.comfort_decel, d.time_headway,
                         d.min_gap)
        braking = ~np.isnan(self.brake_to)
        if np.any(braking):
            done = braking & (v <= self.brake_to + 0.1)
            self.v_override = np.where(done, self.brake_to, self.v_override)
            self.brake_to = np.where(done, np.nan, self.brake_to)
            active = ~np.isnan(self.brake_to)
            accel = np.where(active, np.minimum(accel, -self.brake_decel), accel)
        stopped = (v < 0.3) & self.yielding
        self.waiting = np.where(stopped, self.waiting + self.dt, 0.0)
        if self.any_static:  # a stalled vehicle stays braked
            accel = np.where(self.static, -c.max_decel, accel)
        return np.clip(accel, -c.max_decel, d.max_accel)

    def _zipper(self, rel: Relations, v: np.ndarray, gap: np.ndarray, dv: np.ndarray) -> None:
        """Beside a lane that ends, each vehicle lets in the nearest vehicle ahead of it in
        that lane within ``zipper_within`` m of its end (gap and dv updated in place): it
        keeps its IDM gap to that vehicle as to a leader, so one car from the ending lane
        goes in ahead of each car of the lane that goes on (a zipper merge). The vehicle
        let in is seen by its position, whoever drives it."""
        w = self.graph.config.lane_width
        p = self.paths
        lane = p.current_lane()
        side = self.drop_side[lane]  # (N,) where each vehicle's lane has a drop beside it
        if not side.any():
            return
        ahead = rel.along - np.diag(rel.along)[:, None]
        to_end = self._lane_end()  # the lane beside ends where this vehicle's lane does
        g = ahead - (self.length[:, None] + self.length[None, :]) / 2
        cand = ((side[:, None] != 0) & (np.abs(rel.lat - side[:, None] * w) < w / 2)
                & rel.same_dir & rel.in_window & ~self._eye & (g > 0.5)
                & (ahead < to_end[:, None]) & (ahead > to_end[:, None] - self.cfg.zipper_within))
        g = np.where(cand, g, np.inf)
        j = np.argmin(g, axis=1)
        let_in = np.isfinite(g[self._rows, j]) & (g[self._rows, j] < gap)
        gap[let_in] = g[self._rows, j][let_in]
        dv[let_in] = (v - v[j])[let_in]

    def _band_overlap(self, rel: Relations, horizon: float = 1.0) -> np.ndarray:
        """(N, N) j's footprint (now or ``horizon`` s ahead) overlaps i's swept band."""
        own = np.diag(rel.lat)  # each vehicle's own offset from its path
        lo_i = np.minimum(own, 0.0) - self.width / 2
        hi_i = np.maximum(own, 0.0) + self.width / 2
        lat_f = rel.lat + rel.v_lat * horizon
        lo_j = np.minimum(rel.lat, lat_f) - self.width[None, :] / 2
        hi_j = np.maximum(rel.lat, lat_f) + self.width[None, :] / 2
        return (lo_j < hi_i[:, None] + 0.25) & (hi_j > lo_i[:, None] - 0.25)

    def _leader(self, rel: Relations, v: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Bumper gap to, closing speed on and index of the nearest vehicle ahead in each
        path's band (gap 1e4 where there is none)."""
        own_along = np.diag(rel.along)
        ahead = rel.along - own_along[:, None]
        gap = ahead - (self.length[:, None] + self.length[None, :]) / 2
        cand = (ahead > 0) & rel.in_window & self._band_overlap(rel) & ~self._eye
        if self.any_static:  # a nudgeable obstacle leads until the footprints are clear
            clear = np.abs(np.diag(rel.lat)[:, None] - rel.lat) > (
                self.width[:, None] + self.width[None, :]) / 2 + 0.15
            cand &= ~(self.nudgeable & clear)
        gap = np.where(cand, gap, np.inf)
        j = np.argmin(gap, axis=1)
        g = gap[self._rows, j]
        dv = v - rel.v_along[self._rows, j]
        found = np.isfinite(g)
        return np.where(found, g, 1e4), np.where(found, dv, 0.0), j

    def _nudge(self, rel: Relations) -> None:
        """Each vehicle's sideways shift round the nearest stalled vehicle that reaches
        into its lane (ahead, or alongside until it is past): the shift that clears it by
        ``nudge_margin``, where that is at most ``max_nudge``; none during a lane change.
        The shift moves at ``nudge_rate`` towards its target."""
        c = self.cfg
        ahead = rel.along - np.diag(rel.along)[:, None]
        reach = (self.length[:, None] + self.length[None, :]) / 2
        both = (self.width[:, None] + self.width[None, :]) / 2 + c.nudge_margin
        right = rel.lat < 0  # the obstacle's side of the path
        need = np.where(right, rel.lat + both, rel.lat - both)
        cand = (self.static[None, :] & ~self.static[:, None] & ~self._eye & rel.in_window
                & rel.same_dir & (ahead > -reach - 1.0) & np.where(right, need > 0, need < 0))
        self.nudgeable = cand & (np.abs(need) <= c.max_nudge)
        key = np.where(cand & (ahead - reach < c.nudge_within), ahead, np.inf)
        j = np.argmin(key, axis=1)
        n = need[self._rows, j]
        ok = (np.isfinite(key[self._rows, j]) & self.nudgeable[self._rows, j]
              & ~self._changing())
        self.nudge_j = np.where(ok, j, -1)
        target = np.where(ok, n, 0.0)
        rate = np.full(self.n, c.nudge_rate)
        if (self.oncoming[self.paths.current_lane()] >= 0).any():
            shift = self._oncoming_pass(rel, ahead, reach, both, cand, key)
            passing = self.passing >= 0
            target = np.where(passing, shift, target)
            rate = np.where(passing | (np.abs(self.nudge) > c.max_nudge), c.pass_rate, rate)
        step = rate * self.dt
        self.nudge += np.clip(target - self.nudge, -step, step)

    def _oncoming_pass(self, rel: Relations, ahead: np.ndarray, reach: np.ndarray,
                       both: np.ndarray, cand: np.ndarray, key: np.ndarray) -> np.ndarray:
        """Passes through the oncoming lane on roads with one lane per direction (oncoming_
        overtake): a vehicle whose nearest stalled vehicle ahead in its lane (``cand``,
        ``key`` from _nudge) is within ``pass_within`` and needs more than ``max_nudge``
        starts one when every oncoming vehicle ahead is further than the pass's length D
        (to 6 m past the obstacle) plus what it covers in the pass's time (from the
        vehicle's speed at its comfortable acceleration) plus ``pass_margin`` (5 m for a
        stalled one); a vehicle behind one that passes may follow it out (its IDM keeps
        the gap); the pass ends once the vehicle is 2 m past the obstacle. Updates
        ``self.passing`` and the obstacles it may steer round (``nudgeable``); returns (N,)
        the sideways shift of each pass (to the left: the footprints clear by
        ``nudge_margin``, at most one lane width)."""
        c, d = self.cfg, self.d
        rows, w = self._rows, self.graph.config.lane_width
        lane = self.paths.current_lane()
        # The obstacle passed is the last of the stalled vehicles ahead in the lane that
        # follow each other within 25 m (the two cars of an accident are one obstacle).
        j = np.argmin(key, axis=1)
        order = np.argsort(np.where(cand, ahead, np.inf), axis=1)
        lone = self.oncoming[lane] >= 0
        for i in np.flatnonzero(np.isfinite(key[rows, j]) & (self.passing < 0) & lone):
            for k in order[i, 1:]:
                if not cand[i, k] or ahead[i, k] - ahead[i, j[i]] > reach[i, k] + 25.0:
                    break
                j[i] = k
        j = np.where(self.passing >= 0, self.passing, j)
        a_ij = ahead[rows, j]
        done = (self.passing >= 0) & (a_ij < -(reach[rows, j] + 2.0))
        self.passing[done] = -1
        gap = a_ij - reach[rows, j]
        h = np.flatnonzero(np.isfinite(key[rows, j]) & cand[rows, j] & ~self.nudgeable[rows, j]
                           & lone & (gap < c.pass_within) & (self.passing < 0)
                           & ~self.static & ~self._changing())
        if len(h):  # the gap acceptance of every held vehicle h against every vehicle
            v = np.maximum(self._speed[h], 0.0)
            dist = np.maximum(a_ij[h], 0.0) + reach[h, j[h]] + 6.0
            acc = 0.6 * d.comfort_decel[h]
            t_pass = (np.sqrt(v * v + 2 * acc * dist) - v) / acc
            fwd = np.stack([np.cos(self._yaw[h]), np.sin(self._yaw[h])], 1)
            along = np.einsum("hnk,hk->hn", self._xy[None] - self._xy[h][:, None], fwd)
            opposite = np.cos(self._yaw[None] - self._yaw[h][:, None]) < -0.5
            onc = opposite & (lane[None] == self.oncoming[lane[h]][:, None])
            need = (dist[:, None] + np.maximum(self._speed, 0.0)[None] * t_pass[:, None]
                    + np.where(self.static, 5.0, c.pass_margin)[None])
            conflict = onc & (along > -reach[h]) & (along - reach[h] < need)
            conflict[np.arange(len(h)), h] = False
            go = h[~conflict.any(axis=1)]
            self.passing[go] = j[go]
        passing = self.passing >= 0
        jj = np.maximum(self.passing, 0)
        # Round every stalled vehicle from here to the last one: each clear by the margin.
        group = cand & passing[:, None] & (ahead <= ahead[rows, jj][:, None] + 0.1)
        self.nudgeable |= group
        shift = np.max(np.where(group, rel.lat + both, 0.0), axis=1)
        return np.where(passing, np.minimum(shift, w), 0.0)

    # --- right of way ---------------------------------------------------------------------------
    def _conflict_lanes(self, k: int = 3) -> tuple[np.ndarray, np.ndarray]:
        """(N, k) the next conflict-capable lanes on each route (-1 padded), and the
        arclength of their starts on the route."""
        p = self.paths
        ahead = (p.lanes >= 0) & (p.lane_s1 > p.progress()[:, None])
        keep = ahead & self.conf.capable[np.maximum(p.lanes, 0)]
        order = np.argsort(~keep, axis=1, kind="stable")[:, :k]  # first k kept, route order
        rows = self._rows[:, None]
        pad = max(k - order.shape[1], 0)
        lanes = np.pad(np.where(keep[rows, order], p.lanes[rows, order], -1), ((0, 0), (0, pad)),
                       constant_values=-1)
        starts = np.pad(np.where(keep[rows, order], p.lane_s0[rows, order], 0.0),
                        ((0, 0), (0, pad)))
        return lanes, starts

    def _yield_gap(self, st: VehicleStates, v: np.ndarray) -> np.ndarray:
        """(N,) bumper distance to the stop point before the nearest conflict where the vehicle
        must give way (inf where it has the right of way everywhere)."""
        lanes, starts = self._conflict_lanes()
        valid = lanes >= 0
        if not np.any(valid):
            return np.full(self.n, np.inf)
        prog = self.paths.progress()
        a = np.where(valid, lanes, 0)
        # Pairs (i, k) x (j, l): [i, k, j, l]
        A, B = a[:, :, None, None], a[None, None, :, :]
        conf = self.conf.has[A, B] & valid[:, :, None, None] & valid[None, None, :, :]
        conf &= ~self._eye[:, None, :, None]
        if not np.any(conf):
            return np.full(self.n, np.inf)
        d_in_i = starts[:, :, None, None] + self.conf.s_in[A, B] - prog[:, None, None, None]
        d_in_j = starts[None, None] + self.conf.s_in[B, A] - prog[None, None, :, None]
        d_out_j = starts[None, None] + self.conf.s_out[B, A] - prog[None, None, :, None]
        vi = np.maximum(v, 1.0)[:, None, None, None]
        vj = np.maximum(v, 1.0)[None, None, :, None]
        eta_i, eta_j = np.maximum(d_in_i, 0) / vi, np.maximum(d_in_j, 0) / vj
        stop_dist = v ** 2 / (2 * 4.0) + 0.5
        committed = (d_in_i < stop_dist[:, None, None, None]) | (
            self.waiting > self.cfg.stuck_time)[:, None, None, None]
        committed_j = (d_in_j < stop_dist[None, None, :, None]) | (
            self.waiting > self.cfg.stuck_time)[None, None, :, None]
        rank_i, rank_j = self.conf.rank[A], self.conf.rank[B]
        idx_i = self._rows[:, None, None, None]
        idx_j = self._rows[None, None, :, None]
        j_first = (committed_j & ~committed) | (
            (committed_j == committed) & ((rank_j > rank_i) | (
                (rank_j == rank_i) & ((eta_j < eta_i - 1e-6) | (
                    (np.abs(eta_j - eta_i) <= 1e-6) & (idx_j < idx_i))))))
        cleared = d_out_j + self.length[None, None, :, None] / 2 < 0
        soon = eta_j < eta_i + self.d.critical_gap[:, None, None, None]
        near = d_in_j < 60.0
        must = conf & j_first & ~cleared & soon & near & ~committed & (d_in_i > 0)
        stop = np.where(must, d_in_i - self.length[:, None, None, None] / 2 - 1.5, np.inf)
        return stop.reshape(self.n, -1).min(axis=1)

    # --- lane changes -----------------------------------------------------------------------------
    def _lane_change_target(self, i: int, side: int) -> list[int] | None:
        p = self.paths
        lane = self.graph.lanes[int(p.current_lane()[i])]
        nb = lane.left if side > 0 else lane.right
        if nb < 0 or lane.kind not in ("road",):
            return None
        route = p.routes[i]
        k = route.index(lane.id)
        return parallel_route(self.graph, nb, route[k + 1:])

    def _start_lane_change(self, i: int, side: int, route: list[int], st: VehicleStates,
                           duration: float) -> None:
        self.paths.set_route(i, route, st.xy[i])
        j = self.paths.index[i]
        t = self.paths.tangent[i, j]
        r = st.xy[i] - self.paths.points[i, j]
        self.lc_o0[i] = t[0] * r[1] - t[1] * r[0]
        self.lc_t0[i], self.lc_T[i] = self.time, duration
        self.lane_changes[i, 0 if side > 0 else 1] += 1

    def _lane_end(self) -> np.ndarray:
        """(N,) distance to the end of each vehicle's current lane: the first route lane
        ending ahead [m]."""
        prog = self.paths.progress()
        return np.min(np.where(self.paths.lane_s1 > prog[:, None], self.paths.lane_s1, np.inf),
                      axis=1) - prog

    def _changing(self) -> np.ndarray:
        """(N,) a lane change is under way (its lateral move not yet done)."""
        return self.time < self.lc_t0 + self.lc_T

    def _in_lane_change(self) -> np.ndarray:
        return self.time < self.lc_t0 + self.lc_T + self.cfg.lane_change_cooldown

    def _mobil(self, st: VehicleStates, rel: Relations) -> None:
        d, c = self.d, self.cfg
        v = np.maximum(st.speed, 0.0)
        w = self.graph.config.lane_width
        own_along = np.diag(rel.along)
        ahead = rel.along - own_along[:, None]
        gaps = ahead - (self.length[:, None] + self.length[None, :]) / 2  # >0 j ahead of i
        if self.any_static:  # the gap the IDM keeps to a stalled leader (see _accel)
            gaps = gaps - c.pass_room * self.static[None, :]
        back_gaps = -ahead - (self.length[:, None] + self.length[None, :]) / 2
        lane_now = self.paths.current_lane()
        lane_end = self._lane_end()
        changing = self.time < self.lc_t0 + self.lc_T + 0.5
        near = (np.abs(ahead) < 25.0) & (np.abs(rel.lat) < 1.5 * w) & rel.in_window & ~self._eye
        busy = np.any(near & changing[None, :], axis=1)  # a neighbour is changing lanes
        free = ~self._in_lane_change() & (lane_end > v * d.lane_change_duration + 15.0)
        free &= ~self.yielding & ~busy & ((v > 5.0) | self.blocked)
        if not np.any(free):
            return
        same = (np.abs(rel.lat) < w / 2) & rel.same_dir & rel.in_window & ~self._eye
        if self.any_static:  # an obstacle nudged round does not hold the lane up
            same &= ~self.nudgeable

        def idm(vv, gap, dv, who):
            return interaction(vv, gap, dv, d.max_accel[who], d.comfort_decel[who],
                               d.time_headway[who], d.min_gap[who])

        def nearest(mask, g):
            g = np.where(mask, g, np.inf)
            j = np.argmin(g, axis=1)
            return j, g[self._rows, j]

        lead_j, lead_g = nearest(same & (ahead > 0), gaps)
        fol_j, fol_g = nearest(same & (ahead < 0), back_gaps)
        a_c = np.where(np.isfinite(lead_g), idm(v, lead_g, v - v[lead_j], self._rows), 9.0)
        a_c = np.minimum(a_c, d.max_accel)
        best_side, best_gain = np.zeros(self.n, dtype=int), np.full(self.n, -np.inf)
        neighbour = {1: np.array([self.graph.lanes[k].left >= 0 for k in lane_now]),
                     -1: np.array([self.graph.lanes[k].right >= 0 for k in lane_now])}
        for side in (1, -1):
            band = (np.abs(rel.lat - side * w) < w / 2) & rel.same_dir & rel.in_window
            nl_j, nl_g = nearest(band & (ahead > 0), gaps)
            nf_j, nf_g = nearest(band & (ahead < 0), back_gaps)
            has_nl, has_nf = np.isfinite(nl_g), np.isfinite(nf_g)
            a_c_new = np.where(has_nl, idm(v, nl_g, v - v[nl_j], self._rows), 9.0)
            a_c_new = np.minimum(a_c_new, d.max_accel)
            # New follower: before (behind the new leader), after (behind me).
            vf = v[nf_j]
            gap_f_old = np.where(has_nl, nl_g + nf_g + self.length, 1e4)
            a_n = np.where(has_nf, idm(vf, gap_f_old, vf - np.where(has_nl, v[nl_j], vf), nf_j),
                           0.0)
            a_n_new = np.where(has_nf, idm(vf, nf_g, vf - v, nf_j), 0.0)
            # Old follower: before (behind me), after (behind my old leader).
            vo = v[fol_j]
            has_of = np.isfinite(fol_g)
            gap_o_new = np.where(np.isfinite(lead_g), lead_g + fol_g + self.length, 1e4)
            a_o = np.where(has_of, idm(vo, fol_g, vo - v, fol_j), 0.0)
            a_o_new = np.where(has_of, idm(vo, gap_o_new, vo - np.where(
                np.isfinite(lead_g), v[lead_j], vo), fol_j), 0.0)
            gain = (a_c_new - a_c + d.politeness * (a_n_new - a_n + a_o_new - a_o)
                    - d.lane_change_threshold - (c.keep_right_bias if side > 0 else
                                                 -c.keep_right_bias))
            safe = (a_n_new > -c.safe_decel) & (np.where(has_nf, nf_g, 1e4) > 2.0 + 0.5 * vf) & (
                np.where(has_nl, nl_g, 1e4) > 2.0 + 0.3 * v)
            ok = free & safe & neighbour[side] & (gain > best_gain) & (gain > 0)
            best_side = np.where(ok, side, best_side)
            best_gain = np.where(ok, gain, best_gain)
            # Forced lane changes wait only for the safety criterion (or not at all).
            for i, ev in self.forced_lc.items():
                if ev.side == side and (ev.force or safe[i]) and not self._in_lane_change()[i]:
                    best_side[i], best_gain[i] = side, np.inf
        # One change at a time in a neighbourhood: the largest gains go first, and each
        # accepted change blocks the vehicles near it for this evaluation.
        blocked = np.zeros(self.n, dtype=bool)
        for i in sorted(np.flatnonzero(best_side), key=lambda k: -best_gain[k]):
            if blocked[i]:
                continue
            side = int(best_side[i])
            ev = self.forced_lc.get(int(i))
            route = self._lane_change_target(int(i), side)
            if ev is not None and ev.route and ev.side == side:
                route = list(ev.route) if route and route[0] == ev.route[0] else None
            elif route is not None and is_lane_drop(self.graph, route[-1]):
                continue  # never by choice into a lane that ends
            if route is None:
                continue
            dur = ev.duration if ev is not None and ev.duration > 0 else float(
                d.lane_change_duration[i])
            # At least 25 m long, longer for long vehicles (a truck's rear swings out); out
            # from behind a stalled vehicle, at most 4 s (it may start from a standstill).
            dur = max(dur, max(25.0, 4.0 * self.length[i]) / max(float(v[i]), 1.0))
            if self.blocked[i] or (ev is not None and ev.route):
                dur = min(dur, 4.0)
            self._start_lane_change(int(i), side, route, st, dur)
            blocked |= near[i] | near[:, i]
            if ev is not None and ev.side == side:
                ev.done, ev.fired_at = True, self.time
                del self.forced_lc[int(i)]

    # --- scripted events -----------------------------------------------------------------------
    def _fire_events(self, st: VehicleStates, rel: Relations) -> None:
        pending: set[int] = set()  # vehicles with an earlier event not done yet
        for ev in self.events:
            if ev.done:
                continue
            if self.time < ev.time or ev.vehicle in self.forced_lc or ev.vehicle in pending:
                pending.add(ev.vehicle)
                continue
            pending.add(ev.vehicle)
            i = ev.vehicle
            if ev.kind == "lane_change":
                if ev.min_gap_to >= 0:
                    o = ev.min_gap_to
                    ahead = rel.along[o, i] - rel.along[o, o] - (
                        self.length[o] + self.length[i]) / 2
                    if not (rel.in_window[o, i] and ahead >= ev.min_gap):
                        continue
                self.forced_lc[i] = ev
                self._mobil_now = True  # evaluate it this step
            elif ev.kind == "brake":
                self.brake_to[i], self.brake_decel[i] = ev.speed, ev.decel
                ev.done, ev.fired_at = True, self.time
            else:
                self.v_override[i] = ev.speed
                ev.done, ev.fired_at = True, self.time
