"""Are batched episodes equivalent to one-at-a-time ones? (``eval-closed --batch-scenes``)

Lock-step batching plans several scenes in one forward, and torch's CPU kernels are not
batch-invariant, so a batched episode is not the one-at-a-time episode bit for bit. The
check pairs two runs of the same scenes (one at a time; batched) per learned planner and
scene and asks for equivalence, as the protocol needs it: the paired per-scene
Δ PDMS (batched − one at a time) with its 95 % t-interval over the scenes inside
±``pdms_bound``, and at most ``max_flips`` success flips per 100 scenes.

    python -m experiments.studies.batch_check --one runs/b1 --batched runs/b8 --out runs/check
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.kit.tables import header
from experiments.stages.open_metrics import t_interval
from sim.files import write_atomic
from sim.scores import scores_of

PDMS_BOUND = 0.01
MAX_FLIPS = 2.0
"""Success flips allowed per 100 scenes."""


def equivalence(one: list[dict], batched: list[dict], pdms_bound: float = PDMS_BOUND,
                max_flips: float = MAX_FLIPS) -> dict:
    """Per learned planner (records with a training seed) on the scenes both runs drove:
    {planner: {scenes, delta_pdms, ci95, flips, flips_per_100, identical, equivalent}}.
    A planner on different scene sets in the two runs is an error that names them."""
    def by(records: list[dict]) -> dict:
        out: dict[str, dict] = {}
        for r in records:
            if r.get("train_seed") is not None:
                out.setdefault(r["planner"], {})[(r["family"], int(r["k"]))] = r
        return out

    a, b = by(one), by(batched)
    if sorted(a) != sorted(b):
        raise ValueError(f"the runs hold other learned planners: {sorted(a)} and {sorted(b)}")
    res = {}
    for p in sorted(a):
        if set(a[p]) != set(b[p]):
            raise ValueError(f"{p}: the runs drove other scenes "
                             f"({len(set(a[p]) ^ set(b[p]))} in one run only)")
        scenes = sorted(a[p])
        sa = [scores_of(a[p][s]) for s in scenes]
        sb = [scores_of(b[p][s]) for s in scenes]
        delta = np.array([y.pdms - x.pdms for x, y in zip(sa, sb, strict=True)])
        flips = int(sum(x.success != y.success for x, y in zip(sa, sb, strict=True)))
        mean, half = t_interval(delta)
        lo, hi = mean - half, mean + half
        per100 = 100.0 * flips / len(scenes)
        res[p] = {"scenes": len(scenes), "delta_pdms": float(mean), "ci95": [lo, hi],
                  "flips": flips, "flips_per_100": per100,
                  "identical": int(sum(x == y for x, y in zip(sa, sb, strict=True))),
                  "equivalent": bool(-pdms_bound <= lo and hi <= pdms_bound
                                     and per100 <= max_flips)}
    return res


def _num(x: float) -> str:
    """A signed difference: 4 decimals, or 2 significant digits below 1e-4 (not 0)."""
    return f"{x:+.4f}" if x == 0 or abs(x) >= 1e-4 else f"{x:+.1e}"


def markdown(res: dict, pdms_bound: float = PDMS_BOUND, max_flips: float = MAX_FLIPS) -> str:
    lines = [f"Batched against one at a time, paired by scene: Δ PDMS (batched − one at a "
             f"time) with its 95 % t-interval over the scenes, inside ±{pdms_bound}, and at "
             f"most {max_flips:g} success flips per 100 scenes.", "",
             *header("planner", "scenes", "Δ PDMS", "95 % interval", "success flips",
                     "same scores", "equivalent")]
    for p, r in res.items():
        lo, hi = r["ci95"]
        lines.append(f"| {p} | {r['scenes']} | {_num(r['delta_pdms'])} | [{_num(lo)}, "
                     f"{_num(hi)}] | {r['flips']} ({r['flips_per_100']:.1f} per 100) | "
                     f"{r['identical']} | {'yes' if r['equivalent'] else 'no'} |")
    return "\n".join(lines) + "\n"


def _episodes(run: Path) -> list[dict]:
    files = sorted((Path(run) / "episodes").glob("*.json"))
    if not files:
        raise ValueError(f"{run}: no episodes/*.json (an eval-closed run folder?)")
    return [json.loads(f.read_text()) for f in files]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--one", type=Path, required=True, help="eval-closed run, batch_scenes 1")
    ap.add_argument("--batched", type=Path, required=True, help="the same scenes, batched")
    ap.add_argument("--out", type=Path, required=True, help="folder for the check's files")
    args = ap.parse_args(argv)
    cfgs = [json.loads((r / "config.json").read_text()) for r in (args.one, args.batched)]
    res = equivalence(_episodes(args.one), _episodes(args.batched))
    meta = {"one": str(args.one), "batched": str(args.batched),
            "batch_scenes": [c.get("batch_scenes", 1) for c in cfgs],
            "root_seed": cfgs[0]["seed"], "planners": res}
    args.out.mkdir(parents=True, exist_ok=True)
    write_atomic(args.out / "batch_check.json", json.dumps(meta, indent=1))
    text = markdown(res)
    write_atomic(args.out / "batch_check.md", text)
    print(text)
    return meta


if __name__ == "__main__":
    main()
