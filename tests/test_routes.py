"""Road-level routes (sim.routes): roadblocks of real maps, samples that reveal no lane
choice, decoders that reach the next lane, PDM-Closed over every on-route lane."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from experiments.closedloop.loop import ClosedLoopConfig, check_route, run_closed_loop
from models.fump import VARIANTS, ModelConfig, build
from models.geometry import along_route
from models.synthetic import synthetic_batch
from planners.base import PlanContext
from planners.rules import PDMClosed, PDMClosedAllLanes
from sim.episode import run_episode
from sim.perception import History, SampleConfig, build_sample, map_pieces
from sim.roads import MapConfig, build_map
from sim.routes import (
    RoadRoute,
    centreline_lanes,
    current_lane,
    planner_route,
    reference_lanes,
    road_route,
    roadblocks,
)
from sim.scenarios import ScenarioConfig, graph_for, sample_scenario
from sim.schema import COL, ROUTE_FLAGS


def test_roadblocks_of_real_maps():
    """Neighbours share a roadblock; so do parallel lanes between the same two roadblocks
    (every straight connector of an approach; the merge taper and the lane beside it); the
    two directions and the turns never do."""
    g = build_map(MapConfig(family="merge", lanes_per_direction=2))
    block = roadblocks(g)
    taper = next(ln for ln in g.lanes if ln.turn == "merge")
    beside = [ln.id for ln in g.lanes if ln.kind == "road" and ln.successors
              and set(ln.successors) & set(taper.successors) == set()
              and block[ln.successors[0]] == block[taper.successors[0]]]
    assert beside and all(block[k] == block[taper.id] for k in beside)
    acc = g.lanes[next(ln.id for ln in g.lanes if ln.kind == "ramp")].successors[0]
    assert block[acc] == block[g.lanes[acc].left]
    g = build_map(MapConfig(family="intersection", lanes_per_direction=2))
    block = roadblocks(g)
    for lane in g.lanes:
        for nb in (lane.left, lane.right):
            if nb >= 0:
                assert block[nb] == block[lane.id]
    straight = [ln for ln in g.lanes if ln.turn == "straight"]
    groups = {}
    for ln in straight:
        groups.setdefault(int(block[ln.id]), []).append(ln.id)
    assert len(groups) == 4 and all(len(v) == 2 for v in groups.values())
    turns = [int(block[ln.id]) for ln in g.lanes if ln.turn in ("left", "right")]
    assert len(set(turns)) == len(turns)  # each turn its own roadblock
    fwd_bwd = [int(block[k]) for k in (0, 1)]  # an arm's two directions
    assert fwd_bwd[0] != fwd_bwd[1]


def test_a_road_route_forgets_the_lane_it_was_made_from():
    g = build_map(MapConfig(family="straight", lanes_per_direction=3))
    fwd = [ln.id for ln in g.lanes if ln.centerline[-1, 0] > ln.centerline[0, 0]]
    routes = {road_route(g, [k]) for k in fwd}
    assert len(routes) == 1
    (r,) = routes
    assert r.lanes == frozenset(fwd)
    with pytest.raises(ValueError, match="at least one"):
        road_route(g, [])
    with pytest.raises(ValueError, match="route must be one of"):
        planner_route("lane", g, fwd[:1], fwd[:1])


def _history(g, xy, yaw, speed=10.0, frames=12):
    """A vehicle driving straight at ``speed`` to (xy, yaw), at the log rate (10 Hz)."""
    t = (np.arange(frames) - frames + 1) * 0.1
    st = np.zeros((frames, 1, len(COL)))
    st[:, 0, 0] = xy[0] + speed * t * np.cos(yaw)
    st[:, 0, 1] = xy[1] + speed * t * np.sin(yaw)
    st[:, 0, COL["yaw"]] = yaw
    st[:, 0, COL["vx"]], st[:, 0, COL["vy"]] = speed * np.cos(yaw), speed * np.sin(yaw)
    st[:, 0, COL["speed"]] = speed
    return History(st, np.ones((frames, 1), bool), np.array([[4.5, 1.9]]), np.array([0]), 0.1)


def test_the_road_sample_reveals_no_lane_choice_and_flags_every_route_lane():
    """Two samples of one frame whose expert routes differ only in the lane the expert is
    bound for are equal; every map piece of a lane of the route's roadblocks is on route,
    no other; the reference line is the lane the ego is in (its offset to it is small)."""
    g = build_map(MapConfig(family="straight", lanes_per_direction=3, length=300.0))
    fwd = sorted((ln.id for ln in g.lanes if ln.centerline[-1, 0] > ln.centerline[0, 0]),
                 key=lambda k: -g.lanes[k].centerline[0, 1])  # left to right
    mid = fwd[1]
    xy = g.lanes[mid].to_xy(np.array(80.0)) + np.array([0.0, 0.6])  # drifted left a bit
    hist = _history(g, xy, 0.0)
    cfg = SampleConfig()
    samples = [build_sample(hist, 11, 0, g, cfg,
                            route=planner_route("road", g, [mid], [k])) for k in fwd]
    for s in samples[1:]:
        for key, v in s.items():
            np.testing.assert_array_equal(v, samples[0][key], err_msg=key)
    lane_sample = build_sample(hist, 11, 0, g, cfg, route=[fwd[0]])  # the oracle's lane
    assert not np.array_equal(lane_sample["route_ref"], samples[0]["route_ref"])
    s = samples[0]
    pieces = map_pieces(g, cfg)
    on = np.isin(pieces.lanes, fwd)
    n = int(s["map_mask"].any(1).sum())
    assert n > 0
    flags = s["map_route"][:n]
    assert set(flags.tolist()) <= {ROUTE_FLAGS.index("off_route"), ROUTE_FLAGS.index("on_route")}
    # The sample holds the pieces nearest the ego (sim.perception's order): each is flagged
    # on route exactly when its lane is a forward lane, and the forward ones are there.
    d = np.where(pieces.mask, np.linalg.norm(pieces.points - xy, axis=2), np.inf).min(1)
    sel = np.argsort(d, kind="stable")[:n]
    np.testing.assert_allclose(s["map_polylines"][:n, 0, :2], pieces.points[sel, 0] - xy,
                               atol=1e-4)
    np.testing.assert_array_equal(flags, on[sel].astype(np.int8))
    assert on[sel].sum() >= 3
    assert abs(s["agent_frenet"][0, 0] - 0.6) < 0.05  # to the middle lane, its own
    assert current_lane(g, frozenset(fwd), xy, 0.0) == mid


def test_every_variant_can_decode_a_plan_into_the_next_lane():
    """Route-relative decoding: a lateral offset of one lane width along the sample's
    reference line lands on the neighbour lane's centre; the decoders' heads are linear (no
    bound on the offset), so every variant can output it: with the head set to one lane
    width to the left, each variant's plans end on the left lane's centreline."""
    g = build_map(MapConfig(family="straight", lanes_per_direction=2, length=300.0))
    right = next(ln for ln in g.lanes if ln.left >= 0 and ln.right < 0
                 and ln.centerline[-1, 0] > ln.centerline[0, 0])
    left = g.lanes[right.left]
    xy = right.to_xy(np.array(60.0))
    s = build_sample(_history(g, xy, 0.0), 11, 0, g, SampleConfig(),
                     route=road_route(g, [right.id]))
    ref = torch.as_tensor(s["route_ref"])[None]
    raw = torch.tensor([[[[10.0 * (t + 1), right.width, 0.0] for t in range(6)]]])
    poses = along_route(raw, ref, SampleConfig().polyline_spacing)[0, 0].numpy()
    _, d = left.project(poses[:, :2] + xy)
    assert np.abs(d).max() < 0.05
    batch = synthetic_batch(2, seed=0)
    batch["route_ref"] = ref.expand(2, -1, -1).clone()
    batch["route_mask"] = torch.ones(2, ref.shape[1], dtype=torch.bool)
    for variant in VARIANTS:
        model = build(ModelConfig(variant=variant, d_model=16, heads=2)).eval()
        T, K = model.cfg.future, model.cfg.modes
        target = torch.tensor([[5.0 * (t + 1), right.width, 0.0] for t in range(T)])
        with torch.no_grad():
            if variant == "ad_mlp":
                last = model.ad[-1]
                bias = (target / torch.tensor([10.0, 10.0, 1.0])).flatten()
                last.weight.zero_()
                last.bias.copy_(torch.cat((bias, torch.zeros(1))).repeat(K))
            else:
                heads = [model.motion.head] + ([model.planner.head]
                                               if hasattr(model, "planner") else [])
                for h in heads:
                    h.traj[-1].weight.zero_()
                    h.traj[-1].bias.copy_((target / torch.tensor([10.0, 10.0, 1.0])).flatten())
                if hasattr(model, "cptr"):  # stage 2 refines by a delta: none
                    model.cptr.head.traj[-1].weight.zero_()
                    model.cptr.head.traj[-1].bias.zero_()
            plan = model(batch)["plan"][0].numpy()  # (K, T, 3)
        _, d = left.project(plan.reshape(-1, 3)[:, :2] + xy)
        assert np.abs(d).max() < 0.05, (variant, np.abs(d).max())


def test_pdm_closed_proposes_along_every_lane_of_the_road():
    """With a road route on a three-lane road the all-lanes variant's proposals follow each
    forward lane's centreline (the ego's first) and end on it; with the lane route only the
    ego's lane. tuplan_garage's PDM-Closed follows one centreline, the ego's lane continued
    by the lane-graph search, found at the first plan and kept: 15 proposals."""
    g = build_map(MapConfig(family="straight", lanes_per_direction=3, length=300.0))
    fwd = [ln.id for ln in g.lanes if ln.centerline[-1, 0] > ln.centerline[0, 0]]
    ego = next(k for k in fwd if g.lanes[k].left >= 0 and g.lanes[k].right >= 0)
    xy = g.lanes[ego].to_xy(np.array(60.0))
    hist = _history(g, xy, 0.0)
    road = road_route(g, [ego])
    sample = build_sample(hist, 11, 0, g, SampleConfig(), route=road)
    pdm = PDMClosedAllLanes()
    ctx = PlanContext(graph=g, route=road, pose=np.array([xy[0], xy[1], 0.0]))
    routes = pdm.lane_routes(ctx)
    assert [r[0] for r in routes][0] == ego and {r[0] for r in routes} == set(fwd)
    poses, info = pdm.proposals(sample, ctx)
    ends = poses[:, -1, :2] + xy
    for i, r in enumerate(routes):
        # The centreline proposal at full speed (the slow ones have not crossed by 4 s).
        offset = np.tile([o for o in pdm.offsets for _ in pdm.factors], len(routes))
        fast = np.tile([f for _ in pdm.offsets for f in pdm.factors], len(routes)) == 1.0
        mine = (info["lane"] == i) & np.isclose(offset, 0.0) & fast
        assert mine.sum() == 1
        _, d = g.lanes[r[0]].project(ends[mine])
        assert np.abs(d).max() < 0.3, (r[0], d)
    lane_ctx = PlanContext(graph=g, route=(ego,), pose=ctx.pose)
    PDMClosed().proposals(sample, lane_ctx)
    assert PDMClosed().lane_routes(lane_ctx) == [[ego]]
    assert reference_lanes(g, road, ego) == [ego]
    one = PDMClosed()
    poses, info = one.proposals(sample, ctx)
    assert one.lane_routes(ctx) == [centreline_lanes(g, road, ego)] == [[ego]]
    assert len(poses) == 15 and set(info["lane"]) == {0}
    beside = g.lanes[ego].left  # the ego has moved a lane over: the centreline stays
    moved = PlanContext(graph=g, route=road, pose=np.r_[g.lanes[beside].to_xy(np.array(80.0)),
                                                        0.0])
    assert one.lane_routes(moved) == [[ego]]
    one.reset()
    assert one.lane_routes(moved) == [[beside]]


def test_the_centreline_search_goes_furthest_along_the_route():
    """On an intersection map the search from an incoming lane takes the connector of the
    route's next roadblock (successors only); from any lane of the route it is a chain of
    successors starting there."""
    g = build_map(MapConfig(family="intersection", lanes_per_direction=2, length=200.0))
    start = next(ln.id for ln in g.lanes if ln.kind == "road" and any(
        g.lanes[s].turn == "left" for s in ln.successors))
    left = next(s for s in g.lanes[start].successors if g.lanes[s].turn == "left")
    route = [start, left, g.lanes[left].successors[0]]
    road = road_route(g, route)
    assert centreline_lanes(g, road, start) == route
    for k in road.lanes:  # from any lane of the route: a successor chain from it
        seq = centreline_lanes(g, road, k)
        assert seq[0] == k
        assert all(b in g.lanes[a].successors for a, b in zip(seq[:-1], seq[1:], strict=True))
    with pytest.raises(ValueError, match="not on the route"):
        centreline_lanes(g, road, next(ln.id for ln in g.lanes if ln.id not in road.lanes))


def test_pdm_closed_merges_with_the_road_route_where_its_lane_ends():
    """A merge scene, whose ramp lane ends in a taper: with the road route the all-lanes
    PDM-Closed leaves the acceleration lane for the main-road lane beside it, before the
    taper (no expert picks the lane), and completes the route without an infraction."""
    cfg = ClosedLoopConfig()
    scn = sample_scenario(cfg.scenario, 2, "merge")
    g = graph_for(scn.map)
    road = road_route(g, scn.routes[0])
    res = run_closed_loop(scn, PDMClosedAllLanes(), cfg)
    assert res.scores.success, res.scores.infractions
    st = res.log.states
    lanes = {current_lane(g, road.lanes, st[f, 0, :2], float(st[f, 0, COL["yaw"]]))
             for f in range(20, len(st))}
    taper = next(ln.id for ln in g.lanes if ln.turn == "merge")
    acc = scn.routes[0][1]
    main_beside = g.lanes[acc].left
    assert main_beside in lanes and taper not in lanes, (sorted(lanes), acc, taper)


def test_expert_routes_stay_on_their_road_route_in_real_episodes():
    """The ego expert's lane changes (MOBIL, scripted) keep it on the roadblocks of its
    scene route, so the road route is the route the demonstrations drove."""
    sc = ScenarioConfig(duration=12.0)
    for family, seed in (("overtake", 0), ("lane_change", 1), ("merge", 2)):
        log = run_episode(sample_scenario(sc, seed, family), sc)
        g = graph_for(log.scenario.map)
        road = road_route(g, log.scenario.routes[0])
        for _, r in log.ego_routes:
            assert set(r[:3]) <= road.lanes, (family, r, sorted(road.lanes))


def test_a_checkpoint_is_driven_only_with_the_route_it_was_trained_on():
    class Trained:
        name, sample_route = "fump", "expert_lane"

    check_route(Trained(), ClosedLoopConfig(route="expert_lane"))
    with pytest.raises(ValueError, match="trained on samples with route = 'expert_lane'"):
        check_route(Trained(), ClosedLoopConfig())
    with pytest.raises(ValueError, match="ClosedLoopConfig.route"):
        dataclasses.replace(ClosedLoopConfig(), route="lanes")
    assert isinstance(planner_route("road", build_map(MapConfig()), [0], [0]), RoadRoute)


EXPERT_LANE_STATES_SHA256 = {
    "pdm_closed": "bc9d7faa93fddeb81a56a516979faa08c35678f09939b2e3568596a626cab857",
    "fump": "97ba5e89023b385f4fbf7d723f2d2b625e9eabcc2f544bbef17eae325abe5007",
}
"""sha256 of the logged states of two expert_lane episodes, as the code before road-level
routes (commit 476cf78, ``live_route = True``) wrote them on a machine without AVX-512,
torch on one thread (its sums, and so the plans' last bits, depend on the thread count).
Under the SIMD pin (sim/__init__.py) a machine with AVX-512 writes the same bytes. A
deliberate change of the closed loop's numerics changes them: recompute, and say so in
the commit."""


def test_expert_lane_reproduces_the_episodes_of_the_lane_route_code():
    """The oracle mode is today's closed loop byte for byte: PDM-Closed and a (seeded,
    untrained) FUMP on a lane-change scene, every logged state bit for bit."""
    import hashlib

    from planners.learned import LearnedPlanner

    cfg = ClosedLoopConfig(scenario=ScenarioConfig(duration=10.0), goal_time=8.0,
                           route="expert_lane")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        torch.manual_seed(0)
        model = build(ModelConfig(variant="fump", d_model=16, heads=2))
        scn = sample_scenario(cfg.scenario, 1, "lane_change")
        for name, planner in (("pdm_closed", PDMClosed()), ("fump", LearnedPlanner(model))):
            states = run_closed_loop(scn, planner, cfg).log.states
            digest = hashlib.sha256(states.tobytes()).hexdigest()
            assert digest == EXPERT_LANE_STATES_SHA256[name], name
    finally:
        torch.set_num_threads(threads)


def test_lane_changes_count_moves_across_lanes_not_along_them():
    """A path that moves over one lane (hovering at the boundary on the way) is one lane
    change, there and back two; driving along successor lanes (the merge map's pieces) is
    none."""
    from sim.routes import lane_changes

    g = build_map(MapConfig(family="straight", lanes_per_direction=2, length=300.0))
    right = next(ln for ln in g.lanes if ln.left >= 0 and ln.centerline[-1, 0] > 1)
    road = road_route(g, [right.id])
    x = np.linspace(10.0, 200.0, 191)
    y0, w = float(right.centerline[0, 1]), right.width
    shift = np.clip((x - 60.0) / 30.0, 0.0, 1.0) * w
    hover = (x > 70) & (x < 80)  # ten frames astride the boundary, either side in turn
    shift[hover] = w / 2 + 0.01 * (-1.0) ** np.arange(hover.sum())
    xy = np.stack([x, y0 + shift], 1)
    assert lane_changes(g, road, xy, np.zeros(len(x))) == 1
    there_and_back = np.stack([x, y0 + w * ((x > 60) & (x < 120))], 1)
    assert lane_changes(g, road, there_and_back, np.zeros(len(x))) == 2
    g = build_map(MapConfig(family="merge", lanes_per_direction=1, length=500.0))
    main = next(ln.id for ln in g.lanes if ln.kind == "road" and not ln.predecessors
                and ln.centerline[-1, 0] > ln.centerline[0, 0])
    path = [main]
    while g.lanes[path[-1]].successors:
        path.append(g.lanes[path[-1]].successors[0])
    pts = np.concatenate([g.lanes[k].centerline for k in path])
    assert lane_changes(g, road_route(g, path), pts, np.zeros(len(pts))) == 0
