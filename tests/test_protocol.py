"""The fixed protocol: its file, its refusals, its statistics on hand-made outcomes, and a
miniature run end to end on real generated data."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from experiments.studies.protocol import (
    ProtocolConfig,
    findings_paragraph,
    load_protocol,
    planner_rows,
    primary_endpoints,
    protocol_units,
    results_tables,
    run_protocol,
)


def test_the_committed_protocol_is_valid_and_sealed():
    cfg = load_protocol()
    assert cfg.test_seed not in cfg.dev_seeds and cfg.episodes * 14 >= 140
    assert cfg.seeds["fump"] >= 5 and cfg.seeds["ego_only"] >= 5
    assert len(cfg.endpoints) == 4 and cfg.route == "road"  # the planners choose lanes


@pytest.mark.parametrize("bad, match", [
    ({"test_seed": 7000}, "dev seed"),
    ({"seeds": {"ego_only": 1, "fump": 5}}, "needs >= 2"),
    ({"seeds": {"ego_only": 5, "fump": 5, "gpt": 3}}, "seeds"),
    ({"endpoints": ("held_out/speed",), "targets": (0.1,)}, "endpoints"),
    ({"targets": (0.05,)}, "one per endpoint"),
    ({"route": "lanes"}, "ProtocolConfig.route must be one of"),
])
def test_bad_protocols_are_refused_naming_the_field(bad, match):
    with pytest.raises(ValueError, match=match):
        ProtocolConfig(**bad)


def test_the_protocol_command_refuses_a_dev_seed_as_its_test_root(tmp_path, capsys,
                                                                  monkeypatch):
    from experiments.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["protocol", "--set", "test_seed=7000", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dev seed" in err[0]
    assert not (tmp_path / "p").exists()


def _records(variant: str, seeds: int, scores) -> list[dict]:
    """Episodes of a learned variant on the held-out and long-tail families: scores(seed,
    scene) -> (pdms, success)."""
    from experiments.closedloop.splits import SPLITS

    fams = sorted(set(SPLITS["held_out"]) | set(SPLITS["long_tail"]))
    out = []
    for s in range(seeds):
        for j, f in enumerate(fams):
            for k in range(3):
                pdms, success = scores(s, j * 3 + k)
                out.append({"planner": f"{variant}@x/{variant}-s{s}/last", "family": f,
                            "k": k, "train_seed": s, "recipe": "r", "recipe_fields": {},
                            "scores": {"pdms": pdms, "success": success, "dac": 1.0,
                                       "ds": 100.0 * success}})
    return out


def test_primary_endpoints_on_known_outcomes():
    """Equal planners: no difference detected on every endpoint; a treatment better by 0.1
    PDMS on every scene and seed: that difference exactly, significant after Holm."""
    cfg = ProtocolConfig(seeds={"ego_only": 3, "fump": 3})
    rng = np.random.default_rng(0)
    noise = rng.uniform(0.5, 0.9, (3, 60))

    def base(s, i):
        return float(noise[s, i]), float(noise[s, i] > 0.7)

    same = primary_endpoints(_records("ego_only", 3, base) + _records("fump", 3, base), cfg,
                             n_boot=2000)
    assert same["tests"] == 4 and same["significant"] == 0
    assert same["expected_by_chance"] == pytest.approx(0.2)
    for r in same["endpoints"]:
        assert r["diff"] == pytest.approx(0.0) and r["p"] == 1.0 and r["p_holm"] == 1.0
    assert "no difference detected" in findings_paragraph(same)

    def better(s, i):
        return float(noise[s, i]) + 0.1, float(noise[s, i] > 0.7)

    up = primary_endpoints(_records("ego_only", 3, base) + _records("fump", 3, better), cfg,
                           n_boot=2000)
    pd = {r["endpoint"]: r for r in up["endpoints"]}
    assert pd["held_out/pdms"]["diff"] == pytest.approx(0.1)
    assert pd["held_out/pdms"]["significant"] and pd["long_tail/pdms"]["significant"]
    assert not pd["held_out/success"]["significant"]  # success did not change
    # Holm: the corrected p values are at least the raw ones and keep their order.
    for r in up["endpoints"]:
        assert r["p_holm"] >= r["p"]
    assert up["significant"] == 2


def _condition(rows: dict[str, tuple[float, float]]) -> dict:
    """A findings condition whose held-out and long-tail summaries give each planner the
    (PDMS, success) in ``rows`` (DAC and DS: PDMS)."""
    table = {p: {"pdms": v, "success": s, "dac": v, "ds": v} for p, (v, s) in rows.items()}
    return {"summary": {"held_out": table, "long_tail": table}}


def test_the_results_tables_on_known_rows():
    """A reference's row as driven; a learned variant's seeds pooled: their mean and 95 %
    t half-width; the dev set's optimism is dev − test."""
    test = _condition({"expert": (0.9, 1.0), "fump@fump-s0": (0.6, 0.5),
                       "fump@fump-s1": (0.8, 0.7), "fump@fump-s2": (0.7, 0.6)})
    rows = planner_rows(test, "held_out")
    assert rows["expert"] == {"seeds": None, "pdms": 0.9, "success": 1.0, "dac": 0.9,
                              "ds": 0.9, "ci": {}}
    # Three seeds 0.6, 0.7, 0.8: mean 0.7, sd 0.1, half-width t(0.975, 2) 0.1 / sqrt(3).
    assert rows["fump"]["seeds"] == 3 and rows["fump"]["pdms"] == pytest.approx(0.7)
    assert rows["fump"]["ci"]["pdms"] == pytest.approx(4.302653 * 0.1 / np.sqrt(3))
    dev = _condition({"expert": (0.95, 1.0), "fump@fump-s0": (0.9, 0.9),
                      "fump@fump-s1": (0.9, 0.9), "fump@fump-s2": (0.9, 0.9)})
    md = results_tables({"conditions": {"test": test, "dev": dev}})
    lines = md.splitlines()
    assert lines[0] == ("| planner | seeds | held-out success | PDMS | DAC | DS | "
                        "long-tail success | long-tail PDMS |")
    assert lines[2] == "| expert | — | 1.000 | 0.900 | 0.900 | 0.900 | 1.000 | 0.900 |"
    assert lines[3] == ("| fump | 3 | 0.600 ± 0.248 | 0.700 ± 0.248 | 0.700 | 0.700 | "
                        "0.600 ± 0.248 | 0.700 ± 0.248 |")
    assert lines[-2:] == ["| expert | 0.900 / 0.950 | +0.050 | 1.000 / 1.000 |",
                          "| fump | 0.700 / 0.900 | +0.200 | 0.600 / 0.900 |"]
    # One seed: its value, with no interval.
    alone = _condition({"ego_only@ego_only-s0": (0.5, 0.4)})
    assert results_tables({"conditions": {"test": alone}}).splitlines()[2] == (
        "| ego_only | 1 | 0.400 | 0.500 | 0.500 | 0.500 | 0.400 | 0.500 |")


def test_a_miniature_protocol_runs_end_to_end(tmp_path):
    """Tiny data and training, two seeds per compared variant, the adversarial split only,
    the test condition only, run in units over two "sessions" that share nothing but the
    results folder: the findings, the per-seed values and the split land there, and a
    rerun finds every unit and gives the same findings."""
    from experiments.closedloop.loop import ClosedLoopConfig
    from sim.scenarios import ScenarioConfig

    cfg = ProtocolConfig(name="mini", episodes=1, data_scenes=4, workers=1,
                         seeds={"ego_only": 2, "fump": 2}, references=("constant_velocity",),
                         splits=("adversarial",),
                         endpoints=("adversarial/success", "adversarial/pdms"),
                         targets=(0.05, 0.027),
                         closed_loop=ClosedLoopConfig(scenario=ScenarioConfig(duration=6.0),
                                                      goal_time=4.0))
    results = tmp_path / "results"
    tiny = {"progress": False, "results": results, "only": ("test",),
            "data_overrides": ("split=[0.5, 0.5, 0.0]", "scenes_per_shard=2",
                               "scenario.duration=7.0"),
            "train_overrides": ("steps=2", "batch_size=4", "val_every=2", "log_every=1",
                                "warmup=1", "select_every=0", "model.d_model=16",
                                "model.heads=2")}
    assert protocol_units(cfg) == ["references", "ego_only-s0", "ego_only-s1", "fump-s0",
                                   "fump-s1"]
    run_protocol(cfg, tmp_path / "session-1", **tiny, units=("references", "fump-s0"))
    # A second sitting in the same folder: its fump checkpoint is named "fump" like the
    # first's, and drives in a folder of its own (it once found the first sitting's
    # episodes under that name and wrote a unit without episodes).
    first = run_protocol(cfg, tmp_path / "session-1", **tiny, units=("fump-s1",))
    assert first["units_missing"] == ["ego_only-s0", "ego_only-s1"]
    assert "3 of 5 units" in first["findings"] and not (results / "findings.json").exists()
    assert len(list((tmp_path / "session-1" / "test").iterdir())) == 2
    res = run_protocol(cfg, tmp_path / "session-2", **tiny)
    assert not (tmp_path / "session-2" / "train" / "fump-s0").exists()  # not trained again
    # PDM-Closed, the EP reference, was driven once: the later sittings read its progress
    # from the references unit.
    driven = [len(list(d.glob("episodes/*pdm_closed*")))
              for s in ("session-1", "session-2") for d in (tmp_path / s / "test").iterdir()]
    assert sorted(driven) == [0, 0, 4]
    refs = json.loads((results / "units" / "references.json").read_text())
    pdm = {(r["family"], r["k"]): r["scores"]["progress"]
           for r in refs["conditions"]["test"] if r["planner"] == "pdm_closed"}
    late = json.loads((results / "units" / "fump-s1.json").read_text())["conditions"]["test"]
    early = json.loads((results / "units" / "fump-s0.json").read_text())["conditions"]["test"]
    assert [r["spec"] for r in late] == ["fump-s1/last.pt"] * 4
    assert len(pdm) == 4 and all(r["reference_progress"] == pdm[r["family"], r["k"]]
                                 for r in late + early)
    saved = json.loads((results / "findings.json").read_text())
    test = saved["conditions"]["test"]
    assert test["split"] == "test" and test["root_seed"] == cfg.test_seed
    assert not test["exploratory"] and test["scenes"] == 4
    prim = test["primary"]
    assert [r["endpoint"] for r in prim["endpoints"]] == list(cfg.endpoints)
    for r in prim["endpoints"]:
        assert len(r["baseline_per_seed"]) == 2 and len(r["treatment_per_seed"]) == 2
        assert 0.0 <= r["p_holm"] <= 1.0 and r["detectable"] >= 0.0
    assert res["findings"] == saved["findings"] and "Holm" in saved["findings"]
    assert (results / "findings.md").read_text() == (
        f"# Findings\n\n{saved['findings']}\n\n{results_tables(saved)}")
    # Every seed's planner keeps its unit's name, whichever session drove it.
    assert sorted(test["summary"]["adversarial"]) == [
        "constant_velocity", "ego_only@ego_only-s0", "ego_only@ego_only-s1", "fump@fump-s0",
        "fump@fump-s1"]
    unit = json.loads((results / "units" / "fump-s0.json").read_text())
    assert unit["data_sha256"] and "log" not in unit["conditions"]["test"][0]
    # A rerun resumes: every unit is found in the results, the same findings.
    again = run_protocol(cfg, tmp_path / "session-3", **tiny)
    assert again["conditions"]["test"]["primary"] == prim
    assert not (tmp_path / "session-3" / "data").exists()
    with pytest.raises(ValueError, match="no unit 'fump-s7'"):
        run_protocol(cfg, tmp_path / "x", **tiny, units=("fump-s7",))
    with pytest.raises(ValueError, match="a unit of another protocol"):
        run_protocol(dataclasses.replace(cfg, episodes=2), tmp_path / "y", **tiny)
    # A unit from other code is refused too: the units of one run come from one code.
    path = results / "units" / "fump-s1.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "code_sha256": "0" * 64}))
    with pytest.raises(ValueError, match="fump-s1.json: a unit run by other code"):
        run_protocol(cfg, tmp_path / "z", **tiny)


def test_only_the_protocol_runs_the_sealed_test_scenes(tmp_path, capsys, monkeypatch):
    from experiments.cli import main
    from experiments.closedloop.splits import scene_split, sealed_test_seeds
    from experiments.kit.config import CONFIG_DIR

    roots = sealed_test_seeds()
    files = sorted(CONFIG_DIR.glob("protocol*.toml"))
    assert len(roots) == len(files) >= 2 and len(set(roots)) == len(roots)  # v1, v2, ...
    assert load_protocol().test_seed in roots
    assert load_protocol(CONFIG_DIR / "protocol-v2.toml").test_seed in roots
    assert all(scene_split(r) == "test" for r in roots)
    seed = roots[-1]
    assert (scene_split(7000), scene_split(seed), scene_split(123)) == ("dev", "test", "other")
    monkeypatch.chdir(tmp_path)
    assert main(["eval-closed", "--planner", "idm", "--seed", str(seed), "--out",
                 str(tmp_path / "peek")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sealed test split" in err[0]
    assert not (tmp_path / "peek").exists()


def test_a_run_folder_refuses_a_name_that_meant_another_planner(tmp_path):
    """eval-closed keeps episodes by planner name: a name that meant another checkpoint in
    an earlier call on the folder is refused (its episodes would pass for the new one's)."""
    from experiments.stages.eval_closed import check_names

    check_names(tmp_path, {"pdm_closed": "pdm_closed", "fump": "a/last.pt"})
    check_names(tmp_path, {"fump": "a/last.pt", "idm": "idm"})  # the same, and one added
    with pytest.raises(ValueError, match="'fump' is b/last.pt now and was a/last.pt"):
        check_names(tmp_path, {"fump": "b/last.pt"})
    assert json.loads((tmp_path / "planners.json").read_text()) == {
        "fump": "a/last.pt", "idm": "idm", "pdm_closed": "pdm_closed"}


def _cell(**kw):
    from experiments.studies.protocol import Cell

    return Cell(**{"name": "cut0", "curve": "cut_in", "share": 0.0,
                   "seeds": {"ego_only": 2, "fump": 2}, **kw})


@pytest.mark.parametrize("bad, match", [
    ({"cells": (_cell(name="fump"),)}, r"cells\['fump'\]: a name"),
    ({"cells": (_cell(curve="roundabuot"),)}, "neither 'all' nor a family"),
    ({"cells": (_cell(curve="uturn"),)}, "no family of the splits"),
    ({"cells": (_cell(share=1.0),)}, "share 1 is the main"),
    ({"cells": (_cell(seeds={}),)}, r"\.seeds"),
    ({"cells": (_cell(episodes=11),)}, r"\.episodes"),
    ({"endpoints": ("cut_in/success@nope",), "targets": (0.1,)}, "not group/metric"),
    ({"endpoints": ("hard_brake/success@cut0",), "targets": (0.1,)}, "not group/metric"),
    ({"exploratory": ("adversarial/pdms",)}, "exploratory_targets"),
    ({"conditions": ("dev", "test")}, "test first"),
    ({"family_episodes": {"uturn": 2}}, r"family_episodes\.uturn"),
])
def test_bad_cells_and_endpoints_are_refused_naming_the_field(bad, match):
    base = {"splits": ("adversarial",), "endpoints": ("adversarial/success",),
            "targets": (0.05,), "cells": (_cell(),)}
    with pytest.raises(ValueError, match=match):
        ProtocolConfig(**{**base, **bad})


def test_a_miniature_protocol_with_a_data_curve_runs_end_to_end(tmp_path):
    """A cell (the ego's cut-in demonstrations masked in every training scene) beside the
    main units: its units train with the mask and drive only the cut-in test scenes; its
    endpoint joins the primary family, the exploratory family has its own Holm line, and
    the data curve has the share-0 point from the cell and share 1 from the main units on
    the same scenes."""
    from experiments.closedloop.loop import ClosedLoopConfig
    from experiments.studies.protocol import estimate
    from sim.scenarios import ScenarioConfig

    cfg = ProtocolConfig(name="mini2", episodes=1, data_scenes=4, workers=1,
                         seeds={"ego_only": 2, "fump": 2}, references=("constant_velocity",),
                         splits=("adversarial",), family_episodes={"cut_in": 2},
                         conditions=("test",), statistics="v2", batch_scenes=2,
                         endpoints=("cut_in/success@cut0", "adversarial/pdms"),
                         targets=(0.1, 0.05), exploratory=("cut_in+hard_brake/pdms",),
                         exploratory_targets=(0.05,), cells=(_cell(),),
                         closed_loop=ClosedLoopConfig(scenario=ScenarioConfig(duration=6.0),
                                                      goal_time=4.0))
    assert protocol_units(cfg)[-4:] == ["ego_only-cut0-s0", "ego_only-cut0-s1",
                                        "fump-cut0-s0", "fump-cut0-s1"]
    cost = estimate(cfg)
    assert set(cost["parts"]) == {"references", "main", "cut0"}
    assert cost["core_hours"] == pytest.approx(sum(cost["parts"].values()))
    results = tmp_path / "results"
    tiny = {"progress": False, "results": results,
            "data_overrides": ("split=[0.5, 0.5, 0.0]", "scenes_per_shard=2",
                               "scenario.duration=7.0"),
            "train_overrides": ("steps=2", "batch_size=4", "val_every=2", "log_every=1",
                                "warmup=1", "select_every=0", "model.d_model=16",
                                "model.heads=2")}
    res = run_protocol(cfg, tmp_path / "s", **tiny)
    summary = json.loads((tmp_path / "s" / "train" / "fump-cut0-s0" / "summary.json")
                         .read_text())
    masked = summary["ego_masked"]
    assert masked["by_family"].get("cut_in", {"kept": 0})["kept"] == 0
    assert json.loads((tmp_path / "s" / "train" / "fump-s0" / "summary.json").read_text()
                      )["ego_masked"] is None
    cell_unit = json.loads((results / "units" / "fump-cut0-s1.json").read_text())
    assert cell_unit["batch_scenes"] == 2  # recorded in every unit
    recs = cell_unit["conditions"]["test"]
    assert sorted((r["family"], r["k"]) for r in recs) == [("cut_in", 0), ("cut_in", 1)]
    assert recs[0]["planner"] == "fump@fump-cut0-s1" and "+cut0@" in recs[0]["recipe"]
    main_unit = json.loads((results / "units" / "fump-s0.json").read_text())
    assert len(main_unit["conditions"]["test"]) == 5  # 4 families, cut-in twice
    test = res["conditions"]["test"]
    prim, expl = test["primary"], test["exploratory_endpoints"]
    assert [r["endpoint"] for r in prim["endpoints"]] == list(cfg.endpoints)
    assert prim["endpoints"][0]["scenes"] == 2 and prim["endpoints"][1]["scenes"] == 5
    assert expl["tests"] == 1 and expl["endpoints"][0]["scenes"] == 3
    curve = test["curves"]["cut_in"]
    assert sorted(curve["points"]) == ["0", "1"]
    for point in curve["points"].values():
        assert {"fump", "ego_only"} <= set(point)
        assert all(p["scenes"] == 2 and len(p["per_seed"]) == 2 for p in point.values())
    md = (results / "findings.md").read_text()
    assert "## Primary endpoints" in md and "## Exploratory endpoints" in md
    assert "expected by chance" in md and "## Data curve: cut_in" in md
    assert (results / "curves.png").stat().st_size > 0


def test_the_committed_v2_protocol_states_its_design_and_cost():
    """protocol-v2.toml (final-v2): a new sealed root, the v2 statistics, the primary
    family of six endpoints (the rare families, the must-act families, the shot curve's
    three points), and the core-hours its units cost by the measured rates."""
    from experiments.kit.config import CONFIG_DIR
    from experiments.studies.protocol import estimate, learned_units

    v1 = load_protocol()
    cfg = load_protocol(CONFIG_DIR / "protocol-v2.toml")
    assert cfg.name == "final-v2" and cfg.statistics == "v2" and cfg.recipe == "train-v5"
    assert cfg.test_seed not in (v1.test_seed, *cfg.dev_seeds) and cfg.dev_seeds == (7000,)
    assert len(cfg.endpoints) == 6 and "must_act/success" in cfg.endpoints
    shot = sorted(c.share for c in cfg.cells if c.curve == "uturn")
    assert shot == [0.0, 0.1, 0.25]
    assert all(f"uturn/success@{c.name}" in cfg.endpoints for c in cfg.cells
               if c.curve == "uturn")
    assert cfg.episodes_of("uturn") >= 20  # the shot curve's scenes
    units = learned_units(cfg)
    assert sum(u.cell is None for u in units.values()) == sum(cfg.seeds.values())
    assert cfg.estimated_core_hours == round(estimate(cfg)["core_hours"], 1)


def test_eval_closed_drives_per_family_counts_and_only_the_families_asked():
    from experiments.stages.eval_closed import EvalClosedConfig

    ec = EvalClosedConfig(splits=("held_out",), episodes=2, family_episodes={"uturn": 3},
                          only_families=("uturn", "merge"))
    assert ec.scenes == [("merge", 0), ("merge", 1), ("uturn", 0), ("uturn", 1), ("uturn", 2)]
    every = EvalClosedConfig(splits=("held_out",), episodes=2, family_episodes={"uturn": 3})
    assert set(ec.scenes) < set(every.scenes)  # the k-th scene is one scene, whatever the count
    with pytest.raises(ValueError, match="family_episodes: 'cut_in' is no family"):
        EvalClosedConfig(splits=("held_out",), family_episodes={"cut_in": 2})
    with pytest.raises(ValueError, match=r"family_episodes\.uturn must be a count"):
        EvalClosedConfig(splits=("held_out",), family_episodes={"uturn": 0})
    with pytest.raises(ValueError, match="only_families: 'nope'"):
        EvalClosedConfig(splits=("held_out",), only_families=("nope",))


def test_a_units_training_config_is_the_recipe_with_its_mask():
    from experiments.kit.config import CONFIG_DIR
    from experiments.studies.protocol import Unit, unit_train_config

    v1 = unit_train_config(load_protocol(), Unit("fump", 3), "d")
    assert (v1.seed, v1.model.variant, v1.select_every, v1.ego_keep_family) == (3, "fump", 500,
                                                                              {})
    cfg = load_protocol(CONFIG_DIR / "protocol-v2.toml")
    assert not cfg.selection  # best.pt is never read: the rounds are skipped, last.pt the same
    shot = unit_train_config(cfg, Unit("ego_only", 1, "uturn10"), "d")
    assert shot.ego_keep_family == {"uturn": 0.1} and shot.select_every == 0
    assert unit_train_config(cfg, Unit("fump", 0, "all25"), "d").ego_keep == 0.25
    plain = unit_train_config(cfg, Unit("fump", 0), "d")
    assert plain.ego_keep == 1.0 and plain.ego_keep_family == {} and plain.steps == 3000


def test_a_protocol_with_cells_is_saved_as_toml_that_loads_back(tmp_path):
    """The protocol's copy (results/<name>/protocol.toml) holds the cells as tables: it loads
    back to the same config and hashes as the units' protocol_sha256 (at c30d64b, where
    final-v2's first units ran, a list of tables was written as strings)."""
    import hashlib
    import tomllib

    from experiments.kit.config import CONFIG_DIR, save_toml
    from experiments.studies.protocol import protocol_hash

    cfg = load_protocol(CONFIG_DIR / "protocol-v2.toml")
    save_toml(tmp_path / "protocol.toml", cfg)
    assert load_protocol(tmp_path / "protocol.toml") == cfg
    written = tomllib.loads((tmp_path / "protocol.toml").read_text())
    assert written["cells"][0] == {"name": "uturn0", "curve": "uturn", "share": 0.0,
                                   "seeds": {"ego_only": 5, "fump": 5}, "episodes": 0}
    digest = hashlib.sha256(json.dumps(written, sort_keys=True, default=str).encode())
    assert digest.hexdigest() == protocol_hash(cfg)
