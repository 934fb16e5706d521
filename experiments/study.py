"""``fump study``: the whole question in one command.

Generate demonstrations -> train ``fump`` and ``ego_only`` (``--preset full``: every
variant) -> open-loop tables -> closed loop against the rule-based planners -> one report
(``report.md`` with the tables, PNG plots and an animation) in the run folder.

Every stage is resumable (generation shards, training checkpoints, closed-loop episodes
are kept), so an interrupted study continues where it stopped when rerun on the same
folder. The resolved config is saved with the report.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from experiments.closed_loop import ClosedLoopConfig
from experiments.config import save_toml
from experiments.eval_closed import EvalClosedConfig
from experiments.generate import GenerateConfig
from models.fump import ModelConfig
from sim.files import write_atomic


@dataclass(frozen=True)
class StudyConfig:
    """The sizes of every stage."""

    scenes: int = 60
    """Demonstration scenes generated."""
    seed: int = 0
    """Root seed of the data (and of training)."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Train / validation / test fractions of the scenes."""
    variants: tuple[str, ...] = ("ego_only", "fump")
    steps: int = 300
    """Optimiser steps per variant."""
    batch_size: int = 32
    perturb: float = 0.5
    """Share of training samples with the recovery perturbation (TrainConfig.perturb)."""
    train_seeds: int = 1
    """Training seeds per variant."""
    episodes: int = 1
    """Closed-loop scenes per scenario family."""
    hybrid: bool = True
    """Also run each learned variant with its modes chosen by the PDM score (``+pdm``)."""
    rule_planners: tuple[str, ...] = ("expert", "pdm_closed", "idm", "constant_velocity")
    splits: tuple[str, ...] = ("held_out", "long_tail", "adversarial")
    """Closed-loop test splits."""
    workers: int = 2
    """Processes for generation and the closed loop."""
    threads: int = 2
    """torch threads while training."""
    animate_family: str = "roundabout"
    """The family of the episode drawn as a GIF (the last variant's); it must be in one of
    the splits."""
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)

    def __post_init__(self) -> None:
        for name in ("scenes", "steps", "batch_size", "train_seeds", "episodes", "workers",
                     "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"StudyConfig.{name} must be >= 1, got {getattr(self, name)}")
        from models.fump import VARIANTS

        for v in self.variants:
            if v not in VARIANTS:
                raise ValueError(f"StudyConfig.variants: unknown variant {v!r}; known: "
                                 f"{VARIANTS}")
        if not self.variants:
            raise ValueError("StudyConfig.variants is empty")
        from experiments.eval_closed import SPLITS

        if not any(self.animate_family in SPLITS.get(s, ()) for s in self.splits):
            raise ValueError(f"StudyConfig.animate_family {self.animate_family!r} is in none "
                             f"of the splits {self.splits}")


PRESETS = {
    "quick": StudyConfig(),
    "full": StudyConfig(scenes=1000, variants=("ad_mlp", "ego_only", "ump", "ump_ecsa", "fump"),
                        steps=4000, train_seeds=3, episodes=10),
}
"""``quick``: about 15 minutes on a 2-core machine; ``full``: the scale of stable numbers
(many hours on such a machine; the same code)."""


def _stage(name: str, progress: bool) -> float:
    if progress:
        print(f"\n== {name} ==", flush=True)
    return time.perf_counter()


def run_study(cfg: StudyConfig, out: Path, progress: bool = True) -> dict:
    """Run (or resume) every stage; returns the report's numbers."""
    from experiments.data_tools import run_stats, stats_markdown
    from experiments.eval_closed import markdown as closed_md
    from experiments.eval_closed import run_eval_closed
    from experiments.eval_open import EvalOpenConfig, run_eval_open
    from experiments.eval_open import markdown as open_md
    from experiments.generate import generate
    from experiments.train import TrainConfig, train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "config.toml", cfg)
    times: dict[str, float] = {}

    t = _stage(f"1/4 demonstrations: {cfg.scenes} scenes", progress)
    data = out / "data"
    gen = GenerateConfig(scenes=cfg.scenes, seed=cfg.seed, split=cfg.split,
                         scenario=cfg.closed_loop.scenario,
                         scenes_per_shard=max(1, min(10, cfg.scenes // (2 * cfg.workers))))
    man = generate(gen, data, workers=cfg.workers, progress=progress)
    stats = run_stats(data, out / "data-stats")
    times["generate"] = time.perf_counter() - t

    t = _stage(f"2/4 training {', '.join(cfg.variants)} ({cfg.steps} steps)", progress)
    ckpts, train_summaries = [], {}
    for v in cfg.variants:
        for s in range(cfg.train_seeds):
            name = v if s == 0 else f"{v}-s{s}"
            tc = TrainConfig(data=str(data), steps=cfg.steps, batch_size=cfg.batch_size,
                             seed=cfg.seed + s, threads=cfg.threads, perturb=cfg.perturb,
                             warmup=min(100, cfg.steps // 10),
                             val_every=max(25, (cfg.steps // 4) // 25 * 25),
                             model=ModelConfig(variant=v))
            summary = train(tc, out / "train" / name, progress=progress)
            train_summaries[name] = {"parameters": summary["parameters"],
                                     "final": summary["final"]}
            ckpts.append(str(out / "train" / name / "best.pt"))
    times["train"] = time.perf_counter() - t

    t = _stage("3/4 open loop", progress)
    eo = run_eval_open(EvalOpenConfig(data=str(data), checkpoints=tuple(ckpts)),
                       out / "eval-open", progress=progress)
    times["eval_open"] = time.perf_counter() - t

    t = _stage(f"4/4 closed loop ({cfg.episodes} scene(s) per family)", progress)
    animate_name = cfg.variants[-1]
    seed0 = tuple(str(out / "train" / v / "best.pt") for v in cfg.variants)
    hybrids = tuple(f"{c}+pdm" for c in seed0) if cfg.hybrid else ()
    ec_cfg = EvalClosedConfig(planners=tuple(cfg.rule_planners) + seed0 + hybrids,
        splits=cfg.splits, episodes=cfg.episodes, closed_loop=cfg.closed_loop,
        animate=(f"{animate_name}:{cfg.animate_family}",))
    ec = run_eval_closed(ec_cfg, out / "eval-closed", workers=cfg.workers, progress=progress)
    times["eval_closed"] = time.perf_counter() - t

    report = {"config": dataclasses.asdict(cfg), "counts": man["counts"],
              "train": train_summaries, "eval_open": eo, "eval_closed": ec,
              "stage_seconds": times}
    write_atomic(out / "report.json", json.dumps(report, indent=1, default=str))
    gif = f"eval-closed/{cfg.animate_family}-0-{animate_name}.gif"
    lines = [
        "# FUMP study", "",
        f"Preset sizes: {cfg.scenes} scenes, variants {', '.join(cfg.variants)} "
        f"× {cfg.train_seeds} seed(s) × {cfg.steps} steps, {cfg.episodes} closed-loop "
        f"scene(s) per family. Stage times [s]: "
        + ", ".join(f"{k} {v:.0f}" for k, v in times.items()) + ".", "",
        "## Demonstrations", "", stats_markdown(stats), "",
        "![ego futures](data-stats/ego_futures.png)", "",
        "## Training", "",
        "| run | parameters | val L2 avg [m] | val minADE [m] |", "|---|---|---|---|",
    ]
    for name, s in train_summaries.items():
        f = s["final"]
        lines.append(f"| {name} | {s['parameters']:,} | {f.get('val/l2_avg', float('nan')):.3f}"
                     f" | {f.get('val/min_ade', float('nan')):.3f} |")
    lines += ["", "Loss curves: " + ", ".join(f"[{n}](train/{n}/loss_curve.png)"
                                               for n in train_summaries), "",
              "## Open loop", "", open_md(eo), "",
              closed_md(ec).replace("# Closed-loop evaluation", "## Closed loop"), "",
              "![closed loop](eval-closed/eval_closed.png)", "",
              f"![animation]({gif})", ""]
    write_atomic(out / "report.md", "\n".join(lines))
    return report
