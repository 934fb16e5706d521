"""``fump bench model``: inference latency and training throughput of every variant.

Latency: batch 1, A = 32 agents, M = 64 polylines (synthetic scenes), one torch thread,
median and p90 over ``calls`` calls after a warm-up, in eval mode under
``torch.inference_mode``. Training: samples per second of forward + loss + backward +
AdamW step at batch 32 with the dataset's A = 16, M = 64, one thread. The reference,
timed in the same run the same way, is one ``nn.TransformerEncoderLayer`` (width 64,
4 heads) over the same 96 tokens, for inference and for training (batch 32): the ratios say
how many such layers a variant costs, which is comparable across machines where
milliseconds and samples per second are not.
"""

from __future__ import annotations

import json
import statistics
import time

import torch
from torch import nn

from experiments.kit.tables import header
from models.device import autocast, device_name, resolve_device, to_device
from models.fump import FUMP, VARIANTS, ModelConfig
from models.synthetic import synthetic_batch

TARGET_MS = 15.0
"""Issue target: FUMP <= 15 ms per scene at batch 1 on one core."""


def _sync(device: torch.device) -> None:
    """Wait for the device's queued work (a GPU's kernels run asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def latency(fn, calls: int, device: torch.device | None = None) -> tuple[float, float]:
    device = device or torch.device("cpu")
    for _ in range(20):
        fn()
    _sync(device)
    ts = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        ts.append(time.perf_counter() - t0)
    ts.sort()
    return statistics.median(ts) * 1e3, ts[int(0.9 * (len(ts) - 1))] * 1e3


def _ref_train(layer: nn.Module, tokens: torch.Tensor, steps: int) -> float:
    """Samples per second of training the reference layer (forward, a sum loss, backward,
    AdamW step) at batch 32 on the same 96 tokens per sample."""
    layer.train()
    opt = torch.optim.AdamW(layer.parameters(), lr=1e-4)

    def step():
        with autocast(tokens.device):
            loss = layer(tokens).float().square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    _sync(tokens.device)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(tokens.device)
    layer.eval()
    return steps * tokens.shape[0] / (time.perf_counter() - t0)


def train_samples_per_s(model: FUMP, batch: dict[str, torch.Tensor], steps: int) -> float:
    """Samples per second of ``steps`` training steps (forward + loss + backward + AdamW)
    of ``model`` on ``batch`` (on the model's device, under its autocast), after one
    warm-up step."""
    device = next(model.parameters()).device
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    g = torch.Generator().manual_seed(0)

    def step():
        with autocast(device):
            out = model(batch, g)
            loss, _ = model.loss(batch, out, g)
        opt.zero_grad()
        loss.backward()
        opt.step()

    step()
    _sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    _sync(device)
    model.eval()
    return steps * batch["agent_hist"].shape[0] / (time.perf_counter() - t0)


def bench_models(calls: int = 200, train_steps: int = 10, variants=VARIANTS,
                 cfg: ModelConfig | None = None, device: str = "cpu") -> dict:
    dev = resolve_device(device)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        cfg = cfg or ModelConfig()
        scene = to_device(synthetic_batch(1, 32, 64, seed=0, min_agents=32), dev)
        ref = nn.TransformerEncoderLayer(cfg.d_model, cfg.heads, 2 * cfg.d_model,
                                         batch_first=True).eval().to(dev)
        tokens = torch.randn(1, 32 + 64, cfg.d_model).to(dev)
        with torch.inference_mode(), autocast(dev):
            ref_ms, _ = latency(lambda: ref(tokens), calls, dev)
        batch = to_device(synthetic_batch(32, 16, 64, seed=1), dev)
        ref_sps = _ref_train(ref, tokens.expand(32, -1, -1).contiguous(), train_steps)
        rows = []
        for v in variants:
            torch.manual_seed(0)
            model = FUMP(ModelConfig(**{**cfg.to_dict(), "variant": v})).eval().to(dev)
            with torch.inference_mode(), autocast(dev):
                med, p90 = latency(lambda m=model: m(scene), calls, dev)
            sps = train_samples_per_s(model, batch, train_steps)
            rows.append({"variant": v, "parameters": sum(p.numel() for p in model.parameters()),
                         "latency_ms": med, "latency_p90_ms": p90, "ratio_to_ref": med / ref_ms,
                         "train_samples_per_s": sps, "train_cost_to_ref": ref_sps / sps})
        return {"reference_ms": ref_ms, "reference_train_samples_per_s": ref_sps, "rows": rows,
                "calls": calls, "device": device_name(dev)}
    finally:
        torch.set_num_threads(threads)


def main(calls: int = 200, device: str = "cpu") -> dict:
    res = bench_models(calls=calls, device=device)
    print(f"Model benchmark on {res['device']}: batch 1, A = 32, M = 64, one thread, median "
          f"of {res['calls']} "
          f"calls; reference TransformerEncoderLayer(64, 4) on 96 tokens: "
          f"{res['reference_ms']:.3f} ms; training it: "
          f"{res['reference_train_samples_per_s']:.0f} samples/s")
    print(*header("variant", "parameters", "latency [ms]", "p90 [ms]", "x reference layer",
                  "train samples/s (B 32, A 16)", "train cost x reference layer"), sep="\n")
    for r in res["rows"]:
        print(f"| {r['variant']} | {r['parameters']:,} | {r['latency_ms']:.2f} | "
              f"{r['latency_p90_ms']:.2f} | {r['ratio_to_ref']:.1f} | "
              f"{r['train_samples_per_s']:.0f} | {r['train_cost_to_ref']:.1f} |")
    fump = next(r for r in res["rows"] if r["variant"] == "fump")
    print(f"target: fump <= {TARGET_MS:.0f} ms -> {fump['latency_ms']:.2f} ms "
          f"({'met' if fump['latency_ms'] <= TARGET_MS else 'NOT met'})")
    if resolve_device(device).type == "cpu":  # fump train's path: one CPU thread
        ttd = time_to_driver()
        print()
        print(time_to_driver_markdown(ttd))
        res["time_to_driver"] = ttd
    return res


def small_dataset(root, scenes: int = 4, duration: float = 10.0):
    """A few generated scenes, all in the train split: real samples for the benchmarks."""
    from experiments.stages.generate import GenerateConfig, generate
    from sim.scenarios import ScenarioConfig

    generate(GenerateConfig(scenes=scenes, scenes_per_shard=scenes, seed=4242,
                            split=(1.0, 0.0, 0.0), scenario=ScenarioConfig(duration=duration)),
             root, progress=False)
    return root


def real_batch(split, batch_size: int) -> dict[str, torch.Tensor]:
    """``batch_size`` samples of a train Split (cycled) with the recipes' recovery
    perturbation applied, as a training step sees them."""
    from models.augment import perturb_ego
    from models.parallel import BatchGenerator

    idx = torch.arange(batch_size) % split.n
    return perturb_ego(split.batch(idx), BatchGenerator(torch.Generator().manual_seed(0),
                                                        batch_size), 0.5, 1.0, 0.1, 1.5)


RECIPES = ("train-v2", "train-v3", "train-v4", "train-v5")
"""The shipped recipes compared by :func:`time_to_driver` (experiments/configs/)."""


def time_to_driver(recipes=RECIPES, variants=("ego_only", "fump"), steps: int = 6,
                   train_samples: int = 9920, val_samples: int = 1240) -> dict:
    """The wall time from ``fump train`` to its last checkpoint, per recipe and variant,
    projected from costs measured in this run on real samples (a small dataset generated
    here): a training step at the recipe's batch size (recovery perturbation on), the
    validation forward per sample, and one closed-loop selection episode (the selection
    rounds' unit), each with the recipe's own model (recipes with the same model config
    share one measurement). ``train_samples`` / ``val_samples``: the dataset the
    projection is for (default: ``data/v2-n400``'s split). One thread, like ``fump train``."""
    import tempfile
    from pathlib import Path

    from experiments.kit.config import CONFIG_DIR, load_config, to_dict
    from experiments.stages.selection import ClosedLoopSelector
    from experiments.stages.train import Split, TrainConfig, evaluate

    configs = {r: load_config(TrainConfig, CONFIG_DIR / f"{r}.toml") for r in recipes}
    models: dict[str, int] = {}  # a model config (its JSON) -> its index, in recipe order
    for c in configs.values():
        models.setdefault(json.dumps(to_dict(c.model), sort_keys=True), len(models))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    rows = []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            data = small_dataset(Path(tmp) / "data")
            split = Split(data, "train")  # validation's forward costs the same per sample
            selector = ClosedLoopSelector(data, 1)
            for v in variants:
                cost: dict[tuple[int, int], dict[str, float]] = {}  # (model, batch) -> costs
                for r, c in configs.items():
                    m = models[json.dumps(to_dict(c.model), sort_keys=True)]
                    if (m, c.batch_size) not in cost:
                        torch.manual_seed(0)
                        model = FUMP(ModelConfig(**{**c.model.__dict__, "variant": v}))
                        step = c.batch_size / train_samples_per_s(
                            model, real_batch(split, c.batch_size), steps)
                        t0 = time.perf_counter()
                        evaluate(model, split)
                        val = (time.perf_counter() - t0) / split.n
                        selector(model)  # the references once, as a run computes them once
                        t0 = time.perf_counter()
                        selector(model)
                        cost[m, c.batch_size] = {"step": step, "val": val,
                                                 "episode": time.perf_counter() - t0}
                    k = cost[m, c.batch_size]
                    vals = c.steps // c.val_every
                    rounds = c.steps // c.select_every if c.select_every else 0
                    parts = {"train": c.steps * k["step"],
                             "validation": vals * val_samples * k["val"],
                             "selection": rounds * c.select_scenes * k["episode"]}
                    rows.append({"recipe": r, "variant": v, "model": m, "steps": c.steps,
                                 "batch_size": c.batch_size, "select_rounds": rounds,
                                 "step_s": k["step"], "parts_s": parts,
                                 "total_s": sum(parts.values())})
    finally:
        torch.set_num_threads(threads)
    base = {r["variant"]: r["total_s"] for r in rows if r["recipe"] == recipes[0]}
    for r in rows:
        r["speedup_vs_" + recipes[0]] = base[r["variant"]] / r["total_s"]
    return {"recipes": list(recipes), "rows": rows, "train_samples": train_samples,
            "val_samples": val_samples}


def time_to_driver_markdown(res: dict) -> str:
    ref = res["recipes"][0]
    lines = [f"Time to a driver (projected from costs measured in this run, one thread; "
             f"{res['train_samples']:,} training / {res['val_samples']:,} validation "
             "samples):", "",
             *header("recipe", "variant", "steps × batch", "selection rounds",
                     "training [min]", "validation [min]", "selection [min]", "total [min]",
                     f"× faster than {ref}")]
    for r in res["rows"]:
        p = r["parts_s"]
        lines.append(f"| {r['recipe']} | {r['variant']} | {r['steps']} × {r['batch_size']} | "
                     f"{r['select_rounds']} | {p['train'] / 60:.1f} | "
                     f"{p['validation'] / 60:.1f} | {p['selection'] / 60:.1f} | "
                     f"{r['total_s'] / 60:.1f} | {r['speedup_vs_' + ref]:.2f} |")
    return "\n".join(lines)
