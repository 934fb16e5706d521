"""Closed-loop metrics (sim.metrics) on hand-built rollouts of known answer, on a straight
two-lane-per-direction road: lanes 0 (y = -1.75) and 2 (y = -5.25) run towards +x, lanes 1
and 3 (y = +1.75, +5.25) towards -x; the road edge is at |y| = 7 m."""

import numpy as np
import pytest

from sim.metrics import (
    Rollout,
    collided_within,
    collisions,
    comfort,
    driving_direction,
    driving_score,
    ego_progress,
    event_onset,
    lane_keeping,
    no_collision,
    pdms,
    plan_collisions,
    score_rollout,
    time_to_collision,
)
from sim.roads import MapConfig, build_map

CAR = (4.5, 1.9)


@pytest.fixture(scope="module")
def road():
    return build_map(MapConfig(family="straight", length=200.0, lanes_per_direction=2))


def rollout(tracks, dt=0.1, route=(0,)):
    """tracks: list of (x(t), y(t), yaw(t), speed(t)) arrays of equal length, ego first."""
    F = len(tracks[0][0])
    xy = np.stack([np.stack((np.broadcast_to(x, F), np.broadcast_to(y, F)), -1)
                   for x, y, _, _ in tracks], 1).astype(float)
    yaw = np.stack([np.broadcast_to(h, F) for _, _, h, _ in tracks], 1).astype(float)
    speed = np.stack([np.broadcast_to(v, F) for _, _, _, v in tracks], 1).astype(float)
    n = len(tracks)
    return Rollout(time=np.arange(F) * dt, xy=xy, yaw=yaw, speed=speed,
                   valid=np.ones((F, n), bool), size=np.tile(CAR, (n, 1)), route=list(route))


def cruise(x0, v, F, y=-1.75, dt=0.1):
    t = np.arange(F) * dt
    return (x0 + v * t, np.full(F, y), np.zeros(F), np.full(F, v))


def test_front_collision_is_at_fault(road):
    F = 30
    r = rollout([cruise(50.0, 10.0, F), cruise(65.0, 0.0, F)])  # stopped car 15 m ahead
    ev = collisions(road, r)
    assert len(ev) == 1 and ev[0]["kind"] == "front" and ev[0]["at_fault"]
    assert ev[0]["time"] == pytest.approx(1.1)  # centres 4.5 m apart: (15 - 4.5) / 10 = 1.05 s
    assert no_collision(ev) == 0.0


def test_rear_end_by_another_car_is_not_at_fault(road):
    F = 30
    r = rollout([cruise(50.0, 2.0, F), cruise(35.0, 10.0, F)])  # faster car from behind
    ev = collisions(road, r)
    assert len(ev) == 1 and ev[0]["kind"] == "rear" and not ev[0]["at_fault"]
    assert no_collision(ev) == 1.0
    # A stopped ego is never at fault either, even hit from the side.
    side = (np.full(F, 52.0), np.linspace(-8.0, -1.0, F), np.full(F, np.pi / 2), np.full(F, 3.0))
    r = rollout([cruise(50.0, 0.0, F), side])
    ev = collisions(road, r)
    assert ev and not any(e["at_fault"] for e in ev)


def test_lateral_hit_is_at_fault_only_while_straddling(road):
    F = 20
    # The other car drifts into the ego's lane from lane 2: the ego keeps its lane.
    other = (50.0 + 10 * np.arange(F) * 0.1, np.linspace(-5.25, -2.8, F), np.zeros(F),
             np.full(F, 10.0))
    ev = collisions(road, rollout([cruise(50.0, 10.0, F), other]))
    assert ev and ev[0]["kind"] == "lateral" and not ev[0]["at_fault"]
    # The ego straddles the lane boundary (y = -3.5) and the other keeps its lane.
    ego = cruise(50.0, 10.0, F, y=-3.8)
    ev = collisions(road, rollout([ego, cruise(50.0, 10.0, F, y=-5.25)]))
    assert ev and ev[0]["kind"] == "lateral" and ev[0]["at_fault"]


def test_corner_off_the_drivable_area(road):
    F = 30
    ok = score_rollout(road, rollout([cruise(20.0, 8.0, F, y=-5.25)]))
    assert ok.drivable_area == 1.0
    # Centre 1.2 m inside the edge: a 0.95 m half width leaves the corners 0.25 m inside...
    assert score_rollout(road, rollout([cruise(20.0, 8.0, F, y=-5.8)])).drivable_area == 1.0
    # ... at 6.3 m they stick out 0.25 m beyond it.
    off = score_rollout(road, rollout([cruise(20.0, 8.0, F, y=-6.3)]))
    assert off.drivable_area == 0.0 and off.pdms == 0.0


def test_comfort_violation(road):
    F = 60
    t = np.arange(F) * 0.1
    assert comfort(rollout([cruise(20.0, 10.0, F)])) == 1.0
    v = np.maximum(15.0 - 8.0 * t, 0.0)  # -8 m/s^2 emergency stop
    x = 20.0 + np.cumsum(v) * 0.1
    r = rollout([(x, np.full(F, -1.75), np.zeros(F), v)])
    assert comfort(r) == 0.0


def test_ttc_violation_without_a_collision(road):
    # 10 m/s towards a stopped car 8 m ahead (3.5 m gap); it stops just in time.
    v = np.array([10.0, 5.0, 0.0, 0.0])
    x = np.array([50.0, 50.75, 51.0, 51.0])
    ego = (x, np.full(4, -1.75), np.zeros(4), v)
    r = rollout([ego, cruise(58.0, 0.0, 4)])
    assert collisions(road, r) == []
    assert time_to_collision(road, r) == 0.0
    # The same car *behind* the ego does not count (the ego is in its lane).
    r = rollout([ego, cruise(44.0, 0.0, 4)])
    assert time_to_collision(road, r) == 1.0
    # Far enough ahead (20 m): no violation.
    assert time_to_collision(road, rollout([ego, cruise(70.0, 0.0, 4)])) == 1.0


def test_progress_ratios_and_the_5_m_rule():
    assert ego_progress(30.0, 60.0) == pytest.approx(0.5)
    assert ego_progress(70.0, 60.0) == 1.0  # better than the reference
    assert ego_progress(3.0, 4.0) == 1.0  # both at most 5 m: nothing to compare
    assert ego_progress(1.0, 20.0) == pytest.approx(0.05)
    assert ego_progress(-2.0, 10.0) == 0.0


def test_pdms_formula_and_driving_score_with_two_infractions():
    assert pdms(1, 1, 1, 0.5, 1) == pytest.approx((5 + 2.5 + 2) / 12)
    assert pdms(0, 1, 1, 1, 1) == 0.0
    assert driving_score(80.0, ["vehicle_collision", "timeout"]) == pytest.approx(80 * 0.6 * 0.7)
    assert driving_score(100.0, [], off_route_fraction=0.1) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="unknown infractions"):
        driving_score(50.0, ["red_light"])


def test_lane_keeping(road):
    assert lane_keeping(road, rollout([cruise(20.0, 8.0, 40, y=-1.75 - 0.8)])) == 0.0  # 4 s
    F = 40
    y = np.full(F, -1.75)
    y[10:20] -= 0.8  # 1 s off centre
    r = rollout([(20.0 + 0.8 * np.arange(F), y, np.zeros(F), np.full(F, 8.0))])
    assert lane_keeping(road, r) == 1.0


def test_driving_direction(road):
    F = 30
    # In lane 1 (traffic towards -x) driving towards +x: 5 m per second against traffic.
    slow = rollout([cruise(20.0, 5.0, F, y=1.75)], route=(1,))
    fast = rollout([cruise(20.0, 10.0, F, y=1.75)], route=(1,))
    assert driving_direction(road, slow) == 0.5
    assert driving_direction(road, fast) == 0.0
    assert driving_direction(road, rollout([cruise(20.0, 10.0, F)])) == 1.0


def test_clean_drive_scores_full_marks(road):
    F = 200
    r = rollout([cruise(5.0, 9.5, F), cruise(60.0, 9.5, F, y=-5.25)])
    s = score_rollout(road, r, goal_s=194.0)  # the route ends at x = 194 m
    assert s.pdms == 1.0 and s.comfort == 1.0
    assert s.no_collision == s.drivable_area == s.time_to_collision == 1.0
    assert s.lane_keeping == 1.0 and s.driving_direction == 1.0
    assert s.progress == pytest.approx(9.5 * 19.9, abs=0.1)
    assert s.route_completion == 100.0 and s.success and s.driving_score == pytest.approx(100.0)
    # Driving past the end of the road: a corner leaves the drivable area.
    past = score_rollout(road, rollout([cruise(12.0, 9.5, F)]))
    assert past.drivable_area == 0.0 and past.pdms == 0.0
    # A reference planner that got twice as far halves EP.
    half = score_rollout(road, r, reference_progress=2 * s.progress, goal_s=194.0)
    assert half.route_completion == s.route_completion
    assert half.ego_progress == pytest.approx(0.5)
    assert half.pdms == pytest.approx((5 + 2.5 + 2) / 12)


def test_bad_rollout_shapes_are_named():
    with pytest.raises(ValueError, match="Rollout.speed"):
        Rollout(time=np.zeros(3), xy=np.zeros((3, 2, 2)), yaw=np.zeros((3, 2)),
                speed=np.zeros((3, 1)), valid=np.ones((3, 2), bool), size=np.ones((2, 2)),
                route=[0])


def test_route_completion_with_nothing_to_drive(road):
    """A goal within a metre of the start: the route is complete whatever the ego does."""
    F = 30
    stay = score_rollout(road, rollout([cruise(20.0, 0.0, F)]), goal_s=20.5)
    assert stay.route_completion == 100.0 and stay.success


def test_plan_collision_rate_at_each_horizon_on_a_hand_built_plan():
    # A car stopped 10 m ahead; the plan drives at 5 m/s straight at it. Boxes of length 4.5
    # touch once the gap between centres is below 4.5 m: at x > 5.5 m, i.e. after 1.1 s.
    time = np.arange(0, 5.01, 0.1)
    xy = np.zeros((len(time), 2, 2))
    xy[:, 1, 0] = 10.0
    yaw = np.zeros((len(time), 2))
    size = np.array([CAR, CAR])
    t = np.arange(0, 7) * 0.5
    poses = np.c_[5.0 * t, np.zeros_like(t), np.zeros_like(t)]
    hit = plan_collisions([(0.0, poses)], 0.5, time, xy, yaw, size)
    assert hit.tolist() == [[False, True, True]]
    # The same plan 4 m to the side (the next lane) never collides; poses after the log's
    # end are not checked.
    side = poses + [0.0, 4.0, 0.0]
    assert not plan_collisions([(0.0, side)], 0.5, time, xy, yaw, size).any()
    assert not plan_collisions([(4.9, poses)], 0.5, time, xy, yaw, size).any()


def test_event_onset_and_collisions_within_a_horizon():
    assert event_onset([]) is None
    ev = [{"time": 2.0, "fired": None}, {"time": 3.0, "fired": 4.5}]
    assert event_onset(ev) == 4.5  # the first that fired
    assert event_onset([{"time": 2.0, "fired": None}]) == 2.0  # none fired: the schedule
    cols = [{"time": 6.0}]
    assert not collided_within(cols, 4.5, 1.0) and collided_within(cols, 4.5, 2.0)
    assert not collided_within(cols, 6.5, 3.0)


def test_comfort_is_judged_per_plan_and_the_whole_run_apart(road):
    """NAVSIM's C: each plan on its own trajectory. A plan at constant speed is
    comfortable, one that stops from 10 m/s within 1.5 s is not; the episode's C is the
    share of comfortable plans, and the whole run's comfort is the sub-score c_run (here a
    run of alternating 1 m/s^2 and -3 m/s^2 pieces, each plan smooth on its own, whose
    switches break the jerk bound: C 1, c_run 0)."""
    from experiments.closedloop.loop import _plan_comfort
    from mpc.reference import Reference
    from sim.metrics import plan_comfort

    cruise = np.c_[10.0 * 0.5 * np.arange(1, 9), np.zeros((8, 2))]
    ref = Reference.from_plan(cruise, 0.5, np.zeros(2), 0.0, 3.0, speed=10.0)
    assert _plan_comfort(ref, 3.0, 0.1) == 1.0
    tt = 0.1 * np.arange(16)
    x = 10.0 * tt - 10.0 / 3.0 * tt ** 2  # 10 m/s to 0 in 1.5 s: -6.7 m/s^2
    stop = np.c_[x[5::5], np.zeros((3, 2))]
    assert _plan_comfort(Reference.from_plan(stop, 0.5, np.zeros(2), 0.0, 0.0, speed=10.0),
                         0.0, 0.1) == 0.0
    # Only the first 4 s of a plan count.
    t = 0.1 * np.arange(61)
    late = np.where(t < 4.5, 10.0 * t, 45.0 + 10.0 * (t - 4.5) - 4.0 * (t - 4.5) ** 2)
    assert plan_comfort(t, np.c_[late, np.zeros_like(t)], np.zeros_like(t)) == 1.0
    # A run of pieces: +1 m/s^2 and -3 m/s^2 alternating every 0.5 s.
    acc = np.where((np.arange(150) // 5) % 2 == 0, 1.0, -3.0)
    v = 10.0 + np.cumsum(acc) * 0.1
    xs = 20.0 + np.cumsum(v) * 0.1
    r = rollout([(xs, -1.75, 0.0, v)])
    s = score_rollout(road, r, plan_comforts=[1.0] * 30)
    assert s.comfort_run == 0.0 and s.comfort == 1.0
    assert s.pdms == pytest.approx(pdms(s.no_collision, s.drivable_area, s.time_to_collision,
                                        s.ego_progress, 1.0))
    half = score_rollout(road, r, plan_comforts=[1.0, 0.0, 1.0, 0.0])
    assert half.comfort == 0.5 and half.comfort_run == 0.0
    assert score_rollout(road, r).comfort == 0.0  # no plans (commands): the whole run's
