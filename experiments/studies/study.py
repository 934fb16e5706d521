"""``fump study``: the whole question in one command.

Generate demonstrations -> train ``fump`` and ``ego_only`` (``--preset full``: every
variant) -> open-loop tables -> closed loop against the rule-based planners -> one report
(``report.md`` with the tables, PNG plots and an animation) in the run folder.

Every stage is resumable (generation shards, training checkpoints, closed-loop episodes
are kept), so an interrupted study continues where it stopped when rerun on the same
folder; ``until`` stops after a stage, so a long preset can be run a stage per session.
Every invocation appends its stage times to ``stage_times.json`` (a resumed run keeps the
first run's times beside its own), and the report shows them all. The resolved config is
saved with the report.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import multiprocessing as mp
import time
from dataclasses import dataclass, field
from pathlib import Path

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.kit.config import save_toml
from experiments.kit.tables import header
from experiments.stages.eval_closed import EvalClosedConfig
from experiments.stages.generate import GenerateConfig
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
    w_drivable: float = 1.0
    """Weight of the drivable-area loss of every variant (ModelConfig.w_drivable; 1: the v5
    recipe's, experiments/configs/train-v5.toml; 0: v2's)."""
    train_seeds: int = 1
    """Training seeds per variant."""
    checkpoint: str = "last.pt"
    """The checkpoint of each run that is evaluated (last.pt or best.pt)."""
    episodes: int = 1
    """Closed-loop scenes per scenario family."""
    hybrid: bool = True
    """Also run each learned variant with its modes chosen by the PDM score (``+pdm``)."""
    rule_planners: tuple[str, ...] = ("expert", "pdm_closed", "idm", "constant_velocity")
    splits: tuple[str, ...] = ("held_out", "long_tail", "adversarial", "must_act")
    """Closed-loop test splits."""
    workers: int = 2
    """Processes for generation, training (one run per process, one torch thread each) and
    the closed loop."""
    threads: int = 2
    """torch threads of a training run when runs go one at a time (workers = 1)."""
    backend: str = "local"
    """Where generation and the closed loop run: local processes or a Ray cluster
    (experiments.closedloop.tasks; the results are the same)."""
    address: str = ""
    """An existing Ray cluster's address ("" : Ray starts a local one)."""
    until: str = "report"
    """The last stage run: data, train, eval_open, eval_closed or report."""
    animate_family: str = "roundabout"
    """The family of the episode animated (GIF + MP4, the last variant's); it must be in one
    of the splits."""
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
        if self.backend not in ("local", "ray"):
            raise ValueError(f"StudyConfig.backend must be local or ray, got {self.backend!r}")
        if self.until not in STAGES:
            raise ValueError(f"StudyConfig.until must be one of {STAGES}, got {self.until!r}")
        if self.checkpoint not in ("last.pt", "best.pt"):
            raise ValueError(f"StudyConfig.checkpoint must be last.pt or best.pt, got "
                             f"{self.checkpoint!r}")
        from experiments.closedloop.splits import SPLITS

        if not any(self.animate_family in SPLITS.get(s, ()) for s in self.splits):
            raise ValueError(f"StudyConfig.animate_family {self.animate_family!r} is in none "
                             f"of the splits {self.splits}")


STAGES = ("data", "train", "eval_open", "eval_closed", "report")

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def _preset(name: str) -> StudyConfig:
    from experiments.kit.config import load_config

    return load_config(StudyConfig, CONFIG_DIR / f"study-{name}.toml")


PRESETS = {name: _preset(name) for name in ("quick", "full")}
"""The presets, read from ``experiments/configs/study-<name>.toml`` (copy one to start your
own). ``quick``: about 5 minutes on a 2-core machine; ``full``: the README's tables (400
scenes, every variant x 3 seeds x 3000 steps, 3 closed-loop scenes per family): several
hours here, so run it a stage at a time (``--until train`` ...; the README gives each
stage's time)."""


def _stage(name: str, progress: bool) -> float:
    if progress:
        print(f"\n== {name} ==", flush=True)
    return time.perf_counter()


def _train_all(cfg: StudyConfig, data: Path, out: Path, progress: bool) -> dict:
    """Every variant x seed (resumable); with workers > 1, that many runs at once, one torch
    thread each (on a few cores that beats one run with several threads)."""
    from experiments.stages.train import TrainConfig, train, train_job

    jobs = []
    for v in cfg.variants:
        for s in range(cfg.train_seeds):
            name = v if s == 0 else f"{v}-s{s}"
            tc = TrainConfig(data=str(data), steps=cfg.steps, batch_size=cfg.batch_size,
                             seed=cfg.seed + s, threads=1 if cfg.workers > 1 else cfg.threads,
                             perturb=cfg.perturb, warmup=min(100, cfg.steps // 10),
                             val_every=max(25, (cfg.steps // 4) // 25 * 25),
                             model=ModelConfig(variant=v, w_drivable=cfg.w_drivable))
            jobs.append((name, tc, str(out / "train" / name)))
    done: dict = {}
    if cfg.workers <= 1 or len(jobs) <= 1:
        for name, tc, run in jobs:
            done[name] = train(tc, Path(run), progress=progress)
    else:
        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            for name, summary in pool.imap_unordered(train_job, jobs):
                done[name] = summary
                if progress:
                    f = summary["final"]
                    print(f"trained {name}: step {summary['steps_done']}, val L2 avg "
                          f"{f.get('val/l2_avg', float('nan')):.3f} m "
                          f"({len(done)}/{len(jobs)})", flush=True)
    return {name: done[name] for name, _, _ in jobs}


def _record_times(out: Path, started: str, times: dict) -> list[dict]:
    """Append this invocation's stage times to stage_times.json; returns every entry."""
    path = out / "stage_times.json"
    runs = json.loads(path.read_text()) if path.exists() else []
    runs.append({"started": started, "seconds": {k: round(v, 1) for k, v in times.items()}})
    write_atomic(path, json.dumps(runs, indent=1))
    return runs


def times_markdown(runs: list[dict]) -> list[str]:
    """The stage-time table: one row per invocation (the first run, then each resume)."""
    lines = ["## Stage times", "",
             "Wall seconds per stage and invocation; a resumed invocation finds finished "
             "work and takes only what was left (\"–\": the stage did not run).", "",
             *header("invocation", "started (UTC)", *STAGES, "total [min]")]
    for k, r in enumerate(runs):
        sec = r["seconds"]
        cells = [f"{sec[s]:.0f}" if s in sec else "–" for s in STAGES]
        lines.append(f"| {'first' if k == 0 else f'resume {k}'} | {r['started']} | "
                     + " | ".join(cells) + f" | {sum(sec.values()) / 60:.1f} |")
    return lines + [""]


def run_study(cfg: StudyConfig, out: Path, progress: bool = True) -> dict:
    """Run (or resume) every stage up to ``cfg.until``; returns the report's numbers."""
    from experiments.kit.tables import cell
    from experiments.stages.data_tools import run_stats, stats_markdown
    from experiments.stages.eval_closed import markdown as closed_md
    from experiments.stages.eval_closed import run_eval_closed
    from experiments.stages.eval_open import EvalOpenConfig, run_eval_open
    from experiments.stages.eval_open import markdown as open_md
    from experiments.stages.generate import check_splits, generate
    from experiments.studies.report import ablation_markdown, demote, findings, render

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "config.toml", cfg)
    started = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M")
    times: dict[str, float] = {}
    last = STAGES.index(cfg.until)

    def finish() -> dict:
        runs = _record_times(out, started, times)
        return {"config": dataclasses.asdict(cfg), "stage_seconds": times, "stage_runs": runs}

    t = _stage(f"1/5 demonstrations: {cfg.scenes} scenes", progress)
    data = out / "data"
    gen = GenerateConfig(scenes=cfg.scenes, seed=cfg.seed, split=cfg.split,
                         scenario=cfg.closed_loop.scenario, route=cfg.closed_loop.route,
                         scenes_per_shard=max(1, min(10, cfg.scenes // (2 * cfg.workers))))
    check_splits(gen)
    man = generate(gen, data, workers=cfg.workers, progress=progress, backend=cfg.backend,
                   address=cfg.address or None)
    stats = run_stats(data, out / "data-stats")
    times["data"] = time.perf_counter() - t
    if last == 0:
        return finish()

    t = _stage(f"2/5 training {', '.join(cfg.variants)} × {cfg.train_seeds} seed(s) "
               f"({cfg.steps} steps)", progress)
    summaries = _train_all(cfg, data, out, progress)
    train_summaries = {n: {"parameters": s["parameters"], "final": s["final"]}
                       for n, s in summaries.items()}
    ckpts = [str(out / "train" / n / cfg.checkpoint) for n in summaries]
    times["train"] = time.perf_counter() - t
    if last == 1:
        return finish()

    t = _stage("3/5 open loop", progress)
    eo = run_eval_open(EvalOpenConfig(data=str(data), checkpoints=tuple(ckpts)),
                       out / "eval-open", progress=progress)
    times["eval_open"] = time.perf_counter() - t
    if last == 2:
        return finish()

    t = _stage(f"4/5 closed loop ({cfg.episodes} scene(s) per family)", progress)
    animate_name = cfg.variants[-1]
    hybrids = tuple(f"{out / 'train' / v / cfg.checkpoint}+pdm" for v in cfg.variants) \
        if cfg.hybrid else ()
    ec_cfg = EvalClosedConfig(planners=tuple(cfg.rule_planners) + tuple(ckpts) + hybrids,
                              splits=cfg.splits, episodes=cfg.episodes,
                              closed_loop=cfg.closed_loop, tail_data=str(data),
                              animate=(f"{animate_name}:{cfg.animate_family}",))
    ec = run_eval_closed(ec_cfg, out / "eval-closed", workers=cfg.workers, progress=progress,
                         backend=cfg.backend, address=cfg.address or None)
    times["eval_closed"] = time.perf_counter() - t
    if last == 3:
        return finish()

    t = _stage("5/5 report", progress)
    times["report"] = time.perf_counter() - t
    runs = _record_times(out, started, times)  # every invocation's, this one last
    anim = f"eval-closed/{cfg.animate_family}-0-{ec_cfg.animate[0].split(':')[0]}"
    f = findings(eo, ec)
    train_lines = ["## Training", "",
                   *header("run", "parameters", "val L2 avg [m]", "val minADE [m]")]
    for name, s in train_summaries.items():
        fin = s["final"]
        train_lines.append(f"| {name} | {s['parameters']:,} | "
                           f"{cell(fin.get('val/l2_avg'))} | {cell(fin.get('val/min_ade'))} |")
    train_lines += ["", "Loss curves: " + ", ".join(f"[{n}](train/{n}/loss_curve.png)"
                                                     for n in train_summaries), ""]
    intro = [f"Preset sizes: {cfg.scenes} scenes, variants {', '.join(cfg.variants)} × "
             f"{cfg.train_seeds} seed(s) × {cfg.steps} steps (evaluated: {cfg.checkpoint}), "
             f"{cfg.episodes} closed-loop scene(s) per family, reactive traffic, every plan "
             f"executed by the {cfg.closed_loop.tracker} tracker in MuJoCo."]
    sections = [
        "\n".join(["## Demonstrations", "", demote(stats_markdown(stats), 2), "",
                   "![Expert ego futures of the dataset, in the ego frame; colour: manoeuvre "
                   "(key in the figure), axes in metres](data-stats/ego_futures.png)", ""]),
        "\n".join(train_lines),
        "\n".join(ablation_markdown(eo, ec, cfg.variants)),
        demote(open_md(eo)),
        demote(closed_md(ec)),
        "\n".join(["![Closed-loop scores per planner and split; n scenes per bar in the "
                   "table above](eval-closed/eval_closed.png)", "",
                   f"Animation of `{animate_name}` on a {cfg.animate_family} scene: "
                   f"[MP4]({anim}.mp4), [GIF]({anim}.gif).", "",
                   f"![animation]({anim}.gif)", ""]),
        "\n".join(times_markdown(runs)),
    ]
    write_atomic(out / "report.md", render("FUMP study", intro, f, sections))
    report = {"config": dataclasses.asdict(cfg), "counts": man["counts"],
              "train": train_summaries, "eval_open": eo, "eval_closed": ec.to_json(),
              "findings": f,
              "stage_seconds": times}
    write_atomic(out / "report.json", json.dumps(report, indent=1, default=str))
    report["stage_runs"] = runs
    return report


def load_study(path: Path | None, overrides: list[str], preset: str = "quick",
               backend: str | None = None, address: str | None = None) -> StudyConfig:
    """``fump study``'s config: the preset, then the config file, then the overrides (the
    backend flags among them)."""
    from experiments.kit.config import load_config

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    flags = [f"{k}={json.dumps(v)}" for k, v in (("backend", backend), ("address", address))
             if v is not None]
    return load_config(StudyConfig, path, list(overrides) + flags, base=PRESETS[preset])


def summary_text(out: Path, minutes: float) -> str:
    return (f"\nwrote {out}/report.md (+ report.json, stage_times.json, PNGs, GIF + MP4) in "
            f"{minutes:.1f} min")
