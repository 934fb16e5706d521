"""The MuJoCo wheeled vehicle: parameters, MjSpec builder and the low-level controller.

Geometry (body frame, ISO 8855: x forward, y left, z up). The body origin is the centre of
the footprint at wheel-centre height; the axles sit at x = +wheelbase/2 (front, steered) and
x = -wheelbase/2 (rear, driven). The bicycle model of mpc/ refers to the rear axle.

Wheel geometry was chosen by measurement (``tests/test_vehicle.py`` and ``fump bench sim``):
spheres give one contact each and, under MuJoCo's pyramidal friction cone, almost no tyre slip
below the friction limit, so steady cornering follows the kinematic bicycle L / tan(delta) to
well under 1 % (measured 0.0-0.3 % at 5 m/s, delta 0.1-0.35 rad) while costing about half of
a cylinder's two contacts (9,400 vs 4,875 steps/s for 10 cars at 5 ms, `fump bench sim`
on the 2-core machine). Above
v^2 / R = mu * g the contact saturates and the car slides wide, which the tests show.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import mujoco
import numpy as np

# Collision bits: wheels touch only the ground; chassis touch each other and the ground.
GROUND_BITS = 1
WHEEL_CONTYPE, WHEEL_CONAFFINITY = 2, 1
CHASSIS_CONTYPE, CHASSIS_CONAFFINITY = 4, 4 | 1

WHEEL_NAMES = ("fl", "fr", "rl", "rr")
KNUCKLE_MASS = 1.0  # steering knuckle [kg], part of VehicleParams.mass


@dataclass(frozen=True)
class VehicleParams:
    """Physical parameters of one vehicle class (SI units, angles in rad)."""

    length: float = 4.6
    """Body length [m] (collision box and the sample's agent_size)."""
    width: float = 1.85
    """Body width [m]."""
    height: float = 1.45
    """Body height [m]."""
    mass: float = 1500.0
    """Total mass including wheels [kg]."""
    wheelbase: float = 2.8
    """Distance between the axles [m]."""
    track: float = 1.6
    """Distance between left and right wheel centres [m]."""
    wheel_radius: float = 0.33
    """Wheel radius [m]."""
    wheel_mass: float = 20.0
    """Mass of one wheel [kg]."""
    cg_height: float = 0.55
    """Height of the centre of mass above the ground [m]."""
    max_steer: float = 0.6
    """Bicycle-equivalent steering angle limit [rad] (each wheel's limit follows by Ackermann)."""
    max_steer_rate: float = 0.7
    """Bicycle-equivalent steering rate limit [rad/s]."""
    max_drive_torque: float = 1800.0
    """Drive torque limit per driven (rear) wheel [N m]."""
    max_brake_torque: float = 2500.0
    """Brake torque limit per wheel [N m]."""
    max_accel: float = 3.0
    """Longitudinal acceleration command limit [m/s^2]."""
    min_accel: float = -8.0
    """Longitudinal deceleration command limit [m/s^2] (negative)."""
    tyre_friction: float = 1.0
    """Tyre-road sliding friction coefficient mu [-]."""

    def __post_init__(self) -> None:
        positive = ("length", "width", "height", "mass", "wheelbase", "track", "wheel_radius",
                    "wheel_mass", "cg_height", "max_steer", "max_steer_rate",
                    "max_drive_torque", "max_brake_torque", "max_accel", "tyre_friction")
        for f in fields(self):
            value = getattr(self, f.name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"VehicleParams.{f.name} must be a finite number, got {value!r}")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"VehicleParams.{name} must be > 0, got {getattr(self, name)}")
        if self.min_accel >= 0:
            raise ValueError(f"VehicleParams.min_accel must be < 0, got {self.min_accel}")
        if self.max_steer >= math.pi / 2:
            raise ValueError(f"VehicleParams.max_steer must be below 90 deg (pi/2 rad), "
                             f"got {self.max_steer}")
        if self.wheelbase >= self.length:
            raise ValueError(f"VehicleParams.wheelbase must be shorter than length "
                             f"({self.length}), got {self.wheelbase}")
        if self.track >= self.width:
            raise ValueError(f"VehicleParams.track must be narrower than width ({self.width}), "
                             f"got {self.track}")
        if 4 * self.wheel_mass >= self.mass:
            raise ValueError(f"VehicleParams.wheel_mass must leave mass for the chassis "
                             f"(4 x {self.wheel_mass} >= {self.mass})")
        if self.wheel_radius >= self.height / 2:
            raise ValueError(f"VehicleParams.wheel_radius must be below height / 2, "
                             f"got {self.wheel_radius}")
        if self.cg_height <= self.wheel_radius * 0.5 or self.cg_height >= self.height:
            raise ValueError(f"VehicleParams.cg_height must lie between wheel_radius / 2 and "
                             f"height, got {self.cg_height}")
        # Ackermann: the inner wheel angle must stay below 90 deg at full lock.
        if math.tan(self.max_steer) * self.track / 2 >= self.wheelbase * 0.95:
            raise ValueError("VehicleParams.max_steer too large for this wheelbase and track: "
                             "the inner wheel would pass 90 deg")

    @property
    def wheel_inertia(self) -> float:
        """Spin inertia of one wheel [kg m^2] (solid sphere, as simulated)."""
        return 0.4 * self.wheel_mass * self.wheel_radius**2

    @property
    def effective_mass(self) -> float:
        """Mass felt by a longitudinal force, wheel spin inertia included [kg]."""
        return self.mass + 4 * self.wheel_inertia / self.wheel_radius**2

    @property
    def max_wheel_steer(self) -> float:
        """Inner-wheel angle at full bicycle lock [rad]: the servo's range."""
        return float(np.max(np.abs(ackermann_angles(np.array([self.max_steer]), self))))


VEHICLE_CLASSES: dict[str, VehicleParams] = {
    "car": VehicleParams(),
    "van": VehicleParams(length=5.4, width=2.05, height=2.3, mass=2600.0, wheelbase=3.4,
                         track=1.75, wheel_radius=0.36, wheel_mass=25.0, cg_height=0.85,
                         max_steer=0.55, max_drive_torque=2600.0, max_brake_torque=3500.0,
                         max_accel=2.5),
    "truck": VehicleParams(length=8.5, width=2.45, height=3.2, mass=9000.0, wheelbase=5.0,
                           track=2.0, wheel_radius=0.5, wheel_mass=80.0, cg_height=1.2,
                           max_steer=0.5, max_steer_rate=0.5, max_drive_torque=9000.0,
                           max_brake_torque=14000.0, max_accel=1.5, min_accel=-6.0),
}
"""Vehicle classes from the same builder; the index in this dict is the sample's class id."""
CLASS_IDS = {name: i for i, name in enumerate(VEHICLE_CLASSES)}
CLASS_NAMES = tuple(VEHICLE_CLASSES)
"""Class names by id (the samples' ``agent_class``)."""


@dataclass(frozen=True)
class VehiclePerturbation:
    """A vehicle that is not what its controllers and planners assume (robustness studies).
    Identity by default."""

    friction: float = 1.0
    """Tyre-road friction is this times the class's (VehicleParams.tyre_friction) [-]."""
    mass: float = 1.0
    """The body is this times heavier; its low-level controller keeps the nominal mass [-]."""
    delay: float = 0.0
    """Commands reach the actuators this late [s] (a multiple of the control period)."""
    steer_bias: float = 0.0
    """Added to every steering command [rad] (a miscalibrated steering angle sensor)."""

    def __post_init__(self) -> None:
        for name in ("friction", "mass"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"VehiclePerturbation.{name} must be > 0, got {v!r}")
        if not (math.isfinite(self.delay) and self.delay >= 0):
            raise ValueError(f"VehiclePerturbation.delay must be >= 0 s, got {self.delay!r}")
        if not (math.isfinite(self.steer_bias) and abs(self.steer_bias) < 0.3):
            raise ValueError(f"VehiclePerturbation.steer_bias must be within +-0.3 rad, got "
                             f"{self.steer_bias!r}")

    @property
    def clean(self) -> bool:
        return self == VehiclePerturbation()

    def built(self, p: VehicleParams) -> VehicleParams:
        """The parameters the perturbed vehicle is built with."""
        from dataclasses import replace

        return replace(p, tyre_friction=p.tyre_friction * self.friction, mass=p.mass * self.mass,
                       wheel_mass=p.wheel_mass * self.mass)


class ActuatorFault:
    """The command path of one perturbed vehicle: steering bias, then the delay line."""

    def __init__(self, perturbation: VehiclePerturbation, dt_ctrl: float):
        steps = perturbation.delay / dt_ctrl
        if abs(steps - round(steps)) > 1e-9:
            raise ValueError(f"VehiclePerturbation.delay ({perturbation.delay} s) must be a "
                             f"multiple of the control period ({dt_ctrl} s)")
        self.steps, self.bias = int(round(steps)), perturbation.steer_bias
        self._queue: list[np.ndarray] = []

    def __call__(self, command) -> np.ndarray:
        """(steer, accel) as commanded -> as the actuators get it this control step."""
        cmd = np.array(command, dtype=float)
        cmd[0] += self.bias
        if self.steps == 0:
            return cmd
        if not self._queue:  # before the first command: the actuators hold the first one
            self._queue = [cmd.copy() for _ in range(self.steps)]
        self._queue.append(cmd)
        return self._queue.pop(0)


def rear_to_centre(wheelbase):
    """Rear axle to footprint centre [m] (float or array): the axles sit at +-wheelbase / 2
    (module docstring), so this is the kinematic bicycle's lever arm l_r about the centre."""
    return wheelbase / 2


def bicycle_yaw_rate(v, steer, wheelbase, lr=None):
    """Slip angle beta = atan(l_r / L tan(steer)) of the footprint centre and the yaw rate
    v cos(beta) tan(steer) / L of the kinematic bicycle (arrays broadcast; ``lr`` defaults
    to :func:`rear_to_centre`). Returns (beta, yaw rate)."""
    lr = rear_to_centre(wheelbase) if lr is None else lr
    beta = np.arctan(lr / wheelbase * np.tan(steer))
    return beta, v * np.cos(beta) * np.tan(steer) / wheelbase


def bicycle_step(xy: np.ndarray, yaw: np.ndarray, v: np.ndarray, steer: np.ndarray,
                 accel: np.ndarray, dt: float, wheelbase: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One explicit Euler step of the kinematic bicycle about the footprint centre, for N
    vehicles: xy (N, 2), yaw, v, steer, accel, wheelbase (N,). The speed stays >= 0."""
    # The heading turns by the yaw "rate" of the distance travelled, dt v.
    beta, turn = bicycle_yaw_rate(dt * v, steer, wheelbase)
    xy = xy + dt * v[:, None] * np.stack([np.cos(yaw + beta), np.sin(yaw + beta)], 1)
    return xy, yaw + turn, np.maximum(v + dt * accel, 0.0)


def ackermann_angles(delta: np.ndarray, params: VehicleParams) -> np.ndarray:
    """Left and right front-wheel angles (..., 2) for bicycle steering angles delta [rad]."""
    t = np.tan(delta)
    half = params.track / 2
    left = np.arctan(params.wheelbase * t / (params.wheelbase - half * t))
    right = np.arctan(params.wheelbase * t / (params.wheelbase + half * t))
    return np.stack([left, right], axis=-1)


def bicycle_angle(wheel_angles: np.ndarray) -> np.ndarray:
    """Bicycle-equivalent angle from (..., 2) left/right wheel angles: cot is the mean."""
    tl, tr = np.tan(wheel_angles[..., 0]), np.tan(wheel_angles[..., 1])
    den = tl + tr
    safe = np.abs(den) > 1e-9
    return np.where(safe, np.arctan(2 * tl * tr / np.where(safe, den, 1.0)), 0.0)


def add_vehicle(spec: mujoco.MjSpec, name: str, params: VehicleParams,
                rgba: tuple[float, float, float, float] = (0.2, 0.4, 0.8, 1.0)) -> None:
    """Add one vehicle (bodies, joints, actuators) named ``name`` to ``spec``'s world body.

    Names created: ``{name}`` (chassis body, free joint ``{name}_free``), ``{name}_steer_{fl,fr}``
    (steering hinges and intvelocity servos), ``{name}_spin_{wheel}`` (spin hinges),
    ``{name}_drive_{rl,rr}`` (torque motors) and ``{name}_brake_{wheel}`` (damper brakes).
    """
    p = params
    body = spec.worldbody.add_body(name=name, pos=[0, 0, p.wheel_radius])
    body.add_freejoint(name=f"{name}_free")
    chassis_mass = p.mass - 4 * p.wheel_mass - 2 * KNUCKLE_MASS
    body.explicitinertial = True
    body.mass = chassis_mass
    body.ipos = [0, 0, p.cg_height - p.wheel_radius]
    # Solid box of the body's dimensions, the usual first guess for a car's inertia.
    body.inertia = [chassis_mass / 12 * (p.width**2 + p.height**2),
                    chassis_mass / 12 * (p.length**2 + p.height**2),
                    chassis_mass / 12 * (p.length**2 + p.width**2)]
    clearance = 0.5 * p.wheel_radius
    box_half_h = (p.height - clearance) / 2
    body.add_geom(name=f"{name}_chassis", type=mujoco.mjtGeom.mjGEOM_BOX,
                  size=[p.length / 2, p.width / 2, box_half_h],
                  pos=[0, 0, clearance + box_half_h - p.wheel_radius], rgba=list(rgba),
                  contype=CHASSIS_CONTYPE, conaffinity=CHASSIS_CONAFFINITY, condim=3,
                  friction=[0.5, 0.005, 0.0001])

    wheel_pos = {"fl": (p.wheelbase / 2, p.track / 2), "fr": (p.wheelbase / 2, -p.track / 2),
                 "rl": (-p.wheelbase / 2, p.track / 2), "rr": (-p.wheelbase / 2, -p.track / 2)}
    inertia = p.wheel_inertia
    for w in WHEEL_NAMES:
        x, y = wheel_pos[w]
        parent = body
        if w in ("fl", "fr"):
            # The steering knuckle: a light body on a vertical hinge carrying the wheel.
            parent = body.add_body(name=f"{name}_knuckle_{w}", pos=[x, y, 0])
            parent.explicitinertial = True
            parent.ipos = [0.0, 0.0, 0.0]  # MjSpec does not default this to the body origin
            parent.mass = KNUCKLE_MASS
            parent.inertia = [0.05, 0.05, 0.05]
            parent.add_joint(name=f"{name}_steer_{w}", type=mujoco.mjtJoint.mjJNT_HINGE,
                             axis=[0, 0, 1], range=[-p.max_wheel_steer, p.max_wheel_steer],
                             limited=mujoco.mjtLimited.mjLIMITED_TRUE, damping=5.0,
                             armature=0.5)
            x = y = 0.0
        wheel = parent.add_body(name=f"{name}_wheel_{w}", pos=[x, y, 0])
        wheel.explicitinertial = True
        wheel.ipos = [0.0, 0.0, 0.0]
        wheel.mass = p.wheel_mass
        wheel.inertia = [inertia, inertia, inertia]
        wheel.add_joint(name=f"{name}_spin_{w}", type=mujoco.mjtJoint.mjJNT_HINGE,
                        axis=[0, 1, 0], damping=0.0, armature=0.01)
        wheel.add_geom(name=f"{name}_tyre_{w}", type=mujoco.mjtGeom.mjGEOM_SPHERE,
                       size=[p.wheel_radius, 0, 0], rgba=[0.1, 0.1, 0.1, 1],
                       contype=WHEEL_CONTYPE, conaffinity=WHEEL_CONAFFINITY, condim=3,
                       friction=[p.tyre_friction, 0.0, 0.0])

    # Steering: the servo integrates a rate command (native rate limit, ctrlrange) into a
    # target angle (native angle limit, actrange) and tracks it with a stiff PD.
    for w in ("fl", "fr"):
        act = spec.add_actuator(name=f"{name}_steer_{w}", target=f"{name}_steer_{w}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_intvelocity(kp=3000.0, dampratio=1.0)
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-2.0 * p.max_steer_rate, 2.0 * p.max_steer_rate]
        act.actlimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.actrange = [-p.max_wheel_steer, p.max_wheel_steer]
    for w in ("rl", "rr"):
        act = spec.add_actuator(name=f"{name}_drive_{w}", target=f"{name}_spin_{w}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_motor()
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [-p.max_drive_torque, p.max_drive_torque]
    for w in WHEEL_NAMES:
        # A damper brake (torque = -kv * ctrl * omega, ctrl in [0, 1]) never reverses the
        # wheel, so it stops the car without per-physics-step logic. kv gives the full brake
        # torque at 1 m/s of wheel speed.
        act = spec.add_actuator(name=f"{name}_brake_{w}", target=f"{name}_spin_{w}",
                                trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_damper(kv=brake_kv(p))
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.ctrlrange = [0.0, 1.0]


def brake_kv(params: VehicleParams) -> float:
    """Damper gain of one brake [N m s/rad]: full brake torque at 1 m/s wheel speed."""
    return params.max_brake_torque * params.wheel_radius / 1.0


@dataclass(frozen=True)
class ControllerGains:
    """Gains of the low-level controller."""

    speed_kp: float = 2.0
    """Speed feedback [1/s]: force += m_eff * speed_kp * (v_ref - v)."""
    max_speed_error: float = 1.0
    """Anti-windup: the integrated reference speed stays within this of the measured [m/s]."""
    hold_speed: float = 0.3
    """Below this speed, with a non-positive reference, all brakes are applied fully [m/s]."""


class LowLevelController:
    """Turns ``(steer, accel)`` commands of N vehicles into MuJoCo actuator values.

    Vectorised over vehicles. The command is held over one control period ``dt``; the steering
    angle moves toward its target at most at the rate limit, the drive/brake split uses a
    feed-forward force ``m_eff * accel`` plus feedback on a reference speed integrated from the
    commanded acceleration (so the car reaches the commanded acceleration despite tyre and
    driveline losses).
    """

    def __init__(self, params: list[VehicleParams], dt: float,
                 gains: ControllerGains = ControllerGains()) -> None:
        if dt <= 0:
            raise ValueError(f"LowLevelController.dt must be > 0, got {dt}")
        self.dt = dt
        self.gains = gains
        self.n = len(params)
        arr = lambda name: np.array([getattr(p, name) for p in params], dtype=float)  # noqa: E731
        self.wheelbase, self.half_track = arr("wheelbase"), arr("track") / 2
        self.radius = arr("wheel_radius")
        self.m_eff = np.array([p.effective_mass for p in params])
        self.max_steer, self.max_rate = arr("max_steer"), arr("max_steer_rate")
        self.max_drive, self.max_brake = arr("max_drive_torque"), arr("max_brake_torque")
        self.a_min, self.a_max = arr("min_accel"), arr("max_accel")
        self.brake_kv = np.array([brake_kv(p) for p in params])
        self.v_ref = np.zeros(self.n)
        self.delta = np.zeros(self.n)  # bicycle steering target after the rate limit

    def reset(self, speed: np.ndarray, steer: np.ndarray | None = None) -> None:
        self.v_ref = np.asarray(speed, dtype=float).copy()
        self.delta = np.zeros(self.n) if steer is None else np.asarray(steer, float).copy()

    def wheel_targets(self, delta: np.ndarray) -> np.ndarray:
        """(N, 2) Ackermann left/right wheel angles for bicycle angles delta (N,)."""
        t = np.tan(delta)
        left = np.arctan(self.wheelbase * t / (self.wheelbase - self.half_track * t))
        right = np.arctan(self.wheelbase * t / (self.wheelbase + self.half_track * t))
        return np.stack([left, right], axis=1)

    def compute(self, commands: np.ndarray, speed: np.ndarray, steer_act: np.ndarray,
                wheel_omega: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Actuator values for one control period.

        Args:
            commands: (N, 2) bicycle steering angle [rad] and longitudinal accel [m/s^2].
            speed: (N,) forward speed [m/s].
            steer_act: (N, 2) current servo target angles of the front wheels [rad].
            wheel_omega: (N, 4) wheel spin rates fl, fr, rl, rr [rad/s].

        Returns:
            steer_rate (N, 2) [rad/s], drive (N, 2) [N m], brake (N, 4) in [0, 1].
        """
        commands = np.asarray(commands, dtype=float)
        if commands.shape != (self.n, 2):
            raise ValueError(f"commands must have shape ({self.n}, 2), got {commands.shape}")
        if not np.all(np.isfinite(commands)):
            bad = np.flatnonzero(~np.all(np.isfinite(commands), axis=1))
            raise ValueError(f"commands of vehicles {bad.tolist()} are not finite")
        g = self.gains
        steer = np.clip(commands[:, 0], -self.max_steer, self.max_steer)
        step = np.clip(steer - self.delta, -self.max_rate * self.dt, self.max_rate * self.dt)
        self.delta = self.delta + step
        steer_rate = (self.wheel_targets(self.delta) - steer_act) / self.dt

        accel = np.clip(commands[:, 1], self.a_min, self.a_max)
        self.v_ref = np.maximum(self.v_ref + accel * self.dt, 0.0)
        self.v_ref = np.clip(self.v_ref, speed - g.max_speed_error, speed + g.max_speed_error)
        force = self.m_eff * (accel + g.speed_kp * (self.v_ref - speed))
        drive_each = np.clip(force * self.radius / 2, 0.0, self.max_drive)
        drive = np.repeat(drive_each[:, None], 2, axis=1)
        brake_torque = np.clip(-force * self.radius / 4, 0.0, self.max_brake)
        brake = brake_torque[:, None] / (self.brake_kv[:, None] * np.maximum(
            np.abs(wheel_omega), 1e-3))
        hold = (self.v_ref <= 0.0) & (speed < g.hold_speed)
        brake[hold] = 1.0
        return steer_rate, drive, np.clip(brake, 0.0, 1.0)
