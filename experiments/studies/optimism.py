"""The dev set's optimism, measured from a protocol's committed units once its findings are
in (``results/<name>/findings.json``): every planner's held-out success and PDMS

- on the sealed **test** scenes (the protocol's test condition),
- on the **dev** scenes that chose the checkpoints and recipes (the first ``chosen`` scenes
  of each family of the dev root: the 30 held-out scenes behind the README's dev table,
  ``results/dev-2026-12-*``), and
- on the dev condition's other scenes (the same root, never looked at before the protocol),

with fump − ego_only on each (the paired two-level bootstrap of experiments.kit.stats, seeds and
scenes resampled; Holm over the table, with the count expected by chance). Exploratory: none
of it is a primary endpoint of the protocol, and it was asked after the findings.

    python -m experiments.studies.optimism --units results/final-v1 --out runs/optimism
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.closedloop.splits import SPLITS
from experiments.kit.config import write_json
from experiments.kit.stats import chance_line, correct_family, paired_bootstrap
from experiments.kit.tables import header
from experiments.stages.open_metrics import t_interval
from planners.registry import variant_of
from sim.files import write_atomic
from sim.scores import scores_of

KEYS = ("success", "pdms")
SUBSETS = ("test", "dev-chosen", "dev-other")


def subsets(results: Path, chosen: int = 3) -> dict[str, list[dict]]:
    """{subset: held-out episode records} of a protocol's units (``results/<name>/``), the
    subsets of the module docstring. Refused before the protocol's findings exist (no test
    figure is read before them) and for a ``chosen`` that leaves no other dev scene."""
    from experiments.studies.protocol import load_protocol

    results = Path(results)
    if not (results / "findings.json").exists():
        raise ValueError(f"{results}: no findings.json; the test scenes are read only after "
                         f"the protocol's findings (run fump protocol to the last unit)")
    cfg = load_protocol(results / "protocol.toml")
    if not 0 < chosen < cfg.episodes:
        raise ValueError(f"optimism: chosen = {chosen} must be between 1 and "
                         f"{cfg.episodes - 1} (the protocol drives {cfg.episodes} scenes "
                         f"per family)")
    held_out = set(SPLITS["held_out"])
    units = [json.loads(p.read_text()) for p in sorted((results / "units").glob("*.json"))]
    out: dict[str, list[dict]] = {s: [] for s in SUBSETS}
    for unit in units:
        for r in unit["conditions"]["test"]:
            if r["family"] in held_out:
                out["test"].append(r)
        for r in unit["conditions"]["dev"]:
            if r["family"] in held_out:
                out["dev-chosen" if r["k"] < chosen else "dev-other"].append(r)
    return out


def _per_seed(recs: list[dict], key: str) -> dict[str, dict]:
    """{variant: {training seed: its mean over the scenes}}; a rule planner's one run has
    the seed None."""
    acc: dict[str, dict] = {}
    for r in recs:
        acc.setdefault(variant_of(r["planner"]), {}).setdefault(
            r.get("train_seed"), []).append(scores_of(r).value(key))
    return {v: {s: float(np.mean(x)) for s, x in seeds.items()} for v, seeds in acc.items()}


def summarise(results: Path, chosen: int = 3, n_boot: int = 10_000) -> dict:
    """Every planner's rows per subset and key (mean ± 95 % t half-width over its seeds),
    and fump − ego_only per subset and key, Holm-corrected over the table."""
    from experiments.studies.protocol import endpoint_table

    subs = subsets(results, chosen)
    rows: dict[str, dict] = {}
    scenes: dict[str, int] = {}
    for s, recs in subs.items():
        scenes[s] = len({(r["family"], r["k"]) for r in recs})
        for k in KEYS:
            for v, by_seed in _per_seed(recs, k).items():
                seeds = None if None in by_seed else len(by_seed)
                rows.setdefault(v, {}).setdefault(s, {"seeds": seeds})[k] = list(
                    t_interval(list(by_seed.values())))
    tests = []
    for s, recs in subs.items():
        for k in KEYS:
            _, _, ref = endpoint_table(recs, "held_out", k, "ego_only")
            _, _, cand = endpoint_table(recs, "held_out", k, "fump")
            tests.append({"subset": s, "key": k, **paired_bootstrap(ref, cand, n_boot=n_boot)})
    family = correct_family(tests)
    return {"results": str(results), "chosen": chosen, "scenes": scenes, "rows": rows,
            "fump_vs_ego_only": tests, "family": family}


def markdown(res: dict) -> str:
    """The planners' table (with chosen − test and other − test in PDMS) and the tests."""
    def cell(v: list[float]) -> str:
        return f"{v[0]:.3f}" + ("" if np.isnan(v[1]) else f" ± {v[1]:.3f}")

    sc = res["scenes"]
    names = " / ".join(f"{s} ({sc[s]})" for s in SUBSETS)
    out = [f"Held-out scenes: {names}; dev-chosen: the first {res['chosen']} scenes of "
           f"each family of the dev root. A learned variant: mean ± 95 % t half-width over "
           f"its training seeds.", "",
           *header("planner", "seeds", *(f"{k}: {s}" for k in KEYS for s in SUBSETS),
                   "PDMS dev-chosen − test", "PDMS dev-other − test")]
    for v, by in res["rows"].items():
        pdms = {s: by[s]["pdms"][0] for s in SUBSETS}
        cells = [v, str(by["test"]["seeds"] or "—"),
                 *(cell(by[s][k]) for k in KEYS for s in SUBSETS),
                 f"{pdms['dev-chosen'] - pdms['test']:+.3f}",
                 f"{pdms['dev-other'] - pdms['test']:+.3f}"]
        out.append("| " + " | ".join(cells) + " |")
    out += ["", "fump − ego_only, paired by scene, seeds and scenes resampled:", "",
            *header("subset", "metric", "Δ", "95 % interval", "p", "Holm p")]
    for t in res["fump_vs_ego_only"]:
        out.append(f"| {t['subset']} | {t['key']} | {t['diff']:+.3f} | [{t['ci95'][0]:+.3f}, "
                   f"{t['ci95'][1]:+.3f}] | {t['p']:.3f} | {t['p_holm']:.3f} |")
    out += ["", chance_line(res["family"])]
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--units", type=Path, required=True,
                    help="a protocol's results folder (results/<name>) with its findings")
    ap.add_argument("--chosen", type=int, default=3,
                    help="the dev scenes per family that chose checkpoints and recipes")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    try:
        res = summarise(a.units, a.chosen)
    except ValueError as e:
        raise SystemExit(f"optimism: {e}") from None
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(res)
    write_json(out / "optimism.json", res)
    write_atomic(out / "optimism.md", text)
    print(text)


if __name__ == "__main__":
    main()
