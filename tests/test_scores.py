"""The typed episode scores (sim.scores): the JSON an episode holds, read back to the same
record; old and partial records; and no code outside the record reads the scores by key."""
from __future__ import annotations

import ast
import json
from dataclasses import fields
from pathlib import Path

import pytest

from sim.scores import FIELD, LABEL, SUB_SCORES, EpisodeScores, mean_row, scores_of

ROOT = Path(__file__).resolve().parents[1]


def _scores(**over) -> EpisodeScores:
    base = dict(pdms=0.9, no_collision=1.0, drivable_area=1.0, time_to_collision=1.0,
                ego_progress=0.8, comfort=0.75, comfort_run=0.0, lane_keeping=1.0,
                driving_direction=1.0, progress=120.5, route_completion=100.0,
                driving_score=100.0, infractions=(), manoeuvre=1.0, success=True,
                collisions=(), planner_failures=0)
    return EpisodeScores(**{**base, **over})


def test_every_field_has_one_json_key_and_label():
    names = {f.name for f in fields(EpisodeScores)} - {"collisions"}
    assert set(FIELD.values()) == names and len(FIELD) == len(SUB_SCORES) == len(LABEL)


def test_the_json_round_trip_gives_the_record_back():
    s = _scores(infractions=("timeout",), collisions=({"time": 3.0, "at_fault": True},))
    text = json.dumps(s.to_json())
    assert list(json.loads(text)) == [k for k, _, _ in SUB_SCORES]  # the order episodes hold
    back = EpisodeScores.from_json(json.loads(text), [{"time": 3.0, "at_fault": True}])
    assert back == s
    assert scores_of({"scores": s.to_json(), "collisions": list(s.collisions)}) == s


def test_a_family_without_a_check_has_no_manoeuvre_key():
    s = _scores(manoeuvre=None)
    assert "manoeuvre" not in s.to_json()
    assert EpisodeScores.from_json(s.to_json()).manoeuvre is None


def test_an_old_or_partial_record_reads_and_names_what_it_lacks():
    old = {k: v for k, v in _scores().to_json().items() if k != "c_run"}
    assert EpisodeScores.from_json(old).comfort_run is None
    part = EpisodeScores.from_json({"pdms": 0.5, "success": True, "dac": 1.0})
    assert part.value("pdms") == 0.5 and part.value("success") == 1.0
    with pytest.raises(KeyError, match="'lk' is not in this record"):
        part.value("lk")
    with pytest.raises(KeyError, match="no sub-score 'pdsm'"):
        part.value("pdsm")
    with pytest.raises(ValueError, match=r"unknown keys \['pdsm'\]"):
        EpisodeScores.from_json({"pdms": 0.5, "pdsm": 0.5})


def test_a_row_averages_its_episodes():
    row = mean_row([_scores(pdms=1.0, manoeuvre=None), _scores(pdms=0.5, success=False)])
    assert row["pdms"] == 0.75 and row["c"] == 0.75 and row["values"]["success"] == [1.0, 0.0]
    assert row["manoeuvre"] == 1.0 and row["manoeuvre_episodes"] == 1
    assert "c_run" not in mean_row([_scores(), _scores(comfort_run=None)])


def _keyed_reads(path: Path, root: Path = ROOT) -> list[str]:
    """Reads of an episode's scores by key: ``<x>["scores"][...]``, ``<x>.scores[...]``, and
    the short keys of C, C run, LK and DDC used as a subscript."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if not isinstance(node, ast.Subscript):
            continue
        v, key = node.value, node.slice
        scores = ((isinstance(v, ast.Subscript) and isinstance(v.slice, ast.Constant)
                   and v.slice.value == "scores")
                  or (isinstance(v, ast.Attribute) and v.attr == "scores"))
        short = isinstance(key, ast.Constant) and key.value in ("c", "c_run", "lk", "ddc")
        if scores or short:
            out.append(f"{path.relative_to(root)}:{node.lineno}")
    return out


def test_no_code_reads_the_scores_by_key_outside_the_record():
    found = [hit for pkg in ("sim", "models", "planners", "mpc", "experiments")
             for f in sorted((ROOT / pkg).rglob("*.py")) if f.name != "scores.py"
             for hit in _keyed_reads(f)]
    assert found == []


def test_the_keyed_read_check_finds_one(tmp_path):
    f = tmp_path / "x.py"
    f.write_text('a = r["scores"]["pdms"]\nb = res.scores["rc"]\nc = row["lk"]\nd = r["k"]\n')
    assert _keyed_reads(f, tmp_path) == ["x.py:1", "x.py:2", "x.py:3"]


def test_an_episode_record_reads_a_full_record_and_a_units_subset():
    from experiments.stages.closed_scores import EpisodeRecord, rows_of

    s = _scores(collisions=({"time": 2.0, "at_fault": True},))
    full = {"family": "overtake", "seed": 9, "planner": "fump", "scores": s.to_json(),
            "collisions": list(s.collisions), "planner_failures": [{"time": 3.0,
                                                                    "reason": "nan"}],
            "tracker_fallbacks": 2, "k": 4, "train_seed": 1, "lane_changes": 1,
            "reference_lane_changes": 1, "plans": []}
    e = EpisodeRecord.from_json(full)
    assert e.scores == s and e.k == 4 and e.train_seed == 1 and e.extra == {"seed": 9,
                                                                            "plans": []}
    unit = {"family": "overtake", "k": 4, "planner": "fump", "scores": {"pdms": 0.5,
                                                                        "success": False}}
    u = EpisodeRecord.from_json(unit)
    assert u.scores.pdms == 0.5 and u.planner_failures == () and u.lane_changes is None
    row = rows_of([full, {**full, "k": 5, "collisions": [], "planner_failures": []}],
                  lambda r: True)["fump"]
    assert row["episodes"] == 2 and row["collision_rate"] == 0.5 and row["at_fault_rate"] == 0.5
    assert row["planner_failures"] == 1 and row["tracker_fallbacks"] == 4
    assert row["changed_when_needed"] == 2
