"""Lock-step batched planning across scenes (eval-closed --batch-scenes): deterministic at a
fixed batch size, on the same scenes as one at a time, resumable to the same episodes, the
one-at-a-time loop for one scene or a planner that needs its context, and the equivalence
check's helper on hand-made runs with a known answer."""
from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
import torch

from experiments.closedloop.loop import (
    ClosedLoopConfig,
    batchable,
    run_closed_loop,
    run_closed_loop_batch,
)
from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed
from experiments.studies.batch_check import equivalence, markdown
from sim.scenarios import ScenarioConfig, sample_scenario

SHORT = ClosedLoopConfig(scenario=ScenarioConfig(duration=8.0), goal_time=6.0)


def _checkpoint(path, nan: bool = False) -> str:
    from experiments.kit.config import to_dict
    from models.fump import ModelConfig, build

    torch.manual_seed(0)
    model = build(ModelConfig(variant="fump", d_model=16, heads=2))
    weights = model.state_dict()
    if nan:
        weights = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                   for k, v in weights.items()}
    torch.save({"format": 1, "model_config": to_dict(model.cfg), "model": weights,
                "sample_route": "road"}, path)
    return str(path)


def _episodes(run) -> dict[str, dict]:
    out = {}
    for f in sorted((run / "episodes").glob("*.json")):
        r = json.loads(f.read_text())
        r.pop("timings")
        out[f.name] = r
    return out


def test_batched_runs_are_deterministic_resumable_and_drive_the_same_scenes(tmp_path):
    ck = _checkpoint(tmp_path / "fump.pt")
    cfg = EvalClosedConfig(planners=(ck, "idm"), splits=("must_act",), episodes=1,
                           closed_loop=SHORT, batch_scenes=4)
    run_eval_closed(cfg, tmp_path / "b4", progress=False)
    run_eval_closed(cfg, tmp_path / "b4-again", workers=2, progress=False)
    run_eval_closed(dataclasses.replace(cfg, batch_scenes=1), tmp_path / "b1", progress=False)
    b4, again, b1 = (_episodes(tmp_path / d) for d in ("b4", "b4-again", "b1"))
    assert b4 == again  # the same batch size: the same episodes, workers aside
    assert sorted(b1) == sorted(b4) and len(b4) == 3 * 6  # fump, idm, pdm_closed x 6 scenes
    for name in b4:  # the one-at-a-time planners drive exactly as without batching
        if "-fump" not in name:
            assert b4[name] == b1[name], name
    # Resumed: the episodes of one scene of the first group gone, the rerun drives its group
    # again and writes them back as they were.
    gone = [n for n in b4 if n.startswith("lane_drop-000")]
    for n in gone:
        (tmp_path / "b4" / "episodes" / n).unlink()
    res = run_eval_closed(cfg, tmp_path / "b4", progress=False)
    assert _episodes(tmp_path / "b4") == again
    assert res.run["reference_cache"]["hit"] + res.run["reference_cache"]["computed"] == 4


def test_a_batch_of_one_and_a_context_planner_are_the_one_at_a_time_loop(tmp_path):
    from planners.learned import LearnedPlanner
    from planners.registry import make_planner

    scn = [sample_scenario(SHORT.scenario, 11 + i, "overtake") for i in range(2)]
    learned = LearnedPlanner(_checkpoint(tmp_path / "f.pt"))
    idm = make_planner("idm")
    assert batchable(learned) and not batchable(idm)
    one = run_closed_loop(scn[0], learned, SHORT)
    (batch,) = run_closed_loop_batch(scn[:1], learned, SHORT)
    assert np.array_equal(one.log.states, batch.log.states) and one.scores == batch.scores
    for a, b in zip(run_closed_loop_batch(scn, idm, SHORT),
                    [run_closed_loop(s, idm, SHORT) for s in scn], strict=True):
        assert np.array_equal(a.log.states, b.log.states)


def test_batched_planning_failures_are_recorded_as_one_at_a_time(tmp_path):
    from planners.learned import LearnedPlanner

    scn = [sample_scenario(SHORT.scenario, 21 + i, "follow") for i in range(3)]
    broken = LearnedPlanner(_checkpoint(tmp_path / "nan.pt", nan=True))
    batch = run_closed_loop_batch(scn, broken, SHORT)
    for s, b in zip(scn, batch, strict=True):
        one = run_closed_loop(s, broken, SHORT)
        assert len(b.planner_failures) == len(one.planner_failures) > 0
        assert np.array_equal(b.log.states, one.log.states)
        assert b.timings["planner"] < one.timings["planner"] + 1.0  # its share, not the wait


def _records(pdms, success, planner="fump", seed=0):
    return [{"planner": planner, "family": "cruise", "k": k, "train_seed": seed,
             "scores": {"pdms": float(p), "success": bool(s), "dac": 1.0}}
            for k, (p, s) in enumerate(zip(pdms, success, strict=True))]


def test_the_equivalence_check_on_hand_made_runs():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.5, 1.0, 100)
    ok = rng.uniform(size=100) < 0.8
    one = _records(base, ok) + [{"planner": "idm", "family": "cruise", "k": 0,
                                 "train_seed": None, "scores": {"pdms": 1.0}}]
    # A shift of +0.002 +- 0.001 and one flip: equivalent.
    near = base + 0.002 + rng.normal(0, 0.001, 100)
    flip1 = ok.copy()
    flip1[3] = not flip1[3]
    r = equivalence(one, _records(near, flip1))["fump"]
    assert r["scenes"] == 100 and r["flips"] == 1 and r["equivalent"]
    assert r["ci95"][0] < r["delta_pdms"] < r["ci95"][1]
    assert abs(r["delta_pdms"] - (near - base).mean()) < 1e-12
    # Three flips per 100 scenes, or an interval that leaves +-0.01: not equivalent.
    flip3 = ok.copy()
    flip3[:3] = ~flip3[:3]
    assert not equivalence(one, _records(near, flip3))["fump"]["equivalent"]
    assert not equivalence(one, _records(base + 0.02, ok))["fump"]["equivalent"]
    same = equivalence(one, _records(base, ok))["fump"]
    assert same["identical"] == 100 and same["equivalent"] and same["delta_pdms"] == 0.0
    assert "| fump | 100 |" in markdown({"fump": same})
    with pytest.raises(ValueError, match="other scenes"):
        equivalence(one, _records(base[:99], ok[:99]))
    with pytest.raises(ValueError, match="other learned planners"):
        equivalence(one, _records(base, ok, planner="ego_only"))
