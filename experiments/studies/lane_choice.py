"""Who chooses the lane: learned planners with the road-level route against the expert-lane
oracle, on the same scenes (the issue "Planners decide their own lane changes").

Reads two stored ``fump eval-closed`` runs of the same scenes (the same root seed and
families), one driven with ``closed_loop.route = "road"`` and one with the oracle route
(``expert_lane``; a run made before road-level routes, with ``live_route = true``, is the
same closed loop byte for byte), and writes, per variant and route:

- success, PDMS and DAC per decision family (lane_change, overtake, merge, blind_spot),
  over the four together and over the held-out split: mean ± 95 % t-interval of the
  per-seed means (over the training seeds; each seed's mean over the family's scenes);
- how often the planner changed lanes, and how often the reference run's expert did
  (sim.routes.lane_changes, from the hand-over on; computed from the stored logs where an
  older run did not record it);
- fump against ego_only on the four decision families together and on the held-out
  split, per route: the paired two-level bootstrap (seeds and scenes resampled) of success
  and PDMS, Holm-corrected over the table, with the count expected by chance.

    python -m experiments.studies.lane_choice --road runs/road/closed runs/road/closed-adv \\
        --oracle runs/closed-v2 runs/closed-v2-adv --out runs/lane-choice

or, from a protocol's committed units, its dev condition (``--units results/final-v1
--condition dev``; a test condition is refused: ``fump protocol`` alone reports those).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from experiments.closedloop.splits import SPLITS
from experiments.kit.config import from_dict, write_json
from experiments.kit.stats import (
    chance_line,
    components,
    correct_family,
    detectable,
    paired_bootstrap,
)
from experiments.kit.tables import header
from experiments.stages.open_metrics import t_interval
from planners.registry import RULE_PLANNERS, variant_of
from sim.episode import run_episode
from sim.files import write_atomic
from sim.routes import lane_changes, road_route
from sim.scenarios import ScenarioConfig, graph_for, sample_scenario
from sim.schema import COL
from sim.scores import keys, scores_of

DECISION_FAMILIES = ("lane_change", "overtake", "merge", "blind_spot")
"""The families where the lane is the decision (a lane change, a pass, a merge, a yield to
a vehicle coming into the lane)."""
GROUPS = {**{f: (f,) for f in DECISION_FAMILIES}, "decision (all four)": DECISION_FAMILIES,
          "held_out": SPLITS["held_out"]}
KEYS = keys("success", "pdms", "drivable_area")
VARIANTS = ("ego_only", "fump")


def _records(run: Path) -> tuple[list[dict], dict]:
    cfg = json.loads((run / "config.json").read_text())
    recs = [json.loads(p.read_text()) for p in sorted((run / "episodes").glob("*.json"))]
    if not recs:
        raise ValueError(f"{run}: no episodes")
    return recs, cfg


def _route_of(cfg: dict) -> str:
    cl = cfg["closed_loop"]
    if "route" in cl:
        return cl["route"]
    return "expert_lane" if cl.get("live_route", True) else "initial_lane"


def _fill_lane_changes(recs: list[dict], cfg: dict) -> None:
    """lane_changes / reference_lane_changes of records that lack them, from their logs
    (the reference run is simulated again: it is deterministic)."""
    if all("lane_changes" in r for r in recs):
        return
    sc = from_dict(ScenarioConfig, cfg["closed_loop"]["scenario"], "closed_loop.scenario")
    refs: dict[tuple, object] = {}
    for r in recs:
        if "lane_changes" in r:
            continue
        scn = sample_scenario(sc, int(r["seed"]), r["family"])
        g = graph_for(scn.map)
        road = road_route(g, scn.routes[0])
        f0 = int(r["start_frame"])
        key = (r["family"], int(r["seed"]))
        if key not in refs:
            ref = run_episode(scn, sc)
            refs[key] = lane_changes(g, road, ref.states[f0:, 0, :2],
                                     ref.states[f0:, 0, COL["yaw"]])
        xy = np.asarray(r["log"]["xy"], float)[f0:, 0]
        yaw = np.asarray(r["log"]["yaw"], float)[f0:, 0]
        r["lane_changes"] = lane_changes(g, road, xy, yaw)
        r["reference_lane_changes"] = refs[key]


def _matrix(recs: list[dict], variant: str, fams: tuple[str, ...], key: str
            ) -> tuple[np.ndarray, list]:
    """(seeds, scenes) outcomes of a variant on the families' scenes, scenes in (family, k)
    order; a rule planner is one row."""
    rs = [r for r in recs if variant_of(r["planner"]) == variant and r["family"] in fams]
    seeds = sorted({r.get("train_seed") if r.get("train_seed") is not None else -1
                    for r in rs})
    scenes = sorted({(r["family"], r["k"]) for r in rs})
    m = np.full((len(seeds), len(scenes)), np.nan)
    for r in rs:
        s = r.get("train_seed") if r.get("train_seed") is not None else -1
        m[seeds.index(s), scenes.index((r["family"], r["k"]))] = scores_of(r).value(key)
    return m, scenes


def protocol_records(results: Path, condition: str = "dev") -> tuple[list[dict], int, str]:
    """The episode records of one condition of a protocol's units (``results/<name>/``,
    written by ``fump protocol``), with its root seed and route. A dev condition only: the
    sealed test scenes are reported by ``fump protocol`` alone."""
    from experiments.studies.protocol import conditions, load_protocol

    cfg = load_protocol(results / "protocol.toml")
    known = {name: (split, seed) for name, split, seed, _ in conditions(cfg)}
    if condition not in known:
        raise ValueError(f"{results}: protocol {cfg.name} has no condition {condition!r} "
                         f"(its conditions: {', '.join(known)})")
    split, seed = known[condition]
    if split != "dev":
        raise ValueError(f"lane_choice: condition {condition!r} is on the {split} split; the "
                         f"sealed test scenes are reported by fump protocol alone")
    recs = [r for p in sorted((results / "units").glob("*.json"))
            for r in json.loads(p.read_text())["conditions"].get(condition, [])]
    if not recs:
        raise ValueError(f"{results}/units: no episodes of condition {condition!r}")
    return recs, seed, cfg.route


def summarise(road_runs: list[Path], oracle_runs: list[Path] | None = None,
              units: Path | None = None, condition: str = "dev") -> dict:
    """The tables (module docstring) of the road-route runs against the oracle runs (each
    side one or more eval-closed folders of one root seed, e.g. held_out and adversarial);
    without oracle runs, the road route's rows alone. ``units``: a protocol's results folder,
    whose ``condition`` (a dev one) is read as runs of its route."""
    if not road_runs and units is None:
        raise ValueError("lane_choice: no road-route run")
    runs: dict[str, dict] = {}
    seeds = set()
    for name, paths in (("road", road_runs), ("expert_lane", oracle_runs or [])):
        for path in paths:
            rs, cfg = _records(Path(path))
            route = _route_of(cfg)
            if route != name:
                raise ValueError(f"{path}: its closed loop ran route = {route!r}, not "
                                 f"{name!r}")
            _fill_lane_changes(rs, cfg)
            run = runs.setdefault(name, {"records": [], "paths": []})
            run["records"] += rs
            run["paths"].append(str(path))
            seeds.add(cfg["seed"])
    if units is not None:
        rs, seed, route = protocol_records(Path(units), condition)
        run = runs.setdefault(route, {"records": [], "paths": []})
        run["records"] += rs
        run["paths"].append(f"{units} ({condition})")
        seeds.add(seed)
    if len(seeds) != 1:
        raise ValueError(f"the runs drove different scenes (root seeds {sorted(seeds)})")
    out: dict = {"scenes_root_seed": seeds.pop(), "runs": {k: v["paths"]
                                                          for k, v in runs.items()},
                 "rows": [], "lane_changes": [], "tests": []}
    for route, run in runs.items():
        recs = run["records"]
        present = list(dict.fromkeys(variant_of(r["planner"]) for r in recs))
        for v in [p for p in present if p in VARIANTS or p in RULE_PLANNERS]:
            for group, fams in GROUPS.items():
                row = {"variant": v, "route": route, "group": group}
                for key in KEYS:
                    m, scenes = _matrix(recs, v, fams, key)
                    if not m.size:
                        break
                    mean, half = t_interval(np.nanmean(m, 1))
                    row.update({key: mean, f"{key}_ci95": half, "seeds": len(m),
                                "scenes": len(scenes)})
                if "success" in row:
                    out["rows"].append(row)
            rs = [r for r in recs if variant_of(r["planner"]) == v
                  and r["family"] in SPLITS["held_out"]]
            changed = np.array([r["lane_changes"] > 0 for r in rs])
            needed = np.array([r["reference_lane_changes"] > 0 for r in rs])
            out["lane_changes"].append({
                "variant": v, "route": route, "episodes": len(rs),
                "changed": int(changed.sum()), "needed": int(needed.sum()),
                "changed_when_needed": int((changed & needed).sum()),
                "changed_unneeded": int((changed & ~needed).sum())})
        for group in ("decision (all four)", "held_out"):
            for key in ("success", "pdms"):
                a, sa = _matrix(recs, "ego_only", GROUPS[group], key)
                b, sb = _matrix(recs, "fump", GROUPS[group], key)
                if not a.size or not b.size or sa != sb:
                    continue
                t = paired_bootstrap(a, b) | {"route": route, "group": group, "metric": key}
                # What this design (seeds x scenes) detects at 80 % power.
                t["detectable"] = detectable(components(a, b), len(a), a.shape[1])
                out["tests"].append(t)
    out["family"] = correct_family(out["tests"]) if out["tests"] else None  # Holm
    return out


def markdown(res: dict) -> str:
    lines = ["# Who chooses the lane: road route against the expert-lane oracle", "",
             f"Scenes: root seed {res['scenes_root_seed']}. `road`: the planner is told the "
             "route's roadblocks and chooses its lanes; `expert_lane`: **an oracle**, the "
             "lane MOBIL picks on the true state is handed to the planner (its learned "
             "planners were trained on samples built that way). Mean ± 95 % t-interval "
             "over the training seeds (each seed's mean over the scenes); rule-based "
             "planners: one run.", ""]
    lines += header("variant", "route", "group", "seeds × scenes", "success", "PDMS", "DAC")
    for r in res["rows"]:
        cells = " | ".join(f"{r[k]:.2f}" + ("" if np.isnan(r[f"{k}_ci95"])
                                             else f" ± {r[f'{k}_ci95']:.2f}") for k in KEYS)
        lines.append(f"| {r['variant']} | {r['route']} | {r['group']} | {r['seeds']} × "
                     f"{r['scenes']} | {cells} |")
    lines += ["", "## Lane changes on the held-out scenes (episodes)", "",
              *header("variant", "route", "episodes", "changed lanes",
                      "the reference's expert did", "both", "changed where the expert did not")]
    for r in res["lane_changes"]:
        lines.append(f"| {r['variant']} | {r['route']} | {r['episodes']} | {r['changed']} | "
                     f"{r['needed']} | {r['changed_when_needed']} | {r['changed_unneeded']} |")
    if res["tests"]:
        lines += ["", "## fump − ego_only, paired by scene (two-level bootstrap over seeds "
                  "and scenes)", "",
                  *header("route", "group", "metric", "Δ", "95 % interval", "p", "p (Holm)",
                          "reading", "detectable at 80 % power")]
        for t in res["tests"]:
            lo, hi = t["ci95"]
            reading = "significant" if t["significant"] else "no difference detected"
            lines.append(f"| {t['route']} | {t['group']} | {t['metric']} | {t['diff']:+.3f} | "
                         f"[{lo:+.3f}, {hi:+.3f}] | {t['p']:.2f} | {t['p_holm']:.2f} | "
                         f"{reading} | {t['detectable']:.2f} |")
        lines += ["", chance_line(res["family"])]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--road", nargs="*", default=[],
                    help="eval-closed run(s) with route = road")
    ap.add_argument("--oracle", nargs="*", default=[],
                    help="eval-closed run(s) with the expert-lane route, on the same scenes "
                         "(none: the road route's rows alone)")
    ap.add_argument("--units", type=Path,
                    help="a protocol's results folder (results/<name>): its units' episodes "
                         "of --condition, as runs of the protocol's route")
    ap.add_argument("--condition", default="dev",
                    help="the protocol condition read from --units (a dev one)")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    res = summarise([Path(p) for p in a.road], [Path(p) for p in a.oracle], a.units,
                    a.condition)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "lane_choice.json", res)
    write_atomic(out / "lane_choice.md", markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
