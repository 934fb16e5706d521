"""``fump sweep``: one training recipe over a grid of config values -- every cell trained
(resumable) and driven in closed loop on the same test scenes -- and one table.

- **Grid**: ``key=v1,v2,...`` items over TrainConfig's dotted fields (``train_scenes=50,150``,
  ``model.memory_capacity=100,700``, ``model.variant=ego_only,fump``); the cells are their
  product, times ``seeds`` training seeds (seed = the recipe's seed + 0, 1, ...).
- **Cells** train in ``<out>/<key=value+...>[-s<k>]/`` (fump train's folder: rerun to resume;
  a finished cell is only read).
- **Closed loop**: one eval-closed run over every cell's ``last.pt`` in ``<out>/closed/``
  (``oracle``: FUMP cells also with the true ego state, ``+oracle``); a cell added later
  runs alone there.
- **Table**: per cell, its training seeds pooled: the final validation L2 avg and the
  closed-loop PDMS, success and DAC, mean ± 95 % t-interval over the seeds (over the scenes
  for a single seed, marked so).

The data-efficiency study is ``--grid model.variant=ego_only,fump --grid
train_scenes=50,150,0`` (0: all training scenes).
"""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.kit.config import apply_overrides, from_dict, save_toml, to_dict, write_json
from experiments.kit.tables import header
from experiments.stages.train import TrainConfig
from sim.files import write_atomic
from sim.scores import ENDPOINT_KEYS, KEY, scores_of


def parse_grid(items: tuple[str, ...]) -> list[tuple[str, list]]:
    """[(dotted key, [values])] of ``key=v1,v2`` items (values as TOML literals)."""
    import tomllib

    out = []
    for item in items:
        if "=" not in item:
            raise ValueError(f"SweepConfig.grid: {item!r} must look like key=v1,v2,...")
        key, raw = item.split("=", 1)
        vals = []
        for r in raw.split(","):
            try:
                vals.append(tomllib.loads(f"v = {r.strip()}")["v"])
            except tomllib.TOMLDecodeError:
                vals.append(r.strip())
        if not key.strip() or not vals or any(v == "" for v in vals):
            raise ValueError(f"SweepConfig.grid: {item!r} has an empty key or value")
        out.append((key.strip(), vals))
    return out


@dataclass(frozen=True)
class SweepConfig:
    """What the sweep trains and how its cells are driven."""

    train: TrainConfig = field(default_factory=TrainConfig)
    """The recipe every cell starts from."""
    grid: tuple[str, ...] = ()
    """``key=v1,v2,...`` over TrainConfig's dotted fields."""
    seeds: int = 1
    """Training seeds per cell."""
    splits: tuple[str, ...] = ("held_out",)
    """Closed-loop splits (eval-closed's); the first is tabulated."""
    episodes: int = 1
    """Closed-loop scenes per family."""
    seed: int = 7_000
    """Root seed of the closed-loop test scenes."""
    oracle: bool = False
    """Also drive the cells of variants with the state predictor with the true ego state."""
    workers_closed: int = 0
    """Closed-loop worker processes (0: the command's --workers)."""
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)

    def __post_init__(self) -> None:
        if not self.grid:
            raise ValueError("SweepConfig.grid is empty: give at least one key=v1,v2")
        if self.seeds < 1 or self.episodes < 1:
            raise ValueError("SweepConfig.seeds and episodes must be >= 1")
        base = to_dict(self.train)
        for key, vals in parse_grid(self.grid):
            for v in vals:  # every value must make a valid TrainConfig (names the field)
                from_dict(TrainConfig, apply_overrides(base, [f"{key}={json.dumps(v)}"]),
                          f"SweepConfig.grid {key}")


def cell_name(values: dict) -> str:
    """The folder name of a cell: ``variant=fump+train_scenes=50`` (last key parts)."""
    return "+".join(f"{k.split('.')[-1]}={v}" for k, v in values.items())


def cells(cfg: SweepConfig) -> list[dict]:
    """Every cell: {"values": {key: value}, "seed": s, "name": folder, "train": TrainConfig}."""
    grid = parse_grid(cfg.grid)
    base = to_dict(cfg.train)
    out = []
    for combo in itertools.product(*[v for _, v in grid]):
        values = dict(zip([k for k, _ in grid], combo, strict=True))
        over = [f"{k}={json.dumps(v)}" for k, v in values.items()]
        for s in range(cfg.seeds):
            tc = from_dict(TrainConfig, apply_overrides(
                base, over + [f"seed={cfg.train.seed + s}"]), "sweep cell")
            name = cell_name(values) + ("" if s == 0 else f"-s{s}")
            out.append({"values": values, "seed": tc.seed, "name": name, "train": tc})
    return out


def run_sweep(cfg: SweepConfig, out: Path, workers: int = 1, progress: bool = True) -> dict:
    """Train every cell (resumable), drive them all, aggregate, write the table."""
    from experiments.closedloop.splits import SPLITS
    from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed
    from experiments.stages.open_metrics import t_interval
    from experiments.stages.train import train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "config.toml", cfg)
    write_json(out / "config.json", to_dict(cfg))
    cs = cells(cfg)
    summaries = {}
    for k, c in enumerate(cs):
        if progress:
            print(f"sweep: cell {k + 1}/{len(cs)} {c['name']}", flush=True)
        summaries[c["name"]] = train(c["train"], out / c["name"], progress=progress)
    specs = [str(out / c["name"] / "last.pt") for c in cs]
    if cfg.oracle:
        specs += [s + "+oracle" for s, c in zip(specs, cs, strict=True)
                  if c["train"].model.variant == "fump"]
    ec_cfg = EvalClosedConfig(planners=tuple(specs), splits=cfg.splits, episodes=cfg.episodes,
                              seed=cfg.seed, closed_loop=cfg.closed_loop)
    run_eval_closed(ec_cfg, out / "closed", workers=cfg.workers_closed or workers,
                    progress=progress)
    records = [json.loads(p.read_text()) for p in sorted((out / "closed" / "episodes")
                                                       .glob("*.json"))]
    by_spec = episodes_by_spec(records, set(SPLITS[cfg.splits[0]]))
    rows = []
    for oracle in (False, True) if cfg.oracle else (False,):
        for values in dict.fromkeys(json.dumps(c["values"], sort_keys=True) for c in cs):
            group = [c for c in cs if json.dumps(c["values"], sort_keys=True) == values]
            if oracle and group[0]["train"].model.variant != "fump":
                continue
            row = {"values": group[0]["values"], "oracle": oracle, "seeds": len(group),
                   "cells": [c["name"] for c in group],
                   "train_scenes": summaries[group[0]["name"]].get("train_scenes")}
            l2 = [summaries[c["name"]]["final"].get("val/l2_avg", math.nan) for c in group]
            row["val_l2_avg"] = list(t_interval(l2))
            per_seed = {}
            for c in group:
                spec = str(out / c["name"] / "last.pt") + ("+oracle" if oracle else "")
                per_seed[c["name"]] = by_spec.get(spec, [])
            row["episodes"] = sum(len(v) for v in per_seed.values())
            row["per"] = {}
            for key in ENDPOINT_KEYS:
                if len(group) >= 2:
                    vals = [float(np.mean([scores_of(r).value(key) for r in rs]))
                            for rs in per_seed.values() if rs]
                    row[key] = list(t_interval(vals)) + ["seeds"]
                else:
                    vals = [scores_of(r).value(key) for rs in per_seed.values()
                            for r in sorted(rs, key=lambda r: (r["family"], r["k"]))]
                    row[key] = (list(t_interval(vals)) if vals else [math.nan, math.nan]) + [
                        "scenes"]
                row["per"][key] = vals  # per seed, or per scene for a single seed
            rows.append(row)
    res = {"grid": [list(g) for g in parse_grid(cfg.grid)], "split": cfg.splits[0],
           "seed": cfg.seed, "episodes": cfg.episodes,
           "train_scenes": {c["name"]: summaries[c["name"]].get("train_scenes") for c in cs},
           "rows": rows}
    write_json(out / "sweep.json", res)
    write_atomic(out / "sweep.md", markdown(res))
    plot(res, out / "sweep.png")
    return res


def episodes_by_spec(records: list[dict], families: set[str]) -> dict[str, list[dict]]:
    """Episode records of the given families per planner spec, each scene (family, k) once.
    A folder can hold one episode under two file names: adding a cell of the same variant
    renames the labels (``fump`` becomes ``fump@<cell>``), and the episode is driven again
    under its new name while the old file stays."""
    out: dict[str, list[dict]] = {}
    seen = set()
    for r in records:
        key = (r["spec"], r["family"], r["k"])
        if r["family"] in families and key not in seen:
            seen.add(key)
            out.setdefault(r["spec"], []).append(r)
    return out


def load_result(path: str | Path) -> dict:
    """A sweep's ``sweep.json`` (or its folder), with the test scenes' root seed and scenes
    per family taken from the folder's ``config.json`` where the result predates them."""
    p = Path(path)
    folder, p = (p, p / "sweep.json") if p.is_dir() else (p.parent, p)
    if not p.exists():
        raise FileNotFoundError(f"sweep result {p} not found")
    res = json.loads(p.read_text())
    if ("seed" not in res or "episodes" not in res) and (folder / "config.json").exists():
        saved = json.loads((folder / "config.json").read_text())
        res.setdefault("seed", saved.get("seed"))
        res.setdefault("episodes", saved.get("episodes"))
    return res


def merge(results: list[tuple[str, dict]]) -> list[dict]:
    """Sweeps over the same grid keys, split and test scenes (root seed, scenes per family),
    joined into one result each (in first-seen order), so that cells trained in separate
    sweeps -- e.g. one variant per core -- share one table, plot and data-efficiency
    comparison. ``results``: (source, sweep.json).
    A cell (its values and ego state) found in two sources is an error naming both."""
    groups: dict[tuple, dict] = {}
    seen: dict[tuple, dict[str, str]] = {}
    for src, res in results:
        keys = tuple(k for k, _ in res["grid"])
        gid = (keys, res["split"], res.get("seed"), res.get("episodes"))
        if gid not in groups:
            groups[gid] = {"grid": [[k, []] for k in keys], "split": res["split"],
                           "seed": res.get("seed"), "episodes": res.get("episodes"),
                           "train_scenes": {}, "rows": [], "sources": []}
            seen[gid] = {}
        g = groups[gid]
        g["sources"].append(src)
        for (_, vals), (_, more) in zip(g["grid"], res["grid"], strict=True):
            vals += [v for v in more if v not in vals]
        g["train_scenes"].update(res.get("train_scenes", {}))
        for r in res["rows"]:
            cell_id = json.dumps([r["values"], r["oracle"]], sort_keys=True)
            if cell_id in seen[gid]:
                raise ValueError(f"sweep cell {cell_name(r['values'])} (oracle={r['oracle']}) "
                                 f"is in both {seen[gid][cell_id]} and {src}: give each cell "
                                 f"once")
            seen[gid][cell_id] = src
            g["rows"].append(r)
    for g in groups.values():
        g["rows"].sort(key=lambda r, g=g: _row_order(g, r))
    return list(groups.values())


def _row_order(res: dict, row: dict) -> tuple:
    """A joined table's order: by each grid key's values in grid order, except training
    scenes, ordered by the number really used (so 0, all of them, sits at its count), the
    oracle rows after the model's."""
    out = []
    for k, vals in res["grid"]:
        if k == "train_scenes":
            out.append(row.get("train_scenes") or row["values"][k] or math.inf)
        else:
            out.append(vals.index(row["values"][k]))
    return (*out, row["oracle"])


def value_text(key: str, value) -> str:
    """A grid value for a table: ``train_scenes = 0`` is every scene of the data."""
    return "all" if key == "train_scenes" and value == 0 else str(value)


def over_text(units: set[str]) -> str:
    """What intervals or tests over cells of these units ("seeds", "scenes") run over."""
    if units == {"seeds"}:
        return "over the training seeds"
    if units == {"scenes"}:
        return "over the scenes of one training seed"
    return "over the training seeds, or over the scenes where a cell has one seed"


def interval_text(res: dict) -> str:
    """What the sweep's intervals run over: the seeds, the scenes, or both."""
    return "95 % t-interval " + over_text({r["pdms"][2] for r in res["rows"]
                                           if not r["oracle"]})


def _pm(v: list, nd: int = 3) -> str:
    m, h = v[0], v[1]
    if m is None or not math.isfinite(m):
        return "–"
    return f"{m:.{nd}f}" + ("" if h is None or not math.isfinite(h) else f" ± {h:.{nd}f}")


def markdown(res: dict) -> str:
    keys = [k for k, _ in res["grid"]]
    lines = ["# Sweep", "",
             f"Closed loop on the {res['split']} split. Each cell: mean ± 95 % t-interval over "
             "its training seeds, or over the scenes where it has one seed (the CI column "
             "says which). **val L2 avg** [m]: the final validation open-loop ego L2 of "
             "training; **PDMS** (0-1), **success** (0-1), **DAC** (0-1): closed loop "
             "through the MPC in MuJoCo.", ""]
    if len(res.get("sources", [])) > 1:
        lines += ["Cells joined from the sweeps " + ", ".join(f"`{s}`" for s in res["sources"])
                  + " (the same grid keys, split and test scenes).", ""]
    lines += header(*(k.split(".")[-1] for k in keys), "ego state", "seeds", "train scenes",
                    "val L2 avg [m]", "PDMS", "success", "DAC", "CI over", "episodes")
    for r in res["rows"]:
        vals = " | ".join(value_text(k, r["values"][k]) for k in keys)
        state = "true (oracle)" if r["oracle"] else "model's"
        lines.append(f"| {vals} | {state} | {r['seeds']} | {r.get('train_scenes') or '–'} | "
                     f"{_pm(r['val_l2_avg'])} | "
                     f"{_pm(r['pdms'])} | {_pm(r['success'], 2)} | "
                     f"{_pm(r[KEY['drivable_area']], 2)} | "
                     f"{r['pdms'][2]} | {r['episodes']} |")
    return "\n".join(lines) + "\n"


def scenes_per_seed(res: dict) -> int:
    """The closed-loop scenes each training seed of a cell drove (the plot's and report's n)."""
    return max((r["episodes"] // max(r["seeds"], 1) for r in res["rows"] if not r["oracle"]),
               default=0)


def plot(res: dict, path: Path) -> None:
    """Closed-loop success and validation L2 against the first grid key, one line per
    combination of the others (error bars: the table's intervals)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.stages.open_metrics import bounded_yerr

    keys = [k for k, _ in res["grid"]]
    x_key = keys[-1]
    rows = [r for r in res["rows"] if not r["oracle"]]
    lines: dict[str, list] = {}
    for r in rows:
        label = ", ".join(f"{k.split('.')[-1]}={r['values'][k]}" for k in keys if k != x_key)
        lines.setdefault(label or "all", []).append(r)
    xs_all = [v for _, vals in res["grid"] if _ == x_key for v in vals]
    numeric = all(isinstance(v, (int, float)) for v in xs_all)
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    if x_key == "train_scenes":  # the scenes really used (0 means all of them)
        numeric = True
    clipped = False
    for j, (label, rs) in enumerate(lines.items()):
        xs = [r["train_scenes"] if x_key == "train_scenes" else r["values"][x_key] for r in rs]
        # The lines side by side at each x (by 3 % on the log axis), so that bars of one x
        # do not hide each other; the ticks stay at the true values.
        off = j - (len(lines) - 1) / 2
        pos = ([x * 1.03 ** off for x in xs] if x_key == "train_scenes" else
               [x + 0.01 * off * (max(xs_all) - min(xs_all) or 1) for x in xs] if numeric
               else [k + 0.06 * off for k in range(len(xs))])
        for ax, key, top in ((axes[0], "success", 1.0), (axes[1], "val_l2_avg", math.inf)):
            ys = [r[key][0] for r in rs]
            yerr, cut = bounded_yerr(ys, [r[key][1] for r in rs], hi=top)
            clipped |= cut
            ax.errorbar(pos, ys, yerr=yerr, marker="o", capsize=3, label=label)
            if not numeric:
                ax.set_xticks(range(len(xs)), [str(x) for x in xs])
    if x_key == "train_scenes":  # scene counts usually double: a log axis spaces them
        ticks = sorted({r["train_scenes"] for r in rows if r["train_scenes"]})
        for ax in axes:
            ax.set_xscale("log")
            ax.set_xticks(ticks, [str(t) for t in ticks])
            ax.minorticks_off()
    n = scenes_per_seed(res)
    axes[0].set_ylabel("closed-loop success (0-1)")
    axes[0].set_ylim(-0.05, 1.05)
    axes[1].set_ylabel("validation ego L2 avg [m]")
    for ax in axes:
        ax.set_xlabel("training scenes" if x_key == "train_scenes" else x_key.split(".")[-1])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    fig.suptitle(f"Sweep over {x_key.split('.')[-1]} ({res['split']}, {n} scenes per seed; "
                 f"error bars: {interval_text(res)}"
                 + (", cut at the metric's range" if clipped else "") + ")", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def load_sweep(path: Path | None, overrides: list[str],
               train_config: str | Path | None = None) -> SweepConfig:
    """``fump sweep``'s config: the recipe every cell starts from (``train_config``, a
    TOML or a run's config.toml) as its ``train`` table, then the sweep file on top of it
    (its ``train`` table merged field by field), then the overrides."""
    import tomllib

    from experiments.kit.config import apply_overrides, from_dict, load_config, to_dict
    from experiments.stages.train import TrainConfig

    data: dict = {}
    if train_config:
        data["train"] = to_dict(load_config(TrainConfig, train_config))
    if path:
        top = tomllib.loads(Path(path).read_text())
        data = {**data, **top, "train": {**data.get("train", {}), **top.get("train", {})}}
    return from_dict(SweepConfig, apply_overrides(data, overrides))
