"""The study's report: a **Findings** section that answers the question claim by claim, a
glossary of every abbreviation, and the stage tables under one heading scheme.

``fump report`` (and ``fump study``) read the JSON results that ``eval-open``,
``eval-closed``, ``robustness`` and ``sweep`` write, so a report can be rebuilt from finished
runs without running anything again.

Statistics (docs/metrics.md, Statistics): a comparison of two planners uses their per-seed values
(each seed's mean over the scenes or samples); the difference of the means gets a Welch
t-interval and a Welch t-test. Each table of tests is one family, corrected with Holm's
step-down method (experiments.kit.stats.holm): "significant" means a Holm-adjusted p < 0.05,
and every table says how many of its tests would come out below 0.05 by chance alone. With
three seeds a real but small difference is often not detected, and the report says "no
difference detected" rather than calling it a gain or a loss.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from experiments.kit.stats import ALPHA, chance_line, compare, correct_family
from experiments.kit.tables import cell, header, row_value
from experiments.stages.closed_scores import ClosedResult, SeedRow, SeedStat

GLOSSARY = {
    "ADE / minADE": "average displacement error [m]: the mean distance between a predicted "
                    "and the true trajectory over its steps; minADE takes the best of the K "
                    "predicted modes",
    "FDE / minFDE": "final displacement error [m] at the last step (best mode for minFDE)",
    "MR": "miss rate: share of agents whose minFDE exceeds 2 m",
    "L2": "open-loop planning error [m]: distance between the planned and the expert ego "
          "positions, averaged over the steps up to 1, 2 and 3 s; 'avg' is the mean of those "
          "three",
    "col": "open-loop plan collision rate [%]: share of plans whose ego box overlaps another "
           "vehicle's logged box within the horizon",
    "LT split": "long-tail split: samples of the k smallest OPTICS clusters of the expert ego "
                "futures (rare manoeuvres)",
    "long_tail": "closed-loop long-tail split: the held-out scenes whose reference expert's "
                 "ego trajectory has a 3 s window in the k smallest OPTICS clusters of the "
                 "training futures (before tail data was given: the rare families)",
    "CEGR": "motion-data efficiency (the paper's): relative gain over the ego-only model, "
            "discounted by the share of the extra (other-vehicle) demonstrations used [%]",
    "PDMS": "predictive driver model score (NAVSIM v1), 0-1: NC × DAC × (5 TTC + 5 EP + "
            "2 C) / 12",
    "NC": "no at-fault collision (1, 0.5 for a static object, 0)",
    "DAC": "drivable-area compliance (1 if the ego box stays on the road)",
    "DDC": "driving-direction compliance (1, 0.5 or 0 by the distance driven against traffic)",
    "TTC": "time-to-collision compliance (1 if no collision is predicted within 0.9 s at "
           "constant velocity)",
    "EP": "ego progress: route progress relative to PDM-Closed's on the same scene, 0-1",
    "C": "comfort as NAVSIM judges it: the mean over the episode's plans of 1 if the "
         "acceleration, jerk and yaw-rate limits hold along the plan's own 4 s trajectory "
         "(the whole run's, for an agent that answers with commands)",
    "C run": "the whole executed run's comfort (1 if the limits hold over the run)",
    "LK": "lane keeping (1 if the ego stays near a lane centre)",
    "RC": "route completion [%] (Bench2Drive)",
    "DS": "driving score: RC × the infraction penalties (Bench2Drive), 0-100",
    "success": "share of routes completed (RC ≥ 99 %) with no infraction (Bench2Drive), and, "
               "in a must-act family, with its required manoeuvre done",
    "man.": "required-manoeuvre check of a must-act family: 1 if the ego ends ahead of the "
            "vehicles it must pass (blocked_lane, overtake, parked_nudge; interPlan's "
            "ego_sorts_obstacle), or in the route's next roadblock (route_lane_change)",
    "must_act": "the split of the families whose success needs the manoeuvre: staying in "
                "lane fails them",
    "CR": "closed-loop plan collision rate [%] in adversarial scenes, at 1 / 2 / 3 s",
    "RCE": "relative corruption error [%]: the relative degradation of a metric under a "
           "noise; positive is worse",
    "CI": "95 % confidence interval (t-interval over seeds unless stated)",
    "UMP": "unified motion planning: the ego plan decoded as one more agent of a shared "
           "motion decoder, trained on every vehicle's demonstration (variant `ump`)",
    "ECSA": "equivariant context-sharing scene adapter (variant `ump_ecsa` = UMP + ECSA)",
    "UTTD": "unified two-stage trajectory decoder: JMTG proposals refined by CPTR with the "
            "ego state, the memory queue and the state predictor (variant `fump` = all)",
    "JMTG / CPTR": "the UTTD's first stage (joint multi-mode trajectory generation) and second "
                   "stage (state-conditioned refinement)",
    "STP": "state predictor: the ego state CPTR reads at evaluation, predicted from the scene",
    "ego_only / ad_mlp": "baselines trained on the ego's demonstrations only (a transformer "
                         "planner; an MLP on the ego state and nearest agents)",
    "MPC": "the tracking model-predictive controller that executes every plan in MuJoCo",
    "PDM-Closed / IDM / CV": "rule-based planners: PDM-Closed (centre-line proposals scored by "
                             "a PDM), the IDM lane follower, constant velocity",
}
"""Every abbreviation a report uses, defined once."""

PAPER = {
    "lt_l2": "lower L2 than the ego-only baseline, most of all on the long-tail split "
             "(nuScenes)",
    "all_l2": "lower L2 (nuScenes)",
    "pdms": "higher PDMS (NAVSIM)",
    "success": "higher driving score and success rate (Bench2Drive)",
    "lt_pdms": "better on long-tail scenes",
    "adv_cr": "fewer collisions in adversarial scenes",
    "adv_ep": "fewer collisions in adversarial scenes (the paper measures plans only)",
    "ablation": "each component adds: UMP < UMP + ECSA < FUMP",
}
"""What the paper claims, as the direction of the change. Its exact percentages were not
available offline here, so the report gives the direction, not a number."""


def _closed_group(table: dict[str, SeedRow], variant: str) -> str | None:
    """The over-seeds group of a variant in an eval-closed table (its name, possibly with the
    checkpoint file, e.g. "fump (last)"): the one with the most seeds."""
    from experiments.stages.closed_scores import group_of_variant

    return group_of_variant({g: len(r.seeds) for g, r in table.items()}, variant)


def _closed_values(ec: ClosedResult, split: str, variant: str, key: str
                   ) -> tuple[list, str | None]:
    """Per-seed values of a variant (over_seeds), or -- a single training seed -- its
    per-scene values, the group name then marked "(per scene)"."""
    from planners.registry import variant_of

    table = ec.over_seeds.get(split, {})
    g = _closed_group(table, variant)
    if g:
        return list(table[g].stat(key).values), g
    rows = {p: r for p, r in ec.splits.get(split, {}).items()
            if variant_of(p) == variant and r.per_episode}
    if len(rows) == 1:
        p, r = next(iter(rows.items()))
        return r.values(key), f"{p} (per scene)"
    return [], None


def _adv_values(ec: ClosedResult, variant: str, key: str = "per_seed", single: str = "avg"
                ) -> tuple[list, str | None]:
    from planners.registry import variant_of

    table = ec.adversarial_collisions.get("table", {})
    cands = {g: r for g, r in table.items() if variant_of(g).split(" ")[0] == variant
             and "all" in r}
    if not cands:
        return [], None
    g = max(cands, key=lambda g: len(cands[g]["all"].get(key, [])))
    cell = cands[g]["all"]
    return [100.0 * v for v in cell.get(key, [cell[single]])], g


def _open_values(eo: dict, variant: str, key: str) -> list:
    """Per-seed values of a variant, or its single run's value."""

    st = eo.get("seeds", {}).get(variant, {}).get(key)
    if st:
        return st["values"]
    rows = [r for r in eo.get("rows", []) if r["planner"] == variant]
    v = row_value(rows[0], key) if len(rows) == 1 else None
    return [] if v is None else [v]


CLAIMS = (
    # key, title, unit, source, (split or part), metric, higher is better
    ("lt_l2", "Open loop, long-tail split: ego L2 avg", "m", "open", None, "lt/l2_avg", False),
    ("all_l2", "Open loop, all validation samples: ego L2 avg", "m", "open", None, "l2_avg",
     False),
    ("pdms", "Closed loop, held-out scenes: PDMS", "0-1", "closed", "held_out", "pdms", True),
    ("success", "Closed loop, held-out scenes: success rate", "0-1", "closed", "held_out",
     "success", True),
    ("lt_pdms", "Closed loop, long-tail scenes: PDMS", "0-1", "closed", "long_tail", "pdms",
     True),
    ("adv_cr", "Adversarial scenes: plan collision rate, mean of 1 / 2 / 3 s", "%", "adv",
     None, None, False),
    ("adv_ep", "Adversarial scenes: episodes with an ego collision after the onset", "%",
     "adv", None, "episodes", False),
)


def findings(eo: dict | None, ec: ClosedResult | None, baseline: str = "ego_only",
             treatment: str = "fump", ablation: tuple[str, ...] = ("ump", "ump_ecsa", "fump")
             ) -> dict:
    """Every claim's comparison (treatment vs baseline over training seeds) and the ablation
    order, from eval-open's and eval-closed's results (either may be None)."""
    rows = []
    for key, title, unit, src, split, metric, higher in CLAIMS:
        if src == "open" and eo:
            a, b = _open_values(eo, baseline, metric), _open_values(eo, treatment, metric)
            ga, gb = baseline, treatment
        elif src == "closed" and ec:
            (a, ga), (b, gb) = (_closed_values(ec, split, baseline, metric),
                                _closed_values(ec, split, treatment, metric))
        elif src == "adv" and ec:
            kw = ({"key": "episodes_collided_per_seed", "single": "episodes_collided"}
                  if metric == "episodes" else {})
            (a, ga), (b, gb) = _adv_values(ec, baseline, **kw), _adv_values(ec, treatment, **kw)
        else:
            continue
        if not a or not b:
            continue
        c = compare(a, b, higher)
        if ("(per scene)" in str(ga)) != ("(per scene)" in str(gb)):
            # One side's values are per training seed, the other's per scene (a single
            # seed): not one unit, so no test.
            c.update(p=None, ci95=None, significant=False,
                     reason="per-seed values against per-scene values (one side has a single "
                            "training seed)")
        rows.append({"key": key, "title": title, "unit": unit, "higher_is_better": higher,
                     "baseline": ga, "treatment": gb, "paper": PAPER[key], **c})
    order = []
    for key, title, src, split, metric, higher in (
            ("pdms", "Closed-loop PDMS, held-out", "closed", "held_out", "pdms", True),
            ("lt_l2", "Open-loop L2 avg on the LT split [m]", "open", None, "lt/l2_avg", False)):
        vals = {}
        for v in ablation:
            if src == "closed" and ec:
                vals[v] = _closed_values(ec, split, v, metric)[0]
            elif src == "open" and eo:
                vals[v] = _open_values(eo, v, metric)
        vals = {v: x for v, x in vals.items() if x}
        if len(vals) < 2:
            continue
        names = [v for v in ablation if v in vals]
        steps = [compare(vals[x], vals[y], higher) | {"from": x, "to": y}
                 for x, y in zip(names[:-1], names[1:], strict=True)]
        means = [float(np.mean(vals[v])) for v in names]
        mono = all((m2 > m1) if higher else (m2 < m1) for m1, m2 in zip(means[:-1], means[1:],
                                                                       strict=True))
        order.append({"key": key, "title": title, "variants": names, "means": means,
                      "seeds": [len(vals[v]) for v in names], "monotone": mono,
                      "steps": steps, "family": correct_family(steps)})
    return {"baseline": baseline, "treatment": treatment, "claims": rows, "ablation": order,
            "family": correct_family(rows)}


def data_efficiency(sweep: dict, baseline: str = "ego_only", treatment: str = "fump"
                    ) -> list[dict]:
    """From a sweep over model.variant x train_scenes: per number of training scenes, the
    treatment's closed-loop success and PDMS against the baseline's (Welch over the scenes
    for single seeds, over the seeds otherwise)."""
    keys = [k for k, _ in sweep.get("grid", [])]
    if "model.variant" not in keys or "train_scenes" not in keys:
        return []
    rows = [r for r in sweep["rows"] if not r["oracle"]]
    out = []
    for n in dict.fromkeys(r["values"]["train_scenes"] for r in rows):
        pair = {r["values"]["model.variant"]: r for r in rows
                if r["values"]["train_scenes"] == n}
        if baseline not in pair or treatment not in pair or "per" not in pair[baseline]:
            continue
        a, b = pair[baseline], pair[treatment]
        per = "seeds" if a["seeds"] >= 2 else "scenes"
        out.append({"train_scenes": a.get("train_scenes") or n, "unit": per,
                    "success": compare(a["per"]["success"], b["per"]["success"], True),
                    "pdms": compare(a["per"]["pdms"], b["per"]["pdms"], True),
                    "val_l2": [a["val_l2_avg"][0], b["val_l2_avg"][0]]})
    correct_family([r[k] for r in out for k in ("success", "pdms")])  # one family: the table
    return out


def data_efficiency_markdown(rows: list[dict], baseline: str = "ego_only",
                             treatment: str = "fump") -> list[str]:
    """The data-efficiency finding: the answer, what the tests run over, then one line per
    number of training scenes."""
    if not rows:
        return []
    rows = sorted(rows, key=lambda r: r["train_scenes"])
    tests = [(r["train_scenes"], name, r[name]) for r in rows for name in ("success", "pdms")
             if r[name]["p"] is not None]
    better = sorted({n for n, _, c in tests if c["significant"] and c["better"]})
    worse = sorted({n for n, _, c in tests if c["significant"] and c["worse"]})
    if better or worse:
        def at(ns: list[int]) -> str:
            return ", ".join(str(n) for n in ns)

        parts = ([f"significantly better than `{baseline}` at {at(better)}"] if better else []
                 ) + ([f"significantly worse at {at(worse)}"] if worse else [])
        answer = (f"`{treatment}` is {' and '.join(parts)} training scenes (success or PDMS); "
                  f"elsewhere no difference detected")
    else:
        answer = (f"at no number of training scenes is a difference between `{treatment}` and "
                  f"`{baseline}` detected (success or PDMS, after Holm's correction)")
    from experiments.studies.sweep import over_text

    units = {r["unit"] for r in rows}
    over = "Welch t-tests " + over_text(units) + (
        ", so seed-to-seed variation is not in those" if "scenes" in units else "")
    lines = [f"- **Data efficiency** (does learning from the others need fewer scenes?): "
             f"{answer}. {over}. Closed-loop success and PDMS, `{baseline}` → `{treatment}`:"]

    def sig(c: dict) -> str:
        if c["p"] is None:
            return "no test"
        return (f"{'significant' if c['significant'] else 'no difference detected'}, p = "
                f"{c['p']:.2f}, Holm {c['p_holm']:.2f}")

    for r in rows:
        succ, p = r["success"], r["pdms"]
        lines.append(f"  - {r['train_scenes']} training scenes: success "
                     f"{cell(succ['base_mean'], 2)} → {cell(succ['treat_mean'], 2)} "
                     f"({sig(succ)}); PDMS {cell(p['base_mean'])} → "
                     f"{cell(p['treat_mean'])} ({sig(p)}); validation L2 avg "
                     f"{cell(r['val_l2'][0])} → {cell(r['val_l2'][1])} m.")
    fam = {"tests": len(tests), "expected_by_chance": len(tests) * ALPHA,
           "raw_below": sum(c["p"] < ALPHA for _, _, c in tests),
           "significant": sum(c["significant"] for _, _, c in tests)}
    lines.append(f"  - {chance_line(fam)}")
    return lines


def rel_text(c: dict, direction: str) -> str:
    """"12 % better", or just "worse" where the baseline is 0 (no relative change)."""
    r = c["rel_change"]
    if direction == "no change":
        return "no change"
    if r is None or not math.isfinite(r):
        return f"{direction}; the baseline is 0, so no relative change"
    return f"{abs(r):.0f} % {direction}"


def _sig(c: dict) -> str:
    if c["p"] is None:
        return f"no test ({c.get('reason') or 'one value a side: a single training seed'})"
    holm = f", Holm-adjusted {c['p_holm']:.3f}" if c.get("p_holm") is not None else ""
    if "(per scene)" in str(c.get("baseline")):
        return (f"{'significant' if c['significant'] else 'no difference detected'} over the "
                f"scenes (Welch t-test, p = {c['p']:.3f}{holm}; one training seed, so "
                f"seed-to-seed variation is not in this test)")
    power = (f"; this design detects a difference of {c['detectable']:.3f} at 80 % power"
             if c.get("detectable") is not None else "")
    return (f"significant (Welch t-test, p = {c['p']:.3f}{holm})" if c["significant"] else
            f"no difference detected (p = {c['p']:.2f}{holm}): within seed-to-seed "
            f"variation{power}")


def findings_markdown(f: dict) -> list[str]:
    """The Findings section: the answer first, then one line per claim, then the table."""
    claims = f["claims"]
    lines = ["## Findings", ""]
    de = data_efficiency_markdown(f.get("data_efficiency", []), f["baseline"], f["treatment"])
    if not claims:
        return lines + ["No learned baseline and treatment with two or more training seeds "
                        "each were evaluated, so no claim of the paper can be tested here.",
                        "", *de]
    tested = [c for c in claims if c["p"] is not None]
    good = [c for c in tested if c["better"] and c["significant"]]
    bad = [c for c in tested if c["worse"] and c["significant"]]
    per_scene = any("(per scene)" in str(c["baseline"]) for c in tested)
    t, b = f["treatment"], f["baseline"]
    answer = (f"**Does learning from the other vehicles' demonstrations make the ego planner "
              f"better?** `{t}` (trained on every vehicle's demonstration) against `{b}` "
              f"(the ego's only), "
              + ("over the scenes of a single training seed" if per_scene else
                 "over training seeds")
              + f": significantly better on {len(good)} of {len(claims)} measures"
              + (f" ({', '.join(c['title'] for c in good)})" if good else "")
              + f", significantly worse on {len(bad)}"
              + (f" ({', '.join(c['title'] for c in bad)})" if bad else "")
              + f", not significantly different on {len(tested) - len(good) - len(bad)}"
              + (f", and not testable on {len(claims) - len(tested)} (one value a side)"
                 if len(tested) < len(claims) else "") + ".")
    lines += [answer, ""]

    def direction(c: dict) -> str:
        return "better" if c["better"] else "worse" if c["worse"] else "no change"

    def paper_side(c: dict) -> str:
        if not c["significant"]:  # a non-significant result supports no direction
            return "not told apart from no difference"
        return ("in the same direction" if c["better"] else "in the opposite direction"
                if c["worse"] else "nil (the two are equal)")

    for c in claims:
        ci = ("" if c["ci95"] is None else
              f"; 95 % CI of the difference [{cell(c['ci95'][0])}, {cell(c['ci95'][1])}]")
        lines.append(f"- **{c['title']}** [{c['unit']}]: `{c['baseline']}` "
                     f"{cell(c['base_mean'])} → `{c['treatment']}` {cell(c['treat_mean'])} "
                     f"({rel_text(c, direction(c))}){ci}; {_sig(c)}. "
                     f"The paper: {c['paper']}; here the change is {paper_side(c)}.")
    for o in f["ablation"]:
        parts = ", ".join(f"`{v}` {cell(m)} ({n} seeds)" for v, m, n in
                          zip(o["variants"], o["means"], o["seeds"], strict=True))
        steps = "; ".join(f"{s['from']} → {s['to']}: {_sig(s)}" for s in o["steps"])
        lines.append(f"- **Ablation order, {o['title']}**: {parts}. The paper's order "
                     f"(UMP < +ECSA < +UTTD) {'holds' if o['monotone'] else 'does not hold'} "
                     f"here in the means; {steps}.")
    lines += de
    lines += ["", *header("claim", "unit", "baseline", "treatment", "change [%]",
                          "difference, 95 % CI", "p", "Holm p", "significant (Holm)",
                          "paper's direction", "ours")]
    for c in claims:
        ci = "–" if c["ci95"] is None else f"[{cell(c['ci95'][0])}, {cell(c['ci95'][1])}]"
        n_unit = "scenes" if "(per scene)" in str(c["baseline"]) else "seeds"
        ours = ("no test" if c["p"] is None else "no difference detected"
                if not c["significant"] else "same" if c["better"]
                else "opposite" if c["worse"] else "no change")
        lines.append(f"| {c['title']} | {c['unit']} | {cell(c['base_mean'])} "
                     f"(n = {c['n_base']} {n_unit}) | {cell(c['treat_mean'])} (n = "
                     f"{c['n_treat']}) | {cell(c['rel_change'], 1)} | {ci} | "
                     f"{cell(c['p'], 3)} | {cell(c.get('p_holm'), 3)} | "
                     f"{'yes' if c['significant'] else 'no'} | "
                     f"{c['paper']} | {ours} |")
    fam = f.get("family") or correct_family(claims)
    return lines + ["", chance_line(fam), "",
                    "Change: relative to the baseline, positive = better (lower L2 or "
                    "collision rate, higher PDMS or success). p: two-sided Welch t-test on "
                    "the per-seed values (per-scene values where there is one seed); \"–\": "
                    "no test (fewer than two values on a side, no spread, or mixed units). "
                    "The claims are one family, corrected with Holm's method. The paper's "
                    "exact figures were not available offline; its direction is given.", ""]


def glossary_markdown() -> list[str]:
    lines = ["## Glossary", "", *header("term", "meaning")]
    lines += [f"| {k} | {v} |" for k, v in GLOSSARY.items()]
    return lines + [""]


def demote(md: str, levels: int = 1) -> str:
    """A stage's markdown under the report's headings: every heading ``levels`` deeper."""
    out = []
    for line in md.splitlines():
        if line.startswith("#"):
            line = "#" * levels + line
        out.append(line)
    return "\n".join(out)


def render(title: str, intro: list[str], f: dict, sections: list[str]) -> str:
    """The report: title, intro, Findings, the sections (markdown, already one level below
    the title), the glossary."""
    lines = [f"# {title}", "", *intro, "", *findings_markdown(f)]
    for s in sections:
        lines += [s.rstrip(), ""]
    lines += glossary_markdown()
    return "\n".join(lines) + "\n"


def load(path: str | Path | None) -> dict | None:
    """A result JSON (or the run folder holding it), None for None."""
    if not path:
        return None
    p = Path(path)
    if p.is_dir():
        hits = [p / n for n in ("eval_open.json", "eval_closed.json", "robustness.json",
                                "sweep.json") if (p / n).exists()]
        if not hits:
            raise FileNotFoundError(f"{p}: no eval_open / eval_closed / robustness / sweep "
                                    f"JSON in this folder")
        p = hits[0]
    if not p.exists():
        raise FileNotFoundError(f"result file {p} not found")
    return json.loads(p.read_text())


def ablation_markdown(eo: dict | None, ec: ClosedResult | None,
                      variants: tuple[str, ...] = ("ad_mlp", "ego_only", "ump", "ump_ecsa",
                                                   "fump")) -> list[str]:
    """One row per variant: open-loop L2 (all, LT split) and CEGR, closed-loop PDMS and
    success per split, each mean ± 95 % t-interval over its training seeds."""
    def pm(st: dict | SeedStat | None, nd: int = 3, scale: float = 1.0) -> str:
        if isinstance(st, SeedStat):
            st = st.to_json()
        if not st or not math.isfinite(st.get("mean", math.nan)):
            return "–"
        h = st.get("ci95", math.nan)
        h = "" if not math.isfinite(h) else f" ± {scale * h:.{nd}f}"
        return f"{scale * st['mean']:.{nd}f}{h}"

    splits = [s for s in ("held_out", "long_tail", "adversarial", "must_act")
              if ec and s in ec.over_seeds]
    head = ["variant", "seeds", "L2 avg [m]", "L2 avg, LT [m]", "CEGR, L2 [%]"]
    head += [f"{s}: PDMS (0-1)" for s in splits] + [f"{s}: success (0-1)" for s in splits]
    lines = ["## Ablation over training seeds", "",
             "Mean ± 95 % t-interval over the training seeds (n in the second column); open "
             "loop on the validation split, closed loop on the test scenes of each split.", "",
             *header(*head)]
    any_row = False
    for v in variants:
        st = (eo or {}).get("seeds", {}).get(v, {})
        closed = {s: ec.over_seeds[s].get(_closed_group(ec.over_seeds[s], v) or "")
                  for s in splits} if ec else {}
        if not st and not any(closed.values()):
            continue
        any_row = True
        seeds = st.get("n_seeds") or max((len(c.seeds) for c in closed.values() if c),
                                         default=0)
        cells = [v, str(seeds), pm(st.get("l2_avg")), pm(st.get("lt/l2_avg")),
                 pm(st.get("cegr/all/l2_avg"), 1)]
        cells += [pm(closed[s] and closed[s].stat("pdms")) for s in splits]
        cells += [pm(closed[s] and closed[s].stat("success"), 2) for s in splits]
        lines.append("| " + " | ".join(cells) + " |")
    return lines + [""] if any_row else []


def build_report(out: Path, eval_open: str | Path | None = None,
                 eval_closed: str | Path | None = None, robustness: str | Path | None = None,
                 sweeps: tuple[str | Path, ...] = (), title: str = "FUMP study",
                 intro: list[str] | None = None, baseline: str = "ego_only",
                 treatment: str = "fump") -> dict:
    """Write ``report.md`` and ``findings.json`` in ``out`` from finished runs' results."""
    if not (eval_open or eval_closed or robustness or sweeps):
        raise ValueError("give at least one of --eval-open, --eval-closed, --robustness, "
                         "--sweep (finished run folders)")
    from experiments.stages.eval_closed import markdown as closed_md
    from experiments.stages.eval_open import markdown as open_md
    from sim.files import write_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eo = load(eval_open)
    ec = ClosedResult.from_json(load(eval_closed)) if eval_closed else None
    f = findings(eo, ec, baseline, treatment)
    from experiments.studies.sweep import load_result, merge

    # Sweeps over the same grid and test scenes are one study (e.g. one variant per sweep).
    joined = merge([(str(s), load_result(s)) for s in sweeps])
    f["data_efficiency"] = [r for res in joined for r in data_efficiency(res, baseline,
                                                                         treatment)]
    sections = ["\n".join(ablation_markdown(eo, ec))]
    if eo:
        sections.append(demote(open_md(eo)))
    if ec:
        sections.append(demote(closed_md(ec)))
    if robustness:
        from experiments.kit.config import from_dict
        from experiments.studies.robustness import RobustnessConfig
        from experiments.studies.robustness import markdown as rob_md

        rdir = Path(robustness)
        res = load(rdir)
        rcfg = from_dict(RobustnessConfig, json.loads((rdir / "config.json").read_text()),
                         f"{rdir}/config.json")
        sections.append(demote(rob_md(res, rcfg)))
    from experiments.studies.sweep import interval_text, scenes_per_seed
    from experiments.studies.sweep import markdown as sweep_md
    from experiments.studies.sweep import plot as sweep_plot

    for k, res in enumerate(joined, 1):
        png = f"sweep-{k}.png"
        sweep_plot(res, out / png)
        x_key = res["grid"][-1][0].split(".")[-1]
        n = scenes_per_seed(res)
        sections.append(demote(sweep_md(res)) + "\n\n" + (
            f"![Sweep over {x_key}: closed-loop success ({res['split']} split, n = {n} scenes "
            f"per training seed) and final validation ego L2 [m] per cell; error bars: "
            f"{interval_text(res)}]({png})") + "\n")
    intro = intro or ["Built from: " + ", ".join(
        f"`{p}`" for p in (eval_open, eval_closed, robustness, *sweeps) if p) + "."]
    write_atomic(out / "report.md", render(title, intro, f, sections))
    write_atomic(out / "findings.json", json.dumps(f, indent=1))
    return f


def summary_text(res: dict) -> str:
    """What ``fump report`` prints of its findings."""
    return f"{len(res['claims'])} claim(s) tested"
