"""Scenario catalogue and expert quality gates on seeded episodes (small enough for CI; the
full figures come from `fump data quality`)."""

import numpy as np
import pytest

from sim.episode import run_episode
from sim.labels import check_intent, classify, episode_quality
from sim.metrics import comfort_flags
from sim.roads import MapConfig, build_map
from sim.scenarios import (
    ADVERSARIAL,
    FAMILIES,
    ScenarioConfig,
    graph_for,
    sample_family,
    sample_scenario,
)

CFG = ScenarioConfig()
NORMAL = sorted(set(FAMILIES) - set(ADVERSARIAL))


@pytest.mark.parametrize("family", sorted(FAMILIES))
def test_every_family_builds_a_valid_scene(family):
    """A seeded scene of each family holds about the configured number of vehicles; on a
    road with one lane per direction (oncoming_overtake's, cruise's) the families draw the
    traffic themselves, its gaps set for the pass, and leave the rest unfilled: at least 4."""
    scn = sample_scenario(CFG, 7, family)
    assert scn.family == family and scn.classes[0] == "car"
    lowest = 4 if scn.map.lanes_per_direction == 1 and scn.map.family == "straight" else (
        CFG.vehicles[0] - 3)
    assert lowest <= len(scn.classes) <= CFG.vehicles[1]
    g = graph_for(scn.map)
    for route in scn.routes:
        for a, b in zip(route[:-1], route[1:], strict=False):
            assert b in g.lanes[a].successors
    assert sample_scenario(CFG, 7, family).to_dict() == scn.to_dict()  # seeded


@pytest.mark.parametrize("family", NORMAL)
def test_family_episode_meets_the_quality_gates(family):
    log = run_episode(sample_scenario(CFG, 1000, family), CFG)
    q = episode_quality(log)
    assert not q["collision"], q["collision_pairs"]
    assert q["offroad_vehicles"] == []
    assert q["comfort_fraction"] >= 0.95
    intent = check_intent(log)
    assert intent["ok"], intent


@pytest.mark.parametrize("family", ["cut_in", "hard_brake"])
def test_adversarial_events_happen_and_are_avoidable(family):
    log = run_episode(sample_scenario(CFG, 1000, family), CFG)
    assert not any(0 in (i, j) for _, i, j in log.contacts)  # the ego avoided it
    (who, kind, fired), = [e for e in log.events if e[0] != 0]
    assert np.isfinite(fired), "the adversarial event never fired"
    after = (log.time > fired) & (log.time < fired + 4.0)
    assert log.col("accel_long")[after, 0].min() < -1.0  # the ego had to brake for it


def test_lane_weave_cuts_in_twice_in_order_and_the_expert_avoids_it():
    log = run_episode(sample_scenario(CFG, 1000, "lane_weave"), CFG)
    assert not any(0 in (i, j) for _, i, j in log.contacts)
    events = [e for e in log.events if e[0] != 0]
    assert [e[1] for e in events] == ["lane_change"] * 3 and len({e[0] for e in events}) == 1
    fired = np.array([e[2] for e in events])
    assert np.all(np.isfinite(fired)) and np.all(np.diff(fired) > 2.0)  # in order, one at a time
    who = events[0][0]
    # In, out, in: the weaver's lateral offset from the ego's lane centre (the ego keeps its
    # lane) is small, then large, then small again.
    ego_y, y = log.states[:, 0, 1], log.states[:, who, 1]
    d = [abs(y[np.searchsorted(log.time, t + 3.0)] - ego_y[np.searchsorted(log.time, t + 3.0)])
         for t in fired[:2]]
    assert d[0] < 1.0 < 2.5 < d[1]
    assert "lane_weave" not in CFG.ego_mix  # a test-only family


def test_default_ego_mix_is_long_tailed():
    fams = [sample_family(CFG, np.random.default_rng(s)) for s in range(3000)]
    share = {f: fams.count(f) / len(fams) for f in FAMILIES}
    assert share["cruise"] + share["follow"] > 0.4
    for rare in ("uturn", "roundabout", "merge", "overtake", "intersection_left"):
        assert share[rare] < 0.06


@pytest.mark.parametrize("bad, field", [
    (dict(ego_mix={"teleport": 1.0}), "ego_mix"), (dict(vehicles=(5, 2)), "vehicles"),
    (dict(duration=1.0), "duration"), (dict(truck_fraction=1.5), "truck_fraction"),
    (dict(log_hz=7.0), "log_hz"), (dict(ego_mix={"cruise": -1.0}), "ego_mix")])
def test_invalid_scenario_config_names_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        ScenarioConfig(**bad)


def test_classify_from_geometry():
    g = build_map(MapConfig(family="straight", length=300.0))
    t = np.linspace(0, 10, 21)
    xy = np.stack([10 * t, np.full_like(t, -1.75)], 1)
    lanes = np.full(len(t), g.lanes[0].id)
    assert classify(g, xy, np.zeros_like(t), np.full_like(t, 10.0), lanes) == "cruise"
    assert classify(g, xy[:1].repeat(21, 0), np.zeros_like(t), np.zeros_like(t),
                    lanes) == "stationary"
    yaw = np.linspace(0, np.pi / 2, 21)
    assert classify(g, xy, yaw, np.full_like(t, 5.0), lanes) == "turn_left"
    assert classify(g, xy, -yaw, np.full_like(t, 5.0), lanes) == "turn_right"
    lc = lanes.copy()
    lc[10:] = g.lanes[0].right
    assert classify(g, xy, np.zeros_like(t), np.full_like(t, 10.0), lc) == "lane_change"


def test_comfort_flags_on_closed_form_trajectories():
    t = np.arange(0, 10, 0.1)
    cruise = np.stack([10 * t, np.zeros_like(t)], 1)
    assert comfort_flags(t, cruise, np.zeros_like(t))["all"].all()
    brake = np.stack([10 * t - 3.0 * t ** 2, np.zeros_like(t)], 1)  # -6 m/s^2
    f = comfort_flags(t, brake, np.zeros_like(t))
    assert not f["accel_long"][10:-10].any() and f["yaw_rate"].all()
    r = 10.0  # 10 m/s on a 10 m circle: 10 m/s^2 lateral, 1 rad/s yaw rate
    circle = np.stack([r * np.sin(t), r - r * np.cos(t)], 1)
    f = comfort_flags(t, circle, t.copy())
    assert not f["accel_lat"][10:-10].any() and not f["yaw_rate"][10:-10].any()


def test_family_indices_are_stable():
    # A sample's family field and eval-closed's test-scene seeds index FAMILY_NAMES: a new
    # family must be appended, so format-v2 datasets and stored test scenes keep their meaning.
    from experiments.closedloop.splits import scene_seed
    from sim.scenarios import FAMILY_NAMES

    v2 = ("blind_spot", "cruise", "cut_in", "follow", "hard_brake", "intersection_left",
          "intersection_right", "intersection_straight", "lane_change", "merge", "overtake",
          "roundabout", "uturn")
    assert FAMILY_NAMES[:len(v2)] == v2 and set(FAMILY_NAMES) == set(FAMILIES)
    assert scene_seed(7000, "uturn", 0) == 12921694642240114561  # as before lane_weave


def test_one_registration_gives_the_mix_the_splits_and_the_abilities():
    from experiments.closedloop.splits import SPLITS
    from sim.scenarios import ABILITIES, CATALOGUE, DEFAULT_EGO_MIX, Intent, register

    for name, fam in CATALOGUE.items():
        assert (name in DEFAULT_EGO_MIX) == (fam.weight > 0)
        assert (name in SPLITS["adversarial"]) == fam.adversarial
        assert (name in SPLITS["long_tail"]) == fam.long_tail
        assert (name in SPLITS["held_out"]) == (not fam.adversarial)
        assert all(name in ABILITIES[a] for a in fam.abilities)
    assert sum(DEFAULT_EGO_MIX.values()) == pytest.approx(1.0)
    with pytest.raises(ValueError, match="register"):
        register("cruise", 0.1)  # registered once only
    with pytest.raises(ValueError, match="abilities"):
        register("teleport", 0.1, abilities=("flying",), intent=Intent(("cruise",)))
    # The intent check comes with the registration (sim.labels.check_intent reads it).
    assert all((fam.intent is None) == fam.adversarial for fam in CATALOGUE.values())
    with pytest.raises(ValueError, match="intent missing"):
        register("drift", 0.1)
    with pytest.raises(ValueError, match="measure"):
        Intent(("cruise",), measure="wheelie")
