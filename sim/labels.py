"""What each vehicle of a logged episode did, read from its geometry: the lane it was on,
its manoeuvre label (cruise, turn, lane change, ...), the episode's collisions, off-road and
comfort, and whether the ego did what its scenario family is built for (the family's
Intent in the catalogue, sim.scenarios)."""

from __future__ import annotations

import math

import numpy as np

from sim.episode import EpisodeLog
from sim.experts import oncoming_lanes
from sim.geometry import polyline_project
from sim.metrics import comfort_flags, in_next_roadblock, route_arclength
from sim.perception import route_polyline
from sim.roads import LaneGraph, candidate_lanes, is_lane_drop
from sim.scenarios import CATALOGUE, graph_for
from sim.schema import COL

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


def episode_quality(log: EpisodeLog) -> dict:
    """Collisions, off-road and comfort of every vehicle of an episode. Stalled vehicles
    (stall events) are placed obstacles, never driven: a car parked half on the kerb
    (sim.scenarios._parked) is not an off-road vehicle."""
    comfort = comfort_flags(log.time, log.states[..., :2].transpose(1, 0, 2),
                            log.states[..., COL["yaw"]].T)["all"].T  # (F, N)
    driven = np.ones(log.n, dtype=bool)
    driven[[e.vehicle for e in log.scenario.events if e.kind == "stall"]] = False
    return {
        "collision": bool(len(log.contacts) > 0),
        "collision_pairs": sorted({(int(i), int(j)) for _, i, j in log.contacts}),
        "offroad_vehicles": [int(i) for i in np.flatnonzero(log.offroad.any(axis=0) & driven)],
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


# --- the must-act manoeuvres, by every vehicle -------------------------------------------------

PASS_KINDS = ("pass_stalled", "pass_slow", "pass_parked", "pass_oncoming")
"""The must-act manoeuvres counted for every vehicle (:func:`passes`): getting past a
stalled vehicle (blocked_lane's manoeuvre), past a slow one (overtake's), past a vehicle
parked on the lane's edge (parked_nudge's nudge) and past a stalled vehicle on a road with
one lane per direction, through the oncoming lane (oncoming_overtake's)."""
PARKED_OFFSET = 1.0
"""A stalled vehicle whose spawn sits further than this off its lane's centreline [m] is
parked on the edge (sim.scenarios._parked), not stalled in the lane."""
SLOW_SHARE = 0.6
"""A vehicle held (by a speed event from the start, with no lane changes) below this share
of its lane's speed limit is a slow vehicle to pass."""


def held_vehicles(scene: dict, graph: LaneGraph) -> dict[int, str]:
    """{vehicle: kind} of a scene's vehicles that others must get past (``scene``: the
    Scenario's ``to_dict``): ``pass_stalled`` for a stall event (``pass_parked`` where the
    vehicle is parked on the lane's edge, PARKED_OFFSET; ``pass_oncoming`` where its lane
    has an oncoming lane beside it and no neighbour, sim.experts.oncoming_lanes),
    ``pass_slow`` for a speed
    event at time 0 below SLOW_SHARE of its lane's limit on a vehicle that never changes
    lanes (the overtake family's slow vehicle, and the ones of other scenes)."""
    out: dict[int, str] = {}
    for e in scene["events"]:
        j = int(e["vehicle"])
        if j == 0:
            continue
        if e["kind"] == "stall":
            parked = abs(scene["spawns"][j][3]) > PARKED_OFFSET
            lone = oncoming_lanes(graph)[int(scene["spawns"][j][0])] >= 0
            out[j] = "pass_parked" if parked else "pass_oncoming" if lone else "pass_stalled"
        elif (e["kind"] == "speed" and e["time"] == 0.0 and j not in out
              and scene["overrides"].get(str(j), {}).get("lane_change_threshold", 0) >= 99
              and e["speed"] < SLOW_SHARE * graph.lanes[scene["spawns"][j][0]].speed_limit):
            out[j] = "pass_slow"
    return out


NEAR_FRAMES = 30
"""Frames (3 s at the logs' 10 Hz: a sample's future, sim.perception.SampleConfig) before a
moment of a manoeuvre within which a sample can hold it in an agent's future."""


def _near_ego(states: np.ndarray, i: int, f: int, radius: float) -> bool:
    """Vehicle i is within ``radius`` m of the ego at frame f or in the NEAR_FRAMES before
    it: a sample of the ego taken then holds frame f in i's future (i is one of its
    agents, sim.perception.SampleConfig.agent_radius)."""
    lo = max(f - NEAR_FRAMES, 0)
    d = np.linalg.norm(states[lo:f + 1, i, :2] - states[lo:f + 1, 0, :2], axis=-1)
    return i == 0 or bool((d <= radius).any())


def passes(graph: LaneGraph, scene: dict, states: np.ndarray, valid: np.ndarray,
           size: np.ndarray, radius: float = 60.0) -> list[tuple[str, int, int]]:
    """Every (kind, held vehicle j, passing vehicle i) of an episode: i starts behind j in
    j's lane (within 1.75 m of its centreline, at most 150 m back), ends with its rear
    bumper ahead of j's front bumper along j's lane route, and is within ``radius`` m of
    the ego when it draws level with j or in the 3 s before (_near_ego), so the pass is a
    demonstration a sample can hold (the ego's own passes always are). ``states``
    (F, N, C), ``valid`` (F, N), ``size`` (N, 2) as a log or a shard's scene arrays hold
    them. A vehicle passing two held vehicles of one kind (the two cars of an accident)
    counts once."""
    out, seen = [], set()
    yaw_c = COL["yaw"]
    for j, kind in held_vehicles(scene, graph).items():
        line = route_polyline(graph, scene["routes"][j])
        ok = valid[:, j]
        if not ok.any():
            continue
        f0, f1 = int(np.argmax(ok)), int(len(ok) - 1 - np.argmax(ok[::-1]))
        for i in range(states.shape[1]):
            if i == j or not (valid[f0, i] and valid[f1, i]) or size[i, 0] <= 0:
                continue
            s0, d0 = polyline_project(line, states[f0, [i, j], :2])
            reach = (size[i, 0] + size[j, 0]) / 2
            if not (abs(d0[0]) < 1.75 and -150.0 < s0[0] - s0[1] < -reach):
                continue
            s1 = route_arclength(line, states[f1, [i, j], :2], states[f1, [i, j], yaw_c])
            if s1[0] - size[i, 0] / 2 <= s1[1] + size[j, 0] / 2:
                continue
            # Where i drew level with j: the first frame with i's centre past j's.
            frames = np.arange(f0, f1 + 1)
            s_i = route_arclength(line, states[frames, i, :2], states[frames, i, yaw_c])
            s_j = route_arclength(line, states[frames, j, :2], states[frames, j, yaw_c])
            f = int(frames[np.argmax(s_i >= s_j)])
            # An accident of two is one obstacle.
            if _near_ego(states, i, f, radius) and (kind, i) not in seen:
                seen.add((kind, i))
                out.append((kind, j, i))
    return out


ROUTE_CHANGE = "route_change"
"""The must-act manoeuvre of route_lane_change, counted for every vehicle
(:func:`route_changes`): a lane change that the route's turn needs, made, and the turn
taken."""


LANE_DROP = "lane_drop"
"""The must-act manoeuvre of lane_drop, counted for every vehicle (:func:`route_changes`):
the change out of a lane that ends (sim.roads.is_lane_drop), made before its end."""


def route_changes(graph: LaneGraph, scene: dict, states: np.ndarray, valid: np.ndarray,
                  radius: float = 60.0) -> list[tuple[str, int]]:
    """Every (kind, vehicle i) of an episode's route-required lane changes: i has a
    scripted lane change onto another route (an event with a ``route``: the egos of
    route_lane_change and lane_drop, the others of sim.scenarios._route_changers and
    _dropper) and ends in a lane of that route past its first roadblock
    (sim.metrics.in_next_roadblock), within ``radius`` m of the ego when it entered it or
    in the 3 s before (_near_ego; the ego's own always count). The kind is LANE_DROP
    where i's own route ends in a lane drop, else ROUTE_CHANGE. ``states`` (F, N, C),
    ``valid`` (F, N)."""
    yaw_c = COL["yaw"]
    out = []
    for e in scene["events"]:
        route = e.get("route")
        if e["kind"] != "lane_change" or not route:
            continue
        i = int(e["vehicle"])
        ok = np.flatnonzero(valid[:, i])
        if not len(ok):
            continue
        inside = in_next_roadblock(graph, list(route), states[ok, i, :2], states[ok, i, yaw_c])
        if not inside[-1]:
            continue
        f = int(ok[np.argmax(inside)])
        if _near_ego(states, i, f, radius):
            drop = is_lane_drop(graph, int(scene["routes"][i][-1]))
            out.append((LANE_DROP if drop else ROUTE_CHANGE, i))
    return out
