"""``fump bench gpu``: training and planning on a device beside the CPU, in one run.

For ego_only and fump (default size) on real samples (a small dataset generated here
first, the dataset's own sample builder), on the CPU (one thread) and on the device
asked for (``--device``, default auto):

- training samples/s: forward + loss + backward + AdamW at batch 32 (and at batch 256 on a
  GPU, where one step of 32 leaves it mostly idle), the recipe's recovery perturbation on;
- inference latency: median over calls at batch 1 and at batch 64;
- the closed loop: one FUMP episode of each of two scenes through the MPC in MuJoCo with
  the planner on that device (physics and MPC on the CPU), its real-time factor and the
  planner's share of its wall time.

Without a GPU the device column is the CPU again (said in the header); the script is
tested that way. Sized to finish in under 10 minutes on a 2-core machine.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from experiments.bench.models import latency, real_batch, small_dataset, train_samples_per_s
from experiments.kit.tables import header
from models.device import autocast, device_name, resolve_device
from models.fump import FUMP, ModelConfig

VARIANTS = ("ego_only", "fump")
CLOSED_FAMILIES = ("cruise", "roundabout")


def _latency_ms(model: FUMP, batch: dict, calls: int) -> float:
    dev = next(model.parameters()).device
    with torch.inference_mode(), autocast(dev):
        return latency(lambda: model(batch), calls, dev)[0]


def _closed_loop(model: FUMP, device: torch.device, duration: float) -> dict:
    from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop
    from planners.learned import LearnedPlanner
    from sim.scenarios import ScenarioConfig, sample_scenario

    cl = ClosedLoopConfig(scenario=ScenarioConfig(duration=duration),
                          goal_time=min(15.0, duration))
    planner = LearnedPlanner(model, device=str(device.type))
    tot: dict[str, float] = {}
    t0 = time.perf_counter()
    for k, fam in enumerate(CLOSED_FAMILIES):
        r = run_closed_loop(sample_scenario(cl.scenario, 900 + k, fam), planner, cl)
        for key, v in r.timings.items():
            tot[key] = tot.get(key, 0.0) + v
    wall = time.perf_counter() - t0
    return {"real_time_factor": tot["simulated"] / wall, "planner_share": tot["planner"] / wall}


def bench_gpu(device: str = "auto", scenes: int = 4, duration: float = 20.0,
              train_steps: int = 10, calls: int = 30, closed: bool = True) -> dict:
    """The figures of the module docstring as a dict: {"devices": [...], "rows": [...]}."""
    from experiments.stages.train import Split

    dev = resolve_device(device)
    devices = [torch.device("cpu")] + ([dev] if dev.type != "cpu" else [])
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            data = small_dataset(Path(tmp) / "data", scenes, duration)
            for d in devices:
                train = Split(data, "train", device=d)
                for variant in VARIANTS:
                    torch.manual_seed(0)
                    model = FUMP(ModelConfig(variant=variant)).to(d)
                    row = {"device": device_name(d), "variant": variant}
                    sizes = (32, 256) if d.type == "cuda" else (32,)
                    for bs in sizes:
                        row[f"train_sps_{bs}"] = train_samples_per_s(
                            model, real_batch(train, bs), train_steps)
                    model.eval()
                    for bs in (1, 64):
                        row[f"latency_ms_{bs}"] = _latency_ms(
                            model, train.batch(torch.arange(bs) % train.n), calls)
                    if closed and variant == "fump":
                        row.update(_closed_loop(model, d, duration))
                    rows.append(row)
    finally:
        torch.set_num_threads(threads)
    return {"devices": [device_name(d) for d in devices], "asked": device,
            "gpu": dev.type == "cuda", "rows": rows, "scenes": scenes}


def markdown(res: dict) -> str:
    head = (f"GPU benchmark: {' vs '.join(res['devices'])} (asked: {res['asked']})"
            + ("" if res["gpu"] else "; no GPU visible, so only the CPU is measured")
            + f"; real samples of {res['scenes']} generated scenes, one CPU thread")
    lines = [head, "",
             *header("device", "variant", "train samples/s, B 32", "B 256",
                     "latency B 1 [ms]", "B 64 [ms]", "closed loop × real time",
                     "planner share")]

    def f(v, nd=1, pct=False):
        if v is None or (isinstance(v, float) and np.isnan(v)):
            return "–"
        return f"{100 * v:.0f} %" if pct else f"{v:.{nd}f}"

    for r in res["rows"]:
        lines.append(f"| {r['device']} | {r['variant']} | {f(r.get('train_sps_32'), 0)} | "
                     f"{f(r.get('train_sps_256'), 0)} | {f(r.get('latency_ms_1'), 2)} | "
                     f"{f(r.get('latency_ms_64'), 2)} | {f(r.get('real_time_factor'))} | "
                     f"{f(r.get('planner_share'), pct=True)} |")
    cpu = {r["variant"]: r for r in res["rows"] if r["device"] == "cpu"}
    for r in res["rows"]:
        if r["device"] != "cpu":
            c = cpu[r["variant"]]
            lines.append("")
            lines.append(f"{r['variant']} on {r['device']} / CPU: training "
                         f"{r['train_sps_32'] / c['train_sps_32']:.1f}× at B 32, latency "
                         f"{c['latency_ms_1'] / r['latency_ms_1']:.1f}× at B 1 and "
                         f"{c['latency_ms_64'] / r['latency_ms_64']:.1f}× at B 64")
    return "\n".join(lines)


def main(device: str = "auto", seconds: float = 2.0) -> dict:
    res = bench_gpu(device, calls=max(int(seconds * 15), 10))
    print(markdown(res))
    return res
