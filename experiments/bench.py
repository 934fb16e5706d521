"""Benchmarks. Each prints its figures beside a reference measured in the same run.

``fump bench sim``: vehicle-steps per second and real-time factor of the World (control
update + state read-out + physics) for 1, 8, 16 and 32 vehicles, against bare ``mj_step``
calls on the same model from the same state with no project code in between.
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from sim.roads import MapConfig, build_map
from sim.world import World, WorldConfig, sample_spawns


def _timed(fn, control_steps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(control_steps):
        fn()
    return time.perf_counter() - t0


def _bench_world(graph, cfg: WorldConfig, n: int, seconds: float) -> dict:
    classes = ["car"] * n
    world = World(graph, classes, cfg)
    spawns = sample_spawns(graph, classes, np.random.default_rng(n))
    cmd = np.tile([0.02, 0.3], (n, 1))
    m, d = world.model, world.data

    def project_step() -> None:
        world.step(cmd)
        world.state()

    def raw_step() -> None:
        mujoco.mj_step(m, d, nstep=cfg.substeps)

    # Calibrate the number of control steps, then alternate project and raw runs from the
    # same start state; keep the fastest of three of each (the least disturbed by noise).
    world.reset(spawns)
    world.step(cmd)
    held_ctrl = d.ctrl.copy()  # the actuator values the raw loop holds
    world.reset(spawns)
    k = max(int(seconds / 3 / max(_timed(project_step, 20) / 20, 1e-6)), 20)
    best_p = best_r = np.inf
    for _ in range(3):
        world.reset(spawns)
        best_p = min(best_p, _timed(project_step, k))
        world.reset(spawns)
        d.ctrl[:] = held_ctrl
        best_r = min(best_r, _timed(raw_step, k))
    sim_time, phys_steps = k * cfg.dt_ctrl, k * cfg.substeps
    return dict(vehicles=n, vehicle_steps_per_s=n * phys_steps / best_p,
                steps_per_s=phys_steps / best_p, rtf=sim_time / best_p,
                raw_rtf=sim_time / best_r, overhead=best_p / best_r - 1.0)


def bench_sim(seconds: float = 2.0, counts: tuple[int, ...] = (1, 8, 16, 32)) -> list[dict]:
    graph = build_map(MapConfig(family="straight", length=600.0, lanes_per_direction=2))
    return [_bench_world(graph, WorldConfig(), n, seconds) for n in counts]


def main(target: str, seconds: float = 2.0) -> int:
    if target == "sim":
        cfg = WorldConfig()
        print(f"World benchmark: dt_phys {cfg.dt_phys * 1e3:.0f} ms, control {1 / cfg.dt_ctrl:.0f}"
              f" Hz ({cfg.substeps} substeps per mj_step call), one thread")
        print("| vehicles | vehicle-steps/s | physics steps/s | x real time | raw mj_step x real "
              "time | project overhead vs raw |")
        print("|---|---|---|---|---|---|")
        for r in bench_sim(seconds):
            print(f"| {r['vehicles']} | {r['vehicle_steps_per_s']:,.0f} | {r['steps_per_s']:,.0f} |"
                  f" {r['rtf']:.1f} | {r['raw_rtf']:.1f} | {r['overhead'] * 100:+.1f} % |")
        print("targets: 16 vehicles >= 20x real time; overhead <= 25 %")
        return 0
    raise ValueError(f"unknown benchmark {target!r}")
