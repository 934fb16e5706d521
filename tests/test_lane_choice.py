"""experiments.studies.lane_choice on hand-built run folders: per-seed means, the oracle label, the
paired tests with Holm, and refusals."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.studies.lane_choice import markdown, summarise


def _run(path, route, seed=7000, success=None, live_route=None):
    """A stored eval-closed run: ego_only and fump (two seeds each) and pdm_closed on two
    overtake and two cruise scenes. ``success`` maps (variant, seed) -> 4 outcomes."""
    cl = {"scenario": {}} | ({"live_route": live_route} if live_route is not None
                             else {"route": route})
    (path / "episodes").mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"seed": seed, "closed_loop": cl}))
    scenes = [("overtake", 0), ("overtake", 1), ("cruise", 0), ("cruise", 1)]
    for v, seeds in (("ego_only", (0, 1)), ("fump", (0, 1)), ("pdm_closed", (None,))):
        for s in seeds:
            wins = (success or {}).get((v, s), [1, 1, 1, 1])
            for (fam, k), ok in zip(scenes, wins, strict=True):
                name = v if s is None else f"{v}@{v}-s{s}"
                rec = {"planner": name, "family": fam, "k": k, "train_seed": s,
                       "scores": {"success": ok, "pdms": 0.9 * ok, "dac": 1.0},
                       "lane_changes": int(fam == "overtake" and ok),
                       "reference_lane_changes": int(fam == "overtake")}
                (path / "episodes" / f"{fam}-{k}-{name.replace('@', '_')}.json").write_text(
                    json.dumps(rec))
    return path


def test_lane_choice_tables_and_tests(tmp_path):
    road = _run(tmp_path / "road", "road", success={("ego_only", 0): [0, 0, 1, 1],
                                                    ("ego_only", 1): [0, 1, 1, 1]})
    oracle = _run(tmp_path / "oracle", "expert_lane", live_route=True)  # pre-v3 run
    res = summarise([road], [oracle])
    row = next(r for r in res["rows"] if r["variant"] == "ego_only" and r["route"] == "road"
               and r["group"] == "overtake")
    assert row["success"] == pytest.approx(0.25) and row["seeds"] == 2 and row["scenes"] == 2
    assert row["success_ci95"] == pytest.approx(12.706 * 0.25, rel=1e-3)  # t(1) * sd / sqrt 2
    pdm = next(r for r in res["rows"] if r["variant"] == "pdm_closed" and r["group"] == "overtake")
    assert pdm["seeds"] == 1 and np.isnan(pdm["success_ci95"])
    lc = next(r for r in res["lane_changes"] if r["variant"] == "ego_only" and r["route"] == "road")
    assert (lc["changed"], lc["needed"], lc["changed_when_needed"]) == (1, 4, 1)
    t = next(t for t in res["tests"] if t["route"] == "road" and t["metric"] == "success"
             and t["group"] == "held_out")
    assert t["diff"] == pytest.approx(1.0 - 5 / 8) and t["p_holm"] >= t["p"]
    assert res["family"]["tests"] == len(res["tests"])
    md = markdown(res)
    assert "an oracle" in md and "by chance alone" in md
    with pytest.raises(ValueError, match="not 'road'"):
        summarise([oracle], [oracle])
    other = _run(tmp_path / "other", "expert_lane", seed=91000)
    with pytest.raises(ValueError, match="different scenes"):
        summarise([road], [other])
    alone = summarise([road])  # no oracle runs: the road rows and tests, the same numbers
    assert {r["route"] for r in alone["rows"]} == {"road"}
    assert json.dumps(alone["rows"]) == json.dumps([r for r in res["rows"]
                                                    if r["route"] == "road"])
    assert {t["route"] for t in alone["tests"]} == {"road"}


def test_lane_choice_reads_a_protocols_dev_condition_and_refuses_its_test_ones(tmp_path):
    """On the committed units of the protocol run (results/final-v1): the dev condition's
    episodes give the same tables as an eval-closed folder holding those episodes; a test
    condition is refused (the protocol alone reports the sealed scenes), and so is an
    unknown one."""
    from pathlib import Path

    from experiments.studies.lane_choice import protocol_records

    results = Path(__file__).resolve().parents[1] / "results" / "final-v1"
    recs, seed, route = protocol_records(results, "dev")
    assert (seed, route) == (7000, "road")
    folder = tmp_path / "dev"
    (folder / "episodes").mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps({"seed": seed,
                                                    "closed_loop": {"route": route}}))
    for i, r in enumerate(recs):
        (folder / "episodes" / f"{i:05d}.json").write_text(json.dumps(r))
    res = summarise([], units=results)
    assert res["scenes_root_seed"] == 7000 and set(res["runs"]) == {"road"}
    assert json.dumps(res["rows"]) == json.dumps(summarise([folder])["rows"])
    seeds = len(list((results / "units").glob("fump-s*.json")))
    fump = next(r for r in res["rows"] if r["variant"] == "fump" and r["group"] == "held_out")
    assert fump["seeds"] == seeds and fump["scenes"] == 100  # 10 per non-adversarial family
    for bad, match in (("test", "test split"), ("test-dense", "test split"),
                       ("nowhere", "no condition 'nowhere'")):
        with pytest.raises(ValueError, match=match):
            summarise([], units=results, condition=bad)
