"""The tracking suite: reference manoeuvres driven in closed loop on the MuJoCo vehicle.

A tracker receives, at 2 Hz like a planner's output, the next 3 s of the reference as
poses at 0.5 s (the current pose included) and commands the vehicle at 20 Hz through the
low-level controller. Errors are measured at every control step against the dense
reference at the same time: lateral and heading error of the footprint centre, speed error.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mpc.reference import Reference
from mpc.tracking import Tracker, TrackerState
from sim.roads import MapConfig, build_map, chain
from sim.world import World, WorldConfig


@dataclass(frozen=True)
class Manoeuvre:
    """A dense reference: times (K,), poses (K, 3) and speeds (K,) at 0.05 s."""

    name: str
    times: np.ndarray
    poses: np.ndarray
    speeds: np.ndarray


def _along_path(name: str, pieces: list[tuple], speed_of_t, duration: float,
                dt: float = 0.05) -> Manoeuvre:
    """Drive a path of chain pieces with a speed profile v(t) from the origin heading +x."""
    pts, hs = chain((0.0, 0.0), 0.0, pieces, step=0.02)
    s_path = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    t = np.arange(0.0, duration + 1e-9, dt)
    v = np.array([speed_of_t(x) for x in t])
    s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * dt)])
    if s[-1] > s_path[-1]:
        raise ValueError(f"manoeuvre {name}: the speed profile runs past the path's end")
    poses = np.c_[np.interp(s, s_path, pts[:, 0]), np.interp(s, s_path, pts[:, 1]),
                  np.interp(s, s_path, body_yaw(pts, np.unwrap(hs)))]
    return Manoeuvre(name, t, poses, v)


REAR_TO_CENTRE = 1.4  # the car's rear axle to footprint centre [m]


def body_yaw(pts: np.ndarray, tangent: np.ndarray) -> np.ndarray:
    """Body heading of a car whose footprint centre follows the path: on a curve of
    curvature kappa the centre moves at the slip angle beta = asin(l_r kappa) to the body."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    kappa = np.gradient(tangent, s)
    kappa = np.convolve(kappa, np.ones(25) / 25, mode="same")  # numerical noise of the chain
    return tangent - np.arcsin(np.clip(REAR_TO_CENTRE * kappa, -0.99, 0.99))


def _ramp(points: list[tuple[float, float]]):
    """Piecewise-linear speed profile through (t, v) points."""
    ts, vs = zip(*points, strict=True)
    return lambda t: float(np.interp(t, ts, vs))


def _lane_change(speed: float = 15.0, width: float = 3.5, length: float = 60.0) -> Manoeuvre:
    dt, lead = 0.05, 30.0
    t = np.arange(0.0, (2 * lead + length + 30.0) / speed, dt)
    x = speed * t
    u = np.clip((x - lead) / length, 0.0, 1.0)
    y = width * (1 - np.cos(np.pi * u)) / 2
    dy = np.where((x > lead) & (x < lead + length),
                  width * np.pi / (2 * length) * np.sin(np.pi * u), 0.0)
    yaw = body_yaw(np.c_[x, y], np.arctan(dy))
    # Keep the speed along the path at `speed`: stretch time by the path length.
    ds = np.hypot(np.gradient(x), np.gradient(y))
    s = np.cumsum(ds) - ds[0]
    tt = s / speed
    return Manoeuvre("lane_change_15mps", tt, np.c_[x, y, yaw], np.full(len(t), speed))


def manoeuvres() -> list[Manoeuvre]:
    """The reference suite of the MPC issue."""
    out = [
        _along_path("straight_accel_brake", [("line", 600.0)],
                    _ramp([(0, 5), (2, 5), (7, 15), (11, 15), (15, 3), (18, 3)]), 18.0),
        _lane_change(),
        _along_path("circle_r20_8mps", [("line", 20.0), ("arc", 20.0, 2 * math.pi),
                                        ("line", 60.0)], lambda t: 8.0, 19.0),
        _along_path("s_curve_r30", [("line", 20.0), ("arc", 30.0, math.pi / 2),
                                    ("arc", 30.0, -math.pi / 2), ("line", 60.0)],
                    lambda t: 10.0, 12.0),
        _along_path("uturn_4mps", [("line", 12.0), ("arc", 7.0, math.pi), ("line", 30.0)],
                    lambda t: 4.0, 11.0),
        _along_path("stop_and_go", [("line", 400.0)],
                    _ramp([(0, 8), (1, 8), (5, 0), (7, 0), (12, 8), (14, 8), (18, 0),
                           (20, 0)]), 20.0),
    ]
    return out


@dataclass
class SuiteResult:
    name: str
    rms_lateral: float
    rms_heading: float
    rms_speed: float
    max_steer: float
    max_steer_rate: float
    max_accel: float
    min_accel: float
    fallbacks: int
    log: dict


def run_manoeuvre(world: World, tracker: Tracker, man: Manoeuvre, plan_dt: float = 0.5,
                  plan_horizon: float = 3.0, replan_every: float = 0.5) -> SuiteResult:
    """Closed loop on the first vehicle of ``world`` (the others, if any, are ignored)."""
    cfg = world.config
    x0 = man.poses[0]
    world.reset_to(x0[None, :2], np.array([x0[2]]), np.array([man.speeds[0]]))
    tracker.reset()
    steps = int(man.times[-1] / cfg.dt_ctrl) - 1
    ref = None
    lat, head, spd, steers, accels, cmds = [], [], [], [], [], []
    n_fallback = 0
    every = int(round(replan_every / cfg.dt_ctrl))
    for k in range(steps):
        t = k * cfg.dt_ctrl
        st = world.state()
        if k % every == 0:  # the "planner": the next 3 s of the reference at 0.5 s
            ts = t + plan_dt * np.arange(int(plan_horizon / plan_dt) + 1)
            ts = ts[ts <= man.times[-1]]
            if len(ts) >= 2:
                poses = np.c_[np.interp(ts, man.times, man.poses[:, 0]),
                              np.interp(ts, man.times, man.poses[:, 1]),
                              np.interp(ts, man.times, man.poses[:, 2])]
                ref = Reference(ts, poses)
        state = TrackerState(x=float(st.xy[0, 0]), y=float(st.xy[0, 1]), yaw=float(st.yaw[0]),
                             v=float(st.speed[0]), steer=float(st.steer[0]),
                             accel=float(st.accel_body[0, 0]))
        cmd, status = tracker.command(state, ref, t)
        n_fallback += not status.ok
        commands = np.zeros((world.n, 2))
        commands[0] = (cmd.steer, cmd.accel)
        world.step(commands)
        # Errors of the state after the step, against the dense reference at that time.
        st = world.state()
        tn = t + cfg.dt_ctrl
        rx, ry = np.interp(tn, man.times, man.poses[:, 0]), np.interp(tn, man.times,
                                                                      man.poses[:, 1])
        ryaw = np.interp(tn, man.times, man.poses[:, 2])
        e = st.xy[0] - (rx, ry)
        lat.append(-math.sin(ryaw) * e[0] + math.cos(ryaw) * e[1])
        head.append(math.atan2(math.sin(st.yaw[0] - ryaw), math.cos(st.yaw[0] - ryaw)))
        spd.append(st.speed[0] - np.interp(tn, man.times, man.speeds))
        steers.append(st.steer[0])
        accels.append(st.accel_body[0, 0])
        cmds.append((cmd.steer, cmd.accel))
    rms = lambda a: float(np.sqrt(np.mean(np.square(a))))  # noqa: E731
    steer_rate = np.abs(np.diff(steers)) / cfg.dt_ctrl
    cmds = np.array(cmds)
    return SuiteResult(man.name, rms(lat), rms(head), rms(spd),
                       float(np.max(np.abs(steers))), float(np.max(steer_rate)),
                       float(np.max(cmds[:, 1])), float(np.min(cmds[:, 1])), n_fallback,
                       dict(lateral=np.array(lat), heading=np.array(head), speed=np.array(spd),
                            commands=cmds))


def suite_world() -> World:
    """A single car on a plain plane (the suite's manoeuvres leave any road)."""
    graph = build_map(MapConfig(family="straight", length=100.0, lanes_per_direction=1))
    return World(graph, ["car"], WorldConfig(markings=False))


def run_suite(tracker: Tracker, world: World | None = None,
              names: list[str] | None = None) -> list[SuiteResult]:
    world = world or suite_world()
    return [run_manoeuvre(world, tracker, m) for m in manoeuvres()
            if names is None or m.name in names]
