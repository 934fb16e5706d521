"""Road-level routes: which roads to drive, not which lane (docs/design.md, "Routes").

A *roadblock* is a set of lanes a vehicle can move between without leaving the road: the
same-direction neighbours of a stretch, and the lanes that run parallel between the same
two roadblocks (the straight connectors of every lane of an approach, the merge taper and
the main-road lane beside it). A :class:`RoadRoute` is the sequence of roadblocks a lane
route passes through; it keeps no trace of the lane it was made from, so two lane routes
of one road (the expert before and after a lane change) give the same RoadRoute. This is
what nuPlan hands its planners (the route's roadblocks) and what the samples carry: every
lane of the route's roadblocks is "on route", and the reference line is the lane the
vehicle is in now, continued along the route's roadblocks (:func:`reference_lanes`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.geometry import wrap_angle
from sim.roads import LaneGraph

ROUTE_MODES = ("road", "expert_lane", "initial_lane")
"""What a planner is told of its route (closed_loop.route, the dataset's ``route``):
``road`` the roadblocks of the scene's route (every lane of them on route; the planner
chooses its lane), ``expert_lane`` the lane sequence that the ego's own expert keeps on the
true state (MOBIL decides every lane change: an *oracle*), ``initial_lane`` the scene's
initial lane sequence for the whole episode."""

HEADING_GATE = math.radians(60)
"""A vehicle is in a lane only if their headings differ by less (sim.perception uses it too)."""


def roadblocks(graph: LaneGraph) -> np.ndarray:
    """(L,) the roadblock of every lane (module docstring), numbered by their smallest
    lane id; computed once per graph (``graph.derived``)."""
    key = ("roadblocks",)
    if key in graph.derived:
        return graph.derived[key]  # type: ignore[return-value]
    n = len(graph.lanes)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def union(a: int, b: int) -> bool:
        ra, rb = find(a), find(b)
        if ra == rb:
            return False
        parent[max(ra, rb)] = min(ra, rb)
        return True

    for lane in graph.lanes:
        for nb in (lane.left, lane.right):
            if nb >= 0:
                union(lane.id, nb)
    changed = True
    while changed:  # parallel lanes: the same roadblocks before and after (both non-empty)
        changed = False
        seen: dict[tuple, int] = {}
        for lane in graph.lanes:
            if not lane.predecessors or not lane.successors:
                continue
            k = (frozenset(find(p) for p in lane.predecessors),
                 frozenset(find(s) for s in lane.successors))
            if k in seen:
                changed |= union(seen[k], lane.id)
            else:
                seen[k] = lane.id
    out = np.array([find(i) for i in range(n)])
    out.flags.writeable = False
    graph.derived[key] = out
    return out


@dataclass(frozen=True)
class RoadRoute:
    """A route as roadblocks (module docstring): ``blocks`` in driving order, ``lanes``
    every lane of them."""

    blocks: tuple[int, ...]
    lanes: frozenset[int]

    def __post_init__(self) -> None:
        if not self.blocks:
            raise ValueError("RoadRoute: a route needs at least one roadblock")


def road_route(graph: LaneGraph, route: list[int] | tuple[int, ...]) -> RoadRoute:
    """The :class:`RoadRoute` of a lane sequence: the roadblocks it passes, in order (a
    lane change inside a roadblock adds none)."""
    if not len(route):
        raise ValueError("road_route: a route needs at least one lane")
    key = ("road_route", tuple(int(k) for k in route))
    if key in graph.derived:  # asked at every replanning step and every sample
        return graph.derived[key]  # type: ignore[return-value]
    block = roadblocks(graph)
    seq: list[int] = []
    for k in route:
        b = int(block[int(k)])
        if not seq or seq[-1] != b:
            seq.append(b)
    lanes = frozenset(int(i) for i in np.flatnonzero(np.isin(block, seq)))
    graph.derived[key] = out = RoadRoute(tuple(seq), lanes)
    return out


def check_mode(mode: str, where: str) -> None:
    """A ValueError naming ``where`` unless ``mode`` is one of ROUTE_MODES."""
    if mode not in ROUTE_MODES:
        raise ValueError(f"{where} must be one of {ROUTE_MODES}, got {mode!r}")


def planner_route(mode: str, graph: LaneGraph, initial: list[int], expert: list[int]
                  ) -> RoadRoute | list[int]:
    """What a planner (or a dataset sample) is given as its route under ``mode``
    (ROUTE_MODES): the roadblocks of the scene's ``initial`` lane route, the ``expert``'s
    current lane route, or the initial lane route itself."""
    check_mode(mode, "route")
    if mode == "road":
        return road_route(graph, initial)
    return list(expert) if mode == "expert_lane" else list(initial)


def current_lane(graph: LaneGraph, lanes, xy: np.ndarray, yaw: float) -> int:
    """The lane among ``lanes`` that a vehicle at ``xy`` heading ``yaw`` is in now: the one
    whose centreline is nearest among those it lies along (within its length, heading
    gate), else the nearest by distance (a vehicle off its route)."""
    xy = np.asarray(xy, float).reshape(1, 2)
    best, best_d, near, near_d = -1, math.inf, -1, math.inf
    for k in sorted(int(i) for i in lanes):
        lane = graph.lanes[k]
        s, d = lane.project(xy)
        s, d = float(s[0]), abs(float(d[0]))
        inside = -0.5 <= s <= lane.length + 0.5
        head = float(lane.heading_at(np.array(min(max(s, 0.0), lane.length))))
        dist = math.hypot(d, max(-s, s - lane.length, 0.0))
        if dist < near_d:
            near, near_d = k, dist
        if inside and abs(float(wrap_angle(yaw - head))) < HEADING_GATE and d < best_d:
            best, best_d = k, d
    return best if best >= 0 else near


def reference_lanes(graph: LaneGraph, road: RoadRoute, lane: int) -> list[int]:
    """``lane`` continued along ``road``: at each end, the successor in the route's next
    roadblock (the lowest id where several are). Where the lane has none there (it leaves
    the route at a junction, or ends), the sequence ends: the reference line then runs
    straight on, and reaching the route's next roadblock takes a lane change."""
    block = roadblocks(graph)
    if lane not in road.lanes:
        raise ValueError(f"reference_lanes: lane {lane} is not on the route")
    i = road.blocks.index(int(block[lane]))
    out = [int(lane)]
    while i + 1 < len(road.blocks):
        nxt = [s for s in graph.lanes[out[-1]].successors if block[s] == road.blocks[i + 1]]
        if not nxt:
            break
        out.append(min(nxt))
        i += 1
    return out


def centreline_lanes(graph: LaneGraph, road: RoadRoute, lane: int) -> list[int]:
    """PDM-Closed's centreline (tuplan_garage's lane-graph search over the route): from
    ``lane``, successors only (no lane change), through the route's roadblocks as far as
    any sequence reaches; of the sequences reaching furthest the shortest, then the one of
    the lowest lane ids. Where the lane cannot reach the route's next roadblock the
    sequence ends there, as the search's does."""
    block = roadblocks(graph)
    if lane not in road.lanes:
        raise ValueError(f"centreline_lanes: lane {lane} is not on the route")
    start = road.blocks.index(int(block[lane]))
    best: tuple = ()

    def key(seq: list[int]) -> tuple:
        return (-len(seq), sum(graph.lanes[k].length for k in seq), seq)

    stack = [[int(lane)]]
    while stack:
        seq = stack.pop()
        i = start + len(seq) - 1
        nxt = ([s for s in graph.lanes[seq[-1]].successors if block[s] == road.blocks[i + 1]]
               if i + 1 < len(road.blocks) else [])
        if not nxt:
            if not best or key(seq) < key(list(best)):
                best = tuple(seq)
            continue
        stack.extend(seq + [int(s)] for s in nxt)
    return list(best)


LANE_HOLD_FRAMES = 5
"""A lane counts as taken once a vehicle has been in it this many log frames running (a
lane change's midpoint does not count twice)."""


def lane_changes(graph: LaneGraph, road: RoadRoute, xy: np.ndarray, yaw: np.ndarray) -> int:
    """Lane changes of one vehicle's path (xy (F, 2), yaw (F,) at the log rate) over the
    lanes of ``road``: moves between lanes held for LANE_HOLD_FRAMES frames where the new
    lane is not the old one's successor (or its successor's), nor the reverse."""
    lanes = [current_lane(graph, road.lanes, xy[f], float(yaw[f])) for f in range(len(xy))]
    runs: list[list[int]] = []
    for k in lanes:
        if runs and runs[-1][0] == k:
            runs[-1][1] += 1
        else:
            runs.append([k, 1])
    held = [k for k, n in runs if n >= LANE_HOLD_FRAMES]

    def ahead(a: int, b: int) -> bool:
        nxt = set(graph.lanes[a].successors)
        return b in nxt or any(b in graph.lanes[s].successors for s in nxt)

    return sum(1 for a, b in zip(held, held[1:], strict=False)
               if a != b and not ahead(a, b) and not ahead(b, a))
