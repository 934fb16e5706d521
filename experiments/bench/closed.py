"""``fump bench closed``: closed-loop throughput with FUMP + MPC.

Simulated seconds per wall second of whole episodes (reference run, observation building,
FUMP at 2 Hz, the RTI MPC at 20 Hz, expert traffic, physics, scoring) with one worker and
with two, the share of time in each part, and -- measured in the same run on the same
scenes -- bare ``mj_step`` physics as the reference ratio. Once more with one worker and the
reference runs read from the store (experiments.closedloop.cache, filled beforehand in a
temporary folder), as every command after the first that drives a scene reads them, and once
with those scenes driven in one lock-step batch besides (``eval-closed --batch-scenes``).
FUMP is the default-size model (the checkpoint given, else untrained weights: the cost is
the same).
"""

from __future__ import annotations

import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import mujoco
import numpy as np

from experiments.closedloop.cache import ReferenceCache
from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop, run_closed_loop_batch
from experiments.kit.tables import header
from sim.scenarios import graph_for, sample_scenario
from sim.world import World

FAMILIES = ("cruise", "intersection_left", "roundabout", "merge")


def _planner(checkpoint: str | None):
    import torch

    from models.fump import ModelConfig, build
    from planners.learned import LearnedPlanner

    torch.set_num_threads(1)
    if checkpoint:
        return LearnedPlanner(checkpoint)
    torch.manual_seed(0)
    return LearnedPlanner(build(ModelConfig(variant="fump")))


def _episodes(args: tuple[list[tuple[str, int]], str | None, str | None]
              ) -> tuple[float, dict, float]:
    """Drive the scenes: (simulated s, time per part, wall s). ``store``: where the
    reference runs are read from (None: each is run, timed as ``reference``)."""
    scenes, checkpoint, store = args
    cfg = ClosedLoopConfig()
    planner = _planner(checkpoint)
    refs = ReferenceCache(None if store is None else Path(store))
    timings: dict[str, float] = {"reference": 0.0}
    sim = 0.0
    t0 = time.perf_counter()
    for fam, seed in scenes:
        scn = sample_scenario(cfg.scenario, seed, fam)
        t1 = time.perf_counter()
        ref = refs.reference(scn, cfg.scenario)
        timings["reference"] += time.perf_counter() - t1
        r = run_closed_loop(scn, planner, cfg, reference=ref)
        for k, v in r.timings.items():
            timings[k] = timings.get(k, 0.0) + v
        sim += cfg.scenario.duration
    return sim, timings, time.perf_counter() - t0


def bare_physics_rtf(scenes: list, cfg) -> float:
    """Simulated seconds per wall second of bare ``mj_step`` calls over the scenes
    (sim.scenarios.Scenario, from their spawns, actuators at rest): the reference the
    generation and closed-loop benchmarks are read against."""
    wall = 0.0
    for scn in scenes:
        world = World(graph_for(scn.map), scn.classes, cfg.world)
        world.reset(scn.spawns)
        m, d = world.model, world.data
        t0 = time.perf_counter()
        for _ in range(int(round(cfg.duration / cfg.world.dt_ctrl))):
            mujoco.mj_step(m, d, nstep=cfg.world.substeps)
        wall += time.perf_counter() - t0
    return len(scenes) * cfg.duration / wall


def bench_closed(per_worker: int = 2, checkpoint: str | None = None) -> dict:
    scenes = [(FAMILIES[i % len(FAMILIES)], 100 + i) for i in range(2 * per_worker)]
    cfg = ClosedLoopConfig()
    bare = [sample_scenario(cfg.scenario, seed, fam) for fam, seed in scenes[:per_worker]]
    raw_first = bare_physics_rtf(bare, cfg.scenario)
    sim, timings, wall = _episodes((scenes[:per_worker], checkpoint, None))
    sim_s = timings.pop("simulated")
    inside = sum(timings.values())
    with ProcessPoolExecutor(2) as pool:
        t0 = time.perf_counter()
        parts = list(pool.map(_episodes, [(scenes[:per_worker], checkpoint, None),
                                          (scenes[per_worker:], checkpoint, None)]))
        wall2 = time.perf_counter() - t0
    sim2 = sum(p[0] for p in parts)
    with tempfile.TemporaryDirectory() as store:
        fill = ReferenceCache(Path(store))
        for fam, seed in scenes[:per_worker]:
            fill.reference(sample_scenario(cfg.scenario, seed, fam), cfg.scenario)
        sim_c, timings_c, wall_c = _episodes((scenes[:per_worker], checkpoint, store))
        mine = [sample_scenario(cfg.scenario, seed, fam) for fam, seed in scenes[:per_worker]]
        planner = _planner(checkpoint)
        t0 = time.perf_counter()
        refs = [fill.reference(scn, cfg.scenario) for scn in mine]
        run_closed_loop_batch(mine, planner, cfg, refs)
        wall_b = time.perf_counter() - t0
    # Bare physics timed again at the end: the faster of the two is the machine's pace
    # (a slow first timing, before the caches are warm, would flatter every ratio).
    raw_last = bare_physics_rtf(bare, cfg.scenario)
    raw = max(raw_first, raw_last)
    out = {"scenes_per_worker": per_worker, "rtf_1": sim / wall, "rtf_2": sim2 / wall2,
           "rtf_per_worker_2": sim2 / wall2 / 2, "bare_physics_rtf": raw,
           "bare_physics_rtf_first_last": [raw_first, raw_last],
           "rtf_1_stored_references": sim_c / wall_c,
           "rtf_1_stored_batched": sim_c / wall_b,
           "reference_share_stored": timings_c["reference"] / wall_c,
           "shares": {k: v / wall for k, v in timings.items()},
           "other_share": 1 - inside / wall, "simulated_s": sim_s}
    which = f"checkpoint {checkpoint}" if checkpoint else "untrained"
    print(f"Closed-loop benchmark: FUMP ({which}) at 2 Hz + RTI MPC at 20 Hz, "
          f"{per_worker} x 20 s scenes per worker "
          f"({', '.join(f for f, _ in scenes[:per_worker])}), {os.cpu_count()} cores, one "
          f"thread per worker")
    print(*header("run", "simulated s per wall s", "per worker"), sep="\n")
    print(f"| bare physics (mj_step only, same scenes; the faster of {raw_first:.1f} first and "
          f"{raw_last:.1f} last) | {raw:.1f} | - |")
    print(f"| closed loop, 1 worker | {out['rtf_1']:.1f} | {out['rtf_1']:.1f} |")
    print(f"| closed loop, 2 workers | {out['rtf_2']:.1f} | {out['rtf_per_worker_2']:.1f} |")
    print(f"| closed loop, 1 worker, reference runs from the store | "
          f"{out['rtf_1_stored_references']:.1f} | {out['rtf_1_stored_references']:.1f} |")
    print(f"| closed loop, 1 worker, reference runs from the store, its {per_worker} scenes in "
          f"one lock-step batch | {out['rtf_1_stored_batched']:.1f} | "
          f"{out['rtf_1_stored_batched']:.1f} |")
    print("time shares (1 worker): " + ", ".join(
        f"{k} {100 * v:.0f} %" for k, v in out["shares"].items())
        + f", other (set-up) {100 * out['other_share']:.0f} %; reference runs from the store: "
        f"{100 * out['reference_share_stored']:.1f} %")
    print(f"closed loop / bare physics: {out['rtf_1'] / raw:.3f} "
          f"({out['rtf_1_stored_references'] / raw:.3f} with the reference runs stored, "
          f"{out['rtf_1_stored_batched'] / raw:.3f} batched too); "
          f"target: >= 5x real time per worker")
    return out


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    bench_closed()
