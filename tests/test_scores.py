"""The typed episode scores (sim.scores): the JSON an episode holds, read back to the same
record; old and partial records; and no code outside the record reads the scores by key."""
from __future__ import annotations

import ast
import json
from dataclasses import fields
from pathlib import Path

import pytest

from sim.scores import (
    FIELD,
    KEY,
    LABEL,
    SUB_SCORES,
    EpisodeScores,
    keys,
    mean_row,
    scores_of,
)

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


SHORT = {key for key, name, _ in SUB_SCORES if key != name}
"""The sources' abbreviated keys (nc, dac, ttc, ep, c, c_run, lk, ddc, rc, ds): written only
in sim/scores.py; code elsewhere names a score by its field (sim.scores.KEY, keys)."""


def _keyed_reads(path: Path, root: Path = ROOT) -> list[str]:
    """Reads of an episode's scores by key (``<x>["scores"][...]``, ``<x>.scores[...]``) and
    every abbreviated key written as a string (a subscript, a tuple of keys, an argument)."""
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Constant) and node.value in SHORT:
            out.append(f"{path.relative_to(root)}:{node.lineno}")
        if not isinstance(node, ast.Subscript):
            continue
        v = node.value
        if ((isinstance(v, ast.Subscript) and isinstance(v.slice, ast.Constant)
             and v.slice.value == "scores")
                or (isinstance(v, ast.Attribute) and v.attr == "scores")):
            out.append(f"{path.relative_to(root)}:{node.lineno}")
    return sorted(set(out), key=lambda h: int(h.rsplit(":", 1)[1]))


def test_no_code_reads_the_scores_by_key_outside_the_record():
    assert SHORT == {"nc", "dac", "ttc", "ep", "c", "c_run", "lk", "ddc", "rc", "ds"}
    found = [hit for pkg in ("sim", "models", "planners", "mpc", "experiments")
             for f in sorted((ROOT / pkg).rglob("*.py")) if f.name != "scores.py"
             for hit in _keyed_reads(f)]
    assert found == []


def test_the_keyed_read_check_finds_one(tmp_path):
    f = tmp_path / "x.py"
    f.write_text('a = r["scores"]["pdms"]\nb = res.scores["rc"]\nc = row["lk"]\nd = r["k"]\n'
                 'KEYS = ("pdms", "dac")\ncell(r, "ds")\ne = r["pdms"]\n')
    assert _keyed_reads(f, tmp_path) == ["x.py:1", "x.py:2", "x.py:3", "x.py:5", "x.py:6"]


def test_keys_names_the_json_keys_by_field():
    assert keys("pdms", "drivable_area", "driving_score") == ("pdms", "dac", "ds")
    assert all(FIELD[KEY[name]] == name for name in KEY)
    with pytest.raises(KeyError, match="dac"):
        keys("dac")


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
    assert row.episodes == 2 and row.collision_rate == 0.5 and row.at_fault_rate == 0.5
    assert row.planner_failures == 1 and row.tracker_fallbacks == 4
    assert row.lane_changes.changed_when_needed == 2


def _added(orig, back, where: str = "") -> list[str]:
    """Where ``back`` differs from ``orig``: every key of ``orig`` must come back equal; a
    key only ``back`` has is listed unless it is None or empty (a field newer than the
    file)."""
    if isinstance(orig, dict) and isinstance(back, dict):
        out = [f"{where}/{k}: lost" for k in orig if k not in back]
        out += [f"{where}/{k}: added {back[k]!r}" for k in back
                if k not in orig and back[k] not in (None, {}, [], ())]
        return out + [d for k in orig if k in back for d in _added(orig[k], back[k],
                                                                    f"{where}/{k}")]
    same = json.dumps(orig, sort_keys=True) == json.dumps(back, sort_keys=True)
    return [] if same else [f"{where}: {str(orig)[:40]} became {str(back)[:40]}"]


def test_every_committed_closed_loop_result_reads_back_without_loss():
    """Real result files (six runs from 2026-12-18 on, written before the typed result): read
    through ClosedResult and written back, every key comes back equal; the only additions
    are the fields newer than the file, empty."""
    from experiments.stages.closed_scores import ClosedResult

    paths = sorted((ROOT / "results").rglob("eval_closed.json"))
    assert len(paths) >= 6
    for path in paths:
        orig = json.loads(path.read_text())
        res = ClosedResult.read(path)
        assert _added(orig, res.to_json()) == [], path
        # The dev split (the oldest run predates the record of a run's split).
        assert res.split == ("dev" if "dev-2026-12-18-v2" not in str(path) else None)
        row = next(iter(next(iter(res.splits.values())).values()))
        assert 0.0 <= row.value("pdms") <= 1.0 and 0.0 <= row.route_completion <= 100.0
        assert len(row.values("pdms")) == row.episodes


def test_a_closed_loop_row_and_result_refuse_unknown_keys_and_name_missing_scores(tmp_path):
    from experiments.stages.closed_scores import ClosedResult, ClosedRow

    with pytest.raises(ValueError, match=r"unknown keys \['pdsm'\]"):
        ClosedRow.from_json({"pdsm": 0.5})
    summary = ClosedRow.from_json({"pdms": 0.5, "success": 1.0})  # a findings summary row
    assert summary.value("pdms") == 0.5
    with pytest.raises(KeyError, match="'lk' is not in this row"):
        summary.value("lk")
    with pytest.raises(KeyError, match="no sub-score 'progress'"):
        summary.value("progress")
    with pytest.raises(KeyError, match="no per-episode 'pdms'"):
        summary.values("pdms")
    bad = tmp_path / "eval_closed.json"
    bad.write_text(json.dumps({"splits": {}, "abilitys": {}}))
    with pytest.raises(ValueError, match=r"eval_closed.json: not a closed-loop result .*abilitys"):
        ClosedResult.read(bad)
