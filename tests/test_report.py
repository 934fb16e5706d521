"""The report (Findings, glossary, tables) on given numbers, and a miniature sweep end to end."""

import json
import math

import numpy as np
import pytest

from experiments.kit.stats import compare
from experiments.stages.closed_scores import ClosedResult
from experiments.studies.report import GLOSSARY, build_report, findings, findings_markdown


def _ec(base_pdms, treat_pdms, base_cr, treat_cr):
    def row(vals):
        return {"seeds": list(range(len(vals))), "episodes_per_seed": 30,
                "pdms": {"mean": float(np.mean(vals)), "ci95": 0.01, "values": list(vals)},
                "success": {"mean": float(np.mean(vals)), "ci95": 0.01, "values": list(vals)},
                "dac": {"mean": 1.0, "ci95": 0.0, "values": [1.0] * len(vals)}}

    adv = {"families": ["cut_in"], "threat_window_s": 3.0, "table": {
        "ego_only (last)": {"all": {"1s": 0.1, "2s": 0.1, "3s": 0.1, "avg": np.mean(base_cr),
                                    "n": 9, "plans": 60, "episodes_collided": 0.1,
                                    "per_seed": list(base_cr), "seeds": 3, "avg_ci95": 0.01}},
        "fump (last)": {"all": {"1s": 0.0, "2s": 0.0, "3s": 0.0, "avg": np.mean(treat_cr),
                                "n": 9, "plans": 60, "episodes_collided": 0.0,
                                "per_seed": list(treat_cr), "seeds": 3, "avg_ci95": 0.01}}},
        "reduction": {}}
    return {"splits": {}, "abilities": {}, "timing": {}, "adversarial_collisions": adv,
            "over_seeds": {"held_out": {"ego_only (last)": row(base_pdms),
                                        "fump (last)": row(treat_pdms),
                                        "ump (last)": row([0.5, 0.52, 0.51]),
                                        "ump_ecsa (last)": row([0.6, 0.61, 0.62])}}}


def test_compare_is_a_welch_test_with_signed_relative_change():
    c = compare([0.5, 0.52, 0.51], [0.80, 0.82, 0.81], higher_is_better=True)
    assert c["better"] and c["significant"] and c["p"] < 1e-3
    assert c["rel_change"] == pytest.approx(100 * 0.30 / 0.51)
    assert c["ci95"][0] < 0.30 < c["ci95"][1]
    # Lower is better (L2): a rise is a worsening, with a negative relative change.
    w = compare([1.0, 1.1, 0.9], [1.5, 1.6, 1.4], higher_is_better=False)
    assert not w["better"] and w["significant"] and w["rel_change"] == pytest.approx(-50.0)
    # Overlapping seeds: not significant; a single seed: no test.
    n = compare([0.8, 0.9, 0.7], [0.85, 0.75, 0.9], higher_is_better=True)
    assert not n["significant"] and n["p"] > 0.05
    assert compare([0.8], [0.9], True)["p"] is None
    # No spread on either side: nothing to test the difference against, so no test (it was
    # p = 0, "significant").
    z = compare([0.8, 0.8, 0.8], [0.9, 0.9, 0.9], True)
    assert z["p"] is None and not z["significant"] and z["reason"] == "no spread on either side"


def test_per_seed_values_against_per_scene_values_are_not_tested():
    """Three ego_only seeds against a one-seed fump (per-scene values) are two units: the
    claim is listed without a test (it was Welch over mixed units, "significant")."""
    ec = _ec([0.78, 0.80, 0.79], [0.88, 0.90, 0.89], [0.1, 0.12, 0.11], [0.09, 0.13, 0.1])
    del ec["over_seeds"]["held_out"]["fump (last)"]
    ec["splits"] = {"held_out": {"fump": {"values": {"pdms": [0.9, 0.95, 0.85, 0.92] * 5,
                                                     "success": [1.0, 1.0, 0.0, 1.0] * 5}}}}
    by = {c["key"]: c for c in findings(None, ClosedResult.from_json(ec))["claims"]}
    assert by["pdms"]["treatment"] == "fump (per scene)" and by["pdms"]["p"] is None
    assert "per-seed values against per-scene values" in by["pdms"]["reason"]
    md = "\n".join(findings_markdown(findings(None, ClosedResult.from_json(ec))))
    assert "no test (per-seed values against per-scene values" in md


def test_findings_say_what_is_and_is_not_significant_and_render_without_nan(tmp_path):
    ec = _ec([0.78, 0.80, 0.79], [0.88, 0.90, 0.89], [0.10, 0.12, 0.11], [0.09, 0.13, 0.10])
    f = findings(None, ClosedResult.from_json(ec))
    by = {c["key"]: c for c in f["claims"]}
    assert by["pdms"]["significant"] and by["pdms"]["better"]
    assert not by["adv_cr"]["significant"]
    assert by["pdms"]["baseline"] == "ego_only (last)"
    order = f["ablation"][0]
    assert order["variants"] == ["ump", "ump_ecsa", "fump"] and order["monotone"]
    md = "\n".join(findings_markdown(f))
    assert "significantly better on 2 of 4" in md  # PDMS and success; not the collisions
    assert "within seed-to-seed variation" in md and "nan" not in md.lower()
    # One family of tests, Holm-corrected, with the count expected by chance under it.
    # (4 claims, 3 tested: the adversarial episodes have one value per side.)
    tested = [c for c in f["claims"] if c["p"] is not None]
    assert f["family"]["tests"] == 3 and all(c["p_holm"] >= c["p"] for c in tested)
    assert "3 test(s) in this family: 0.15 would have p < 0.05 by chance alone" in md
    # The whole report from result files: Findings first, a glossary, no nan or raw dicts.
    (tmp_path / "ec").mkdir()
    (tmp_path / "ec" / "eval_closed.json").write_text(json.dumps(ec))
    build_report(tmp_path / "rep", eval_closed=tmp_path / "ec")
    text = (tmp_path / "rep" / "report.md").read_text()
    assert text.index("## Findings") < text.index("## Ablation") < text.index("## Glossary")
    assert "nan" not in text.lower() and "inf |" not in text and "{'" not in text
    headings = [ln for ln in text.splitlines() if ln.startswith("#")]
    assert headings[0].startswith("# ") and all(not h.startswith("# ") for h in headings[1:])
    for term in ("PDMS", "DAC", "L2", "RCE", "CEGR", "STP", "ECSA", "UTTD"):
        assert any(term in k for k in GLOSSARY), term
    assert json.loads((tmp_path / "rep" / "findings.json").read_text())["claims"]


def test_report_without_results_is_an_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no eval_open"):
        build_report(tmp_path / "rep", eval_closed=tmp_path)


def test_miniature_sweep_end_to_end(tmp_path):
    from experiments.closedloop.loop import ClosedLoopConfig
    from experiments.stages.generate import GenerateConfig, generate
    from experiments.stages.train import TrainConfig
    from experiments.studies.sweep import SweepConfig, cells, run_sweep
    from models.fump import ModelConfig
    from sim.scenarios import ScenarioConfig

    data = tmp_path / "data"
    generate(GenerateConfig(scenes=3, scenes_per_shard=3, seed=5, split=(0.67, 0.33, 0.0),
                            scenario=ScenarioConfig(duration=6.0)), data, progress=False)
    tc = TrainConfig(data=str(data), steps=2, batch_size=4, warmup=1, log_every=1,
                     val_every=2, model=ModelConfig(variant="fump", d_model=16, heads=2,
                                                    memory_capacity=20))
    cl = ClosedLoopConfig(scenario=ScenarioConfig(duration=7.0), goal_time=5.0)
    cfg = SweepConfig(train=tc, grid=("model.memory_gamma=0.2,0.4",), splits=("adversarial",),
                      episodes=1, oracle=True, closed_loop=cl)
    assert [c["name"] for c in cells(cfg)] == ["memory_gamma=0.2", "memory_gamma=0.4"]
    res = run_sweep(cfg, tmp_path / "sw", progress=False)
    assert len(res["rows"]) == 4  # 2 cells, each with the model's and the true ego state
    for r in res["rows"]:
        assert r["episodes"] == 4 and 0.0 <= r["pdms"][0] <= 1.0 and r["pdms"][2] == "scenes"
        assert set(r["values"]) == {"model.memory_gamma"} and len(r["per"]["pdms"]) == 4
        assert math.isfinite(r["val_l2_avg"][0])
    md = (tmp_path / "sw" / "sweep.md").read_text()
    assert "true (oracle)" in md and "nan" not in md.lower()
    assert (tmp_path / "sw" / "sweep.png").stat().st_size > 5_000
    # Rerun: every cell and episode is found done; the same table.
    assert run_sweep(cfg, tmp_path / "sw", progress=False)["rows"] == res["rows"]
    with pytest.raises(ValueError, match="grid"):
        SweepConfig(train=tc, grid=("model.memory_gamma",))
    with pytest.raises(ValueError, match="state_mask_p"):
        SweepConfig(train=tc, grid=("model.state_mask_p=0.1,1.5",))


def test_data_efficiency_compares_the_variants_at_each_number_of_scenes():
    from experiments.studies.report import data_efficiency, data_efficiency_markdown

    def row(variant, n, success):
        return {"values": {"model.variant": variant, "train_scenes": n},
                "per": {"success": success, "pdms": [0.5 + 0.4 * x for x in success]},
                "oracle": False, "seeds": 1, "train_scenes": n or 329,
                "val_l2_avg": [0.4, 0.01]}

    sweep = {"grid": [["model.variant", ["ego_only", "fump"]], ["train_scenes", [50, 0]]],
             "rows": [row("ego_only", 50, [0.0] * 10 + [1.0] * 10),
                      row("fump", 50, [1.0] * 18 + [0.0] * 2),
                      row("ego_only", 0, [1.0] * 19 + [0.0]), row("fump", 0, [1.0] * 20)]}
    rows = data_efficiency(sweep)
    assert [r["train_scenes"] for r in rows] == [50, 329]
    assert rows[0]["success"]["significant"] and rows[0]["unit"] == "scenes"
    assert not rows[1]["success"]["significant"]
    text = "\n".join(data_efficiency_markdown(rows))
    assert "50 training scenes" in text and "329 training" in text and "nan" not in text
    assert data_efficiency({"grid": [["model.memory_gamma", [0.2]]], "rows": []}) == []


def test_sweep_table_header_and_rows_have_the_same_columns():
    from experiments.studies.sweep import markdown

    row = {"values": {"model.variant": "fump", "train_scenes": 50}, "oracle": False,
           "seeds": 1, "train_scenes": 50, "val_l2_avg": [0.4, 0.01], "episodes": 30,
           "pdms": [0.7, 0.1, "scenes"], "success": [0.8, 0.1, "scenes"],
           "dac": [0.9, 0.1, "scenes"]}
    md = markdown({"grid": [["model.variant", ["fump"]], ["train_scenes", [50]]],
                   "split": "held_out", "rows": [row]})
    table = [ln for ln in md.splitlines() if ln.startswith("|")]
    assert len({ln.count("|") for ln in table}) == 1, table


def _sweep_row(variant, n, success):
    mean = float(np.mean(success))
    return {"values": {"model.variant": variant, "train_scenes": n}, "oracle": False,
            "seeds": 1, "cells": [f"variant={variant}+train_scenes={n}"], "train_scenes": n,
            "val_l2_avg": [0.4, math.nan], "episodes": len(success),
            "pdms": [mean, 0.1, "scenes"], "success": [mean, 0.1, "scenes"],
            "dac": [1.0, 0.0, "scenes"],
            "per": {"success": list(success), "pdms": list(success), "dac": [1.0] * 20}}


def test_a_joined_sweep_reads_in_grid_order_with_all_scenes_last(tmp_path):
    from experiments.studies.sweep import interval_text, markdown, merge

    every = _sweep_row("fump", 0, [1.0] * 20)
    every["train_scenes"] = 652  # train_scenes = 0: every scene of the data
    two_seeds = _sweep_row("ego_only", 100, [1.0] * 20)
    two_seeds.update(seeds=2, pdms=[0.8, 0.2, "seeds"])
    grid = [["model.variant", ["fump"]], ["train_scenes", [0, 50]]]
    fump = {"grid": grid, "split": "held_out", "seed": 7000, "episodes": 2,
            "rows": [every, _sweep_row("fump", 50, [1.0] * 20)]}
    ego = {"grid": [["model.variant", ["ego_only"]], ["train_scenes", [100]]],
           "split": "held_out", "seed": 7000, "episodes": 2, "rows": [two_seeds]}
    [joined] = merge([("fump", fump), ("ego", ego)])
    order = [(r["values"]["model.variant"], r["train_scenes"]) for r in joined["rows"]]
    assert order == [("fump", 50), ("fump", 652), ("ego_only", 100)]
    table = [ln for ln in markdown(joined).splitlines() if ln.startswith("| fump")]
    assert table[1].startswith("| fump | all | model's | 1 | 652 |"), table
    assert interval_text(joined) == ("95 % t-interval over the training seeds, or over the "
                                     "scenes where a cell has one seed")
    assert interval_text(fump) == "95 % t-interval over the scenes of one training seed"


def test_a_sweep_counts_each_scene_once_when_an_episode_is_stored_under_two_names():
    from experiments.studies.sweep import episodes_by_spec

    def ep(spec, family, k, pdms):
        return {"spec": spec, "family": family, "k": k, "scores": {"pdms": pdms}}

    # The seed-0 cell's episodes, first as "cruise-000-fump.json", then again as
    # "cruise-000-fump@<cell>.json" after a second seed's cell joined the sweep.
    records = [ep("a/last.pt", "cruise", 0, 0.9), ep("a/last.pt", "cruise", 1, 0.5),
               ep("a/last.pt", "cruise", 0, 0.9), ep("b/last.pt", "cruise", 0, 0.7),
               ep("a/last.pt", "uturn", 0, 0.1)]
    by = episodes_by_spec(records, {"cruise"})
    assert {k: [(r["k"], r["scores"]["pdms"]) for r in v] for k, v in by.items()} == {
        "a/last.pt": [(0, 0.9), (1, 0.5)], "b/last.pt": [(0, 0.7)]}


def test_sweeps_of_one_variant_each_join_into_one_data_efficiency_study(tmp_path):
    from experiments.studies.sweep import load_result, merge

    def write(name, variant, rows, seed=7000):
        d = tmp_path / name
        d.mkdir()
        res = {"grid": [["model.variant", [variant]], ["train_scenes", [50, 100]]],
               "split": "held_out", "train_scenes": {}, "rows": rows}
        (d / "sweep.json").write_text(json.dumps(res))
        # An older sweep.json without the test scenes' seed: the folder's config has it.
        (d / "config.json").write_text(json.dumps({"seed": seed, "episodes": 2}))
        return d

    ego = write("ego", "ego_only", [_sweep_row("ego_only", 50, [0.0] * 10 + [1.0] * 10),
                                    _sweep_row("ego_only", 100, [1.0] * 19 + [0.0])])
    fump = write("fump", "fump", [_sweep_row("fump", 50, [1.0] * 18 + [0.0] * 2),
                                  _sweep_row("fump", 100, [1.0] * 20)])
    joined = merge([(str(ego), load_result(ego)), (str(fump), load_result(fump))])
    assert len(joined) == 1 and len(joined[0]["rows"]) == 4
    assert joined[0]["grid"][0] == ["model.variant", ["ego_only", "fump"]]
    f = build_report(tmp_path / "rep", sweeps=(ego, fump))
    assert [r["train_scenes"] for r in f["data_efficiency"]] == [50, 100]
    assert f["data_efficiency"][0]["success"]["significant"]
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "50 training scenes" in md and "joined from the sweeps" in md
    assert "nan" not in md.lower() and "](sweep-1.png)" in md
    assert (tmp_path / "rep" / "sweep-1.png").stat().st_size > 5_000
    # Other test scenes (another root seed): two studies, not one.
    other = write("other", "fump", [_sweep_row("fump", 50, [1.0] * 20)], seed=7001)
    assert len(merge([(str(p), load_result(p)) for p in (ego, other)])) == 2
    # The same cell twice is refused, naming both sources.
    with pytest.raises(ValueError, match="variant=fump.*is in both"):
        merge([(str(fump), load_result(fump)), ("again", load_result(fump))])


def test_an_untested_claim_reads_no_test_in_the_findings_table():
    """A claim with one value a side has no test: the table says "no test", not "no
    difference detected" (which is a tested, non-significant result)."""
    base = {"title": "T", "unit": "m", "baseline": "ego_only", "treatment": "fump",
            "paper": "lower"}
    untested = compare([1.0], [2.0], higher_is_better=False) | base
    tested = compare([1.0, 1.2, 0.9], [1.1, 1.0, 1.05], higher_is_better=False) | base
    f = {"claims": [untested, tested], "ablation": [], "baseline": "ego_only",
         "treatment": "fump", "data_efficiency": []}
    rows = [line for line in findings_markdown(f) if line.startswith("| T |")]
    assert [r.split("|")[-2].strip() for r in rows] == ["no test", "no difference detected"]
