"""System identification of the MPC's bicycle model from MuJoCo runs of the vehicle.

Excitations on a single car through the low-level controller (what the MPC commands):
- steady circles at several speeds and steering angles: the effective wheelbase from the
  yaw rate, r = v cos(beta) tan(delta) / L with beta = atan(l_r tan(delta) / L);
- acceleration steps: the first-order lag from commanded to realised acceleration, and the
  largest accelerations reached;
- a full-lock steering step: the steering rate and angle limits.
The fitted values and their fit quality are written to ``runs/sysid/{class}.json``; the MPC
reads ``mpc/params/{class}.json``, which only an explicit ``--out mpc/params/{class}.json``
replaces.
"""

from __future__ import annotations

import datetime
import json
import math
from pathlib import Path

import numpy as np
from scipy.optimize import minimize_scalar

from experiments.kit.config import write_json
from mpc.model import BicycleParams
from sim.roads import MapConfig, build_map
from sim.vehicle import VEHICLE_CLASSES, bicycle_yaw_rate, rear_to_centre
from sim.world import World, WorldConfig


def _world(cls: str) -> World:
    graph = build_map(MapConfig(family="straight", length=100.0, lanes_per_direction=1))
    return World(graph, [cls], WorldConfig(markings=False))


def _hold(world: World, steer: float, accel_fn, seconds: float) -> list:
    out = []
    for k in range(int(seconds / world.config.dt_ctrl)):
        st = world.state()
        world.step(np.array([[steer, accel_fn(st, k)]]))
        out.append(world.state())
    return out


def identify(cls: str = "car") -> dict:
    vp = VEHICLE_CLASSES[cls]
    world = _world(cls)
    lr = rear_to_centre(vp.wheelbase)
    # 1. Steady circles: (v, delta, yaw rate).
    samples = []
    for v in (4.0, 8.0, 12.0):
        for delta in (-0.2, -0.05, 0.05, 0.1, 0.2, 0.3):
            if v**2 * math.tan(abs(delta)) / vp.wheelbase > 4.0:
                continue  # stay well inside the friction limit
            world.reset_to(np.zeros((1, 2)), np.zeros(1), np.array([v]))
            log = _hold(world, delta, lambda st, k, v=v: 2.0 * (v - st.speed[0]), 8.0)
            tail = log[len(log) // 2:]
            samples.append((np.mean([s.speed[0] for s in tail]),
                            np.mean([s.steer[0] for s in tail]),
                            np.mean([s.yaw_rate[0] for s in tail])))
    S = np.array(samples)

    def yaw_rate(L, v, d):
        return bicycle_yaw_rate(v, d, L, lr)[1]

    fit = minimize_scalar(lambda L: np.sum((yaw_rate(L, S[:, 0], S[:, 1]) - S[:, 2]) ** 2),
                          bounds=(0.5 * vp.wheelbase, 1.5 * vp.wheelbase), method="bounded")
    L = float(fit.x)
    rel = (yaw_rate(L, S[:, 0], S[:, 1]) - S[:, 2]) / np.abs(S[:, 2])

    # 2. Acceleration steps from a steady speed: fit a_meas = a_cmd (1 - exp(-t / tau)).
    dt = world.config.dt_ctrl
    steps, reached = [], []
    for v0, a in ((10.0, 1.0), (10.0, 2.0), (5.0, vp.max_accel), (20.0, -2.0), (20.0, -4.0),
                  (25.0, vp.min_accel)):
        world.reset_to(np.zeros((1, 2)), np.zeros(1), np.array([v0]))
        log = _hold(world, 0.0, lambda st, k, a=a: a, 1.5)
        acc = np.array([s.accel_body[0, 0] for s in log])
        steps.append((a, acc))
        reached.append(float(acc[10:].mean()))
    # The realised acceleration is a finite difference over one control period, i.e. the
    # mean over [t - dt, t]: compare the model's mean over the same interval.
    t_end = dt * np.arange(1, 31)

    def step_error(tau):
        err = 0.0
        for a, acc in steps:
            mean_resp = a * (1 - tau / dt * (np.exp(-(t_end - dt) / tau) - np.exp(-t_end / tau)))
            err += np.sum((mean_resp - acc[:30]) ** 2)
        return err

    # The lag cannot be resolved below one control period (the measurement's resolution);
    # that is also the floor that keeps RK4 at the MPC's 0.1 s step stable.
    tau_fit = minimize_scalar(step_error, bounds=(dt, 0.5), method="bounded")
    tau = float(tau_fit.x)
    rms_tau = math.sqrt(step_error(tau) / (30 * len(steps)))

    # 3. Full-lock steering step at low speed.
    world.reset_to(np.zeros((1, 2)), np.zeros(1), np.array([4.0]))
    log = _hold(world, 10.0, lambda st, k: 0.0, 2.0)
    steer = np.array([s.steer[0] for s in log])
    rate = float(np.percentile(np.abs(np.diff(steer)) / dt, 95))

    params = BicycleParams(wheelbase=L, rear_to_ref=lr, accel_lag=tau,
                           max_steer=float(steer.max()), max_steer_rate=rate,
                           max_accel=min(vp.max_accel, max(reached)),
                           min_accel=max(vp.min_accel, min(reached)),
                           mass=vp.mass, yaw_inertia=vp.mass / 12 * (vp.length**2 + vp.width**2))
    return {
        "vehicle_class": cls,
        "params": params.to_dict(),
        "fit": {
            "wheelbase": {"value": L, "geometric": vp.wheelbase, "circles": len(S),
                          "rms_relative_yaw_rate_residual": float(np.sqrt(np.mean(rel**2)))},
            "accel_lag": {"value": tau, "rms_residual_mps2": rms_tau, "steps": len(steps),
                          "lower_bound": dt},
            "accel_reached": reached,
            "steer": {"max": float(steer.max()), "rate_p95": rate,
                      "commanded_limit": vp.max_steer, "rate_limit": vp.max_steer_rate},
        },
        "generated": datetime.date.today().isoformat(),
        "command": f"fump sysid --vehicle {cls}",
    }


def default_out(vehicle: str) -> Path:
    """Where ``fump sysid`` writes without ``--out``: a run folder, never the package."""
    return Path("runs") / "sysid" / f"{vehicle}.json"


def main(vehicle: str = "car", out: Path | None = None) -> dict:
    out = Path(out) if out else default_out(vehicle)
    if out.is_dir():
        raise ValueError(f"--out {out} is a folder; sysid writes one JSON file")
    result = identify(vehicle)
    write_json(out, result)
    return result


def summary_text(res: dict, out: Path, vehicle: str) -> str:
    return (json.dumps(res["fit"], indent=2) + f"\nwrote {out} (the MPC reads "
            f"mpc/params/{vehicle}.json: pass it as --out to replace it)")
