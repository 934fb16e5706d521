"""``fump protocol``: the study's fixed protocol on the sealed test scenes.

The protocol is a committed file (``experiments/configs/protocol.toml``) read before
anything runs. One resumable command runs all of it:

1. the demonstrations (``data_scenes`` scenes, the recipe's generator);
2. every variant × its seeds with the committed recipe (``seeds``: ≥ 5 for the two compared
   variants);
3. the closed loop (MPC, reactive traffic) of every variant and every rule reference on the
   **test** scenes (root ``test_seed``, ``episodes`` per family of all 14) at the training
   traffic density and with denser traffic, and on the **dev** scenes (the first of
   ``dev_seeds``) at the training density, so the optimism of the dev set is measured;
4. the statistics: for each primary endpoint, the treatment against the baseline paired by
   scene, a two-level bootstrap over seeds and scenes, Holm's correction over the endpoints
   (one family), the expected-by-chance line, the smallest detectable difference and the
   seeds the target differences need;
5. the small result files (findings, per-planner summaries, per-seed values, each unit's
   episode scores; no checkpoints or logs) in ``results/<name>/``, to be committed, and
   ``findings.md``.

It runs in units (the rule references; each variant × seed), and a unit's scores are kept
in ``results/<name>/units/`` as soon as it is done, so a protocol longer than one session
on this machine is run over several (``--unit`` chooses what runs now); the statistics
come from the committed unit files once all of them are there.

A test root that is a dev seed is refused, and every result records its split.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.closedloop.splits import DEV_SEEDS
from experiments.kit.code import code_hash
from experiments.kit.config import CONFIG_DIR, load_config, save_toml, write_json
from experiments.kit.stats import ALPHA, expected_by_chance, holm
from experiments.stages.eval_closed import REFERENCE
from sim.files import write_atomic
from sim.routes import check_mode
from sim.scores import ENDPOINT_KEYS, keys, scores_of

RESULTS_DIR = Path(__file__).resolve().parents[2] / "results"
STATISTICS = ("v1", "v2")
"""The versions of the findings' statistics (ProtocolConfig.statistics)."""
KEYS = keys("pdms", "success", "drivable_area", "driving_score")
"""The scores the per-planner summaries keep (by JSON key)."""


@dataclass(frozen=True)
class ProtocolConfig:
    """The protocol (module docstring); its file is ``experiments/configs/protocol.toml``."""

    name: str = "final-v1"
    test_seed: int = 91_000
    """Root seed of the sealed test scenes."""
    dev_seeds: tuple[int, ...] = DEV_SEEDS
    episodes: int = 10
    """Test scenes per scenario family (14 families)."""
    recipe: str = "train-v5"
    """The training recipe, experiments/configs/<recipe>.toml."""
    data_scenes: int = 400
    baseline: str = "ego_only"
    treatment: str = "fump"
    route: str = "road"
    """The route the planners are trained and driven with (sim.routes.ROUTE_MODES): road
    (the roadblocks; the planners choose their lanes) or expert_lane (MOBIL's live lane
    choice on the true state, an oracle). It sets the data's and the closed loop's route."""
    references: tuple[str, ...] = ("expert", "pdm_closed", "idm", "constant_velocity")
    dense_vehicles: tuple[int, int] = (18, 22)
    """Vehicles per scene of the dense-traffic condition (training: ScenarioConfig's)."""
    endpoints: tuple[str, ...] = ("held_out/success", "held_out/pdms", "long_tail/success",
                                  "long_tail/pdms")
    """The primary endpoints, split/metric, one family of tests."""
    targets: tuple[float, ...] = (0.05, 0.027, 0.05, 0.027)
    """The differences the power line asks about, one per endpoint."""
    seeds: dict[str, int] = field(default_factory=lambda: {
        "ego_only": 5, "fump": 5, "ad_mlp": 3, "ump": 3, "ump_ecsa": 3})
    """Training seeds per variant."""
    splits: tuple[str, ...] = ("held_out", "long_tail", "adversarial")
    workers: int = 2
    statistics: str = "v1"
    """How the findings state power and effect: ``v1`` (final-v1's, frozen: the normal
    line, "seeds needed" or None) or ``v2`` (the t line at the design's degrees of freedom,
    what would reach each target where seeds alone cannot, and beside the mean the IQM and
    the probability of improvement with stratified-bootstrap intervals over seeds and
    scenes: experiments.kit.stats)."""
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    """The closed loop of every condition (the dense one raises its vehicle count)."""

    def __post_init__(self) -> None:
        from experiments.closedloop.splits import SPLITS
        from models.fump import VARIANTS

        if self.test_seed in self.dev_seeds or self.test_seed in DEV_SEEDS:
            raise ValueError(f"ProtocolConfig.test_seed {self.test_seed} is a dev seed: the "
                             f"test scenes must be ones no choice was made on")
        if self.episodes < 1 or self.workers < 1 or self.data_scenes < 1:
            raise ValueError("ProtocolConfig: episodes, workers and data_scenes must be >= 1")
        for v, n in self.seeds.items():
            if v not in VARIANTS or n < 1:
                raise ValueError(f"ProtocolConfig.seeds: {v} = {n} (a variant of {VARIANTS}, "
                                 f">= 1 seed)")
        for v in (self.baseline, self.treatment):
            if self.seeds.get(v, 0) < 2:
                raise ValueError(f"ProtocolConfig.seeds: the compared variant {v} needs >= 2 "
                                 f"seeds")
        if len(self.targets) != len(self.endpoints):
            raise ValueError("ProtocolConfig.targets: one per endpoint")
        for e in self.endpoints:
            split, _, key = e.partition("/")
            if split not in SPLITS or key not in ENDPOINT_KEYS or split not in self.splits:
                raise ValueError(f"ProtocolConfig.endpoints: {e!r} is not split/metric with a "
                                 f"split of {self.splits} and a metric of {ENDPOINT_KEYS}")
        check_mode(self.route, "ProtocolConfig.route")
        if self.statistics not in STATISTICS:
            raise ValueError(f"ProtocolConfig.statistics: {self.statistics!r}; known: "
                             f"{STATISTICS}")


def load_protocol(path: str | Path | None = None, overrides: list[str] | None = None
                  ) -> ProtocolConfig:
    return load_config(ProtocolConfig, path or CONFIG_DIR / "protocol.toml", overrides)


# --- statistics ----------------------------------------------------------------------------------


def endpoint_table(records: list[dict], split: str, key: str,
                   variant: str) -> tuple[list[int], list[tuple], np.ndarray]:
    """(seeds, scenes, outcomes (seeds, scenes)) of a variant on one split's scenes
    (eval_closed.in_split: the OPTICS tail by the records' flags where they have them)."""
    from experiments.closedloop.splits import in_split
    from experiments.studies.guard import per_seed_scene

    rows = [r for r in records if in_split(r, split)]
    table = per_seed_scene(rows).get(variant, {})
    if not table:
        raise ValueError(f"protocol: no episodes of {variant} on the {split} split")
    seeds = sorted(table)
    scenes = sorted(next(iter(table.values())))
    for s in seeds:
        if sorted(table[s]) != scenes:
            raise ValueError(f"protocol: {variant} seed {s} drove other scenes")
    return seeds, scenes, np.array([[table[s][sc][key] for sc in scenes] for s in seeds])


def primary_endpoints(records: list[dict], cfg: ProtocolConfig, n_boot: int = 10_000
                      ) -> dict:
    """The treatment against the baseline on every endpoint: the two-level bootstrap, Holm
    over the endpoints, the detectable difference and the seeds each target needs."""
    from experiments.kit.stats import (
        components,
        design_df,
        detectable,
        paired_bootstrap,
        reach,
        seeds_needed,
        stratified_bootstrap,
    )

    rows = []
    for e, target in zip(cfg.endpoints, cfg.targets, strict=True):
        split, _, key = e.partition("/")
        _, scenes, ref = endpoint_table(records, split, key, cfg.baseline)
        _, scenes_t, cand = endpoint_table(records, split, key, cfg.treatment)
        if scenes != scenes_t:
            raise ValueError(f"protocol: {cfg.treatment} and {cfg.baseline} drove other "
                             f"scenes of {split}")
        boot = paired_bootstrap(ref, cand, n_boot=n_boot)
        comp = components(ref, cand)
        seeds = min(len(ref), len(cand))
        q = "t" if cfg.statistics == "v2" else "z"
        row = {"endpoint": e, "baseline_mean": float(ref.mean()),
               "treatment_mean": float(cand.mean()), **boot,
               "baseline_per_seed": ref.mean(1).tolist(),
               "treatment_per_seed": cand.mean(1).tolist(),
               "detectable": detectable(comp, seeds, len(scenes), quantiles=q),
               "target": target,
               "seeds_needed": seeds_needed(comp, target, len(scenes), quantiles=q)}
        if cfg.statistics == "v2":
            row.update(quantiles=q, df=design_df(comp, seeds, len(scenes)),
                       reach=reach(comp, target, seeds, len(scenes)),
                       stratified=stratified_bootstrap(ref, cand))
        rows.append(row)
    for r, q in zip(rows, holm([r["p"] for r in rows]), strict=True):
        r["p_holm"] = q
        r["significant"] = bool(q < ALPHA)
    return {"baseline": cfg.baseline, "treatment": cfg.treatment, "endpoints": rows,
            "tests": len(rows), "expected_by_chance": expected_by_chance(len(rows), ALPHA),
            "significant": sum(r["significant"] for r in rows)}


def findings_paragraph(prim: dict, split: str = "test") -> str:
    """The answer in one paragraph, with the corrected p values and the power line."""
    parts = []
    for r in prim["endpoints"]:
        verdict = ("significant" if r["significant"] else "no difference detected")
        head = (f"{r['endpoint']}: {prim['treatment']} {r['treatment_mean']:.3f} vs "
                f"{prim['baseline']} {r['baseline_mean']:.3f}, Δ {r['diff']:+.3f} "
                f"[{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}], Holm p = {r['p_holm']:.3f} "
                f"({verdict}; detectable {r['detectable']:.3f}")
        if "reach" not in r:  # the statistics of final-v1, as it printed them
            parts.append(head + f", seeds needed for {r['target']:+.3f}: {r['seeds_needed']})")
            continue
        st = r["stratified"]
        iq = {s: st["iqm"][s] for s in ("candidate", "reference")}
        poi = st["probability_of_improvement"]
        parts.append(head + f" (t); for {r['target']:+.3f}: {r['reach']['text']}; IQM "
                     + " vs ".join(f"{iq[s]['point']:.3f} [{iq[s]['ci95'][0]:.3f}, "
                                   f"{iq[s]['ci95'][1]:.3f}]" for s in iq)
                     + f", P(improvement) {poi['point']:.2f} [{poi['ci95'][0]:.2f}, "
                       f"{poi['ci95'][1]:.2f}])")
    n_sig = prim["significant"]
    head = (f"On the {split} scenes, {n_sig} of {prim['tests']} primary endpoints differ after "
            f"Holm's correction ({prim['expected_by_chance']:.2f} would be below 0.05 by "
            f"chance alone): ")
    return head + "; ".join(parts) + "."


def planner_rows(condition: dict, split: str) -> dict[str, dict]:
    """{planner: row} of one condition's split in a findings file: a rule reference's row as
    driven (``seeds`` None); a learned variant's mean over its training seeds (the summary's
    ``variant@unit`` rows, one per seed) with the 95 % t half-width over the seeds (``ci``)."""
    from experiments.stages.closed_scores import ClosedRow
    from experiments.stages.open_metrics import t_interval

    table = {n: ClosedRow.from_json(r) for n, r in condition["summary"][split].items()}
    rows: dict[str, dict] = {}
    seeded: dict[str, list[ClosedRow]] = {}
    for name, row in table.items():
        if "@" in name:
            seeded.setdefault(name.split("@", 1)[0], []).append(row)
        else:
            rows[name] = {"seeds": None, **{k: row.value(k) for k in KEYS}, "ci": {}}
    for variant, per_seed in seeded.items():
        row: dict = {"seeds": len(per_seed), "ci": {}}
        for k in KEYS:
            row[k], row["ci"][k] = t_interval([r.value(k) for r in per_seed])
        rows[variant] = row
    return rows


def results_tables(found: dict) -> str:
    """The findings' tables in markdown, as the README shows them: every planner on the test
    scenes (its first split, held-out, in full; success and PDMS of the others; a learned
    variant as mean ± 95 % t half-width over its seeds), then the first split's PDMS and
    success under denser traffic and on the dev scenes beside the test scenes' (dev − test:
    the dev set's optimism)."""
    from experiments.kit.tables import header

    conds = found["conditions"]
    main, *more = conds["test"]["summary"]
    test = planner_rows(conds["test"], main)
    extra = {s: planner_rows(conds["test"], s) for s in more}

    def cell(row: dict, k: str, ci: bool = True) -> str:
        half = row["ci"].get(k)  # none for a reference, nan for a single seed
        shown = ci and half is not None and not np.isnan(half)
        return f"{row[k]:.3f}" + (f" ± {half:.3f}" if shown else "")

    label = {s: s.replace("_", "-") for s in conds["test"]["summary"]}
    head = ["planner", "seeds", f"{label[main]} success", "PDMS", "DAC", "DS",
            *(f"{label[s]} {k}" for s in more for k in ("success", "PDMS"))]
    out = header(*head)
    for p, r in test.items():
        cells = [p, str(r["seeds"] or "—"), cell(r, "success"), cell(r, "pdms"),
                 *(cell(r, k, False) for k in keys("drivable_area", "driving_score")),
                 *(cell(extra[s][p], k) for s in more for k in ("success", "pdms"))]
        out.append("| " + " | ".join(cells) + " |")
    others = {c: planner_rows(conds[c], main) for c in ("test-dense", "dev") if c in conds}
    if others:
        names = " / ".join(["test", *others])
        out += ["", *header("planner", f"{label[main]} PDMS: {names}", "dev − test",
                            f"{label[main]} success: {names}")]
        for p, r in test.items():
            rows = [r, *(o[p] for o in others.values())]
            gap = f"{others['dev'][p]['pdms'] - r['pdms']:+.3f}" if "dev" in others else "—"
            pdms = " / ".join(f"{x['pdms']:.3f}" for x in rows)
            success = " / ".join(f"{x['success']:.3f}" for x in rows)
            out.append(f"| {p} | {pdms} | {gap} | {success} |")
    return "\n".join(out) + "\n"


# --- the run -------------------------------------------------------------------------------------


def conditions(cfg: ProtocolConfig) -> list[tuple[str, str, int, dict]]:
    """(name, split label, root seed, closed-loop scenario overrides) of every closed loop."""
    return [("test", "test", cfg.test_seed, {}),
            ("test-dense", "test", cfg.test_seed, {"vehicles": list(cfg.dense_vehicles)}),
            ("dev", "dev", cfg.dev_seeds[0], {})]


REFERENCES_UNIT = "references"
"""The unit of the rule references (the other units are ``<variant>-s<seed>``)."""
UNIT_KEYS = ("family", "k", "seed", "planner", "spec", "scores", "collisions",
             "planner_failures", "tracker_fallbacks", "train_seed", "recipe", "recipe_fields",
             "reference_progress", "lane_changes", "reference_lane_changes")
"""What a unit file keeps of an episode record: what the statistics and the summary tables
read (no logs, plans or predictions)."""


def protocol_units(cfg: ProtocolConfig) -> list[str]:
    """Every unit of the protocol, in order: the references, then each variant's seeds."""
    return [REFERENCES_UNIT] + [f"{v}-s{s}" for v, n in cfg.seeds.items() for s in range(n)]


def protocol_hash(cfg: ProtocolConfig) -> str:
    """sha256 of the resolved protocol: every unit of one protocol run carries it."""
    from experiments.kit.config import to_dict

    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True, default=str)
                          .encode()).hexdigest()




def _unit_of(record: dict, checkpoints: dict[str, str]) -> str:
    return checkpoints.get(record.get("spec"), REFERENCES_UNIT)


def load_units(folder: Path, cfg: ProtocolConfig) -> dict[str, dict]:
    """The finished units under ``folder`` (results/<name>/units), each checked to belong to
    this protocol and to the same demonstrations as the others."""
    found = {}
    for path in sorted(Path(folder).glob("*.json")):
        unit = json.loads(path.read_text())
        if unit.get("protocol_sha256") != protocol_hash(cfg):
            raise ValueError(f"{path}: a unit of another protocol (its protocol.toml "
                             f"differs from {cfg.name}'s): move it away or restore the file")
        if unit.get("code_sha256") != code_hash():
            raise ValueError(f"{path}: a unit run by other code (sim/, models/, planners/, "
                             f"mpc/ or experiments/ changed since, commit "
                             f"{unit['provenance'].get('commit')}): the units of one protocol "
                             f"run come from one code; rerun it (delete the file) or check "
                             f"that commit out")
        found[unit["unit"]] = unit
    data = {u["data_sha256"] for u in found.values() if u.get("data_sha256")}
    if len(data) > 1:
        raise ValueError(f"{folder}: its units were trained on different demonstrations "
                         f"(manifest sha256 {sorted(data)})")
    return found


def run_protocol(cfg: ProtocolConfig, out: Path, progress: bool = True,
                 results: Path | None = None, train_overrides: tuple[str, ...] = (),
                 data_overrides: tuple[str, ...] = (), only: tuple[str, ...] = (),
                 units: tuple[str, ...] = ()) -> dict:
    """Every stage (module docstring), resumable; returns the findings. ``results``: where
    the small result files go (default ``results/<name>``); the overrides shrink the
    training and the data, and ``only`` the conditions (``test`` at least), for tests.

    The protocol runs in units (:func:`protocol_units`): the rule references, and each
    variant × seed (its training and its episodes). A finished unit's episodes, without
    logs, are written to ``results/<name>/units/<unit>.json`` (commit them): a unit found
    there is not run again, so the protocol can be run over several sessions, ``units``
    naming the ones to run now (default: all that are missing). Units of another protocol
    file or other code (:func:`code_hash`) are refused. The statistics are computed from
    the unit files once every unit is there; until then the result says which units are
    missing."""
    from experiments.stages.closed_scores import over_seeds, split_tables
    from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed
    from experiments.stages.generate import GenerateConfig, check_splits, generate
    from experiments.stages.train import TrainConfig, train_job
    from sim.files import sha256_file

    every = protocol_units(cfg)
    unknown = [u for u in units if u not in every]
    if unknown:
        raise ValueError(f"protocol: no unit {unknown[0]!r}; the units of {cfg.name}: "
                         f"{', '.join(every)}")
    dest = Path(results) if results is not None else RESULTS_DIR / cfg.name
    unit_dir = dest / "units"
    done = load_units(unit_dir, cfg)
    todo = [u for u in (units or every) if u not in done]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "protocol.toml", cfg)
    learned = [u for u in todo if u != REFERENCES_UNIT]
    data, data_sha = out / "data", None
    if learned:
        gen = load_config(GenerateConfig, None, [f"scenes={cfg.data_scenes}",
                                                 f'route="{cfg.route}"', *data_overrides])
        check_splits(gen)
        generate(gen, data, workers=cfg.workers, progress=progress)
        data_sha = sha256_file(data / "manifest.json")
    recipe = CONFIG_DIR / f"{cfg.recipe}.toml"
    jobs = []
    for u in learned:
        v, _, s = u.rpartition("-s")
        tc = load_config(TrainConfig, recipe, [f"data={json.dumps(str(data))}",
                                               f'model.variant="{v}"', f"seed={s}",
                                               *train_overrides])
        jobs.append((u, tc, str(out / "train" / u)))
    if cfg.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            list(pool.imap_unordered(train_job, jobs))
    else:
        for job in jobs:
            train_job(job)
    checkpoints = {str(Path(run) / "last.pt"): u for u, _, run in jobs}
    planners = (*(cfg.references if REFERENCES_UNIT in todo else ()), *checkpoints)
    base_cl = replace(cfg.closed_loop, route=cfg.route)
    new: dict[str, dict] = {u: {} for u in todo}
    # One folder per planner set: a sitting's checkpoints are named by their variant, so a
    # later sitting's would find the earlier one's episodes under the same names.
    sitting = hashlib.sha256("\n".join(planners).encode()).hexdigest()[:12]
    for name, _, seed, scenario in conditions(cfg):
        if (only and name not in only) or not planners:
            continue
        cl = replace(base_cl, scenario=replace(base_cl.scenario, **{
            k: tuple(v) if isinstance(v, list) else v for k, v in scenario.items()}))
        ec = EvalClosedConfig(planners=planners, splits=cfg.splits, episodes=cfg.episodes,
                              seed=seed, closed_loop=cl)
        refs = done.get(REFERENCES_UNIT, {}).get("conditions", {}).get(name, [])
        known = {(r["family"], r["k"]): scores_of(r).progress for r in refs
                 if r["planner"] == REFERENCE}  # PDM-Closed's EP reference, kept
        drive = out / name / sitting
        run_eval_closed(ec, drive, workers=cfg.workers, progress=progress, sealed=True,
                        reference_progress=known)
        for path in sorted((drive / "episodes").glob("*.json")):
            r = json.loads(path.read_text())
            unit = _unit_of(r, checkpoints)
            if unit in new and (r.get("spec") in planners or (unit == REFERENCES_UNIT and
                                                              r["planner"] == REFERENCE)):
                kept = {k: r[k] for k in UNIT_KEYS if k in r}
                if unit != REFERENCES_UNIT:  # one recipe and one name in every session (the
                    # run folder, its data path and the planners beside it are its own)
                    kept.update(recipe=f"{cfg.recipe}@{data_sha[:12]}", spec=f"{unit}/last.pt",
                                planner=f"{unit.rpartition('-s')[0]}@{unit}",
                                recipe_fields={"recipe": cfg.recipe, "data_sha256": data_sha})
                new[unit].setdefault(name, []).append(kept)
        for u in todo:  # never a unit without its episodes
            if len(new[u].get(name, [])) < len(ec.families) * cfg.episodes:
                raise RuntimeError(f"protocol: unit {u} has {len(new[u].get(name, []))} "
                                   f"episodes in {drive}, expected "
                                   f"{len(ec.families) * cfg.episodes} or more")
    from experiments.kit.config import provenance

    unit_dir.mkdir(parents=True, exist_ok=True)
    for u, conds in new.items():
        rec = {"unit": u, "protocol": cfg.name, "protocol_sha256": protocol_hash(cfg),
               "code_sha256": code_hash(),
               "data_sha256": data_sha if u != REFERENCES_UNIT else None,
               "provenance": provenance(), "conditions": conds}
        write_json(unit_dir / f"{u}.json", rec)
        done[u] = rec
    save_toml(dest / "protocol.toml", cfg)
    missing = [u for u in every if u not in done]
    if missing:
        return {"protocol": cfg.name, "units_done": [u for u in every if u in done],
                "units_missing": missing,
                "findings": f"{len(every) - len(missing)} of {len(every)} units of "
                            f"{cfg.name} are done; missing: {', '.join(missing)} (run "
                            f"fump protocol again, --unit to choose; the statistics come "
                            f"when every unit is there)"}
    found: dict = {"protocol": cfg.name, "route": cfg.route, "conditions": {},
                   "units": {u: {"provenance": done[u]["provenance"]} for u in every}}
    for name, split, seed, scenario in conditions(cfg):
        records = [r for u in every for r in done[u]["conditions"].get(name, [])]
        if not records:
            continue
        prim = primary_endpoints(records, cfg)
        # The references unit keeps PDM-Closed (every planner's EP reference) even where it
        # is not one of cfg.references; the tables show the protocol's planners.
        shown = [r for r in records
                 if r.get("train_seed") is not None or r.get("spec") in cfg.references]
        found["conditions"][name] = {
            "split": split, "root_seed": seed, "scenario": scenario,
            "scenes": len({(r["family"], r["k"]) for r in records}), "primary": prim,
            "exploratory": name != "test",
            "summary": {s: {p: {k: row.value(k) for k in KEYS} for p, row in t.items()}
                        for s, t in split_tables(shown, cfg.splits).items()},
            "over_seeds": {s: {g: row.to_json() for g, row in t.items()} for s, t in
                           over_seeds(shown, EvalClosedConfig(splits=cfg.splits)).items()}}
    found["findings"] = findings_paragraph(found["conditions"]["test"]["primary"])
    write_json(dest / "findings.json", found)
    write_atomic(dest / "findings.md", "# Findings\n\n" + found["findings"] + "\n\n"
                 + results_tables(found))
    return found


def summary_text(res: dict, cfg: ProtocolConfig, out: Path) -> str:
    """What ``fump protocol`` prints: the findings (or the units still missing), and where
    the result files are."""
    where = f"results/{cfg.name}/"
    if "units_missing" in res:
        return (f"{res['findings']}\nwrote {out}/ (data, train, test, test-dense, dev) and "
                f"{where}units/ (one file per finished unit: commit them)")
    return (f"{res['findings']}\nwrote {out}/ (data, train, test, test-dense, dev) and "
            f"{where} (units/, findings.json, findings.md, protocol.toml: commit these)")
