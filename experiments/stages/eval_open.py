"""``fump eval-open``: open-loop tables of planners on a dataset split (docs/metrics.md).

Every planner is scored by the same code (experiments.stages.open_metrics): planning L2 and
collision rate at 1 / 2 / 3 s and their average, in both conventions (mean up to t, value at t);
motion minADE / minFDE / miss rate of the other agents (learned models); a breakdown by the
ego's manoeuvre label; the long-tail (LT) split -- OPTICS on the split's expert ego futures,
the k smallest clusters -- with its size and manoeuvre mix; CEGR of every model against the
ego-only baseline. Writes ``eval_open.json``, ``eval_open.md`` and ``config.toml``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from experiments.kit.config import save_toml, write_atomic, write_json
from experiments.kit.tables import cell, header, row_value
from experiments.stages import long_tail
from experiments.stages.open_metrics import (
    cegr,
    collision_rates,
    motion_metrics,
    plan_collisions,
    plan_l2,
    t_interval,
)
from planners.base import ConstantVelocity, Planner
from planners.learned import LearnedPlanner
from sim.dataset import SAMPLE_KEYS, DatasetReader
from sim.scenarios import MANOEUVRES, RARE_MANOEUVRES


@dataclass(frozen=True)
class EvalOpenConfig:
    """What is evaluated and how the LT split is built."""

    data: str = "data/demos-seed0-n200"
    """Dataset folder."""
    split: str = "val"
    """Split to score (the LT split is built on it)."""
    checkpoints: tuple[str, ...] = ()
    """Model checkpoints (fump train's best.pt / last.pt)."""
    baseline: str = "ego_only"
    """Variant whose metrics are the CEGR baseline."""
    use_command: bool = True
    """Learned planners pick the best-scored mode that agrees with the navigation command."""
    lt_clusters: int = 3
    """k: the LT split is the samples of the k smallest OPTICS clusters."""
    optics_min_samples: int = 5
    """OPTICS min_samples."""
    optics_eps: float = 2.0
    """Clusters are extracted from the OPTICS ordering DBSCAN-style at this reachability
    [m, distance between flattened futures]; 0 uses OPTICS' xi method instead (which splits
    the dense cruise mass into many small leaf clusters)."""
    batch_size: int = 64
    """Samples per forward pass."""
    device: str = "cpu"
    """Where the model runs: auto (CUDA where a GPU is visible, else the CPU), cpu or cuda
    (bf16 autocast; models.device)."""

    def __post_init__(self) -> None:
        if self.lt_clusters < 1 or self.optics_min_samples < 2 or self.batch_size < 1:
            raise ValueError("EvalOpenConfig: lt_clusters >= 1, optics_min_samples >= 2 and "
                             "batch_size >= 1 are required")


def long_tail_split(fut: np.ndarray, valid: np.ndarray, k: int, min_samples: int,
                    eps: float = 2.0) -> tuple[np.ndarray, dict]:
    """Indices of the LT samples: OPTICS on the flattened expert ego futures (N, T, 2) of
    the samples with a complete future; clusters ranked by size, the k smallest kept (never
    the largest: at most all clusters but one)."""
    full = np.flatnonzero(valid.all(-1))
    if len(full) < 2 * min_samples:
        return np.zeros(0, int), {"clusters": 0}
    if eps > 0:  # the closed loop's clusters too (experiments.stages.long_tail)
        labels, _ = long_tail.fit(fut[full, :, :2], long_tail.TailConfig(
            clusters=k, min_samples=min_samples, eps=eps, max_samples=max(len(full), 10)))
    else:
        from sklearn.cluster import OPTICS

        labels = OPTICS(min_samples=min_samples).fit(
            fut[full, :, :2].reshape(len(full), -1)).labels_
    ids, sizes = np.unique(labels[labels >= 0], return_counts=True)
    order = ids[np.argsort(sizes, kind="stable")]
    keep = order[: min(k, len(order) - 1)]
    lt = full[np.isin(labels, keep)]
    return lt, {"clusters": int(len(ids)), "noise": int((labels < 0).sum()),
                "cluster_sizes": sorted(sizes.tolist()), "kept": [int(x) for x in keep]}


def score_plans(plans: np.ndarray, arrays: dict[str, np.ndarray], idx: np.ndarray | None = None
           ) -> dict[str, float]:
    sel = slice(None) if idx is None else idx
    fut, valid = arrays["agent_fut"][sel], arrays["agent_fut_valid"][sel]
    res = plan_l2(plans[sel], fut[:, 0], valid[:, 0])
    others = arrays["agent_mask"][sel][:, 1:, None] & valid[:, 1:]
    col, counted = plan_collisions(plans[sel], fut[:, 0], arrays["agent_size"][sel][:, 0],
                                   fut[:, 1:], others, arrays["agent_size"][sel][:, 1:])
    res.update(collision_rates(col, counted, valid[:, 0]))
    return res


def evaluate_planners(cfg: EvalOpenConfig, planners: list[Planner] | None = None,
                      progress: bool = True) -> dict:
    reader = DatasetReader(cfg.data, cfg.split)
    if len(reader) == 0:
        raise ValueError(f"{cfg.data}: the {cfg.split} split has no samples")
    arrays = reader.arrays(SAMPLE_KEYS + ("agent_label", "family"))
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    n = len(reader)
    if planners is None:
        planners = [ConstantVelocity()] + [LearnedPlanner(p, cfg.use_command,
                                                          device=cfg.device)
                                           for p in cfg.checkpoints]
    lt, lt_info = long_tail_split(arrays["agent_fut"][:, 0], arrays["agent_fut_valid"][:, 0],
                                  cfg.lt_clusters, cfg.optics_min_samples, cfg.optics_eps)
    ego_label = arrays["agent_label"][:, 0].astype(int)
    lt_info["size"] = int(len(lt))
    lt_info["mix"] = {MANOEUVRES[m]: int((ego_label[lt] == m).sum())
                      for m in np.unique(ego_label[lt])} if len(lt) else {}

    rows = []
    it = planners
    if progress:
        from tqdm import tqdm

        it = tqdm(planners, desc="eval-open", unit="planner")
    for p in it:
        plans, motion = [], []
        for i in range(0, n, cfg.batch_size):
            chunk = {k: v[i: i + cfg.batch_size] for k, v in arrays.items() if k in SAMPLE_KEYS}
            pl, out = p.plan_with_outputs(chunk)
            plans.append(pl)
            if "motion" in out:
                motion.append(out["motion"])
        plans_a = np.concatenate(plans)
        row: dict = {"planner": p.name, "seed": p.seed,
                     **score_plans(plans_a, arrays)}
        if motion:
            m = np.concatenate(motion)
            others = arrays["agent_mask"].copy()
            others[:, 0] = False
            row["motion"] = motion_metrics(m[others], arrays["agent_fut"][others],
                                           arrays["agent_fut_valid"][others])
        row["by_manoeuvre"] = {}
        for lab in np.unique(ego_label):
            if lab < 0:
                continue
            r = score_plans(plans_a, arrays, np.flatnonzero(ego_label == lab))
            row["by_manoeuvre"][MANOEUVRES[lab]] = {k: r.get(k) for k in ("n", "l2_avg",
                                                                          "col_avg")}
        rare = np.flatnonzero(np.isin(ego_label, [MANOEUVRES.index(m) for m in RARE_MANOEUVRES]))
        row["rare"] = score_plans(plans_a, arrays, rare) if len(rare) else {"n": 0}
        row["lt"] = score_plans(plans_a, arrays, lt) if len(lt) else {"n": 0}
        rows.append(row)

    counts = reader.manifest["counts"]
    bases = [r for r in rows if r["planner"] == cfg.baseline]
    if bases:
        for r in rows:
            # Against the baseline trained with the same seed where there is one.
            base = next((b for b in bases if b["seed"] == r["seed"]), bases[0])
            r["cegr"] = {}
            for key, metric in (("l2_avg", "l2_avg"), ("col_avg", "col_avg")):
                for part in ("all", "lt"):
                    a = r if part == "all" else r["lt"]
                    b = base if part == "all" else base["lt"]
                    if metric in a and b.get(metric, 0) > 0:
                        r["cegr"][f"{part}/{key}"] = cegr(a[metric], b[metric], counts["d_ego"],
                                                          counts["d_agent"])
    return {"split": cfg.split, "samples": n, "lt": lt_info, "rows": rows,
            "d_ego": counts["d_ego"], "d_agent": counts["d_agent"], "seeds": over_seeds(rows)}


SEED_KEYS = ("l2_avg", "col_avg", "rare/l2_avg", "lt/l2_avg", "motion/min_ade",
             "cegr/all/l2_avg")
"""Metrics aggregated over training seeds (``part/metric`` reads a nested table)."""


def over_seeds(rows: list[dict]) -> dict:
    """Mean and 95 % t-interval half-width over the training seeds of each planner that
    has more than one (docs/metrics.md, Statistics)."""
    out: dict = {}
    for name in dict.fromkeys(r["planner"] for r in rows):
        group = [r for r in rows if r["planner"] == name]
        if len(group) < 2:
            continue
        stats = {"n_seeds": len(group), "seeds": [r["seed"] for r in group]}
        for key in SEED_KEYS:
            vals = np.array([v for v in (row_value(r, key) for r in group) if v is not None], float)
            if len(vals) >= 2:
                mean, half = t_interval(vals)
                stats[key] = {"mean": mean, "ci95": half, "values": vals.tolist()}
        out[name] = stats
    return out


def lt_mix_text(lt: dict) -> str:
    """The LT split's manoeuvre mix in words, saying so when it holds one manoeuvre only."""
    mix = lt.get("mix", {})
    if not mix:
        return "no samples"
    text = ", ".join(f"{m} {n}" for m, n in sorted(mix.items(), key=lambda x: -x[1]))
    if len(mix) == 1:
        text += (f" -- OPTICS picked {next(iter(mix))} samples only, so the LT columns "
                 f"measure that one manoeuvre; the by-manoeuvre table below gives the others")
    return text


def _label(res: dict, r: dict) -> str:
    """A row's planner, with its training seed where several rows share the name."""
    if sum(x["planner"] == r["planner"] for x in res["rows"]) > 1 and r.get("seed") is not None:
        return f"{r['planner']} (seed {r['seed']})"
    return r["planner"]


def markdown(res: dict) -> str:
    L = [f"# Open-loop evaluation ({res['split']} split, {res['samples']} samples)", "",
         "L2 [m] and collision rate [%] of the executed (highest-scored, command-consistent) "
         "plan: mean of the per-step values up to t (SparseDrive / VAD convention) and, in "
         "the second table, the value at t (UniAD convention).", "",
         *header("planner", "L2 1s [m]", "L2 2s [m]", "L2 3s [m]", "L2 avg [m]", "col 1s [%]",
                 "col 2s [%]", "col 3s [%]", "col avg [%]", "n samples", "skipped")]
    for r in res["rows"]:
        vals = " | ".join(cell(r.get(k), 2) for k in ("l2_1s", "l2_2s", "l2_3s", "l2_avg",
                                                     "col_1s", "col_2s", "col_3s", "col_avg"))
        L.append(f"| {_label(res, r)} | {vals} | {r['n']} | {r['skipped']} |")
    L += ["", *header("planner", "L2 at 1s [m]", "at 2s [m]", "at 3s [m]", "col at 1s [%]",
                      "at 2s [%]", "at 3s [%]")]
    for r in res["rows"]:
        vals = " | ".join(cell(r.get(k), 2) for k in ("l2_at_1s", "l2_at_2s", "l2_at_3s",
                                                     "col_at_1s", "col_at_2s", "col_at_3s"))
        L.append(f"| {_label(res, r)} | {vals} |")
    lt = res["lt"]
    L += ["", f"Long-tail split: {lt['size']} samples from the {len(lt.get('kept', []))} "
          f"smallest of {lt.get('clusters', 0)} OPTICS clusters; ego manoeuvres in it: "
          f"{lt_mix_text(lt)}. Rare = ego labelled {', '.join(RARE_MANOEUVRES)}.", "",
          *header("planner", "L2 avg (all) [m]", "L2 avg (rare) [m]", "n rare",
                  "L2 avg (LT) [m]", "col avg (LT) [%]", "CEGR L2 [%]", "CEGR L2 (LT) [%]")]
    for r in res["rows"]:
        c = r.get("cegr", {})
        L.append(f"| {_label(res, r)} | {cell(r.get('l2_avg'), 2)} | "
                 f"{cell(r['rare'].get('l2_avg'), 2)} | "
                 f"{r['rare']['n']} | {cell(r['lt'].get('l2_avg'), 2)} | "
                 f"{cell(r['lt'].get('col_avg'), 2)} | {cell(c.get('all/l2_avg'), 1)} | "
                 f"{cell(c.get('lt/l2_avg'), 1)} |")
    L += ["", f"CEGR [%] against `ego_only` with D_ego = {res['d_ego']}, D_agent = "
          f"{res['d_agent']} (positive: better than the baseline).", "",
          *header("planner", "minADE [m]", "minFDE [m]", "miss rate (0-1)")]
    for r in res["rows"]:
        m = r.get("motion")
        if m:
            L.append(f"| {_label(res, r)} | {cell(m.get('min_ade'))} | {cell(m.get('min_fde'))} | "
                     f"{cell(m.get('miss_rate'), 3)} |")
    if res.get("seeds"):
        L += ["", "Over training seeds: mean ± 95 % t-interval half-width (L2 and minADE "
              "[m], col [%], CEGR [%]).", "",
              *header("planner", "seeds", *SEED_KEYS)]
        for name, st in res["seeds"].items():
            cells = [f"{cell(st[k]['mean'], 3)} ± {cell(st[k]['ci95'], 3)}" if k in st else "–"
                     for k in SEED_KEYS]
            L.append(f"| {name} | {st['n_seeds']} | " + " | ".join(cells) + " |")
    mans = sorted({m for r in res["rows"] for m in r["by_manoeuvre"]})
    L += ["", "L2 avg [m] by the ego's manoeuvre (n samples):", "",
          *header("planner", *mans)]
    for r in res["rows"]:
        cells = [f"{cell(r['by_manoeuvre'].get(m, {}).get('l2_avg'))} "
                 f"({r['by_manoeuvre'].get(m, {}).get('n', 0)})" for m in mans]
        L.append(f"| {_label(res, r)} | " + " | ".join(cells) + " |")
    return "\n".join(L) + "\n"


def default_out(cfg: EvalOpenConfig) -> Path:
    """``fump eval-open``'s folder without ``--out``."""
    return Path("runs") / f"eval-open-{Path(cfg.data).name}-{cfg.split}"


def run_eval_open(cfg: EvalOpenConfig, out: Path, progress: bool = True) -> dict:
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    res = evaluate_planners(cfg, progress=progress)
    save_toml(out / "config.toml", cfg)
    write_json(out / "eval_open.json", res)
    write_atomic(out / "eval_open.md", markdown(res))
    return res
