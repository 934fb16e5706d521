"""The world: determinism, contacts, off-road detection and bad input."""

import numpy as np
import pytest

from sim.experts import DriverDistribution, Experts, random_route
from sim.roads import MapConfig, build_map
from sim.world import Spawn, World, WorldConfig, sample_spawns


def _run(seed: int) -> bytes:
    graph = build_map(MapConfig(family="roundabout", length=80.0))
    classes = ["car", "van", "car", "truck", "car"]
    rng = np.random.default_rng(seed)
    world = World(graph, classes)
    spawns = sample_spawns(graph, classes, rng)
    routes = [random_route(graph, s.lane, rng) for s in spawns]
    keeper = Experts(graph, routes, world.size, np.array([p.wheelbase for p in world.params]),
                     DriverDistribution().sample(world.n, rng), world.config.dt_ctrl)
    st = world.reset(spawns)
    log = [st.as_array()]
    for _ in range(60):
        world.step(keeper.commands(st))
        st = world.state()
        log.append(st.as_array())
    return np.stack(log).tobytes()


def test_same_seed_gives_identical_bytes():
    a, b = _run(3), _run(3)
    assert a == b
    assert a != _run(4)


def test_reset_reuses_the_model_and_repeats_the_episode(long_straight):
    world = World(long_straight, ["car", "car"], WorldConfig(markings=False))
    spawns = [Spawn(lane=0, s=50.0, speed=10.0), Spawn(lane=1, s=80.0, speed=12.0)]
    logs = []
    for _ in range(2):
        world.reset(spawns)
        for _ in range(20):
            world.step(np.array([[0.05, 1.0], [-0.02, -1.0]]))
        logs.append(world.state().as_array())
    assert np.array_equal(logs[0], logs[1])


def test_vehicle_contact_is_detected(long_straight):
    world = World(long_straight, ["car", "car"], WorldConfig(markings=False))
    world.reset([Spawn(lane=0, s=50.0, speed=15.0), Spawn(lane=0, s=70.0, speed=0.0)])
    hit_time = None
    for _ in range(60):
        world.step(np.array([[0.0, 0.0], [0.0, -6.0]]))
        pairs = world.vehicle_contacts()
        if len(pairs):
            hit_time = world.time
            assert pairs.tolist() == [[0, 1]]
            break
    # Bumpers are 20 - 4.6 = 15.4 m apart at a closing speed of 15 m/s.
    assert hit_time is not None and 0.9 < hit_time < 1.2


def test_offroad_vehicle_is_flagged(long_straight):
    world = World(long_straight, ["car", "car"], WorldConfig(markings=False))
    world.reset([Spawn(lane=1, s=50.0, speed=8.0), Spawn(lane=0, s=150.0, speed=8.0)])
    assert not np.any(world.offroad())
    for _ in range(40):  # vehicle 0 steers right, off the road's right edge
        world.step(np.array([[-0.3, 0.0], [0.0, 0.0]]))
    assert world.offroad().tolist() == [True, False]


def test_overlapping_spawns_are_rejected_and_state_is_untouched(long_straight):
    world = World(long_straight, ["car", "car"], WorldConfig(markings=False))
    world.reset([Spawn(lane=0, s=50.0, speed=5.0), Spawn(lane=0, s=90.0, speed=5.0)])
    before = world.state().as_array()
    with pytest.raises(ValueError, match="overlap"):
        world.reset([Spawn(lane=0, s=50.0), Spawn(lane=0, s=53.0)])
    assert np.array_equal(world.state().as_array(), before)


@pytest.mark.parametrize("spawn,match", [(Spawn(lane=99, s=1.0), "lane 99"),
                                         (Spawn(lane=0, s=-5.0), "outside lane"),
                                         (Spawn(lane=0, s=5.0, speed=-1.0), "speed")])
def test_bad_spawn_names_the_problem(long_straight, spawn, match):
    world = World(long_straight, ["car"], WorldConfig(markings=False))
    with pytest.raises(ValueError, match=match):
        world.reset([spawn])


def test_more_vehicles_than_lanes_hold_is_an_error():
    graph = build_map(MapConfig(family="straight", length=40.0, lanes_per_direction=1))
    with pytest.raises(ValueError, match="vehicles"):
        sample_spawns(graph, ["car"] * 20, np.random.default_rng(0))


def test_unknown_vehicle_class_is_an_error(long_straight):
    with pytest.raises(ValueError, match="unknown vehicle classes"):
        World(long_straight, ["car", "spaceship"])


def test_bad_world_config():
    with pytest.raises(ValueError, match="multiple"):
        WorldConfig(dt_phys=0.003, dt_ctrl=0.05)
