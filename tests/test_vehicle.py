"""Vehicle physics against closed-form values, and the parameter validation."""

import math

import numpy as np
import pytest

from sim.vehicle import VEHICLE_CLASSES, VehicleParams, ackermann_angles, bicycle_angle
from sim.world import Spawn, World, WorldConfig


@pytest.fixture(scope="module")
def car_world(long_straight):
    return World(long_straight, ["car"], WorldConfig(markings=False))


def _circle_radius(points: np.ndarray) -> float:
    A = np.c_[2 * points, np.ones(len(points))]
    c = np.linalg.lstsq(A, (points**2).sum(1), rcond=None)[0]
    return float(np.sqrt(c[2] + c[0] ** 2 + c[1] ** 2))


def _steady_circle(world: World, delta: float, speed: float, seconds: float = 10.0):
    """Drive at a fixed steering angle holding ``speed``; rear-axle path and final speed."""
    world.reset([Spawn(lane=0, s=100.0, speed=speed)])
    half_l = world.params[0].wheelbase / 2
    rear, speeds = [], []
    for k in range(int(seconds / world.config.dt_ctrl)):
        st = world.state()
        world.step(np.array([[delta, 2.0 * (speed - st.speed[0])]]))
        if k * world.config.dt_ctrl > seconds / 2:
            st = world.state()
            rear.append(st.xy[0] - half_l * np.array([math.cos(st.yaw[0]), math.sin(st.yaw[0])]))
            speeds.append(st.speed[0])
    return np.array(rear), np.array(speeds)


@pytest.mark.parametrize("delta", [0.1, 0.2, 0.3])
def test_low_speed_cornering_matches_bicycle(car_world, delta):
    rear, speeds = _steady_circle(car_world, delta, 5.0)
    predicted = car_world.params[0].wheelbase / math.tan(delta)
    assert abs(_circle_radius(rear) / predicted - 1) < 0.03
    assert abs(speeds.mean() - 5.0) < 0.1


def test_beyond_friction_limit_the_car_departs_from_the_kinematic_path(car_world):
    delta, speed = 0.3, 13.0
    predicted = car_world.params[0].wheelbase / math.tan(delta)
    mu_g = car_world.params[0].tyre_friction * 9.81
    assert speed**2 / predicted > 1.5 * mu_g  # the kinematic path would need 1.9 g
    rear, speeds = _steady_circle(car_world, delta, speed)
    radius = _circle_radius(rear)
    # It either slides wide or cannot hold the speed: lateral accel stays near mu g.
    slid_wide = radius > 1.3 * predicted
    lost_speed = speeds.mean() < 0.8 * speed
    assert slid_wide or lost_speed
    assert speeds.mean() ** 2 / radius < 1.15 * mu_g


@pytest.mark.parametrize("accel", [-6.0, -4.0, -2.0, -1.0, 1.0, 2.0, 3.0])
def test_commanded_acceleration_is_reached(car_world, accel):
    v0 = 25.0 if accel < 0 else 2.0
    car_world.reset([Spawn(lane=0, s=20.0, speed=v0)])
    speeds = []
    for _ in range(40):
        car_world.step(np.array([[0.0, accel]]))
        speeds.append(car_world.state().speed[0])
    measured = (speeds[30] - speeds[10]) / (20 * car_world.config.dt_ctrl)
    assert abs(measured / accel - 1) < 0.10


@pytest.mark.parametrize("decel", [-3.0, -6.0])
def test_braking_distance(car_world, decel):
    v0 = 20.0
    car_world.reset([Spawn(lane=0, s=20.0, speed=v0)])
    x0 = car_world.state().xy[0, 0]
    for _ in range(int(2 * v0 / -decel / car_world.config.dt_ctrl)):
        car_world.step(np.array([[0.0, decel]]))
    st = car_world.state()
    assert abs(st.speed[0]) < 0.05
    assert abs((st.xy[0, 0] - x0) / (v0**2 / (2 * -decel)) - 1) < 0.10


def test_steering_rate_and_angle_limits(car_world):
    p = car_world.params[0]
    car_world.reset([Spawn(lane=0, s=20.0, speed=3.0)])
    steers = []
    for _ in range(40):
        car_world.step(np.array([[1.2, 0.0]]))  # beyond the limit
        steers.append(car_world.state().steer[0])
    rates = np.diff(steers) / car_world.config.dt_ctrl
    assert np.max(rates) < p.max_steer_rate * 1.15
    assert abs(steers[-1] - p.max_steer) < 0.02


def test_random_extreme_commands_stay_upright_and_finite(long_straight):
    world = World(long_straight, ["car"], WorldConfig(markings=False))
    rng = np.random.default_rng(7)
    world.reset([Spawn(lane=0, s=500.0, speed=10.0)])
    cmd = np.zeros((1, 2))
    for k in range(int(60 / world.config.dt_ctrl)):
        if k % 10 == 0:  # a new extreme command every 0.5 s
            cmd = np.array([[rng.choice([-1, 1]) * 0.6, rng.choice([-8.0, 3.0])]])
        world.step(cmd)
        st = world.state()
        assert np.all(np.isfinite(st.as_array()))
        assert st.up[0] > 0.8, f"rolled over at t={world.time:.2f}"


def test_vehicle_classes_build_and_differ(long_straight):
    world = World(long_straight, list(VEHICLE_CLASSES), WorldConfig(markings=False))
    masses = [world.model.body_subtreemass[b] for b in world._body]
    assert masses == pytest.approx([p.mass for p in VEHICLE_CLASSES.values()], rel=1e-6)
    assert len({tuple(s) for s in world.size}) == len(VEHICLE_CLASSES)


def test_ackermann_inner_wheel_turns_more_and_inverts():
    p = VehicleParams()
    delta = np.array([-0.4, -0.1, 0.1, 0.4])
    wheels = ackermann_angles(delta, p)
    assert np.all(np.abs(wheels[delta > 0, 0]) > np.abs(wheels[delta > 0, 1]))  # left inner
    assert np.allclose(bicycle_angle(wheels), delta)


@pytest.mark.parametrize("field,value", [("mass", -1.0), ("wheelbase", 0.0),
                                         ("max_steer", math.radians(95)),
                                         ("tyre_friction", float("nan")),
                                         ("min_accel", 1.0), ("wheelbase", 10.0)])
def test_invalid_params_name_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        VehicleParams(**{field: value})


# --- physics perturbations (robustness studies) ------------------------------------------


def _perturbed(long_straight, **kw):
    from sim.vehicle import VehiclePerturbation

    pert = VehiclePerturbation(**kw)
    car = VEHICLE_CLASSES["car"]
    return World(long_straight, ["car"], WorldConfig(markings=False), params=[pert.built(car)],
                 controller_params=[car]), pert


def test_lower_friction_gives_a_larger_radius_at_the_same_steer_and_speed(long_straight):
    delta, speed = 0.12, 11.0  # kinematic path: 0.87 g lateral, within mu = 1, not 0.5
    radii = []
    for mu in (1.0, 0.5):
        world, _ = _perturbed(long_straight, friction=mu)
        assert world.params[0].tyre_friction == pytest.approx(mu)
        rear, speeds = _steady_circle(world, delta, speed)
        radii.append(_circle_radius(rear))
        assert speeds.mean() ** 2 / radii[-1] < 1.15 * mu * 9.81  # grip-limited
    assert radii[1] > 1.3 * radii[0]


def test_a_heavier_body_with_the_nominal_controller_accelerates_less(long_straight):
    gains = []
    for m in (1.0, 1.5):
        world, _ = _perturbed(long_straight, mass=m)
        world.reset([Spawn(lane=0, s=20.0, speed=2.0)])
        v0 = world.state().speed[0]
        for _ in range(20):  # 1 s at 2 m/s^2
            world.step(np.array([[0.0, 2.0]]))
        gains.append(world.state().speed[0] - v0)
    assert gains[1] < 0.9 * gains[0]


def test_actuator_delay_and_steering_bias(long_straight):
    """A 0.25 s delay: the yaw-rate response to a steering step starts 5 control steps later;
    a 0.02 rad steering bias turns a car commanded straight, to the bias's side."""
    from sim.vehicle import ActuatorFault

    def yaw_rates(**kw):
        world, pert = _perturbed(long_straight, **kw)
        fault = ActuatorFault(pert, world.config.dt_ctrl)
        world.reset([Spawn(lane=0, s=20.0, speed=8.0)])
        out, yaw = [], world.state().yaw[0]
        for k in range(40):
            cmd = fault([0.1 if k >= 10 else 0.0, 0.0])
            world.step(cmd[None])
            y = world.state().yaw[0]
            out.append((y - yaw) / world.config.dt_ctrl)
            yaw = y
        return np.array(out)

    base, late = yaw_rates(), yaw_rates(delay=0.25)
    onset = lambda r: int(np.argmax(np.abs(r) > 0.02))  # noqa: E731
    assert onset(late) - onset(base) == 5
    biased = yaw_rates(steer_bias=0.02)
    assert biased[5] > 0.01 and abs(base[5]) < 1e-3
    with pytest.raises(ValueError, match="delay"):
        ActuatorFault(pert := _perturbed(long_straight, delay=0.03)[1], 0.05)
    assert pert.delay == 0.03
