"""``fump robustness``: noise-injection study, every planner under perception and physics
noises at stated severities, open and closed loop, with RCE (docs/metrics.md, Robustness).

- **Closed loop**: for each noise and severity, ``eval-closed`` on the same test scenes
  (its own resumable run folder, ``closed/<noise>-<level>/``; ``closed/clean/`` once).
  Perception noises corrupt the other agents in every observation the planner gets
  (sim.perception.NoiseConfig); physics noises change the ego's MuJoCo vehicle
  (sim.vehicle.VehiclePerturbation) while the trackers keep the nominal model. The noise
  draws are seeded by the scene, so a result does not depend on the worker count.
- **Open loop** (learned planners and constant velocity; rule-based planners need the
  closed loop's map context): the dataset's first ``open_scenes`` test scenes are
  simulated again from the generator config in its manifest and their samples rebuilt
  with the noise (the expert futures stay clean); ego L2 and plan collisions as eval-open.
  Physics noises do not change logged samples: their open-loop cells are "–".
- **RCE** per noise and severity, and its mean over the severities: PDMS and success in
  closed loop (higher is better), L2 in open loop (lower is better).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.kit.config import save_toml, to_dict, write_json
from experiments.kit.stats import chance_line, compare, correct_family
from experiments.kit.tables import header, signed_cell
from experiments.stages.open_metrics import bounded_yerr, t_interval
from planners.registry import make_planners, variant_of
from sim.files import write_atomic
from sim.perception import NoiseConfig
from sim.scores import scores_of
from sim.vehicle import VehiclePerturbation

NOISES: dict[str, tuple[str, tuple[float, ...], str]] = {
    # name: (kind, severities, unit); the field of NoiseConfig / VehiclePerturbation = name
    "gaussian": ("perception", (0.25, 0.5, 1.0), "m (std)"),
    "heading": ("perception", (0.05, 0.1, 0.2), "rad (std)"),
    "box": ("perception", (0.1, 0.25, 0.5), "relative size error"),
    "drop": ("perception", (0.1, 0.3, 0.5), "probability"),
    "ghost": ("perception", (0.5, 1.0, 2.0), "ghosts per sample (mean)"),
    "blur": ("perception", (0.3, 0.5, 0.7), "weight of the previous step"),
    "latency": ("perception", (1, 3, 5), "log frames (0.1 s)"),
    "friction": ("physics", (0.8, 0.6, 0.4), "x tyre friction"),
    "mass": ("physics", (1.2, 1.5, 2.0), "x mass"),
    "delay": ("physics", (0.1, 0.2, 0.3), "s"),
    "steer_bias": ("physics", (0.01, 0.02, 0.04), "rad"),
}
"""Every noise of the study with its three severities (mild, medium, strong)."""


@dataclass(frozen=True)
class RobustnessConfig:
    """What the robustness study runs."""

    planners: tuple[str, ...] = ("expert", "pdm_closed", "idm", "constant_velocity")
    """As eval-closed's (rule-based names or checkpoints)."""
    noises: tuple[str, ...] = tuple(NOISES)
    """Which noises of NOISES."""
    levels: int = 3
    """The first this many severities of each noise (1-3)."""
    splits: tuple[str, ...] = ("held_out",)
    """Closed-loop splits (eval-closed's); the first is tabulated."""
    episodes: int = 1
    """Closed-loop scenes per family."""
    seed: int = 7_000
    """Root seed of the closed-loop test scenes (eval-closed's)."""
    data: str = ""
    """Dataset whose test scenes the open-loop part rebuilds ("" = no open loop)."""
    open_scenes: int = 10
    """Test scenes rebuilt for the open loop."""
    open_only: bool = False
    """Open loop only, no closed-loop runs (needs data): minutes instead of hours, e.g. to
    repeat the open-loop part over several training seeds."""
    closed_loop: ClosedLoopConfig = ClosedLoopConfig()

    def __post_init__(self) -> None:
        unknown = [n for n in self.noises if n not in NOISES]
        if unknown:
            raise ValueError(f"RobustnessConfig.noises: unknown {unknown}; known: "
                             f"{list(NOISES)}")
        if not 1 <= self.levels <= 3:
            raise ValueError(f"RobustnessConfig.levels must be 1-3, got {self.levels}")
        if self.open_scenes < 1 or self.episodes < 1:
            raise ValueError("RobustnessConfig.open_scenes and episodes must be >= 1")
        if self.open_only and not self.data:
            raise ValueError("RobustnessConfig.open_only needs data (the dataset whose test "
                             "scenes the open loop rebuilds)")


def conditions(cfg: RobustnessConfig) -> list[tuple[str, float | None]]:
    """(noise, severity) of every run, the clean one first as ("clean", None)."""
    return [("clean", None)] + [(n, lv) for n in cfg.noises for lv in NOISES[n][1][:cfg.levels]]


def perception_noise(noise: str, level: float) -> NoiseConfig:
    """One perception noise at one severity (latency in whole log frames)."""
    return NoiseConfig(**{noise: int(level) if noise == "latency" else float(level)})


def corrupted(cl: ClosedLoopConfig, noise: str, level: float | None) -> ClosedLoopConfig:
    """The closed-loop config with one noise at one severity (clean for None)."""
    if level is None:
        return cl
    if NOISES[noise][0] == "perception":
        return replace(cl, noise=perception_noise(noise, level))
    return replace(cl, ego_vehicle=VehiclePerturbation(**{noise: float(level)}))


def _tag(noise: str, level: float | None) -> str:
    return "clean" if level is None else f"{noise}-{level:g}"


# --- closed loop ------------------------------------------------------------------------------


def _closed(cfg: RobustnessConfig, out: Path, workers: int, progress: bool) -> dict:
    """{tag: {split: {planner: {metric: (mean, ci95)}}}} from one eval-closed per condition."""
    from experiments.closedloop.splits import in_split
    from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed

    res: dict = {}
    for noise, level in conditions(cfg):
        tag = _tag(noise, level)
        ec = EvalClosedConfig(planners=cfg.planners, splits=cfg.splits, episodes=cfg.episodes,
                              seed=cfg.seed, closed_loop=corrupted(cfg.closed_loop, noise, level))
        if progress:
            print(f"robustness: closed loop, {tag}", flush=True)
        run_eval_closed(ec, out / "closed" / tag, workers=workers, progress=progress)
        records = [json.loads(p.read_text())
                   for p in sorted((out / "closed" / tag / "episodes").glob("*.json"))]
        # The planners in the order given (episode files sort "-s1" before seed 0), then
        # any the run folder holds besides (eval-closed's PDM-Closed reference).
        order = {s: k for k, s in enumerate(cfg.planners)}
        spec_of: dict[str, str | None] = {}
        for r in records:
            spec_of.setdefault(r["planner"], r.get("spec"))
        names = sorted(spec_of, key=lambda n: order.get(spec_of[n], len(order)))
        res[tag] = {}
        for split in cfg.splits:
            table = {}
            for name in names:
                rs = sorted((r for r in records if r["planner"] == name
                             and in_split(r, split)), key=lambda r: (r["family"], r["k"]))
                vals = {"pdms": [scores_of(r).pdms for r in rs],
                        "success": [float(scores_of(r).success) for r in rs],
                        "collision_rate": [float(bool(r["collisions"])) for r in rs]}
                table[name] = {k: list(t_interval(v)) for k, v in vals.items()}
                table[name]["n"] = len(rs)
                # Per scene, in one order for every condition: the pairs of the RCE intervals.
                table[name]["values"] = vals
                table[name]["scenes"] = [[r["family"], r["k"]] for r in rs]
            res[tag][split] = table
    return res


# --- open loop --------------------------------------------------------------------------------


def _open(cfg: RobustnessConfig, progress: bool) -> dict:
    """{tag: {planner: {"l2_avg": (mean, ci95), "col_avg": (mean, ci95), "n": samples}}} for
    the perception noises (physics ones are absent); the learned planners of cfg.planners."""
    from experiments.kit.config import from_dict
    from experiments.stages.eval_open import score_plans
    from experiments.stages.generate import GenerateConfig
    from sim.dataset import episode_samples
    from sim.episode import run_episode
    from sim.scenarios import sample_scenario, scene_seed
    from sim.schema import SAMPLE_KEYS

    man = json.loads((Path(cfg.data) / "manifest.json").read_text())
    gen = from_dict(GenerateConfig, man["generator"], f"{cfg.data} generator config")
    test = sorted(int(i) for i in man["splits"]["test"])[:cfg.open_scenes]
    if not test:
        raise ValueError(f"{cfg.data}: no test scene to rebuild for the open loop")
    logs = [(i, run_episode(sample_scenario(gen.scenario, scene_seed(gen.seed, i)),
                            gen.scenario)) for i in test]
    planners = make_planners(["constant_velocity"] + [p for p in cfg.planners
                                                      if p.endswith(".pt")])
    names = [p.name for p in planners]
    res: dict = {}
    for noise, level in conditions(cfg):
        if noise != "clean" and NOISES[noise][0] != "perception":
            continue
        tag = _tag(noise, level)
        nz = None if level is None else perception_noise(noise, level)
        parts = [episode_samples(log, gen.sample, i, gen.sample_hz, noise=nz,
                                 rng=np.random.default_rng([int(i), 2]), route=gen.route)
                 for i, log in logs]
        arrays = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        res[tag] = {}
        for name, p in zip(names, planners, strict=True):
            plans = p.plan_batch({k: arrays[k] for k in SAMPLE_KEYS})
            per = [score_plans(plans, arrays, np.array([j])) for j in range(len(plans))]
            # Per sample, nan where undefined (an incomplete expert future): the samples of
            # every condition are the same, in the same order, for the paired RCE intervals.
            l2_all = [float(r.get("l2_avg", math.nan)) if r.get("l2_avg") is not None
                      else math.nan for r in per]
            l2 = [v for v in l2_all if math.isfinite(v)]
            col = [r["col_avg"] for r in per if r.get("col_avg") is not None
                   and math.isfinite(r["col_avg"])]
            res[tag][name] = {"l2_avg": list(t_interval(l2)), "col_avg": list(t_interval(col)),
                              "n": len(l2), "values": {"l2_avg": l2_all}}
        if progress:
            print(f"robustness: open loop, {tag}: {len(arrays['frame'])} samples", flush=True)
    return res


# --- tables, plots, the report -----------------------------------------------------------------


def rce_table(res: dict, cfg: RobustnessConfig) -> dict:
    """{part: {noise: {planner: {"levels": [RCE per severity], "mean": their mean,
    "levels_ci": [[lo, hi], ...], "mean_ci": [lo, hi], "n": pairs}}}}: RCE of the mean
    metric, with 95 % paired bootstrap intervals over the scenes (closed loop) or samples
    (open loop) -- experiments.stages.open_metrics.rce_interval."""
    from experiments.stages.open_metrics import rce_interval

    out: dict = {}
    parts = [("closed/pdms", "closed", "pdms", True),
             ("closed/success", "closed", "success", True),
             ("open/l2_avg", "open", "l2_avg", False)]
    split = cfg.splits[0]
    for part, where, key, higher in parts:
        table = res.get(where) or {}
        clean = table.get("clean")
        if clean is None:
            continue
        clean = clean[split] if where == "closed" else clean
        out[part] = {}
        for noise in cfg.noises:
            tags = [_tag(noise, lv) for lv in NOISES[noise][1][:cfg.levels]]
            if not all(t in table for t in tags):
                continue
            rows = {}
            for name, base in clean.items():
                cur = [(table[t][split] if where == "closed" else table[t]).get(name)
                       for t in tags]
                if any(c is None for c in cur):
                    continue
                ri = rce_interval(base["values"][key], [c["values"][key] for c in cur], higher)
                rows[name] = {"levels": [r[0] for r in ri["levels"]], "mean": ri["mean"][0],
                              "levels_ci": [r[1:] for r in ri["levels"]],
                              "mean_ci": ri["mean"][1:], "n": ri["n"]}
            out[part][noise] = rows
    return out


def planner_info(cfg: RobustnessConfig) -> dict:
    """{display name: {"spec", "train_seed", "recipe", "recipe_fields"}} of cfg's learned
    planners (their checkpoints loaded once more; the names are eval-closed's and the open
    loop's): what eval_closed.seed_grouping pools training seeds by."""
    from experiments.stages.recipes import recipe_identity

    specs = list(cfg.planners)
    planners = make_planners(specs)
    out = {}
    for n, s, p in zip([p.name for p in planners], specs, planners, strict=True):
        if p.seed is not None:
            recipe, fields = recipe_identity(getattr(p, "train_config", None))
            out[n] = {"spec": s, "train_seed": p.seed, "recipe": recipe,
                      "recipe_fields": fields}
    return out


def over_seeds(rce: dict, planners: dict | None = None, baseline: str = "ego_only",
               treatment: str = "fump") -> dict:
    """{part: {noise: {"variants": {group: {"values": [mean RCE of each checkpoint], "mean",
    "ci95", "n"}}, "compare": report.compare(...) or None}}}: the mean RCE over the
    severities across one experiment's checkpoints (its training seeds), for the groups of
    two or more, and the Welch comparison treatment vs baseline (each variant's group with
    the most seeds) where both are; lower RCE is better. Checkpoints are grouped as
    eval-closed pools seeds (eval_closed.seed_grouping: the variant, the checkpoint file
    unless best.pt, the training recipe where one name has several) from ``planners``
    (planner_info); a name it lacks (results written before it was kept) is grouped by its
    variant alone. Empty where no group has two checkpoints."""
    from experiments.stages.closed_scores import group_of_variant, seed_grouping

    planners = planners or {}

    def record(name: str) -> dict:
        if name in planners:
            return {"planner": name, **planners[name]}
        # No record kept: a name with "@" is one of a variant's several checkpoints, its
        # seed unknown (any value but None marks a learned planner for seed_grouping).
        return {"planner": name, "train_seed": "?" if variant_of(name) != name else None}

    # One grouping over every planner of the run, so a group has one name in every table.
    records = {n: record(n) for table in rce.values() for by in table.values() for n in by}
    group = seed_grouping(list(records.values()))
    out: dict = {}
    for part, table in rce.items():
        rows = {}
        for noise, by_planner in table.items():
            groups: dict[str, list[float]] = {}
            for name, r in by_planner.items():
                rec = records[name]
                if rec["train_seed"] is not None and r["mean"] is not None \
                        and math.isfinite(r["mean"]):
                    groups.setdefault(group(rec), []).append(float(r["mean"]))
            stats = {g: dict(zip(("mean", "ci95"), t_interval(xs), strict=True),
                             values=xs, n=len(xs))
                     for g, xs in groups.items() if len(xs) >= 2}
            if not stats:
                continue
            sizes = {g: st["n"] for g, st in stats.items()}
            b, t = group_of_variant(sizes, baseline), group_of_variant(sizes, treatment)
            both = b is not None and t is not None
            rows[noise] = {"variants": stats, "compare": (
                compare(stats[b]["values"], stats[t]["values"], higher_is_better=False)
                | {"baseline": b, "treatment": t}) if both else None}
        if rows:
            # Each part's table is one family of tests: Holm's correction over its noises.
            correct_family([r["compare"] for r in rows.values() if r["compare"]])
            out[part] = rows
    return out


def over_seeds_markdown(seeds: dict, baseline: str = "ego_only",
                        treatment: str = "fump") -> list[str]:
    """The over_seeds tables, one per part; no lines when there is nothing to show."""
    titles = {"closed/pdms": "closed-loop PDMS", "closed/success": "closed-loop success",
              "open/l2_avg": "open-loop ego L2"}
    lines: list[str] = []
    for part, rows in seeds.items():
        variants = list(dict.fromkeys(v for r in rows.values() for v in r["variants"]))
        ns = {v: max(r["variants"][v]["n"] for r in rows.values() if v in r["variants"])
              for v in variants}
        compared = any(r["compare"] for r in rows.values())
        head = [f"{v}, n = {ns[v]} [%]" for v in variants]
        if compared:
            head += [f"{treatment} − {baseline} [pp]", "p"]
        lines += ["", f"## Over training seeds: {titles.get(part, part)}, mean RCE", "",
                  "Each checkpoint's RCE averaged over the severities, then mean ± 95 % "
                  "t-interval over the checkpoints of one variant and training recipe (its "
                  "training seeds, n). p: "
                  f"Welch t-test of {treatment} against {baseline} over those per-seed "
                  "values, with Holm's correction over the table's noises (p_Holm); lower "
                  "RCE is better.", "",
                  *header("noise", *head)]
        for noise, r in rows.items():
            cells = []
            for v in variants:
                st = r["variants"].get(v)
                cells.append("–" if st is None else
                             f"{signed_cell(st['mean'])} ± {signed_cell(st['ci95']).lstrip('+')}")
            if compared:
                c = r["compare"]
                cells += ["–", "–"] if c is None else [
                    signed_cell(c["diff"]), "–" if c["p"] is None else
                    f"{c['p']:.3f}, p_Holm {c['p_holm']:.3f}"
                    + (" (significant)" if c["significant"] else "")]
            lines.append(f"| {noise} | " + " | ".join(cells) + " |")
        if compared:
            tests = [r["compare"] for r in rows.values() if r["compare"]]
            lines += ["", chance_line(correct_family(tests))]
    return lines


def markdown(res: dict, cfg: RobustnessConfig) -> str:
    split = cfg.splits[0]
    lines = ["# Robustness (noise injection)", "",
             ("Closed loop: not run (open loop only); " if cfg.open_only else
              f"Closed loop: {split} scenes, {cfg.episodes} per family, reactive traffic, "
              f"{cfg.closed_loop.tracker} tracker; ")
             + "open loop: "
             + (f"{cfg.open_scenes} test scenes of `{cfg.data}` rebuilt with the noise."
                if cfg.data else "not run (no --data)."),
             "",
             "**RCE** (relative corruption error, docs/metrics.md) = (clean − noisy) / clean "
             "× 100 % for PDMS and success, (noisy − clean) / clean × 100 % for L2: positive is a "
             "degradation. **PDMS**: NAVSIM's predictive driver model score (0–1). "
             "**L2**: mean ego plan error over 0.5–3 s [m]. Cells: RCE [%] at the severities "
             "in order, then their mean with its 95 % paired bootstrap interval over the "
             "scenes (closed loop) or samples (open loop) in brackets; \"–\": not defined "
             "there (physics noises do not change logged samples; a zero clean score has no "
             "relative error).", "",
             "## Severities", "", *header("noise", "kind", "severities", "unit")]
    for n in cfg.noises:
        kind, lv, unit = NOISES[n]
        lines.append(f"| {n} | {kind} | {', '.join(f'{x:g}' for x in lv[:cfg.levels])} | "
                     f"{unit} |")
    for part, title in (("closed/pdms", "Closed-loop PDMS, RCE [%]"),
                        ("closed/success", "Closed-loop success, RCE [%]"),
                        ("open/l2_avg", "Open-loop ego L2, RCE [%]")):
        table = res["rce"].get(part)
        if not table:
            continue
        planners = list(next(iter(table.values())).keys()) if table else []
        lines += ["", f"## {title}", "", *header("noise", *planners)]
        for noise, rows in table.items():
            cells = []
            for p in planners:
                r = rows.get(p)
                if r is None:
                    cells.append("–")
                    continue
                lo, hi = r["mean_ci"]
                ci = "" if not (math.isfinite(lo) and math.isfinite(hi)) else (
                    f" [{signed_cell(lo, 0)}, {signed_cell(hi, 0)}]")
                cells.append(" / ".join(signed_cell(v) for v in r["levels"])
                             + f" (mean {signed_cell(r['mean'])}{ci})")
            lines.append(f"| {noise} | " + " | ".join(cells) + " |")
    # Results written before "rce_seeds" was kept are grouped again from their RCE table.
    lines += over_seeds_markdown(res["rce_seeds"] if "rce_seeds" in res
                                 else over_seeds(res["rce"]))
    clean = res.get("closed", {}).get("clean", {}).get(split, {})
    if clean:
        lines += ["", "## Clean closed loop (the reference of every RCE)", "",
                  *header("planner", "n", "PDMS", "success", "collision rate")]
        for p, r in clean.items():
            lines.append(f"| {p} | {r['n']} | {r['pdms'][0]:.3f} | {r['success'][0]:.2f} | "
                         f"{r['collision_rate'][0]:.2f} |")
    return "\n".join(lines) + "\n"


def plot(res: dict, cfg: RobustnessConfig, path: Path, part: str = "closed") -> None:
    """One panel per noise: closed-loop PDMS (``part="closed"``) or open-loop ego L2
    (``"open"``, perception noises only) vs severity, clean at 0 on the x axis (1 for the
    x-scales), one line per planner, 95 % t-interval error bars over the scenes or
    samples. Nothing is drawn when that part has no clean run."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    split = cfg.splits[0]
    table = res.get(part, {})
    if "clean" not in table:
        return

    def at(tag: str) -> dict:
        t = table.get(tag, {})
        return t.get(split, {}) if part == "closed" else t

    key, ylabel = (("pdms", "closed-loop PDMS (0-1)") if part == "closed"
                   else ("l2_avg", "open-loop ego L2 avg [m]"))
    noises = [n for n in cfg.noises if part == "closed" or NOISES[n][0] == "perception"]
    if not noises:
        return
    planners = list(at("clean"))
    # One colour per variant, one line style per checkpoint (training seed) of it.
    variants = list(dict.fromkeys(map(variant_of, planners)))
    styles: dict[str, str] = {}
    drawn = Counter()
    for p in planners:
        styles[p] = ("-", "--", ":", "-.")[drawn[variant_of(p)] % 4]
        drawn[variant_of(p)] += 1
    cols = min(4, len(noises))
    rows = math.ceil(len(noises) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols, 3.0 * rows), squeeze=False)
    clipped = False
    for ax, noise in zip(axes.flat, noises, strict=False):
        lv = NOISES[noise][1][:cfg.levels]
        xs = [0.0 if noise not in ("friction", "mass") else 1.0, *lv]
        for k, p in enumerate(planners):
            ys, es = [], []
            for t in ["clean"] + [_tag(noise, x) for x in lv]:
                m, h = at(t).get(p, {}).get(key, [math.nan] * 2)
                ys.append(m)
                es.append(h)
            yerr, cut = bounded_yerr(ys, es, hi=1.0 if part == "closed" else math.inf)
            clipped |= cut
            ax.errorbar(np.array(xs) + (k - len(planners) / 2) * 0.004 * (max(xs) - min(xs)),
                        ys, yerr=yerr, marker="o", ms=3, capsize=2, label=p,
                        color=f"C{variants.index(variant_of(p)) % 10}", linestyle=styles[p])
        ax.set_title(noise)
        ax.set_xlabel(NOISES[noise][2])
        ax.set_ylabel(ylabel)
        if part == "closed":
            ax.set_ylim(-0.05, 1.05)
        else:
            ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
    for ax in list(axes.flat)[len(noises):]:
        ax.axis("off")
    handles, labels = axes.flat[0].get_legend_handles_labels()
    n = at("clean")[planners[0]]["n"]
    what = (f"Closed-loop PDMS under noise ({split})\nn = {n} scenes per point"
            if part == "closed" else
            f"Open-loop ego L2 under perception noise\nn = {n} samples per point")
    fig.suptitle(f"{what}; error bars: 95 % t-interval"
                 + (" (cut at the metric's range)" if clipped else "")
                 + "; clean at 0 (1 for x-scales)",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.97))
    # Below the panels (the saved figure grows to hold it), as many columns as the names'
    # length lets fit the figure's width.
    ncol = max(1, min(len(planners), 5, int(40 * cols / max(map(len, labels)))))
    fig.legend(handles, labels, loc="upper center", ncol=ncol, bbox_to_anchor=(0.5, 0.0),
               fontsize=8)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def run_robustness(cfg: RobustnessConfig, out: Path, workers: int = 1,
                   progress: bool = True) -> dict:
    """The whole study (resumable: finished closed-loop episodes are kept)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "config.toml", cfg)
    write_json(out / "config.json", to_dict(cfg))
    res: dict = {"closed": {} if cfg.open_only else _closed(cfg, out, workers, progress)}
    if cfg.data:
        res["open"] = _open(cfg, progress)
    res["rce"] = rce_table(res, cfg)
    res["planners"] = planner_info(cfg)
    res["rce_seeds"] = over_seeds(res["rce"], res["planners"])
    write_json(out / "robustness.json", res)
    write_atomic(out / "robustness.md", markdown(res, cfg))
    plot(res, cfg, out / "robustness.png")
    if "open" in res:
        plot(res, cfg, out / "robustness-open.png", part="open")
    return res
