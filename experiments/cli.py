"""The ``fump`` command line: one entry point, one subcommand per experiment."""

from __future__ import annotations

import argparse
import functools
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any


def _add_backend_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--backend", default=None if p.prog.endswith("study") else "local",
                   choices=["local", "ray"],
                   help="where the tasks run: local processes or a Ray cluster (pip install "
                        "-e '.[distributed]'); the results are the same")
    p.add_argument("--address", default=None,
                   help="address of an existing Ray cluster (default: Ray starts a local one)")


def _add_config_args(p: argparse.ArgumentParser, help: str = "TOML config file") -> None:
    p.add_argument("--config", type=Path, default=None, help=help)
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
    return list(getattr(args, "overrides", [])) + [f"{k}={literal(v)}"
                                                   for k, v in given.items()
                                                   if v is not None and v != []]


FIELD = "field__"
"""Prefix of the argparse destinations of config-field flags."""
_NUMBER = {"int": int, "float": float}


def _field(p: argparse.ArgumentParser, flag: str, where: str, path: str, **kw) -> None:
    """A flag that sets config field ``path`` (dotted) of the dataclass ``where``
    (``"module:Class"``). Its type and its help come from the field's annotation and
    docstring (experiments.kit.config.field_source, read without importing the module); a
    tuple field repeats the flag, a bool one is a switch. Left out, the field keeps the
    config's value (``--config``, ``--set``, the preset)."""
    import ast
    import re

    from experiments.kit.config import field_source

    ann, doc, default = field_source(where, path)
    doc = re.sub(r":\w+:`([^`]*)`", r"\1", doc).replace("``", "")
    kw.setdefault("help", doc)
    try:  # a literal default (not a factory) is shown
        value = ast.literal_eval(default)
    except (ValueError, SyntaxError):
        value = None
    repeat = ann.startswith("tuple[")
    if not flag.startswith("-"):  # a positional: the help as given
        pass
    elif isinstance(value, tuple):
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
    if not flag.startswith("-"):  # positional: its dest is its name, shown as the flag
        if kw.pop("action", None) == "append":
            kw["nargs"] = "*"
        kw.pop("metavar", None)
        p.add_argument(FIELD + path.replace(".", "__"), metavar=flag, **kw)
        return
    if kw.get("action") == "append":
        kw.setdefault("default", [])
    p.add_argument(flag, dest=FIELD + path.replace(".", "__"), **kw)


@dataclass(frozen=True)
class Command:
    """One row of the command table, from which the parser and the run are built.

    A command loads its config (``config``, a ``"module:Class"`` dataclass, from
    ``--config``, ``--set`` and its field flags; ``load``, a ``"module:function"``, does it
    instead where a command adds to that: it takes ``path`` (the config file), ``overrides``
    and any argument it names, and returns the config), calls ``run`` and prints
    ``text``'s account of the result, then what the run wrote (``wrote``: the names, globs
    allowed, that exist under ``--out``). Functions are named as ``"module:function"`` and
    imported when the command runs (building the parser imports neither torch nor MuJoCo);
    each is called with the arguments it names of: ``cfg``, ``out``, ``res`` (run's result),
    ``minutes`` (the run's wall time), ``progress``, ``workers``, ``backend``, ``address``
    and the command's plain ``args`` (their argparse destinations).
    """

    name: str
    help: str
    run: str
    config: str | None = None
    load: str | None = None
    fields: tuple[tuple, ...] = ()
    """(flag, field path[, argparse keywords]): flags that set a config field (:func:`_field`);
    a flag without a leading dash is positional."""
    args: tuple[tuple, ...] = ()
    """(flag, argparse keywords): plain arguments, passed to the functions by name."""
    out: str | None = None
    """The default ``--out``: a format of ``cfg`` and the plain arguments, or a
    ``"module:function"`` of them; None: no ``--out``."""
    out_help: str = "run folder (rerun to resume)"
    config_help: str = "TOML config file"
    options: tuple[str, ...] = ("config", "quiet")
    """Standard flags: config (--config, --set), quiet, workers, backend (--backend,
    --address)."""
    workers_help: str = "worker processes"
    text: str | None = None
    wrote: str = ""
    example: str = ""
    exit: Callable[[Any], int] | None = None
    """The exit code from the result (default 0)."""


DEMO, GENERATE = "experiments.stages.demo:DemoConfig", "experiments.stages.generate:GenerateConfig"
EVAL_CLOSED, ROBUSTNESS = ("experiments.stages.eval_closed:EvalClosedConfig",
                           "experiments.studies.robustness:RobustnessConfig")

COMMANDS = (
    Command(
        "demo", "drive a dozen vehicles on a procedural map, headless",
        run="experiments.stages.demo:run_demo", config=DEMO,
        fields=(("--family", "map.family",
                 {"help": "map family (straight, curve, intersection, roundabout, merge, "
                          "uturn)"}),
                ("--vehicles", "vehicles"), ("--seed", "seed")),
        out="runs/demo-{cfg.map.family}-seed{cfg.seed}", out_help="run folder",
        text="experiments.stages.demo:summary_text",
        wrote="topdown.png, summary.json, config.toml, states.npy",
        example="fump demo --family intersection --vehicles 12 --seed 3 "
                "--out runs/demo-intersection"),
    Command(
        "sysid", "identify the MPC model's parameters from MuJoCo runs",
        run="experiments.stages.sysid:main", options=(),
        args=(("--vehicle", {"default": "car", "help": "vehicle class"}),),
        out="experiments.stages.sysid:default_out",
        out_help="output JSON (default runs/sysid/<vehicle>.json; the MPC's own parameters "
                 "are mpc/params/<vehicle>.json)",
        text="experiments.stages.sysid:summary_text", example="fump sysid --vehicle car"),
    Command(
        "generate", "simulate expert scenes and write the demonstration dataset (resumable)",
        run="experiments.stages.generate:generate", config=GENERATE,
        load="experiments.stages.generate:load_generate",
        fields=(("--scenes", "scenes"), ("--seed", "seed")),
        out="experiments.stages.generate:default_out", out_help="dataset folder (rerun to resume)",
        options=("config", "workers", "quiet", "backend"),
        text="experiments.stages.generate:summary_text",
        wrote="manifest.json, config.json, shard-*.npz",
        example="fump generate --scenes 200 --workers 2 --out data/demos"),
    Command(
        "data", "dataset statistics and plots (stats), expert quality over seeded episodes "
                "of every family (quality)",
        run="experiments.stages.data_tools:run_data",
        config="experiments.stages.data_tools:QualityConfig",
        args=(("action", {"choices": ["stats", "quality"], "help": "what to compute"}),
              ("dataset", {"type": Path, "nargs": "?", "default": None,
                           "help": "dataset folder (stats)"})),
        fields=(("--episodes", "episodes"),),
        out="experiments.stages.data_tools:default_out", out_help="output folder",
        text="experiments.stages.data_tools:summary_text",
        wrote="stats.json, stats.md, gallery.png, ego_futures.png, manoeuvres.png, "
              "quality.json, quality.md, config.toml",
        example="fump data stats data/demos"),
    Command(
        "train", "train a model variant on a generated dataset (resumable: rerun with the "
                 "same --out)",
        run="experiments.stages.train:train", config="experiments.stages.train:TrainConfig",
        fields=(("--variant", "model.variant"), ("--data", "data"), ("--steps", "steps"),
                ("--seed", "seed"), ("--device", "device")),
        out="runs/train-{cfg.model.variant}-seed{cfg.seed}", out_help="run folder",
        text="experiments.stages.train:summary_text",
        wrote="last.pt, best.pt, metrics.csv, loss_curve.png, summary.json, config.toml",
        example="fump train --variant fump --data data/demos --steps 1500 --out runs/fump\n"
                "  torchrun --standalone --nproc_per_node 2 -m experiments.cli train "
                "--variant fump --data data/demos --out runs/fump   # DDP, same results"),
    Command(
        "eval-open", "open-loop tables (L2, collisions, motion, LT split, CEGR) of "
                     "checkpoints and rule-based planners",
        run="experiments.stages.eval_open:run_eval_open",
        config="experiments.stages.eval_open:EvalOpenConfig",
        fields=(("checkpoints", "checkpoints", {"type": Path, "help": "model checkpoints"}),
                ("--data", "data"), ("--device", "device")),
        out="experiments.stages.eval_open:default_out", out_help="output folder",
        text="experiments.stages.eval_open:markdown",
        wrote="eval_open.json, eval_open.md, config.toml",
        example="fump eval-open runs/*/last.pt --data data/demos --out runs/eval-open"),
    Command(
        "probe", "lateral-response probe of checkpoints: restoring fraction of a lateral "
                 "shift, yaw-rate bump response",
        run="experiments.stages.probe:run_probe", config="experiments.stages.probe:ProbeConfig",
        fields=(("checkpoints", "checkpoints", {"type": Path, "help": "model checkpoints"}),
                ("--data", "data"), ("--samples", "samples"),
                ("--shift", "shift"), ("--yaw-rate", "yaw_rate"), ("--device", "device")),
        out="runs/probe", out_help="output folder", options=("config",),
        text="experiments.stages.probe:markdown", wrote="probe.json, probe.md",
        example="fump probe runs/fump/last.pt --data data/demos"),
    Command(
        "eval-closed", "closed loop: planners -> tracking MPC -> MuJoCo among expert "
                       "traffic, PDMS / DS / success (resumable)",
        run="experiments.stages.eval_closed:run_eval_closed", config=EVAL_CLOSED,
        fields=(("--planner", "planners"), ("--scenarios", "splits"),
                ("--episodes", "episodes"), ("--seed", "seed"),
                ("--tracker", "closed_loop.tracker"), ("--mode", "closed_loop.mode"),
                ("--animate", "animate"), ("--device", "device"),
                ("--tail-data", "tail_data"), ("--batch-scenes", "batch_scenes")),
        out="runs/eval-closed-seed{cfg.seed}-n{cfg.episodes}",
        options=("config", "workers", "quiet", "backend"),
        text="experiments.stages.eval_closed:markdown",
        wrote="eval_closed.json, eval_closed.md, eval_closed.png, episodes/*.json, "
              "config.toml, *.gif",
        example="fump eval-closed --planner pdm_closed --planner runs/fump/last.pt "
                "--scenarios adversarial --episodes 3 --workers 2 --out runs/closed"),
    Command(
        "robustness", "noise-injection study: every planner under perception and physics "
                      "noises at three severities, closed and open loop, RCE (resumable)",
        run="experiments.studies.robustness:run_robustness", config=ROBUSTNESS,
        fields=(("--planner", "planners"), ("--noise", "noises"), ("--levels", "levels"),
                ("--scenarios", "splits"), ("--episodes", "episodes"), ("--data", "data"),
                ("--open-scenes", "open_scenes"), ("--open-only", "open_only")),
        out="runs/robustness-n{cfg.episodes}", options=("config", "workers", "quiet"),
        text="experiments.studies.robustness:markdown",
        wrote="robustness.json, robustness.md, robustness.png, robustness-open.png, "
              "config.toml, closed/*-*/",
        example="fump robustness --planner pdm_closed --planner runs/fump/last.pt "
                "--data data/demos --noise gaussian --workers 2 --out runs/rob"),
    Command(
        "sweep", "one training recipe over a grid of config values: train every cell, "
                 "drive them all, one table (resumable)",
        run="experiments.studies.sweep:run_sweep", config="experiments.studies.sweep:SweepConfig",
        load="experiments.studies.sweep:load_sweep",
        args=(("--train-config", {"default": None, "help": "TOML of the recipe every cell "
                                  "starts from (a run's config.toml)"}),),
        fields=(("--grid", "grid"), ("--seeds", "seeds"), ("--scenarios", "splits"),
                ("--episodes", "episodes"), ("--oracle", "oracle")),
        out="runs/sweep", options=("config", "workers", "quiet"),
        workers_help="closed-loop worker processes", text="experiments.studies.sweep:markdown",
        wrote="sweep.json, sweep.md, sweep.png, config.toml, */, closed/",
        example="fump sweep --train-config runs/fump/config.toml "
                "--grid model.memory_gamma=0.2,0.4 --episodes 3 --out runs/sweep"),
    Command(
        "report", "the report (Findings, tables, glossary) from finished eval-open / "
                  "eval-closed / robustness / sweep runs",
        run="experiments.studies.report:build_report", options=(),
        args=(("--eval-open", {"type": Path, "default": None,
                               "help": "eval-open run folder or JSON"}),
              ("--eval-closed", {"type": Path, "default": None,
                                 "help": "eval-closed run folder or JSON"}),
              ("--robustness", {"type": Path, "default": None, "help": "robustness run folder"}),
              ("--sweep", {"dest": "sweeps", "metavar": "SWEEP", "type": Path, "action": "append",
                           "default": [],
                           "help": "sweep run folder (repeat)"})),
        out="runs/report", out_help="report folder", text="experiments.studies.report:summary_text",
        wrote="report.md, findings.json",
        example="fump report --eval-open runs/eval-open --eval-closed runs/closed "
                "--out runs/report"),
    Command(
        "guard", "closed-loop guard of a training recipe: a candidate's eval-closed run "
                 "against a reference recipe's on the same scenes, per variant over the "
                 "training seeds",
        run="experiments.studies.guard:run_guard", config="experiments.studies.guard:GuardConfig",
        options=(),
        args=(("--reference", {"type": Path, "required": True, "help": "eval-closed run "
                               "folder of the reference recipe's checkpoints"}),
              ("--candidate", {"type": Path, "required": True, "help": "eval-closed run "
                               "folder of the candidate recipe's checkpoints"})),
        fields=(("--pdms-margin", "pdms_margin"), ("--success-margin", "success_margin")),
        out="runs/guard", out_help="output folder", text="experiments.studies.guard:markdown",
        wrote="guard.json, guard.md", exit=lambda res: 0 if res["passed"] else 1,
        example="fump guard --reference runs/closed-v2 --candidate runs/closed-v3 "
                "--out runs/guard-v3"),
    Command(
        "dagger", "closed-loop data for a learned planner: drive, label with the privileged "
                  "expert, fine-tune (resumable)",
        run="experiments.studies.dagger:run_dagger",
        config="experiments.studies.dagger:DaggerConfig",
        fields=(("--checkpoint", "checkpoint"), ("--data", "data"), ("--rounds", "rounds"),
                ("--scenes", "scenes"), ("--steps", "steps"), ("--beta", "beta"),
                ("--scenes-from", "scenes_from"), ("--device", "device")),
        out="experiments.studies.dagger:default_out", options=("config", "workers", "quiet",
        "backend"),
        workers_help="worker processes (collection)", text="experiments.studies.dagger:markdown",
        wrote="dagger.json, dagger.md, dagger.png, config.toml, round-*/data, round-*/train",
        example="fump dagger --checkpoint runs/fump/last.pt --data data/demos --rounds 3 "
                "--out runs/dagger-fump"),
    Command(
        "protocol", "the study's fixed protocol on the sealed test scenes: train every "
                    "variant x seeds, drive test and dev scenes, corrected statistics "
                    "(resumable)",
        run="experiments.studies.protocol:run_protocol",
        config="experiments.studies.protocol:ProtocolConfig",
        load="experiments.studies.protocol:load_protocol",
        config_help="protocol file (default experiments/configs/protocol.toml)",
        args=(("--unit", {"dest": "units", "metavar": "UNIT", "action": "append",
                          "default": [], "help": "run only this unit (repeat): references, "
                          "<variant>-s<seed> or a cell's <variant>-<cell>-s<seed>; "
                          "default: every unit not yet in results/<name>/units"}),),
        out="runs/protocol-{cfg.name}", text="experiments.studies.protocol:summary_text",
        example="fump protocol --config experiments/configs/protocol.toml --out runs/protocol"),
    Command(
        "study", "the whole study: data -> training -> open and closed loop -> report.md "
                 "(resumable)",
        run="experiments.studies.study:run_study", config="experiments.studies.study:StudyConfig",
        load="experiments.studies.study:load_study",
        args=(("--preset", {"default": "quick", "help": "quick (~5 min here) or full (hours: "
                            "run it a stage at a time, --until)"}),),
        fields=(("--until", "until"), ("--workers", "workers")),
        out="runs/study-{preset}", options=("config", "quiet", "backend"),
        text="experiments.studies.study:summary_text", example="fump study --preset quick"),
    Command(
        "bench", "benchmarks that print ratios to a same-run reference",
        run="experiments.bench.main:run", options=(), out=None,
        args=(("target", {"choices": ["sim", "mpc", "generate", "model", "closed", "env",
                                      "gpu", "batching"],
                          "help": "what to benchmark (gpu: training and planning on the "
                                  "device beside the CPU, under 10 min; batching: whether "
                                  "one batched forward can plan several closed-loop "
                                  "episodes)"}),
              ("--device", {"default": None, "choices": ["auto", "cpu", "cuda"],
                            "help": "model: where the models run (default cpu); gpu: the "
                                    "device measured beside the CPU (default auto)"}),
              ("--checkpoint", {"default": None, "help": "closed: a FUMP checkpoint "
                                "(default: untrained weights, same cost)"}),
              ("--seconds", {"type": float, "default": 2.0,
                             "help": "wall time per measurement"}),
              ("--backend", {"default": "local", "choices": ["local", "ray"],
                             "help": "generate: also time the Ray backend beside the local "
                                     "pool"})),
        exit=int, example="fump bench sim"),
)
"""Every ``fump`` command, in the order of ``fump --help``."""


def _resolve(name: str):
    """The object ``"module:attribute"`` names (imported now)."""
    import importlib

    module, attr = name.split(":")
    return getattr(importlib.import_module(module), attr)


def _call(fn: Callable, **available):
    """``fn`` called with the ``available`` arguments it names."""
    import inspect

    names = inspect.signature(fn).parameters
    return fn(**{k: v for k, v in available.items() if k in names})


def _plain_dests(cmd: Command) -> list[str]:
    return [kw.get("dest", flag.lstrip("-").replace("-", "_")) for flag, kw in cmd.args]


def _default_out(cmd: Command, cfg, plain: dict) -> Path | None:
    if cmd.out is None:
        return None
    if ":" in cmd.out:
        return Path(_call(_resolve(cmd.out), cfg=cfg, **plain))
    return Path(cmd.out.format(cfg=cfg, **plain))


def _written(out: Path, wrote: str) -> str:
    """The entries of ``wrote`` (names or globs) that exist under ``out``."""
    found = [w for w in (w.strip() for w in wrote.split(",")) if w
             and any(Path(out).glob(w.rstrip("/")))]
    return f"wrote {out}/: {', '.join(found)}" if found else ""


def run_command(cmd: Command, args: argparse.Namespace) -> int:
    """Load ``cmd``'s config from the parsed ``args``, run it, print its account."""
    import time

    plain = {d: getattr(args, d) for d in _plain_dests(cmd)}
    given = {"progress": not getattr(args, "quiet", False),
             "workers": getattr(args, "workers", 1), "backend": getattr(args, "backend", None),
             "address": getattr(args, "address", None), **plain}
    cfg = None
    if cmd.load:
        cfg = _call(_resolve(cmd.load), path=getattr(args, "config", None),
                    overrides=_overrides(args), **given)
    elif cmd.config:
        from experiments.kit.config import load_config

        cfg = load_config(_resolve(cmd.config), getattr(args, "config", None), _overrides(args))
    out = getattr(args, "out", None) or _default_out(cmd, cfg, plain)
    t = time.perf_counter()
    res = _call(_resolve(cmd.run), cfg=cfg, out=out, **given)
    minutes = (time.perf_counter() - t) / 60
    if not int(os.environ.get("RANK", "0")):  # under torchrun, rank 0 reports
        if cmd.text:
            print(_call(_resolve(cmd.text), res=res, cfg=cfg, out=out, minutes=minutes,
                        **plain))
        if cmd.wrote and out is not None and (done := _written(out, cmd.wrote)):
            print(done)
    return cmd.exit(res) if cmd.exit else 0


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(prog="fump", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    for cmd in COMMANDS:
        p = sub.add_parser(cmd.name, help=cmd.help, description=cmd.help,
                           formatter_class=_Formatter,
                           epilog="example:\n  " + cmd.example if cmd.example else None)
        for flag, kw in cmd.args:
            p.add_argument(flag, **kw)
        if "config" in cmd.options:
            _add_config_args(p, cmd.config_help)
        for flag, path, *kw in cmd.fields:
            _field(p, flag, cmd.config, path, **(kw[0] if kw else {}))
        if "workers" in cmd.options:
            p.add_argument("--workers", type=int, default=1, help=cmd.workers_help)
        if cmd.out is not None:
            shown = "" if "{" in cmd.out or ":" in cmd.out else f" (default: {cmd.out})"
            p.add_argument("--out", type=Path, default=None, help=cmd.out_help + shown)
        if "quiet" in cmd.options:
            p.add_argument("--quiet", action="store_true", help="no progress bars")
        if "backend" in cmd.options:
            _add_backend_args(p)
        p.set_defaults(func=functools.partial(run_command, cmd))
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
    from experiments.closedloop.tasks import TaskError

    args = build_parser().parse_args(argv)
    before, absent = _entries(args), _absent_roots(args)
    try:
        _check_out(args)
        _check_workers(args)
        code = args.func(args)
        out = getattr(args, "out", None)
        if code == 0 and out is not None and Path(out).is_dir():
            from experiments.kit.config import write_provenance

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
