"""The must-act families (sim.scenarios: success needs the manoeuvre): the ``pass`` check on
hand-built rollouts that pass and that stay in lane, success built on it, the stalled
vehicles of the experts, the refusal of a scene that cannot be made, and real scenes where
the privileged expert passes and lane following does not."""

import numpy as np
import pytest

from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop
from experiments.closedloop.splits import SPLITS, scene_seed
from experiments.stages.closed_scores import ClosedResult, family_rows
from experiments.stages.eval_closed import must_act_markdown
from planners.registry import make_planner
from sim.episode import run_episode
from sim.experts import Event
from sim.labels import PASS_KINDS, held_vehicles, passes
from sim.metrics import Rollout, passed, score_rollout
from sim.perception import route_polyline
from sim.roads import MapConfig, build_map
from sim.scenarios import (
    CATALOGUE,
    CHECKS,
    MUST_ACT,
    ScenarioConfig,
    SceneSpecError,
    graph_for,
    sample_scenario,
)
from sim.schema import COL

CAR, TRUCK = (4.5, 1.9), (9.0, 2.5)


@pytest.fixture(scope="module")
def road():
    return build_map(MapConfig(family="straight", length=200.0, lanes_per_direction=2))


def _rollout(ego_x, ego_y, others, sizes):
    """Ego track (x(t), y(t)) and others [(x(t), y)] heading +x; lane 0 is y = -1.75."""
    F = len(ego_x)
    xy = np.stack([np.stack([ego_x, ego_y], -1)]
                  + [np.stack([np.broadcast_to(x, F), np.full(F, y)], -1) for x, y in others], 1)
    n = xy.shape[1]
    speed = np.vstack([np.gradient(xy[:, i, 0], 0.1) for i in range(n)]).T
    return Rollout(time=np.arange(F) * 0.1, xy=xy.astype(float), yaw=np.zeros((F, n)),
                   speed=speed, valid=np.ones((F, n), bool), size=np.array(sizes, float),
                   route=[0])


def _lane_change_past(x_obs, F=150):
    """The ego drives at 10 m/s from x = 20, moves to the left lane before the obstacle
    and ends ahead of it."""
    x = 20.0 + 10.0 * np.arange(F) * 0.1
    y = -1.75 - 3.5 * np.clip((x - (x_obs - 35.0)) / 25.0, 0.0, 1.0)
    return x, y


def test_pass_check_counts_only_an_ego_ahead_of_the_target(road):
    line = route_polyline(road, [0])
    F = 150
    # Staying in lane behind a stalled truck at x = 100: stops 8 m behind it.
    x_stay = np.minimum(20.0 + 10.0 * np.arange(F) * 0.1, 100.0 - 4.5 - 2.25 - 8.0)
    stay = _rollout(x_stay, np.full(F, -1.75), [(100.0, -1.75)], [CAR, TRUCK])
    assert passed(line, stay, (1,)) == 0.0
    # Round it in the neighbour lane to x = 170: ahead.
    x, y = _lane_change_past(100.0)
    assert passed(line, _rollout(x, y, [(100.0, -1.75)], [CAR, TRUCK]), (1,)) == 1.0
    # Alongside it (the rear bumper not yet past its front) is not ahead.
    side = _rollout(np.full(F, 103.0), np.full(F, -5.25), [(100.0, -1.75)], [CAR, TRUCK])
    assert passed(line, side, (1,)) == 0.0
    # A slow vehicle followed to the end of the run (it keeps 20 m ahead): not passed.
    t = np.arange(F) * 0.1
    follow = _rollout(30.0 + 6.0 * t, np.full(F, -1.75), [(55.0 + 6.0 * t, -1.75)],
                      [CAR, TRUCK])
    assert passed(line, follow, (1,)) == 0.0
    # Every target must be behind: an accident of two, one of them still ahead.
    two = _rollout(x, y, [(100.0, -1.75), (190.0, -1.75)], [CAR, CAR, CAR])
    assert passed(line, two, (1,)) == 1.0 and passed(line, two, (1, 2)) == 0.0
    with pytest.raises(ValueError, match="target"):
        passed(line, two, ())
    with pytest.raises(ValueError, match="other vehicles"):
        passed(line, two, (0,))


def test_success_needs_the_check_and_the_sub_score_is_named(road):
    F = 150
    x_stay = np.minimum(20.0 + 10.0 * np.arange(F) * 0.1, 85.0)
    stay = _rollout(x_stay, np.full(F, -1.75), [(100.0, -1.75)], [CAR, TRUCK])
    # The goal at x = 80 is reached without passing: complete, no infraction...
    plain = score_rollout(road, stay, goal_s=80.0)
    assert plain.success and plain.manoeuvre is None
    # ... and still no success once the family requires the pass.
    checked = score_rollout(road, stay, goal_s=80.0, check="pass", targets=(1,))
    assert checked.route_completion == 100.0 and not checked.infractions
    assert checked.manoeuvre == 0.0 and not checked.success
    x, y = _lane_change_past(100.0)
    done = score_rollout(road, _rollout(x, y, [(100.0, -1.75)], [CAR, TRUCK]), goal_s=140.0,
                         check="pass", targets=(1,), route_lanes=[0, 2])
    assert done.manoeuvre == 1.0 and done.success, done.infractions
    with pytest.raises(ValueError, match="check"):
        score_rollout(road, stay, check="wheelie", targets=(1,))


def test_must_act_families_are_registered_with_a_check_and_a_split():
    assert set(MUST_ACT) == {n for n, f in CATALOGUE.items() if f.check}
    assert {"blocked_lane", "overtake", "parked_nudge"} <= set(MUST_ACT)
    assert SPLITS["must_act"] == MUST_ACT
    assert all(CATALOGUE[n].check in CHECKS for n in CATALOGUE)
    # Tail weights in the ego's mix (each at most 3 %).
    cfg = ScenarioConfig()
    names, w = cfg.mix()
    for n in MUST_ACT:
        assert 0 < w[names.index(n)] <= 0.03


def test_stall_event_is_checked():
    with pytest.raises(ValueError, match="stall"):
        Event(time=1.0, vehicle=1, kind="stall")
    Event(time=0.0, vehicle=1, kind="stall")


def test_blocked_lane_refuses_a_road_without_a_neighbour_lane(monkeypatch):
    import sim.scenarios as scenarios

    one_lane = MapConfig(family="straight", lanes_per_direction=1, length=500.0)
    monkeypatch.setattr(scenarios, "_highway", lambda rng, *a, **k: one_lane)
    with pytest.raises(SceneSpecError, match="blocked_lane: map.lanes_per_direction"):
        sample_scenario(ScenarioConfig(), 3, "blocked_lane")


def _ego_offset(scn, log):
    """(F,) the ego's signed offset from its first lane's centreline [m, + left]."""
    lane = graph_for(scn.map).lanes[scn.spawns[0].lane]
    return lane.project(log.states[:, 0, :2])[1]


@pytest.mark.parametrize("family", ["blocked_lane", "overtake", "parked_nudge",
                                    "route_lane_change", "lane_drop", "oncoming_overtake"])
def test_a_dev_scene_is_solved_by_the_expert_and_failed_by_lane_following(family):
    """Real MuJoCo episodes of a dev scene: the expert ends ahead of the targets with no
    infraction; IDM (lane following, no lane change) completes no pass. The stalled
    vehicles never move, and the ego's expert starts its manoeuvre (a lane change, or the
    nudge's sideways shift) only after the hand-over, in the part that is scored."""
    cfg = ClosedLoopConfig()
    scn = sample_scenario(cfg.scenario, scene_seed(7000, family, 0), family)
    lane_check = CATALOGUE[family].check == "lane"
    assert lane_check or (scn.targets and all(0 < j < len(scn.classes) for j in scn.targets))
    ref = run_episode(scn, cfg.scenario)
    warm = ref.time <= cfg.warmup
    if family == "parked_nudge":  # in its lane throughout, shifted round the parked car
        assert len(ref.ego_routes) == 1
        off = _ego_offset(scn, ref)
        assert np.abs(off[warm]).max() < 0.1 and 0.3 < off.max() < 1.3, off.max()
    elif family == "oncoming_overtake":  # out into the oncoming lane and back, no change
        assert len(ref.ego_routes) == 1
        off = _ego_offset(scn, ref)
        assert np.abs(off[warm]).max() < 0.1 and 1.8 < off.max() < 3.5, off.max()
    else:
        assert ref.ego_routes[-1][0] > int(np.flatnonzero(warm)[-1])  # after hand-over
    stalled = [e.vehicle for e in scn.events if e.kind == "stall"]
    assert (family in ("blocked_lane", "parked_nudge", "oncoming_overtake")) == bool(stalled)
    if stalled:
        assert np.abs(ref.states[:, stalled, COL["speed"]]).max() < 0.2
        moved = np.linalg.norm(ref.states[-1, stalled, :2] - ref.states[0, stalled, :2], axis=1)
        assert moved.max() < 0.3
    expert = run_closed_loop(scn, make_planner("expert"), cfg, reference=ref)
    idm = run_closed_loop(scn, make_planner("idm"), cfg, reference=ref)
    assert expert.scores.manoeuvre == 1.0 and expert.scores.success, expert.scores
    assert idm.scores.manoeuvre == 0.0 and not idm.scores.success
    # The data's pass counter agrees with the check on both logs.
    kind = {"blocked_lane": "pass_stalled", "overtake": "pass_slow",
            "parked_nudge": "pass_parked", "oncoming_overtake": "pass_oncoming"}.get(family)
    g = graph_for(scn.map)

    def ego_passes(log):
        return [p for p in passes(g, scn.to_dict(), log.states, log.valid, log.size)
                if p[2] == 0]
    assert {p[0] for p in ego_passes(ref)} == ({kind} if kind else set())
    assert not ego_passes(idm.log)
    if lane_check:  # the expert took the turning route; the scene's own route went on
        assert ref.ego_routes[-1][1] == list(scn.plan_route) != list(scn.routes[0])
    # The family table reads the check from the episode records.
    recs = [dict(r.summary(), k=0) for r in (expert, idm)]
    rows = family_rows(recs, (family,))
    assert rows["expert"].manoeuvre == 1.0 and rows["idm"].manoeuvre == 0.0
    text = "\n".join(must_act_markdown(ClosedResult(splits={}, abilities={},
                                                    must_act_families={family: rows})))
    assert f"| {family} | idm | 1 | 0.00 | 0.00 |" in text


def test_the_other_vehicles_meet_the_must_act_situations_in_other_families():
    """Highway scenes of other families hold stalled, slow and parked vehicles for the others
    (sim.scenarios._others_meet): on real follow scenes the others pass them, the ego (kept
    in its lane) never, and the held vehicles are read back from the scene record."""
    cfg = ScenarioConfig()
    found = dict.fromkeys(set(PASS_KINDS) - {"pass_oncoming"}, 0)  # two-lane roads: below
    for k in range(6):
        scn = sample_scenario(cfg, scene_seed(7000, "follow", k), "follow")
        g = graph_for(scn.map)
        held = held_vehicles(scn.to_dict(), g)
        stalled = {e.vehicle for e in scn.events if e.kind == "stall"}
        assert stalled == {j for j, kind in held.items() if kind != "pass_slow"}
        log = run_episode(scn, cfg)
        assert len(log.contacts) == 0
        for kind, j, i in passes(g, scn.to_dict(), log.states, log.valid, log.size):
            assert i != 0 and held[j] == kind
            found[kind] += 1
    assert all(n > 0 for n in found.values()), found


def _parked_scene(reach: float):
    """A hand-built scene: the ego at 12 m/s in the right lane of a straight two-lane road
    (no lane changes), a car parked on the lane's edge 60 m ahead reaching ``reach`` m
    into the lane."""
    from sim.scenarios import Scenario
    from sim.world import Spawn

    mcfg = MapConfig(family="straight", lanes_per_direction=2, length=300.0)
    g = graph_for(mcfg)
    lane = next(ln.id for ln in g.lanes if ln.kind == "road" and ln.right < 0
                and np.cos(ln.headings[0]) > 0.5)
    d = -(g.lanes[lane].width / 2 + 1.85 / 2 - reach)
    return Scenario("demo", "cruise", mcfg, ["car", "car"],
                    [Spawn(lane, 20.0, 12.0), Spawn(lane, 80.0, 0.0, d)], [[lane], [lane]],
                    [Event(time=0.0, vehicle=1, kind="stall")],
                    {0: {"lane_change_threshold": 99.0}}, targets=(1,))


def test_the_expert_nudges_round_a_parked_car_only_when_a_nudge_clears_it():
    """Reaching 1.2 m into the lane, the parked car is passed with a sideways shift that
    leaves the nudge margin (0.5 m) and stays under max_nudge (1.2 m), no contact and no
    lane change; reaching 2.2 m (a 1.9 m shift needed) it blocks the lane: the ego, kept
    in its lane, stops behind it without touching it."""
    cfg = ScenarioConfig(vehicles=(2, 2))
    scn = _parked_scene(1.2)
    log = run_episode(scn, cfg)
    assert len(log.contacts) == 0 and len(log.ego_routes) == 1
    off = _ego_offset(scn, log)
    assert 0.5 < off.max() < 1.25, off.max()
    line = route_polyline(graph_for(scn.map), scn.routes[0])
    r = Rollout(time=log.time, xy=log.states[:, :, :2], yaw=log.states[:, :, COL["yaw"]],
                speed=log.states[:, :, COL["speed"]], valid=log.valid, size=log.size,
                route=scn.routes[0])
    assert passed(line, r, (1,)) == 1.0
    assert abs(off[-1]) < 0.2  # back on the centreline once past
    blocked = _parked_scene(2.2)
    log = run_episode(blocked, cfg)
    assert len(log.contacts) == 0 and np.abs(_ego_offset(blocked, log)).max() < 0.1
    assert log.states[-1, 0, COL["speed"]] < 0.3 and log.states[-1, 0, 0] < 80.0 - 4.0


def test_lane_check_needs_the_route_s_next_roadblock():
    """The ``lane`` check (route_lane_change) on hand-built runs through a junction whose
    left turn only the left lane has: going straight on from the right lane scores 0 (and
    fails success although nothing was hit), turning left from the left lane scores 1, and
    stopping in the right lane before the junction scores 0."""
    from sim.metrics import reached_next_roadblock

    g = build_map(MapConfig(family="intersection", lanes_per_direction=2, length=200.0))
    left_lane = next(ln.id for ln in g.lanes if ln.kind == "road" and ln.arm == 0 and any(
        g.lanes[s].turn == "left" for s in ln.successors))
    turn = next(s for s in g.lanes[left_lane].successors if g.lanes[s].turn == "left")
    right_lane = g.lanes[left_lane].right
    ahead = next(s for s in g.lanes[right_lane].successors if g.lanes[s].turn == "straight")
    route = [left_lane, turn, g.lanes[turn].successors[0]]

    def along(lanes, start=150.0):
        pts = np.concatenate([g.lanes[k].centerline for k in lanes])
        pts = pts[np.linalg.norm(pts - g.lanes[lanes[0]].to_xy(np.array(start)), axis=1).argmin():]
        pts = pts[::10]
        yaw = np.arctan2(*np.diff(pts, axis=0).T[::-1])
        pts = pts[1:]
        F = len(pts)
        return Rollout(time=np.arange(F) * 0.1, xy=pts[:, None], yaw=yaw[:, None],
                       speed=np.full((F, 1), 8.0), valid=np.ones((F, 1), bool),
                       size=np.array([CAR]), route=route)
    straight = along([right_lane, ahead, g.lanes[ahead].successors[0]])
    turned = along(route)
    assert reached_next_roadblock(g, straight) == 0.0
    assert reached_next_roadblock(g, turned) == 1.0
    stopped = along([right_lane], start=150.0)
    assert reached_next_roadblock(g, stopped) == 0.0
    s = score_rollout(g, straight, check="lane")
    assert s.manoeuvre == 0.0 and not s.success


def test_the_other_vehicles_make_route_lane_changes_at_two_lane_junctions():
    """Two-lane intersection scenes hold other vehicles whose route turns where only the
    neighbour lane has the turn (sim.scenarios._route_changers): on real scenes they change
    lanes and take the turn without a contact, and sim.labels.route_changes counts them;
    the ego of a route_lane_change scene counts as the ego."""
    from sim.labels import ROUTE_CHANGE, route_changes

    cfg = ScenarioConfig()
    counted = 0
    for seed in (500, 501):
        scn = sample_scenario(cfg, seed, "intersection_left")
        assert scn.map.lanes_per_direction == 2
        changers = {e.vehicle for e in scn.events if e.route}
        assert len(changers) >= 2 and 0 not in changers
        log = run_episode(scn, cfg)
        assert len(log.contacts) == 0
        found = route_changes(graph_for(scn.map), scn.to_dict(), log.states, log.valid)
        assert all(kind == ROUTE_CHANGE and i in changers for kind, i in found)
        counted += len(found)
    assert counted >= 2
    scn = sample_scenario(cfg, scene_seed(7000, "route_lane_change", 1), "route_lane_change")
    log = run_episode(scn, cfg)
    assert (ROUTE_CHANGE, 0) in route_changes(graph_for(scn.map), scn.to_dict(), log.states,
                                               log.valid)


def test_lane_drop_map_ends_one_lane_per_direction():
    """The lane-drop map: in each direction the outer lane ends halfway with no successor
    (sim.roads.is_lane_drop), the lane beside it goes on; a map's last lanes and the merge
    map's acceleration lane are no lane drops; one lane per direction is refused."""
    from sim.roads import is_lane_drop

    for n in (2, 3):
        g = build_map(MapConfig(family="lane_drop", lanes_per_direction=n, length=400.0))
        drops = [ln for ln in g.lanes if is_lane_drop(g, ln.id)]
        assert len(drops) == 2 and {round(float(np.cos(ln.headings[0]))) for ln in drops} == {
            -1, 1}
        for ln in drops:
            assert ln.right < 0 and g.lanes[ln.left].successors and ln.length == 200.0
            end = ln.centerline[-1]
            inward = g.lanes[g.lanes[ln.left].successors[0]].centerline[0] - ln.centerline[-1]
            # The 30 m taper after the end is paved; straight on past it is off the road.
            ahead = np.array([np.cos(ln.headings[-1]), np.sin(ln.headings[-1])])
            assert g.is_drivable((end + 5.0 * ahead + 0.2 * inward)[None])[0]
            assert not g.is_drivable((end + 40.0 * ahead)[None])[0]
    for family in ("straight", "merge"):
        g = build_map(MapConfig(family=family, length=200.0))
        assert not any(is_lane_drop(g, ln.id) for ln in g.lanes)
    with pytest.raises(ValueError, match="lanes_per_direction"):
        build_map(MapConfig(family="lane_drop", lanes_per_direction=1))


def test_lane_check_on_a_lane_drop_needs_the_lane_beside_it():
    """The ``lane`` check on hand-built lane-drop runs: the ego that stops at its lane's end
    scores 0 (and fails success), the one that moves into the lane beside it and goes on
    past the drop scores 1."""
    from sim.metrics import reached_next_roadblock
    from sim.roads import is_lane_drop

    g = build_map(MapConfig(family="lane_drop", lanes_per_direction=2, length=400.0))
    drop = next(ln for ln in g.lanes if is_lane_drop(g, ln.id) and np.cos(ln.headings[0]) > 0)
    beside = g.lanes[drop.left]
    route = [beside.id, beside.successors[0]]
    F = 150
    x = 100.0 + np.minimum(np.arange(F) * 1.0, 96.0 - 0.0)  # stops 4 m before the end
    stay = Rollout(time=np.arange(F) * 0.1, xy=np.stack([x, np.full(F, -5.25)], -1)[:, None],
                   yaw=np.zeros((F, 1)), speed=np.full((F, 1), 5.0),
                   valid=np.ones((F, 1), bool), size=np.array([CAR]), route=route)
    assert reached_next_roadblock(g, stay) == 0.0
    s = score_rollout(g, stay, check="lane")
    assert s.manoeuvre == 0.0 and not s.success
    x = 100.0 + np.arange(F) * 1.0
    y = -5.25 + 3.5 * np.clip((x - 140.0) / 30.0, 0.0, 1.0)
    moved = Rollout(time=np.arange(F) * 0.1, xy=np.stack([x, y], -1)[:, None],
                    yaw=np.zeros((F, 1)), speed=np.full((F, 1), 10.0),
                    valid=np.ones((F, 1), bool), size=np.array([CAR]), route=route)
    assert reached_next_roadblock(g, moved) == 1.0


def test_the_others_change_out_of_a_lane_that_ends_and_never_into_one():
    """On real lane-drop scenes (the cruise family's, the ego beside the drop) the others
    change out of the lanes that end without a contact and are counted as LANE_DROP
    (sim.labels.route_changes); a driver in the lane beside a drop, held up by a slow car,
    never changes into the lane that ends (MOBIL's target must go on), though it is free."""
    from sim.labels import LANE_DROP, route_changes
    from sim.scenarios import Scenario
    from sim.world import Spawn

    cfg = ScenarioConfig()
    counted = 0
    for k in range(40):
        scn = sample_scenario(cfg, scene_seed(7000, "cruise", k), "cruise")
        if scn.map.family != "lane_drop":
            continue
        log = run_episode(scn, cfg)
        assert len(log.contacts) == 0
        found = route_changes(graph_for(scn.map), scn.to_dict(), log.states, log.valid)
        assert all(kind == LANE_DROP and i != 0 for kind, i in found)
        counted += len(found)
    assert counted >= 2
    mcfg = MapConfig(family="lane_drop", lanes_per_direction=2, length=400.0)
    g = graph_for(mcfg)  # the only change open to the ego is into the lane that ends
    mid = next(ln.id for ln in g.lanes if ln.kind == "road" and np.cos(ln.headings[0]) > 0
               and ln.right >= 0)
    scn = Scenario("demo", "cruise", mcfg, ["car", "truck"],
                   [Spawn(mid, 100.0, 12.0), Spawn(mid, 125.0, 4.0)],
                   [[mid, g.lanes[mid].successors[0]], [mid, g.lanes[mid].successors[0]]],
                   [Event(time=0.0, vehicle=1, kind="speed", speed=4.0)],
                   {0: {"lane_change_threshold": 0.0, "politeness": 0.0},
                    1: {"lane_change_threshold": 99.0}})
    log = run_episode(scn, ScenarioConfig(vehicles=(2, 2), duration=12.0))
    drop = g.lanes[mid].right
    assert all(r[0] != drop for _, r in log.ego_routes), log.ego_routes


def _two_lane_scene(oncoming_x: float | None):
    """A hand-built scene on a road with one lane per direction: the ego at 10 m/s at
    x = 20, a car stalled in its lane at x = 80, and (at ``oncoming_x``) a car coming the
    other way at 10 m/s."""
    from sim.scenarios import Scenario
    from sim.world import Spawn

    mcfg = MapConfig(family="straight", lanes_per_direction=1, length=400.0)
    g = graph_for(mcfg)
    fwd = next(ln.id for ln in g.lanes if np.cos(ln.headings[0]) > 0.5)
    back = next(ln.id for ln in g.lanes if ln.id != fwd)
    spawns, routes = [Spawn(fwd, 20.0, 10.0), Spawn(fwd, 80.0, 0.0)], [[fwd], [fwd]]
    if oncoming_x is not None:
        spawns.append(Spawn(back, 400.0 - oncoming_x, 10.0))
        routes.append([back])
    return Scenario("demo", "overtake", mcfg, ["car"] * len(spawns), spawns, routes,
                    [Event(time=0.0, vehicle=1, kind="stall")], targets=(1,))


def test_the_expert_passes_through_the_oncoming_lane_when_the_gap_allows():
    """On a road with one lane per direction (sim.experts.oncoming_lanes: each lane's
    oncoming lane; none on a two-lane-per-direction road), a stalled car is passed through
    the oncoming lane: at once on an empty road, and only after the oncoming car has gone
    by when it comes (the ego waits behind the obstacle in its lane meanwhile), with no
    contact and no lane change; the pass is counted as pass_oncoming."""
    from sim.experts import oncoming_lanes

    g1 = build_map(MapConfig(family="straight", lanes_per_direction=1, length=200.0))
    assert sorted(oncoming_lanes(g1).tolist()) == [0, 1]
    g2 = build_map(MapConfig(family="straight", lanes_per_direction=2, length=200.0))
    assert (oncoming_lanes(g2) == -1).all()
    cfg = ScenarioConfig(vehicles=(2, 3), duration=25.0)
    starts = {}
    for oncoming_x in (None, 150.0):
        scn = _two_lane_scene(oncoming_x)
        log = run_episode(scn, cfg)
        assert len(log.contacts) == 0 and len(log.ego_routes) == 1
        off = _ego_offset(scn, log)
        assert 1.8 < off.max() < 3.5 and abs(off[-1]) < 0.5, off.max()
        starts[oncoming_x] = float(log.time[np.argmax(off > 0.3)])
        g = graph_for(scn.map)
        line = route_polyline(g, scn.routes[0])
        r = Rollout(time=log.time, xy=log.states[:, :, :2], yaw=log.states[:, :, COL["yaw"]],
                    speed=log.states[:, :, COL["speed"]], valid=log.valid, size=log.size,
                    route=scn.routes[0])
        assert passed(line, r, (1,)) == 1.0
        assert ("pass_oncoming", 1, 0) in passes(g, scn.to_dict(), log.states, log.valid,
                                                 log.size)
        if oncoming_x is not None:  # the oncoming car had gone by before the ego pulled out
            f = int(np.argmax(off > 0.3))
            assert log.states[f, 2, 0] < log.states[f, 0, 0]
    assert starts[150.0] > starts[None] + 2.0, starts


def test_the_others_pass_through_the_oncoming_lane_on_two_lane_roads():
    """Cruise scenes on a road with one lane per direction hold a stalled vehicle in the
    oncoming lane whose followers pass it through the ego's lane once the ego has gone by
    (sim.scenarios._oncoming_others): on real scenes they do, without a contact, counted as
    pass_oncoming of the others."""
    cfg = ScenarioConfig()
    counted = 0
    for k in range(30):
        scn = sample_scenario(cfg, scene_seed(7000, "cruise", k), "cruise")
        if scn.map.lanes_per_direction != 1:
            continue
        log = run_episode(scn, cfg)
        assert len(log.contacts) == 0
        found = passes(graph_for(scn.map), scn.to_dict(), log.states, log.valid, log.size)
        assert all(kind == "pass_oncoming" and i != 0 for kind, _, i in found)
        counted += len(found)
    assert counted >= 2
