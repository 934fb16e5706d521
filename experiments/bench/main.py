"""Benchmarks. Each prints its figures beside a reference measured in the same run.

``fump bench sim``: vehicle-steps per second and real-time factor of the World (control
update + state read-out + physics) for 1, 8, 16 and 32 vehicles, against bare ``mj_step``
calls on the same model from the same state with no project code in between.

``fump bench generate``: dataset generation (experts + physics + logging + labels + sample
building + shard writing) in simulated seconds per wall second, with 1 worker and with 2,
and the scaling ratio; against the bare physics of the same scenes (``mj_step`` alone).
"""

from __future__ import annotations

import time

import mujoco
import numpy as np

from experiments.kit.tables import header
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


def bench_mpc() -> None:
    """Per-step cost of the RTI MPC (N = 30) against IPOPT's warm-started NMPC, both driving
    the tracking suite in closed loop on MuJoCo, and the suite's errors of every tracker;
    the RTI MPC also with its linearisation on CasADi's virtual machine (the uncompiled
    reference, same numbers) and its step's ratio to OSQP's own solve time."""
    from dataclasses import replace

    from experiments.bench.tracking import manoeuvres, run_manoeuvre, suite_world
    from mpc.model import BicycleParams
    from mpc.tracking import MPCConfig, MPCTracker, NMPCTracker, PurePursuitTracker, StanleyTracker

    params, cfg = BicycleParams.load(), MPCConfig(horizon=30)
    world = suite_world()
    # IPOPT twice: at the tolerance the tests check the QP against (1e-8), and at OSQP's own
    # (cfg.eps), the fairer speed comparison.
    loose = f"NMPC (IPOPT, tol {cfg.eps:g})"
    vm = "MPC (OSQP, RTI, CasADi VM)"
    trackers = {"MPC (OSQP, RTI)": MPCTracker(params, cfg),
                vm: MPCTracker(params, replace(cfg, compiled=False)),
                "NMPC (IPOPT)": NMPCTracker(params, cfg),
                loose: NMPCTracker(params, cfg, {"ipopt.tol": cfg.eps}),
                "pure pursuit + PID": PurePursuitTracker(params),
                "Stanley + PID": StanleyTracker(params)}
    results, timings = {}, {}
    for name, tr in trackers.items():
        results[name], timings[name] = [], []
        for man in manoeuvres():
            results[name].append(run_manoeuvre(world, tr, man))
            timings[name] += [s for _, s in tr.log]  # the log is cleared at each reset
    print(f"Per control step at horizon {cfg.horizon} x {cfg.dt} s over the tracking suite "
          "(closed loop on MuJoCo, one thread):")
    print(*header("tracker", "steps", "median [ms]", "p99 [ms]", "solver alone median [ms]",
                  "iterations median"), sep="\n")
    med = {}
    for name in ("MPC (OSQP, RTI)", vm, "NMPC (IPOPT)", loose):
        st = timings[name]
        t = np.array([s.solve_time for s in st]) * 1e3
        sv = np.array([s.solver_time for s in st]) * 1e3
        it = np.array([s.iterations for s in st])
        med[name] = np.median(t)
        med[name + " solver"] = np.median(sv)
        print(f"| {name} | {len(t)} | {np.median(t):.3f} | {np.percentile(t, 99):.3f} | "
              f"{np.median(sv):.3f} | {np.median(it):.0f} |")
    rti = med["MPC (OSQP, RTI)"]
    print(f"ratio IPOPT / RTI-MPC (median): {med['NMPC (IPOPT)'] / rti:.1f}x at tol 1e-8, "
          f"{med[loose] / rti:.1f}x at tol {cfg.eps:g}")
    for name in ("MPC (OSQP, RTI)", vm):
        print(f"{name}: step / OSQP solve alone (median) {med[name] / med[name + ' solver']:.2f}x")
    print("targets: median <= 0.6 ms, p99 <= 2 ms, >= 8x faster than IPOPT, step <= 1.5x the "
          "solve alone\n")
    print("Tracking suite, RMS lateral [m] / heading [rad] / speed [m/s]:")
    names = [r.name for r in results["MPC (OSQP, RTI)"]]
    print(*header("manoeuvre", *trackers), sep="\n")
    for i, man in enumerate(names):
        cells = [f"{results[t][i].rms_lateral:.3f} / {results[t][i].rms_heading:.3f} / "
                 f"{results[t][i].rms_speed:.2f}" for t in trackers]
        print(f"| {man} | " + " | ".join(cells) + " |")
    means = [f"{np.mean([r.rms_lateral for r in results[t]]):.3f}" for t in trackers]
    print("| mean lateral | " + " | ".join(means) + " |")


def print_sim(seconds: float) -> None:
    """``fump bench sim``: World.step against raw mj_step, 1-32 vehicles."""
    cfg = WorldConfig()
    print(f"World benchmark: dt_phys {cfg.dt_phys * 1e3:.0f} ms, control {1 / cfg.dt_ctrl:.0f}"
          f" Hz ({cfg.substeps} substeps per mj_step call), one thread")
    print(*header("vehicles", "vehicle-steps/s", "physics steps/s", "x real time",
                  "raw mj_step x real time", "project overhead vs raw"), sep="\n")
    for r in bench_sim(seconds):
        print(f"| {r['vehicles']} | {r['vehicle_steps_per_s']:,.0f} | {r['steps_per_s']:,.0f} |"
              f" {r['rtf']:.1f} | {r['raw_rtf']:.1f} | {r['overhead'] * 100:+.1f} % |")
    print("targets: 16 vehicles >= 20x real time; overhead <= 25 %")


def bench_generate(scenes: int = 8, backend: str = "local") -> dict:
    """Generation throughput with 1 and 2 workers, and bare physics of the same scenes;
    ``backend="ray"`` also runs the Ray backend at 1 and 2 workers in the same run and
    prints its overhead over the local pool (the Ray start-up included: a local cluster is
    started once, before the timed runs)."""
    import os
    import tempfile
    from pathlib import Path

    from experiments.bench.closed import bare_physics_rtf
    from experiments.stages.generate import GenerateConfig, generate
    from sim.scenarios import sample_scenario, scene_seed

    cfg = GenerateConfig(scenes=scenes, scenes_per_shard=1, seed=12345)
    out: dict = {"scenes": scenes, "cores": os.cpu_count()}
    sim_s = scenes * cfg.scenario.duration
    out["raw_physics_rtf"] = bare_physics_rtf(
        [sample_scenario(cfg.scenario, scene_seed(cfg.seed, i)) for i in range(scenes)],
        cfg.scenario)
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            generate(cfg, Path(tmp), workers=workers, progress=False)
            wall = time.perf_counter() - t0
        out[f"rtf_{workers}"] = sim_s / wall
    out["rtf_per_worker_2"] = out["rtf_2"] / 2
    out["scaling"] = out["rtf_2"] / out["rtf_1"]
    if backend == "ray":
        import ray

        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        try:
            for workers in (1, 2):
                with tempfile.TemporaryDirectory() as tmp:
                    t0 = time.perf_counter()
                    generate(cfg, Path(tmp), workers=workers, progress=False, backend="ray")
                    out[f"ray_rtf_{workers}"] = sim_s / (time.perf_counter() - t0)
        finally:
            ray.shutdown()
    print(f"Generation benchmark: {scenes} scenes x {cfg.scenario.duration:.0f} s, "
          f"{os.cpu_count()} cores")
    print(*header("run", "simulated s per wall s", "per worker"), sep="\n")
    print(f"| bare physics (mj_step only, same scenes) | {out['raw_physics_rtf']:.1f} | - |")
    print(f"| generate, 1 worker | {out['rtf_1']:.1f} | {out['rtf_1']:.1f} |")
    print(f"| generate, 2 workers | {out['rtf_2']:.1f} | {out['rtf_per_worker_2']:.1f} |")
    if backend == "ray":
        for w in (1, 2):
            print(f"| generate on Ray, {w} worker(s) | {out[f'ray_rtf_{w}']:.1f} | - |  "
                  f"overhead over the local pool {out[f'rtf_{w}'] / out[f'ray_rtf_{w}'] - 1:+.0%}")
        print("target: <= 10 % overhead at 2 workers")
    print(f"scaling 2 workers / 1 worker: {out['scaling']:.2f}x; "
          f"generation / bare physics: {out['rtf_1'] / out['raw_physics_rtf']:.2f}")
    print("target: >= 15x real time per worker")
    return out


def run(target: str, seconds: float = 2.0, device: str | None = None,
        checkpoint: str | None = None, backend: str = "local") -> int:
    """``fump bench TARGET``: every benchmark, this module's and the others'."""
    if target == "env":
        from experiments.closedloop.env import bench_env

        bench_env(seconds=max(seconds, 1.0) * 5)
    elif target == "closed":
        from experiments.bench.closed import bench_closed

        bench_closed(per_worker=max(int(seconds), 1), checkpoint=checkpoint)
    elif target == "model":
        from experiments.bench import models as bench_models

        bench_models.main(calls=max(int(seconds * 100), 200), device=device or "cpu")
    elif target == "batching":
        from experiments.bench import batching as bench_batching

        bench_batching.main()
    elif target == "gpu":
        from experiments.bench import gpu as bench_gpu

        bench_gpu.main(device=device or "auto", seconds=seconds)
    elif target == "sim":
        print_sim(seconds)
    elif target == "mpc":
        bench_mpc()
    elif target == "generate":
        bench_generate(scenes=max(int(seconds * 4), 8), backend=backend)
    else:
        raise ValueError(f"unknown benchmark {target!r}")
    return 0
