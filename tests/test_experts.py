"""Expert drivers: car following, right of way, lane-change routes, conflict tables, events."""

import math

import numpy as np
import pytest

from sim.experts import (
    DriverDistribution,
    Event,
    ExpertConfig,
    Experts,
    conflict_table,
    parallel_route,
)
from sim.roads import MapConfig, build_map
from sim.world import Spawn, World, WorldConfig


def _drivers(n, **fixed):
    d = DriverDistribution().sample(n, np.random.default_rng(0))
    for k, v in fixed.items():
        getattr(d, k)[:] = v
    return d


def _run(graph, classes, spawns, routes, seconds, events=None, **fixed):
    world = World(graph, classes, WorldConfig(markings=False))
    st = world.reset(spawns)
    ex = Experts(graph, routes, world.size, np.array([p.wheelbase for p in world.params]),
                 _drivers(len(classes), **fixed), world.config.dt_ctrl, events=events)
    log, contacts = [], 0
    for _ in range(int(seconds / world.config.dt_ctrl)):
        world.step(ex.commands(st))
        st = world.state()
        contacts += len(world.vehicle_contacts())
        log.append(np.c_[st.xy, st.yaw, st.speed])
    return np.array(log), contacts, ex


def test_follower_stops_behind_a_stopped_vehicle(long_straight):
    lane = long_straight.lanes[0].id
    spawns = [Spawn(lane, 20.0, 12.0), Spawn(lane, 90.0, 0.0)]
    log, contacts, ex = _run(long_straight, ["car", "car"], spawns, [[lane], [lane]], 14.0,
                             events=[Event(time=0.0, vehicle=1, kind="speed", speed=0.0)],
                             lane_change_threshold=99.0)  # no overtaking: it must stop
    assert contacts == 0
    gap = log[-1, 1, 0] - log[-1, 0, 0] - 4.6
    assert log[-1, 0, 3] < 0.2  # stopped
    assert 1.0 < gap < 6.0  # near the jam distance, not in the other car
    # The deceleration stayed within what the expert commands.
    assert np.min(np.diff(log[:, 0, 3]) / 0.05) > -ExpertConfig().max_decel - 0.5


def test_first_command_follows_the_lane_of_a_mid_lane_spawn(long_straight):
    lane = long_straight.lanes[0]
    world = World(long_straight, ["car"], WorldConfig(markings=False))
    st = world.reset([Spawn(lane.id, 300.0, 10.0)])
    ex = Experts(long_straight, [[lane.id]], world.size, np.array([2.8]), _drivers(1), 0.05)
    steer = ex.commands(st)[0, 0]
    assert abs(steer) < 1e-3  # progress found at s = 300, not at the lane start
    assert ex.paths.progress()[0] == pytest.approx(300.0, abs=0.6)


def test_conflict_table_of_an_intersection_and_a_roundabout():
    g = build_map(MapConfig(family="intersection", lanes_per_direction=1, length=60.0))
    t = conflict_table(g)
    conn = [ln for ln in g.lanes if ln.kind == "connector"]
    left = [c for c in conn if c.turn == "left"]
    straight = [c for c in conn if c.turn == "straight"]
    # Every left turn crosses some straight movement; connectors from one lane never conflict.
    assert all(any(t.has[a.id, b.id] for b in straight) for a in left)
    for a in conn:
        for b in conn:
            if set(a.predecessors) & set(b.predecessors):
                assert not t.has[a.id, b.id]
    assert np.array_equal(t.has, t.has.T)
    assert t.rank[straight[0].id] > t.rank[left[0].id]
    r = build_map(MapConfig(family="roundabout", length=60.0))
    tr = conflict_table(r)
    for entry in (ln for ln in r.lanes if ln.turn == "entry"):
        ring_in = [p for p in r.lanes if p.kind == "ring" and set(p.successors) & set(
            entry.successors)]
        assert ring_in and tr.has[entry.id, ring_in[0].id]
        assert tr.rank[ring_in[0].id] > tr.rank[entry.id]


def test_parallel_route_keeps_the_movement():
    g = build_map(MapConfig(family="intersection", lanes_per_direction=2, length=60.0))
    inc = [ln for ln in g.lanes if ln.kind == "road" and any(
        g.lanes[s].kind == "connector" for s in ln.successors) and ln.arm == 0]
    inner = next(ln for ln in inc if any(g.lanes[s].turn == "left" for s in ln.successors))
    outer = g.lanes[inner.right]
    left = next(s for s in inner.successors if g.lanes[s].turn == "left")
    straight = next(s for s in inner.successors if g.lanes[s].turn == "straight")
    assert parallel_route(g, outer.id, [straight, g.lanes[straight].successors[0]]) is not None
    assert parallel_route(g, outer.id, [left, g.lanes[left].successors[0]]) is None


def test_crossing_vehicles_give_way_and_do_not_touch():
    g = build_map(MapConfig(family="intersection", lanes_per_direction=1, length=80.0,
                            speed_limit=10.0))
    routes, spawns = [], []
    for arm in (0, 1):  # perpendicular arms, both straight on, same arrival time
        inc = next(ln for ln in g.lanes if ln.kind == "road" and ln.arm == arm and any(
            g.lanes[s].turn == "straight" for s in ln.successors))
        conn = next(s for s in inc.successors if g.lanes[s].turn == "straight")
        routes.append([inc.id, conn, g.lanes[conn].successors[0]])
        spawns.append(Spawn(inc.id, inc.length - 30.0, 8.0))
    log, contacts, _ = _run(g, ["car", "car"], spawns, routes, 14.0)
    assert contacts == 0
    # Both crossed the junction (from one arm to the opposite one).
    assert np.all(np.linalg.norm(log[-1, :, :2] - log[0, :, :2], axis=1) > 60.0)
    # They passed the crossing point one after the other, with a gap in time.
    d = np.linalg.norm(log[:, None, 0, :2] - log[None, :, 1, :2], axis=2)  # (t0, t1)
    t0, t1 = np.unravel_index(np.argmin(d), d.shape)
    assert d[t0, t1] < 1.0  # the paths do cross
    assert abs(int(t0) - int(t1)) * 0.05 >= 1.0


def test_forced_lane_change_moves_one_lane_over(long_straight):
    lane = next(ln for ln in long_straight.lanes if ln.left >= 0)
    spawns = [Spawn(lane.id, 30.0, 10.0)]
    ev = Event(time=1.0, vehicle=0, kind="lane_change", side=1)
    log, contacts, ex = _run(long_straight, ["car"], spawns, [[lane.id]], 10.0, events=[ev],
                             lane_change_threshold=99.0)
    _, d = lane.project(log[[0, -1], 0, :2])
    assert d[-1] - d[0] == pytest.approx(lane.width, abs=0.25)
    assert ex.lane_changes[0].tolist() == [1, 0]
    assert np.max(np.abs(log[:, 0, 2])) < 0.15  # a smooth change, not a swerve


@pytest.mark.parametrize("bad, field", [
    (dict(kind="teleport"), "kind"), (dict(kind="lane_change", side=0), "side"),
    (dict(kind="brake", decel=20.0), "decel")])
def test_bad_events_name_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        Event(time=0.0, vehicle=0, **bad)


def test_bad_driver_distribution_names_the_field():
    with pytest.raises(ValueError, match="time_headway"):
        DriverDistribution(time_headway=(2.0, 1.0))
    with pytest.raises(ValueError, match="min_lookahead"):
        ExpertConfig(min_lookahead=-1.0)
    assert math.isfinite(DriverDistribution().sample(3, np.random.default_rng(1)).min_gap[0])
