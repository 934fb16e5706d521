"""The ``fump`` command line: one entry point, one subcommand per experiment."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path


def _add_backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default=None if p.prog.endswith("study") else "local",
                   choices=["local", "ray"],
                   help="where the tasks run: local processes or a Ray cluster (pip install "
                        "-e '.[distributed]'); the results are the same")
    p.add_argument("--address", default=None,
                   help="address of an existing Ray cluster (default: Ray starts a local one)")


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", type=Path, default=None, help="TOML config file")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a config field, e.g. map.family=uturn")


def _overrides(args: argparse.Namespace, **flags) -> list[str]:
    """``--set`` overrides, then the command's config-field flags that were given (see
    :func:`_field`), then ``flags``, as ``field=<TOML literal>`` (strings and paths quoted,
    lists bracketed)."""
    import json

    def literal(v) -> str:
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(literal(x) for x in v) + "]"
        if isinstance(v, bool):
            return "true" if v else "false"
        return json.dumps(str(v)) if isinstance(v, (str, Path)) else str(v)

    given = {k[len(FIELD):].replace("__", "."): v for k, v in vars(args).items()
             if k.startswith(FIELD)}
    given.update({k.replace("__", "."): v for k, v in flags.items()})
    return list(args.overrides) + [f"{k}={literal(v)}" for k, v in given.items()
                                   if v is not None and v != []]


FIELD = "field__"
"""Prefix of the argparse destinations of config-field flags."""
_NUMBER = {"int": int, "float": float}
DEMO, GENERATE = "experiments.demo:DemoConfig", "experiments.generate:GenerateConfig"


def _field(p: argparse.ArgumentParser, flag: str, where: str, path: str, **kw) -> None:
    """A flag that sets config field ``path`` (dotted) of the dataclass ``where``
    (``"module:Class"``). Its type and its help come from the field's annotation and
    docstring (experiments.config.field_source, read without importing the module); a
    tuple field repeats the flag, a bool one is a switch. Left out, the field keeps the
    config's value (``--config``, ``--set``, the preset)."""
    import ast
    import re

    from experiments.config import field_source

    ann, doc, default = field_source(where, path)
    doc = re.sub(r":\w+:`([^`]*)`", r"\1", doc).replace("``", "")
    kw.setdefault("help", doc)
    try:  # a literal default (not a factory) is shown
        value = ast.literal_eval(default)
    except (ValueError, SyntaxError):
        value = None
    repeat = ann.startswith("tuple[")
    if isinstance(value, tuple):
        shown = ", ".join(map(str, value)) or "none"
        kw["help"] += f" (repeat; config default: {shown})"
    elif value is not None and default:
        kw["help"] += f" (config default: {default})"
    elif repeat:
        kw["help"] += " (repeat)"
    if ann != "bool":
        kw.setdefault("metavar", flag.lstrip("-").replace("-", "_").upper())
    if ann.startswith("tuple["):
        kw.setdefault("action", "append")
        kw.setdefault("type", _NUMBER.get(ann[6:-1].split(",")[0].strip(), str))
    elif ann == "bool":
        kw.setdefault("action", "store_const")
        kw.setdefault("const", True)
    else:
        kw.setdefault("type", _NUMBER.get(ann, str))
    if kw.get("action") == "append":
        kw.setdefault("default", [])
    p.add_argument(flag, dest=FIELD + path.replace(".", "__"), **kw)


def cmd_demo(args: argparse.Namespace) -> int:
    from experiments.config import load_config
    from experiments.demo import DemoConfig, run_demo

    overrides = _overrides(args)
    cfg = load_config(DemoConfig, args.config, overrides)
    out = args.out or Path("runs") / f"demo-{cfg.map.family}-seed{cfg.seed}"
    summary = run_demo(cfg, out, progress=not args.quiet)
    print(f"wrote {out}/topdown.png, summary.json, config.toml, states.npy")
    print(f"{len(summary['vehicles'])} vehicles, {cfg.duration:.0f} s simulated at "
          f"{summary['real_time_factor']}x real time; contact pairs: "
          f"{summary['contact_pairs']}; off-road vehicles: {summary['offroad_vehicles']}")
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    if args.target == "env":
        from experiments.runtime.env import bench_env

        bench_env(seconds=max(args.seconds, 1.0) * 5)
        return 0
    if args.target == "closed":
        from experiments.bench_closed import bench_closed

        bench_closed(per_worker=max(int(args.seconds), 1), checkpoint=args.checkpoint)
        return 0
    if args.target == "model":
        from experiments import bench_models

        bench_models.main(calls=max(int(args.seconds * 100), 200), device=args.device or "cpu")
        return 0
    if args.target == "batching":
        from experiments import bench_batching

        bench_batching.main()
        return 0
    if args.target == "gpu":
        from experiments import bench_gpu

        bench_gpu.main(device=args.device or "auto", seconds=args.seconds)
        return 0
    from experiments import bench

    return bench.main(args.target, args.seconds, backend=args.backend)


def cmd_sysid(args: argparse.Namespace) -> int:
    import json

    from experiments import sysid

    out = args.out or sysid.default_out(args.vehicle)
    result = sysid.main(args.vehicle, out)
    print(json.dumps(result["fit"], indent=2))
    print(f"wrote {out} (the MPC reads mpc/params/{args.vehicle}.json: pass it as --out to "
          f"replace it)")
    return 0


def cmd_generate(args: argparse.Namespace) -> int:
    from experiments.config import load_config
    from experiments.generate import (
        GenerateConfig,
        check_splits,
        default_out,
        generate,
        split_counts_text,
    )

    overrides = _overrides(args)
    cfg = load_config(GenerateConfig, args.config, overrides)
    check_splits(cfg)  # before any simulation: a split without scenes cannot train
    out = args.out or default_out(cfg)
    man = generate(cfg, out, workers=args.workers, progress=not args.quiet,
                   backend=args.backend, address=args.address)
    c = man["counts"]
    print(f"wrote {out}: {c['scenes']} scenes, {c['samples']} samples, D_ego {c['d_ego']}, "
          f"D_agent {c['d_agent']} ({c['d_agent'] / max(c['d_ego'], 1):.1f} : 1)")
    print(f"splits: {split_counts_text(man)}")
    if c.get("d_ego_recovery") or c.get("d_agent_recovery"):
        print(f"recovery windows (a disturbance in the history): D_ego {c['d_ego_recovery']}, "
              f"D_agent {c['d_agent_recovery']} "
              f"({c['d_agent_recovery'] / max(c['d_ego_recovery'], 1):.1f} : 1)")
    return 0


def cmd_data(args: argparse.Namespace) -> int:
    if args.action == "stats":
        from experiments.data_tools import run_stats, stats_markdown

        if args.dataset is None:
            raise ValueError("fump data stats needs a dataset folder")
        st = run_stats(args.dataset, args.out)
        print(stats_markdown(st))
        print(f"wrote {args.out or args.dataset / 'stats'}/stats.json, stats.md, gallery.png, "
              f"ego_futures.png, manoeuvres.png")
        return 0
    from experiments.config import load_config
    from experiments.data_tools import QualityConfig, quality_table, run_quality

    overrides = _overrides(args)
    cfg = load_config(QualityConfig, args.config, overrides)
    out = args.out or Path("runs") / f"quality-{cfg.episodes}"
    res = run_quality(cfg, out, progress=not args.quiet)
    print(quality_table(res))
    print({k: round(v, 4) if isinstance(v, float) else v for k, v in res["summary"].items()})
    print(f"wrote {out}/quality.json, quality.md, config.toml")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from experiments.config import load_config
    from experiments.train import TrainConfig, train

    overrides = _overrides(args)
    cfg = load_config(TrainConfig, args.config, overrides)
    out = args.out or Path("runs") / f"train-{cfg.model.variant}-seed{cfg.seed}"
    s = train(cfg, out, progress=not args.quiet)
    if int(os.environ.get("RANK", "0")):  # under torchrun, rank 0 reports
        return 0
    f = s["final"]
    print(f"{cfg.model.variant}: {s['parameters']:,} parameters, step {s['steps_done']}, "
          f"val/l2_avg {f.get('val/l2_avg', float('nan')):.3f} m, val/min_ade "
          f"{f.get('val/min_ade', float('nan')):.3f} m, "
          f"{s['samples_per_s_this_call']:.0f} samples/s")
    print(f"wrote {out}/last.pt, best.pt, metrics.csv, loss_curve.png, summary.json, config.toml")
    return 0


def cmd_eval_open(args: argparse.Namespace) -> int:
    from experiments.config import load_config
    from experiments.eval_open import EvalOpenConfig, markdown, run_eval_open

    overrides = _overrides(args, checkpoints=args.checkpoints)
    cfg = load_config(EvalOpenConfig, args.config, overrides)
    out = args.out or Path("runs") / f"eval-open-{Path(cfg.data).name}-{cfg.split}"
    res = run_eval_open(cfg, out, progress=not args.quiet)
    print(markdown(res))
    print(f"wrote {out}/eval_open.json, eval_open.md, config.toml")
    return 0


def cmd_probe(args: argparse.Namespace) -> int:
    from experiments.probe import ProbeConfig, markdown, run_probe

    cfg = ProbeConfig(checkpoints=tuple(str(c) for c in args.checkpoints), data=str(args.data),
                      samples=args.samples, shift=args.shift, yaw_rate=args.yaw_rate,
                      device=args.device)
    if not cfg.checkpoints:
        raise ValueError("probe: give at least one checkpoint")
    out = args.out or Path("runs") / "probe"
    res = run_probe(cfg, out)
    print(markdown(res, cfg))
    print(f"wrote {out}/probe.json, probe.md")
    return 0


def cmd_eval_closed(args: argparse.Namespace) -> int:
    from experiments.config import load_config
    from experiments.eval_closed import EvalClosedConfig, markdown, run_eval_closed

    overrides = _overrides(args)
    cfg = load_config(EvalClosedConfig, args.config, overrides)
    out = args.out or Path("runs") / f"eval-closed-seed{cfg.seed}-n{cfg.episodes}"
    res = run_eval_closed(cfg, out, workers=args.workers, progress=not args.quiet,
                          backend=args.backend, address=args.address)
    print(markdown(res))
    print(f"wrote {out}/eval_closed.json, eval_closed.md, eval_closed.png, episodes/*.json, "
          f"config.toml" + (", *.gif" if cfg.animate else ""))
    return 0


def cmd_robustness(args: argparse.Namespace) -> int:
    from experiments.config import load_config
    from experiments.robustness import RobustnessConfig, markdown, run_robustness

    overrides = _overrides(args)
    cfg = load_config(RobustnessConfig, args.config, overrides)
    out = args.out or Path("runs") / f"robustness-n{cfg.episodes}"
    res = run_robustness(cfg, out, workers=args.workers, progress=not args.quiet)
    print(markdown(res, cfg))
    wrote = [f.name for f in (out / "robustness.json", out / "robustness.md",
                              out / "robustness.png", out / "robustness-open.png",
                              out / "config.toml") if f.exists()]
    print(f"wrote {out}/: {', '.join(wrote)}"
          + ("" if cfg.open_only else ", closed/<noise>-<level>/"))
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    import tomllib

    from experiments.config import apply_overrides, from_dict, load_config, to_dict
    from experiments.sweep import SweepConfig, markdown, run_sweep
    from experiments.train import TrainConfig

    data: dict = {}
    if args.train_config:  # the recipe; --config and --set come on top of it
        data["train"] = to_dict(load_config(TrainConfig, args.train_config))
    if args.config:
        top = tomllib.loads(Path(args.config).read_text())
        data = {**data, **top, "train": {**data.get("train", {}), **top.get("train", {})}}
    overrides = _overrides(args)
    cfg = from_dict(SweepConfig, apply_overrides(data, overrides))
    out = args.out or Path("runs") / "sweep"
    res = run_sweep(cfg, out, workers=args.workers, progress=not args.quiet)
    print(markdown(res))
    print(f"wrote {out}/sweep.json, sweep.md, sweep.png, config.toml, <cell>/, closed/")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from experiments.report import build_report

    if not (args.eval_open or args.eval_closed or args.robustness or args.sweep):
        raise ValueError("give at least one of --eval-open, --eval-closed, --robustness, "
                         "--sweep (finished run folders)")
    f = build_report(args.out, args.eval_open, args.eval_closed, args.robustness,
                     tuple(args.sweep))
    print(f"{len(f['claims'])} claim(s) tested; wrote {args.out}/report.md, findings.json")
    return 0


def cmd_guard(args: argparse.Namespace) -> int:
    from experiments.guard import GuardConfig, markdown, run_guard

    res = run_guard(args.reference, args.candidate, args.out,
                    GuardConfig(pdms_margin=args.pdms_margin, success_margin=args.success_margin))
    print(markdown(res))
    print(f"wrote {args.out}/guard.json, guard.md")
    return 0 if res["passed"] else 1


def cmd_dagger(args: argparse.Namespace) -> int:
    from experiments.config import load_config, save_toml
    from experiments.dagger import DaggerConfig, markdown, run_dagger

    overrides = _overrides(args)
    cfg = load_config(DaggerConfig, args.config, overrides)
    out = args.out or Path("runs") / f"dagger-{Path(cfg.checkpoint).parent.name}"
    res = run_dagger(cfg, out, workers=args.workers, progress=not args.quiet,
                     backend=args.backend, address=args.address)
    save_toml(out / "config.toml", cfg)
    print(markdown(res))
    print(f"wrote {out}/dagger.json, dagger.md, dagger.png, config.toml, round-*/data, "
          f"round-*/train")
    return 0


def cmd_protocol(args: argparse.Namespace) -> int:
    from experiments.protocol import load_protocol, run_protocol

    cfg = load_protocol(args.config, _overrides(args))
    out = args.out or Path("runs") / f"protocol-{cfg.name}"
    res = run_protocol(cfg, out, progress=not args.quiet)
    print(res["findings"])
    print(f"wrote {out}/ (data, train, test, test-dense, dev) and results/{cfg.name}/ "
          f"(findings.json, findings.md, protocol.toml: commit these)")
    return 0


def cmd_study(args: argparse.Namespace) -> int:
    import time

    from experiments.config import load_config
    from experiments.study import PRESETS, StudyConfig, run_study

    if args.preset not in PRESETS:
        raise ValueError(f"unknown preset {args.preset!r}; known: {sorted(PRESETS)}")
    cfg = load_config(StudyConfig, args.config, _overrides(args, backend=args.backend,
                                                            address=args.address),
                      base=PRESETS[args.preset])
    out = args.out or Path("runs") / f"study-{args.preset}"
    t = time.perf_counter()
    run_study(cfg, out, progress=not args.quiet)
    print(f"\nwrote {out}/report.md (+ report.json, stage_times.json, PNGs, GIF + MP4) in "
          f"{(time.perf_counter() - t) / 60:.1f} min")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fump", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("demo", help="drive a dozen vehicles on a procedural map, headless")
    _add_config_args(p)
    _field(p, "--family", DEMO, "map.family", help="map family (straight, curve, intersection, "
                                                   "roundabout, merge, uturn)")
    _field(p, "--vehicles", DEMO, "vehicles")
    _field(p, "--seed", DEMO, "seed")
    p.add_argument("--out", type=Path, default=None, help="run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("sysid", help="identify the MPC model's parameters from MuJoCo runs")
    p.add_argument("--vehicle", default="car", help="vehicle class")
    p.add_argument("--out", type=Path, default=None,
                   help="output JSON (default runs/sysid/<vehicle>.json; the MPC's own "
                        "parameters are mpc/params/<vehicle>.json)")
    p.set_defaults(func=cmd_sysid)

    p = sub.add_parser("generate", help="simulate expert scenes and write the demonstration "
                                        "dataset (resumable)")
    _add_config_args(p)
    _field(p, "--scenes", GENERATE, "scenes")
    _field(p, "--seed", GENERATE, "seed")
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--out", type=Path, default=None, help="dataset folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_backend_args(p)
    p.set_defaults(func=cmd_generate)

    p = sub.add_parser("data", help="dataset statistics and plots (stats), expert quality "
                                    "over seeded episodes of every family (quality)")
    p.add_argument("action", choices=["stats", "quality"], help="what to compute")
    p.add_argument("dataset", type=Path, nargs="?", default=None, help="dataset folder (stats)")
    _add_config_args(p)
    _field(p, "--episodes", "experiments.data_tools:QualityConfig", "episodes")
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_data)

    p = sub.add_parser("train", help="train a model variant on a generated dataset "
                                     "(resumable: rerun with the same --out)")
    _add_config_args(p)
    for flag, path in (("--variant", "model.variant"), ("--data", "data"), ("--steps", "steps"),
                       ("--seed", "seed"), ("--device", "device")):
        _field(p, flag, "experiments.train:TrainConfig", path)
    p.add_argument("--out", type=Path, default=None, help="run folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("eval-open", help="open-loop tables (L2, collisions, motion, LT split, "
                                         "CEGR) of checkpoints and rule-based planners")
    _add_config_args(p)
    p.add_argument("checkpoints", nargs="*", type=Path, help="model checkpoints")
    _field(p, "--data", "experiments.eval_open:EvalOpenConfig", "data")
    _field(p, "--device", "experiments.eval_open:EvalOpenConfig", "device")
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_eval_open)

    p = sub.add_parser("probe", help="lateral-response probe of checkpoints: restoring "
                                     "fraction of a lateral shift, yaw-rate bump response")
    p.add_argument("checkpoints", nargs="*", type=Path, help="model checkpoints")
    p.add_argument("--data", type=Path, required=True, help="dataset folder (val split)")
    p.add_argument("--samples", type=int, default=256, help="validation samples probed")
    p.add_argument("--shift", type=float, default=0.5, help="lateral shift [m]")
    p.add_argument("--yaw-rate", type=float, default=0.05, help="yaw-rate bump [rad/s]")
    p.add_argument("--device", default="cpu", choices=["auto", "cpu", "cuda"],
                   help="where the models run (models.device)")
    p.add_argument("--out", type=Path, default=None, help="output folder")
    p.set_defaults(func=cmd_probe)

    p = sub.add_parser("eval-closed", help="closed loop: planners -> tracking MPC -> MuJoCo "
                                           "among expert traffic, PDMS / DS / success "
                                           "(resumable)")
    _add_config_args(p)
    for flag, path in (("--planner", "planners"), ("--scenarios", "splits"),
                       ("--episodes", "episodes"), ("--seed", "seed"),
                       ("--tracker", "closed_loop.tracker"), ("--mode", "closed_loop.mode"),
                       ("--animate", "animate"), ("--device", "device")):
        _field(p, flag, "experiments.eval_closed:EvalClosedConfig", path)
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--out", type=Path, default=None, help="run folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    _add_backend_args(p)
    p.set_defaults(func=cmd_eval_closed)

    p = sub.add_parser("robustness", help="noise-injection study: every planner under "
                                          "perception and physics noises at three "
                                          "severities, closed and open loop, RCE (resumable)",
                       epilog="example: fump robustness --planner pdm_closed --planner "
                              "runs/v2/fump/last.pt --data data/v2-n400 --noise gaussian "
                              "--noise friction --workers 2")
    _add_config_args(p)
    for flag, path in (("--planner", "planners"), ("--noise", "noises"), ("--levels", "levels"),
                       ("--scenarios", "splits"), ("--episodes", "episodes"), ("--data", "data"),
                       ("--open-scenes", "open_scenes"), ("--open-only", "open_only")):
        _field(p, flag, "experiments.robustness:RobustnessConfig", path)
    p.add_argument("--workers", type=int, default=1, help="worker processes")
    p.add_argument("--out", type=Path, default=None, help="run folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_robustness)

    p = sub.add_parser("sweep", help="one training recipe over a grid of config values: "
                                     "train every cell, drive them all, one table (resumable)")
    _add_config_args(p)
    p.add_argument("--train-config", default=None,
                   help="TOML of the recipe every cell starts from (a run's config.toml)")
    for flag, path in (("--grid", "grid"), ("--seeds", "seeds"), ("--scenarios", "splits"),
                       ("--episodes", "episodes"), ("--oracle", "oracle")):
        _field(p, flag, "experiments.sweep:SweepConfig", path)
    p.add_argument("--workers", type=int, default=1, help="closed-loop worker processes")
    p.add_argument("--out", type=Path, default=None, help="run folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="the report (Findings, tables, glossary) from finished "
                                      "eval-open / eval-closed / robustness / sweep runs")
    p.add_argument("--eval-open", type=Path, default=None, help="eval-open run folder or JSON")
    p.add_argument("--eval-closed", type=Path, default=None,
                   help="eval-closed run folder or JSON")
    p.add_argument("--robustness", type=Path, default=None, help="robustness run folder")
    p.add_argument("--sweep", type=Path, action="append", default=[],
                   help="sweep run folder (repeat)")
    p.add_argument("--out", type=Path, default=Path("runs/report"), help="report folder")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("guard", help="closed-loop guard of a training recipe: a candidate's "
                                     "eval-closed run against a reference recipe's on the "
                                     "same scenes, per variant over the training seeds")
    p.add_argument("--reference", type=Path, required=True,
                   help="eval-closed run folder of the reference recipe's checkpoints")
    p.add_argument("--candidate", type=Path, required=True,
                   help="eval-closed run folder of the candidate recipe's checkpoints")
    p.add_argument("--pdms-margin", type=float, default=0.03,
                   help="the candidate's mean PDMS may be this much below the reference's")
    p.add_argument("--success-margin", type=float, default=0.05,
                   help="the candidate's mean success may be this much below the reference's")
    p.add_argument("--out", type=Path, default=Path("runs/guard"), help="output folder")
    p.set_defaults(func=cmd_guard)

    p = sub.add_parser("dagger", help="closed-loop data for a learned planner: drive, label "
                                      "with the privileged expert, fine-tune (resumable)")
    _add_config_args(p)
    for flag, path in (("--checkpoint", "checkpoint"), ("--data", "data"), ("--rounds", "rounds"),
                       ("--scenes", "scenes"), ("--steps", "steps"), ("--beta", "beta"),
                       ("--scenes-from", "scenes_from"), ("--device", "device")):
        _field(p, flag, "experiments.dagger:DaggerConfig", path)
    p.add_argument("--workers", type=int, default=1, help="worker processes (collection)")
    p.add_argument("--out", type=Path, default=None, help="run folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_backend_args(p)
    p.set_defaults(func=cmd_dagger)

    p = sub.add_parser("protocol", help="the study's fixed protocol on the sealed test "
                                        "scenes: train every variant x seeds, drive test "
                                        "and dev scenes, corrected statistics (resumable)")
    p.add_argument("--config", type=Path, default=None,
                   help="protocol file (default experiments/configs/protocol.toml)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="KEY=VALUE", help="override a protocol field, e.g. workers=1")
    p.add_argument("--out", type=Path, default=None, help="run folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_protocol)

    p = sub.add_parser("study", help="the whole study: data -> training -> open and closed "
                                     "loop -> report.md (resumable)")
    _add_config_args(p)
    p.add_argument("--preset", default="quick", help="quick (~5 min here) or full (hours: "
                                                     "run it a stage at a time, --until)")
    _field(p, "--until", "experiments.study:StudyConfig", "until")
    _field(p, "--workers", "experiments.study:StudyConfig", "workers")
    p.add_argument("--out", type=Path, default=None, help="run folder (rerun to resume)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    _add_backend_args(p)
    p.set_defaults(func=cmd_study)

    p = sub.add_parser("bench", help="benchmarks that print ratios to a same-run reference")
    p.add_argument("target", choices=["sim", "mpc", "generate", "model", "closed", "env", "gpu",
                                        "batching"],
                   help="what to benchmark (gpu: training and planning on the device beside "
                        "the CPU, under 10 min; batching: whether one batched forward can "
                        "plan several closed-loop episodes)")
    p.add_argument("--device", default=None, choices=["auto", "cpu", "cuda"],
                   help="model: where the models run (default cpu); gpu: the device measured "
                        "beside the CPU (default auto)")
    p.add_argument("--checkpoint", default=None, help="closed: a FUMP checkpoint (default: "
                                                      "untrained weights, same cost)")
    p.add_argument("--seconds", type=float, default=2.0, help="wall time per measurement")
    p.add_argument("--backend", default="local", choices=["local", "ray"],
                   help="generate: also time the Ray backend beside the local pool")
    p.set_defaults(func=cmd_bench)
    helps = {a.dest: a.help for a in sub._choices_actions}
    for name, sp in sub.choices.items():
        sp.formatter_class = _Formatter
        sp.description = sp.description or helps.get(name)
        if name in EXAMPLES:
            sp.epilog = "example:\n  " + EXAMPLES[name]
    return parser


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Help with the defaults shown where a flag has one of its own (flags left at None take
    the config's value, which ``--config`` / ``--set`` decide)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        if "%(default)" not in h and action.default not in (None, False, [],
                                                             argparse.SUPPRESS):
            h += " (default: %(default)s)"
        return h


EXAMPLES = {
    "demo": "fump demo --family intersection --vehicles 12 --seed 3 --out runs/demo-intersection",
    "sysid": "fump sysid --vehicle car",
    "generate": "fump generate --scenes 200 --workers 2 --out data/demos",
    "data": "fump data stats data/demos",
    "train": "fump train --variant fump --data data/demos --steps 1500 --out runs/fump\n"
             "  torchrun --standalone --nproc_per_node 2 -m experiments.cli train --variant fump "
             "--data data/demos --out runs/fump   # DDP, same results",
    "eval-open": "fump eval-open runs/*/last.pt --data data/demos --out runs/eval-open",
    "probe": "fump probe runs/fump/last.pt --data data/demos",
    "eval-closed": "fump eval-closed --planner pdm_closed --planner runs/fump/last.pt "
                   "--scenarios adversarial --episodes 3 --workers 2 --out runs/closed",
    "robustness": "fump robustness --planner pdm_closed --planner runs/fump/last.pt "
                  "--data data/demos --noise gaussian --workers 2 --out runs/rob",
    "sweep": "fump sweep --train-config runs/fump/config.toml --grid model.memory_gamma=0.2,0.4 "
             "--episodes 3 --out runs/sweep",
    "report": "fump report --eval-open runs/eval-open --eval-closed runs/closed --out "
              "runs/report",
    "guard": "fump guard --reference runs/closed-v2 --candidate runs/closed-v3 --out "
             "runs/guard-v3",
    "dagger": "fump dagger --checkpoint runs/fump/last.pt --data data/demos --rounds 3 "
              "--out runs/dagger-fump",
    "study": "fump study --preset quick",
    "protocol": "fump protocol --config experiments/configs/protocol.toml --out runs/protocol",
    "bench": "fump bench sim",
}
"""One example per subcommand, shown under its --help."""


CONFIG_FILES = {"config.toml", "config.json", "provenance.json"}


def _entries(args: argparse.Namespace) -> set[Path]:
    """The folders a command may create: its --out (if given) and what is under runs/."""
    out = getattr(args, "out", None)
    roots = [Path("runs")] + ([Path(out).parent] if out else [])
    return {p for r in roots if r.is_dir() for p in r.iterdir()}


def _absent_roots(args: argparse.Namespace) -> set[Path]:
    """The highest missing folders a command may create: runs/ and --out's first missing
    ancestor (a command that fails removes them again when it leaves nothing in them)."""
    out = getattr(args, "out", None)
    found = set()
    for p in [Path("runs")] + ([Path(out)] if out else []):
        top = None
        for q in [p, *p.parents]:
            if str(q) in ("", ".") or q.exists():
                break
            top = q
        if top is not None:
            found.add(top)
    return found


def _only_configs(folder: Path) -> bool:
    return all(p.is_dir() or p.name in CONFIG_FILES for p in folder.rglob("*"))


def _remove_new_empty_runs(before: set[Path], absent: set[Path],
                           args: argparse.Namespace) -> None:
    """After a user error: remove the run folders this command created that hold nothing
    but its config files (a folder with any result in it is kept, so nothing is lost), and
    the missing parents it created for them (runs/, --out's)."""
    import shutil

    for p in sorted(_entries(args) - before) + sorted(absent):
        if p.is_dir() and not p.is_symlink() and _only_configs(p):
            shutil.rmtree(p)


def _check_workers(args: argparse.Namespace) -> None:
    workers = getattr(args, "workers", None)
    if workers is not None and workers < 1:
        raise ValueError(f"--workers must be >= 1, got {workers}")


def _check_out(args: argparse.Namespace) -> None:
    """A run or dataset folder given as --out must not be an existing file (sysid's --out is
    its one JSON file)."""
    out = getattr(args, "out", None)
    if out is not None and args.command != "sysid" and Path(out).exists() \
            and not Path(out).is_dir():
        raise ValueError(f"--out {out} is an existing file, not a folder: give a folder "
                         f"(new or one of this command's to resume)")


def main(argv: list[str] | None = None) -> int:
    from experiments.runtime.tasks import TaskError

    args = build_parser().parse_args(argv)
    before, absent = _entries(args), _absent_roots(args)
    try:
        _check_out(args)
        _check_workers(args)
        code = args.func(args)
        out = getattr(args, "out", None)
        if code == 0 and out is not None and Path(out).is_dir():
            from experiments.config import write_provenance

            write_provenance(out)  # the commit and package versions of the run
        return code
    except (ValueError, FileNotFoundError) as e:  # bad input: one line naming it, no traceback
        print(f"fump {args.command}: error: {e}", file=sys.stderr)
        _remove_new_empty_runs(before, absent, args)
        return 2
    except TaskError as e:  # a task raised: it is named; what finished before is kept
        print(f"fump {args.command}: error: {e}; the finished work is kept, rerun the same "
              f"command to resume", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"fump {args.command}: interrupted; rerun the same command to resume",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
