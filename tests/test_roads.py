"""Lane graph geometry and connectivity."""

import numpy as np
import pytest

from sim.roads import MAP_FAMILIES, MapConfig, build_map


@pytest.fixture(scope="module", params=sorted(MAP_FAMILIES))
def graph(request):
    return build_map(MapConfig(family=request.param, length=120.0))


def test_successors_start_where_predecessors_end(graph):
    for lane in graph.lanes:
        for s in lane.successors:
            gap = np.linalg.norm(lane.centerline[-1] - graph.lanes[s].centerline[0])
            assert gap < 0.01, (graph.family, lane.id, s, gap)
            assert lane.id in graph.lanes[s].predecessors


def test_centerline_spacing_is_fixed(graph):
    for lane in graph.lanes:
        seg = np.diff(lane.s)
        assert seg.max() <= graph.config.spacing + 1e-9
        assert seg.max() - seg.min() < 0.02


def test_projection_round_trips(graph, rng):
    for lane in graph.lanes:
        s = rng.uniform(0, lane.length, 300)
        d = rng.uniform(-lane.width / 2, lane.width / 2, 300)
        s2, d2 = lane.project(lane.to_xy(s, d))
        assert np.max(np.abs(s2 - s)) < 0.01 and np.max(np.abs(d2 - d)) < 0.01


def test_graph_projection_finds_the_lane(graph, rng):
    lane = graph.lanes[0]
    s = rng.uniform(1, lane.length - 1, 50)
    xy = lane.to_xy(s, 0.3)
    ids, s2, d2 = graph.project(xy, headings=lane.heading_at(s))
    assert np.all(np.abs(d2 - 0.3) < 0.01)
    assert np.all(np.abs(np.hypot(*(graph.lanes[i].to_xy(np.array(a), np.array(b)) - p)) < 0.01)
                  for i, a, b, p in zip(ids, s2, d2, xy, strict=False))


def test_neighbours_are_mutual_and_parallel(graph):
    for lane in graph.lanes:
        if lane.left >= 0:
            other = graph.lanes[lane.left]
            assert other.right == lane.id
            s, d = other.project(lane.centerline[len(lane.centerline) // 2][None])
            assert abs(d[0] + lane.width) < 0.05  # the left lane's right is our centre


def test_lane_centres_are_drivable_and_far_points_are_not(graph):
    res = graph.config.raster_resolution  # the raster is exact to one cell at the lane ends
    for lane in graph.lanes:
        s = np.clip(lane.s, res, lane.length - res)
        assert np.all(graph.is_drivable(lane.to_xy(s, 0.0)))
        assert np.all(graph.is_drivable(lane.to_xy(s, lane.width / 2 - res)))
    far = graph.bounds[1] + 100.0
    assert not graph.is_drivable(far[None])[0]


def test_every_turn_movement_has_a_route_across_the_intersection():
    g = build_map(MapConfig(family="intersection", lanes_per_direction=2))
    movements = {}
    for c in (ln for ln in g.lanes if ln.kind == "connector"):
        (src,), (dst,) = c.predecessors, c.successors
        movements[(g.lanes[src].arm, c.turn)] = (src, dst)
    assert set(movements) == {(a, t) for a in range(4) for t in ("left", "straight", "right")}
    for (_arm, turn), (src, dst) in movements.items():
        route = g.route(src, dst)
        assert route is not None and route[0] == src and route[-1] == dst
        heading_change = np.angle(np.exp(1j * (g.lanes[dst].heading_at(np.array(1.0))
                                                - g.lanes[src].heading_at(np.array(0.0)))))
        expected = {"left": np.pi / 2, "straight": 0.0, "right": -np.pi / 2}[turn]
        assert abs(heading_change - expected) < 0.05


def test_route_uses_lane_changes_when_needed():
    g = build_map(MapConfig(family="intersection", lanes_per_direction=2))
    # From the outer incoming lane, a left turn needs a change to the inner lane first.
    conn = next(ln for ln in g.lanes if ln.kind == "connector" and ln.turn == "left")
    src = g.lanes[conn.predecessors[0]]
    outer = src.right
    route = g.route(outer, conn.successors[0])
    assert route[:2] == [outer, src.id]


def test_roundabout_ring_is_a_closed_loop():
    g = build_map(MapConfig(family="roundabout"))
    ring = [ln for ln in g.lanes if ln.kind == "ring"]
    start = ring[0].id
    lane, visited = start, []
    for _ in range(len(ring)):
        visited.append(lane)
        lane = next(s for s in g.lanes[lane].successors if g.lanes[s].kind == "ring")
    assert lane == start and len(set(visited)) == len(ring)
    total = sum(g.lanes[i].length for i in visited)
    assert abs(total / (2 * np.pi * g.config.ring_radius) - 1) < 0.01
    # Every arm can be reached from every arm.
    entries = [ln for ln in g.lanes if ln.turn == "entry"]
    exits = [ln for ln in g.lanes if ln.turn == "exit"]
    for e in entries:
        for x in exits:
            assert g.route(e.id, x.successors[0]) is not None


def test_uturn_turns_around():
    g = build_map(MapConfig(family="uturn"))
    c = next(ln for ln in g.lanes if ln.turn == "uturn")
    before, after = g.lanes[c.predecessors[0]], g.lanes[c.successors[0]]
    h0, h1 = before.headings[-1], after.headings[0]  # straight lanes: exact headings
    assert abs(abs(np.angle(np.exp(1j * (h1 - h0)))) - np.pi) < 0.05


def test_merge_has_two_lanes_into_one():
    g = build_map(MapConfig(family="merge"))
    joined = [ln for ln in g.lanes if len(ln.predecessors) == 2]
    assert len(joined) == 1
    kinds = sorted(g.lanes[p].kind for p in joined[0].predecessors)
    assert kinds == ["connector", "road"]


def test_bad_map_config_names_the_field():
    with pytest.raises(ValueError, match="family"):
        MapConfig(family="spaghetti")
    with pytest.raises(ValueError, match="lane_width"):
        MapConfig(lane_width=0.5)
    with pytest.raises(ValueError, match="lanes_per_direction"):
        MapConfig(lanes_per_direction=0)


@pytest.mark.parametrize("family", sorted(MAP_FAMILIES))
def test_drivable_raster_has_no_seams_between_lanes(family):
    """Centerlines and the boundaries shared by neighbour lanes are drivable all along."""
    g = build_map(MapConfig(family=family, lanes_per_direction=3))
    for ln in g.lanes:
        s = ln.s[1:-1]  # the ends of the map's outer lanes sit on the raster's edge
        for d in [0.0] + ([ln.width / 2] if ln.left >= 0 else []):
            assert g.is_drivable(ln.to_xy(s, d)).all(), (ln.id, d)


def test_windowed_projection_matches_the_full_solve(graph, rng):
    """Lane.project solves only the segments around each point's nearest vertex; near the
    lane (within two widths) that gives what solving every segment gives."""
    for lane in graph.lanes:
        s = rng.uniform(-2, lane.length + 2, 200)
        d = rng.uniform(-2 * lane.width, 2 * lane.width, 200)
        pts = lane.to_xy(np.clip(s, 0, lane.length), d)
        s_w, d_w = lane.project(pts)
        S = len(lane.centerline) - 1
        seg = np.broadcast_to(np.arange(S)[None], (len(pts), S))
        c0, a = lane.centerline[:-1], np.diff(lane.centerline, axis=0)
        n0, b = lane.normals[:-1], np.diff(lane.normals, axis=0)
        s_f, d_f = lane._solve_spans(pts, seg, c0[seg], a[seg], n0[seg], b[seg])
        ok = np.isfinite(d_f)
        assert np.allclose(s_w[ok], s_f[ok], atol=1e-6) and np.allclose(d_w[ok], d_f[ok],
                                                                         atol=1e-6)
