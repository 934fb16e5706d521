"""``fump guard``: does a faster training recipe still drive as well as the one it replaces?

Two finished ``eval-closed`` runs on the same scenes (the same seed root, episodes, splits
and closed-loop config), one holding the reference recipe's checkpoints, one the candidate
recipe's, each variant with several training seeds. Per variant (learned planners pooled
over their seeds by eval_closed.seed_grouping) the candidate passes when

- its mean PDMS over the seeds is at least the reference's minus ``pdms_margin`` (0.03),
- its mean success at least the reference's minus ``success_margin`` (0.05),
- and none of its seeds is below the reference's worst seed, in PDMS and in success.

Beside the verdict: each seed's PDMS / success / DAC, and the paired difference per scene
(candidate minus reference, each side first averaged over its seeds) with its 95 %
t-interval over the scenes. Three seeds cannot give a statistical non-inferiority bound
when one seed's spread is ~0.1 PDMS; this is the practical guard of the throughput issue.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.kit.config import write_json
from experiments.kit.stats import components, detectable, paired_bootstrap, seeds_needed
from experiments.kit.tables import header
from experiments.stages.closed_scores import ClosedResult
from experiments.stages.open_metrics import t_interval
from sim.files import write_atomic
from sim.scores import keys, scores_of

KEYS = keys("pdms", "success", "drivable_area")
TARGET_EFFECT = {"pdms": 0.027, "success": 0.05}
"""Differences the power line asks about: the paper's +2.7 PDMS points, +5 points of
success."""
SCENE_KEYS = ("seed", "episodes", "splits", "closed_loop", "use_command", "device")
"""What must agree between the two runs for their scenes and episodes to be comparable."""


@dataclass(frozen=True)
class GuardConfig:
    pdms_margin: float = 0.03
    """The candidate's mean PDMS may be this much below the reference's."""
    success_margin: float = 0.05
    """The candidate's mean success may be this much below the reference's."""

    def __post_init__(self) -> None:
        if self.pdms_margin < 0 or self.success_margin < 0:
            raise ValueError("GuardConfig: the margins must be >= 0")


def per_seed_scene(records: list[dict]) -> dict[str, dict[int, dict[tuple, dict]]]:
    """Learned planners' episodes as {variant: {train seed: {(family, k): scores}}} (the
    variant of the planner's name; rule-based planners and records without a seed are left
    out). A variant with two recipes in one run is refused: the guard compares one recipe
    per run."""
    from experiments.stages.closed_scores import seed_grouping
    from planners.registry import variant_of

    group = seed_grouping(records)
    out: dict[str, dict[int, dict[tuple, dict]]] = {}
    groups: dict[str, str] = {}
    for r in records:
        if r.get("train_seed") is None:
            continue
        v = variant_of(r["planner"])
        g = group(r)
        if groups.setdefault(v, g) != g:
            raise ValueError(f"{v}: two recipes in one run ({groups[v]!r}, {g!r}); give each "
                             f"recipe its own eval-closed run")
        cell = out.setdefault(v, {}).setdefault(int(r["train_seed"]), {})
        sc = scores_of(r)
        cell[(r["family"], int(r["k"]))] = {k: sc.value(k) for k in KEYS}
    return out


def compare(reference: dict[int, dict[tuple, dict]], candidate: dict[int, dict[tuple, dict]],
            cfg: GuardConfig = GuardConfig()) -> dict:
    """The guard for one variant: {seed: {scene: scores}} of each recipe (module docstring).
    Every seed of both recipes must have driven the same scenes."""
    scenes = sorted(next(iter(reference.values())))
    for name, side in (("reference", reference), ("candidate", candidate)):
        for seed, cells in side.items():
            if sorted(cells) != scenes:
                raise ValueError(f"guard: the {name} recipe's seed {seed} drove other scenes "
                                 f"than the reference's seed {next(iter(reference))}")
    out: dict = {"scenes": len(scenes), "reference_seeds": sorted(reference),
                 "candidate_seeds": sorted(candidate), "per_seed": {}, "mean": {},
                 "paired": {}, "checks": {}}
    for side, data in (("reference", reference), ("candidate", candidate)):
        out["per_seed"][side] = {
            k: [float(np.mean([data[s][sc][k] for sc in scenes])) for s in sorted(data)]
            for k in KEYS}
        out["mean"][side] = {k: float(np.mean(out["per_seed"][side][k])) for k in KEYS}
    for k in KEYS:
        # Per scene: each recipe's mean over its seeds, then candidate minus reference.
        d = [np.mean([candidate[s][sc][k] for s in candidate])
             - np.mean([reference[s][sc][k] for s in reference]) for sc in scenes]
        mean, half = t_interval(d)
        out["paired"][k] = {"mean": mean, "ci95": half, "per_scene": [float(x) for x in d]}
        # Seeds and scenes both as sources of variation: the two-level bootstrap, and what
        # this design (its seeds and scenes) could detect at 80 % power.
        ra = np.array([[reference[s][sc][k] for sc in scenes] for s in sorted(reference)])
        ca = np.array([[candidate[s][sc][k] for sc in scenes] for s in sorted(candidate)])
        out["paired"][k]["bootstrap"] = paired_bootstrap(ra, ca)
        comp = components(ra, ca)
        seeds = min(len(reference), len(candidate))
        out["paired"][k]["power"] = {
            "components": comp, "detectable": detectable(comp, seeds, len(scenes)),
            **({"target": TARGET_EFFECT[k],
                "seeds_needed": seeds_needed(comp, TARGET_EFFECT[k], len(scenes))}
               if k in TARGET_EFFECT else {})}
    checks = out["checks"]
    for k, margin in (("pdms", cfg.pdms_margin), ("success", cfg.success_margin)):
        ref_mean, cand_mean = out["mean"]["reference"][k], out["mean"]["candidate"][k]
        checks[f"{k}_mean"] = {"candidate": cand_mean, "bound": ref_mean - margin,
                               "ok": bool(cand_mean >= ref_mean - margin - 1e-12)}
        worst = min(out["per_seed"]["reference"][k])
        cand_worst = min(out["per_seed"]["candidate"][k])
        checks[f"{k}_worst_seed"] = {"candidate": cand_worst, "bound": worst,
                                     "ok": bool(cand_worst >= worst - 1e-12)}
    out["passed"] = all(c["ok"] for c in checks.values())
    return out


def per_seed_scene_of_results(res: ClosedResult, cfg: dict
                              ) -> dict[str, dict[int, dict[tuple, dict]]]:
    """:func:`per_seed_scene` of a committed result folder (``eval_closed.json`` without its
    episodes, results/README.md): each split's per-scene values, in (family, k) order, of
    the learned planners pooled in its ``over_seeds`` rows, their seeds from there."""
    from experiments.stages.closed_scores import run_split_families
    from planners.registry import variant_of

    out: dict[str, dict[int, dict[tuple, dict]]] = {}
    groups: dict[str, str] = {}
    for split, rows in res.over_seeds.items():
        scenes = ([tuple(sc) for sc in res.split_scenes[split]]
                  if split in res.split_scenes else
                  sorted((f, k) for f in run_split_families(res, cfg, split)
                         for k in range(int(cfg["episodes"]))))
        for g, row in rows.items():
            v = variant_of(row.members[0])
            if groups.setdefault(v, g) != g:
                raise ValueError(f"{v}: two recipes in one run ({groups[v]!r}, {g!r})")
            for seed, member in zip(row.seeds, row.members, strict=True):
                values = {k: res.splits[split][member].values(k) for k in KEYS}
                if any(len(values[k]) != len(scenes) for k in KEYS):
                    raise ValueError(f"{member}: {len(values['pdms'])} scenes in {split}, "
                                     f"expected {len(scenes)}")
                cell = out.setdefault(v, {}).setdefault(int(seed), {})
                for i, sc in enumerate(scenes):
                    cell[sc] = {k: float(values[k][i]) for k in KEYS}
    return out


def _sides(run: Path) -> tuple[dict, dict[str, dict[int, dict[tuple, dict]]]]:
    """A run's config and its learned planners' scores per seed and scene: from its episodes,
    or, where it has none (a committed result folder), from its eval_closed.json."""
    cfg_path = run / "config.json"
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{run}: not a finished eval-closed run (no config.json)")
    cfg = json.loads(cfg_path.read_text())
    eps = sorted((run / "episodes").glob("*.json"))
    if eps:
        return cfg, per_seed_scene([json.loads(p.read_text()) for p in eps])
    if (run / "eval_closed.json").is_file():
        return cfg, per_seed_scene_of_results(ClosedResult.read(run / "eval_closed.json"), cfg)
    raise ValueError(f"{run}: no episodes and no eval_closed.json")


def run_guard(reference: Path, candidate: Path, out: Path,
              cfg: GuardConfig = GuardConfig()) -> dict:
    """Compare the two runs' learned planners variant by variant; write guard.json and
    guard.md to ``out``. Either run may be a committed result folder (no episodes)."""
    (ref_cfg, ref), (cand_cfg, cand) = _sides(Path(reference)), _sides(Path(candidate))
    for k in SCENE_KEYS:
        if ref_cfg.get(k) != cand_cfg.get(k):
            raise ValueError(f"guard: the runs differ in {k!r} ({ref_cfg.get(k)!r} vs "
                             f"{cand_cfg.get(k)!r}): their episodes are not on the same "
                             f"scenes under the same conditions")
    common = [v for v in ref if v in cand]
    if not common:
        raise ValueError(f"guard: no learned variant in both runs (reference {sorted(ref)}, "
                         f"candidate {sorted(cand)})")
    res = {"reference": str(reference), "candidate": str(candidate),
           "margins": {"pdms": cfg.pdms_margin, "success": cfg.success_margin},
           "split": "dev", "scene_root": ref_cfg.get("seed"),
           "variants": {v: compare(ref[v], cand[v], cfg) for v in common}}
    res["passed"] = all(r["passed"] for r in res["variants"].values())
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "guard.json", res)
    write_atomic(out / "guard.md", markdown(res))
    return res


def markdown(res: dict) -> str:
    m = res["margins"]
    lines = ["# Recipe guard (closed loop)", "",
             f"Reference: `{res['reference']}`; candidate: `{res['candidate']}`; scene root "
             f"{res['scene_root']} ({res['split']}). The candidate passes a variant when its "
             f"mean PDMS is at least the reference's − {m['pdms']:g}, its mean success at "
             f"least the reference's − {m['success']:g}, and its worst seed is not below the "
             "reference's worst seed (PDMS and success). Paired: per scene, the candidate's "
             "mean over its seeds minus the reference's, mean ± 95 % t-interval over the "
             "scenes.", "",
             *header("variant", "recipe", "seeds", "PDMS per seed", "success per seed",
                     "DAC per seed", "mean PDMS", "mean success", "mean DAC")]
    for v, r in res["variants"].items():
        for side in ("reference", "candidate"):
            ps, mn = r["per_seed"][side], r["mean"][side]
            lines.append(f"| {v} | {side} | {', '.join(map(str, r[side + '_seeds']))} | "
                         + " | ".join(", ".join(f"{x:.3f}" for x in ps[k]) for k in KEYS)
                         + " | " + " | ".join(f"{mn[k]:.3f}" for k in KEYS) + " |")
    lines += ["", *header("variant", "scenes", "paired Δ PDMS", "paired Δ success",
                          "paired Δ DAC", "PDMS mean", "PDMS worst seed", "success mean",
                          "success worst seed", "verdict")]
    def cell(check: dict) -> str:
        return (f"{check['candidate']:.3f} ≥ {check['bound']:.3f} "
                f"{'✓' if check['ok'] else '✗'}")

    for v, r in res["variants"].items():
        p, c = r["paired"], r["checks"]
        lines.append(f"| {v} | {r['scenes']} | "
                     + " | ".join(f"{p[k]['mean']:+.3f} ± {p[k]['ci95']:.3f}" for k in KEYS)
                     + f" | {cell(c['pdms_mean'])} | {cell(c['pdms_worst_seed'])} | "
                       f"{cell(c['success_mean'])} | {cell(c['success_worst_seed'])} | "
                       f"{'passed' if r['passed'] else 'failed'} |")
    lines += ["", "Over seeds and scenes (two-level bootstrap: scenes resampled for both recipes, "
              "then each recipe's seeds; 10,000 draws) and what the design could detect (two-"
              "sided, α = 0.05, 80 % power, from the variance components of these runs):", "",
              *header("variant", "metric", "Δ (candidate − reference)",
                      "95 % bootstrap interval", "p", "detectable difference",
                      "seeds per variant for the target at these scenes")]
    for v, r in res["variants"].items():
        for k in KEYS:
            b, pw = r["paired"][k]["bootstrap"], r["paired"][k]["power"]
            need = "–"
            if "target" in pw:
                need = (f"{pw['seeds_needed']} for {pw['target']:g}" if pw["seeds_needed"]
                        else f"> 1000 for {pw['target']:g}")
            lines.append(f"| {v} | {k} | {b['diff']:+.3f} | [{b['ci95'][0]:+.3f}, "
                         f"{b['ci95'][1]:+.3f}] | {b['p']:.3f} | {pw['detectable']:.3f} | "
                         f"{need} |")
    lines += ["", f"Overall: {'passed' if res['passed'] else 'failed'}.", ""]
    return "\n".join(lines)
