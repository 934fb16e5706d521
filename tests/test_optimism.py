"""experiments.studies.optimism on the committed protocol units (results/final-v1): its test rows
are the protocol's findings, its dev subsets are the scenes they claim to be, and it refuses
to read test scenes before the findings or a subset that leaves nothing."""
from __future__ import annotations

import functools
import json
import shutil
from pathlib import Path

import pytest

from experiments.studies.optimism import subsets, summarise

RESULTS = Path(__file__).resolve().parents[1] / "results" / "final-v1"


def needs_findings(fn):
    """final-v1 is a sealed, committed record: a test that reads its findings fails (it
    does not skip) when the file is gone."""
    def wrapped(*args, **kwargs):
        assert (RESULTS / "findings.json").exists(), f"{RESULTS}/findings.json is missing"
        return fn(*args, **kwargs)
    return functools.wraps(fn)(wrapped)


@needs_findings
def test_the_test_rows_and_the_comparison_are_the_protocols_findings():
    from experiments.studies.protocol import planner_rows

    res = summarise(RESULTS, n_boot=2000)
    found = json.loads((RESULTS / "findings.json").read_text())
    want = planner_rows(found["conditions"]["test"], "held_out")
    assert set(res["rows"]) == set(want)
    for planner, row in want.items():
        for k in ("success", "pdms"):
            assert res["rows"][planner]["test"][k][0] == pytest.approx(row[k], abs=1e-12)
        assert res["rows"][planner]["test"]["seeds"] == row["seeds"]
    primary = {e["endpoint"]: e for e in found["conditions"]["test"]["primary"]["endpoints"]}
    for t in res["fump_vs_ego_only"]:
        if t["subset"] == "test":
            assert t["diff"] == pytest.approx(primary[f"held_out/{t['key']}"]["diff"])
    assert res["family"]["tests"] == 6


@needs_findings
def test_the_dev_subsets_split_the_dev_scenes_by_their_index():
    subs = subsets(RESULTS, chosen=3)
    assert {s: len({(r["family"], r["k"]) for r in recs}) for s, recs in subs.items()} == {
        "test": 100, "dev-chosen": 30, "dev-other": 70}
    assert {r["k"] for r in subs["dev-chosen"]} == {0, 1, 2}
    assert min(r["k"] for r in subs["dev-other"]) == 3


def test_no_test_scene_is_read_before_the_findings(tmp_path):
    folder = tmp_path / "final-v1"
    folder.mkdir()
    shutil.copy(RESULTS / "protocol.toml", folder / "protocol.toml")
    with pytest.raises(ValueError, match="no findings.json"):
        subsets(folder)


@needs_findings
@pytest.mark.parametrize("chosen", [0, 10])
def test_a_subset_that_leaves_nothing_is_refused(chosen):
    with pytest.raises(ValueError, match="chosen"):
        subsets(RESULTS, chosen=chosen)


@needs_findings
def test_the_committed_optimism_tables_are_the_units():
    """results/optimism-2026-12-22 (the figures the README's test reading quotes) is what
    the committed units give: the bootstrap is seeded."""
    committed = RESULTS.parent / "optimism-2026-12-22" / "optimism.json"
    want = json.loads(committed.read_text())
    got = json.loads(json.dumps(summarise(RESULTS, chosen=want["chosen"])))
    assert got["rows"] == want["rows"] and got["scenes"] == want["scenes"]
    assert got["fump_vs_ego_only"] == want["fump_vs_ego_only"]
