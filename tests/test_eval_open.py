"""Planners and open-loop evaluation: box collisions, collision-rate convention, CEGR,
command-aware mode selection, the LT split, and fump eval-open end to end."""

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from experiments.stages.eval_open import EvalOpenConfig, long_tail_split, over_seeds, run_eval_open
from experiments.stages.generate import GenerateConfig, generate
from experiments.stages.open_metrics import cegr, collision_rates, plan_collisions, rce, t_interval
from experiments.stages.train import TrainConfig, train
from models.checkpoint import load_model
from models.fump import ModelConfig
from planners.base import ConstantVelocity, Trajectory
from planners.learned import LearnedPlanner, select_mode
from sim.geometry import box_corners, boxes_overlap
from sim.scenarios import ScenarioConfig


def box(x, y, yaw, L=4.0, W=2.0):
    return box_corners(np.array([x, y], float), np.array(yaw, float), L, W)


def test_boxes_overlap_on_hand_built_cases():
    assert boxes_overlap(box(0, 0, 0), box(3.9, 0, 0))  # bumpers overlap by 0.1 m
    assert not boxes_overlap(box(0, 0, 0), box(4.0, 0, 0))  # touching is not overlapping
    assert not boxes_overlap(box(0, 0, 0), box(0, 2.1, 0))  # side by side, 0.1 m apart
    assert boxes_overlap(box(0, 0, 0), box(0, 2.5, np.pi / 2))  # crossing, 0.5 m deep
    assert not boxes_overlap(box(0, 0, 0), box(0, 3.1, np.pi / 2))
    # Diagonal near miss that axis-aligned bounding boxes would call a hit.
    assert not boxes_overlap(box(0, 0, np.pi / 4), box(3.2, 3.2, np.pi / 4))


def test_collision_counts_only_where_the_expert_is_clear():
    T = 6
    t = np.arange(1, T + 1) * 0.5
    gt = np.stack((5 * t, np.zeros(T), np.zeros(T)), -1)[None]  # expert at 5 m/s
    plan = np.stack((10 * t, np.zeros(T), np.zeros(T)), -1)[None]  # plan twice as fast
    lead = np.stack((10.0 + 5 * t, np.zeros(T), np.zeros(T)), -1)[None, None]  # 10 m ahead
    col, counted = plan_collisions(plan, gt, np.array([[4.0, 2.0]]), lead,
                                   np.ones((1, 1, T), bool), np.array([[[4.0, 2.0]]]))
    # Centres 4 m apart or less (box length 4 m) from t = 1.5 s (15 vs 17.5 m) to 2.5 s
    # (25 vs 22.5 m); at 3 s the plan is 5 m past the leader's centre and clear again.
    assert col[0].tolist() == [False, False, True, True, True, False]
    assert counted.all()
    r = collision_rates(col, counted, np.ones((1, T), bool))
    assert r["col_1s"] == 0.0 and r["col_at_2s"] == 100.0
    assert r["col_2s"] == pytest.approx(50.0)  # steps 1..4: two of four
    assert r["col_3s"] == pytest.approx(50.0)
    # The expert itself inside the leader at every step: nothing is counted.
    _, counted = plan_collisions(plan, lead[:, 0], np.array([[4.0, 2.0]]), lead,
                                 np.ones((1, 1, T), bool), np.array([[[4.0, 2.0]]]))
    assert not counted.any()


def test_cegr_on_given_numbers():
    # 20 % lower L2 than the baseline, 4 of 5 demonstrations from other vehicles: 16 %.
    assert cegr(0.8, 1.0, d_ego=100, d_agent=400) == pytest.approx(16.0)
    assert cegr(1.2, 1.0, 100, 400) == pytest.approx(-16.0)
    with pytest.raises(ValueError, match="positive"):
        cegr(1.0, 0.0, 1, 1)


def test_mode_selection_drops_modes_that_turn_against_the_command():
    T = 6
    straight = np.zeros((T, 3))
    straight[:, 0] = np.arange(1, T + 1)
    left, right = straight.copy(), straight.copy()
    left[:, 2] = np.linspace(0.1, 1.2, T)
    right[:, 2] = -left[:, 2]
    plans = np.stack((right, straight, left))[None]
    scores = np.array([[3.0, 2.0, 1.0]])  # the right turn scores best
    pick = lambda cmd: select_mode(plans, scores, None if cmd is None else np.array([cmd]))[0]
    assert np.array_equal(pick(0), straight)  # "left": the right turn is dropped
    assert np.array_equal(pick(2), right)  # "right"
    assert np.array_equal(pick(1), right)  # "straight" constrains nothing
    assert np.array_equal(pick(None), right)
    only_right = np.stack((right, right))[None]
    assert np.array_equal(select_mode(only_right, scores[:, :2], np.array([0]))[0], right)


def test_over_seeds_mean_and_t_interval():
    rows = [{"planner": "ump", "seed": k, "l2_avg": v, "rare": {"l2_avg": 2 * v}}
            for k, v in enumerate((0.3, 0.4, 0.5))] + [{"planner": "cv", "seed": None,
                                                        "l2_avg": 1.0}]
    st = over_seeds(rows)
    assert list(st) == ["ump"] and st["ump"]["n_seeds"] == 3
    assert st["ump"]["l2_avg"]["mean"] == pytest.approx(0.4)
    # t(0.975, 2) = 4.303; sd = 0.1; half width = 4.303 * 0.1 / sqrt(3)
    assert st["ump"]["l2_avg"]["ci95"] == pytest.approx(4.3027 * 0.1 / np.sqrt(3), rel=1e-3)
    assert st["ump"]["rare/l2_avg"]["mean"] == pytest.approx(0.8)


def test_trajectory_validates():
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        Trajectory(np.zeros((6, 2)), 0.5)
    with pytest.raises(ValueError, match="non-finite"):
        Trajectory(np.full((6, 3), np.nan), 0.5)


def test_constant_velocity_planner():
    hist = np.zeros((1, 2, 5, 7))
    hist[0, 0, -1] = [0, 0, 1, 0, 4.0, 1.0, 1]
    plan = ConstantVelocity().plan({"agent_hist": hist[0]})
    assert np.allclose(plan.poses[-1], [12.0, 3.0, 0.0])


def test_long_tail_split_keeps_the_smallest_clusters():
    rng = np.random.default_rng(0)
    t = np.arange(1, 7)[:, None] * 0.5

    def group(n, vx, vy):  # straight futures at velocity (vx, vy), speeds within +-3 %
        return (np.array([vx, vy]) * (1 + rng.normal(0, 0.03, (n, 1, 1)))) * t[None]

    fut = np.concatenate((group(60, 10, 0), group(20, 6, 4), group(8, 3, -6)))
    lt, info = long_tail_split(fut, np.ones((len(fut), 6), bool), k=1, min_samples=5, eps=2.0)
    assert info["cluster_sizes"] == [8, 20, 60]
    assert lt.tolist() == list(range(80, 88))
    lt2, _ = long_tail_split(fut, np.ones((len(fut), 6), bool), k=2, min_samples=5, eps=2.0)
    assert lt2.tolist() == list(range(60, 88))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    root = tmp_path_factory.mktemp("evalopen")
    data = root / "data"
    generate(GenerateConfig(scenes=4, scenes_per_shard=2, seed=2, split=(0.5, 0.5, 0.0),
                            scenario=ScenarioConfig(duration=7.0)), data, progress=False)
    ckpts = []
    for v in ("ego_only", "fump"):
        cfg = TrainConfig(data=str(data), steps=4, batch_size=4, warmup=1, log_every=2,
                          val_every=4, model=ModelConfig(variant=v, d_model=16, heads=2))
        train(cfg, root / v, progress=False)
        ckpts.append(str(root / v / "last.pt"))
    return data, ckpts


def test_eval_open_end_to_end(trained, tmp_path):
    data, ckpts = trained
    cfg = EvalOpenConfig(data=str(data), checkpoints=tuple(ckpts), optics_min_samples=3)
    res = run_eval_open(cfg, tmp_path / "ev", progress=False)
    names = [r["planner"] for r in res["rows"]]
    assert names == ["constant_velocity", "ego_only", "fump"]
    for r in res["rows"]:
        assert r["n"] + r["skipped"] == res["samples"] and np.isfinite(r["l2_avg"])
    fump = res["rows"][2]
    assert fump["motion"]["min_ade"] > 0 and "all/l2_avg" in fump["cegr"]
    ego = res["rows"][1]
    assert ego["cegr"]["all/l2_avg"] == pytest.approx(0.0)  # the baseline against itself
    # fump's CEGR is the formula on its and the baseline's L2 and the dataset's counts, and
    # its sign follows which of the two plans better.
    want = cegr(fump["l2_avg"], ego["l2_avg"], res["d_ego"], res["d_agent"])
    assert fump["cegr"]["all/l2_avg"] == pytest.approx(want)
    assert fump["l2_avg"] != ego["l2_avg"] and res["d_agent"] > res["d_ego"] > 0
    assert (fump["cegr"]["all/l2_avg"] > 0) == (fump["l2_avg"] < ego["l2_avg"])
    saved = json.loads((tmp_path / "ev" / "eval_open.json").read_text())
    assert saved["samples"] == res["samples"]
    assert "| fump |" in (tmp_path / "ev" / "eval_open.md").read_text()


def test_learned_planner_and_bad_checkpoints(trained, tmp_path):
    data, ckpts = trained
    planner = LearnedPlanner(ckpts[1])
    from sim.dataset import DatasetReader

    sample = DatasetReader(data, "val")[0]
    assert planner.plan(sample).poses.shape == (6, 3)
    ck = torch.load(ckpts[1], weights_only=True)
    ck["format"] = 99
    torch.save(ck, tmp_path / "future.pt")
    with pytest.raises(ValueError, match="format"):
        load_model(tmp_path / "future.pt")
    ck = torch.load(ckpts[1], weights_only=True)
    ck["model_config"]["variant"] = "ump"  # fump weights under another variant's config
    torch.save(ck, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="do not fit"):
        load_model(tmp_path / "other.pt")
    torch.save({"weights": 1}, tmp_path / "junk.pt")
    with pytest.raises(ValueError, match="not a FUMP checkpoint"):
        load_model(tmp_path / "junk.pt")


def test_corrupt_truncated_or_empty_checkpoints_are_one_line_and_leave_nothing(
        trained, tmp_path, capsys, monkeypatch):
    """Defect 2: a broken checkpoint file is a one-line error naming it (exit 2, no torch
    traceback, no weights_only=False advice), and the run folder the command created is
    removed."""
    from experiments.cli import main

    data, ckpts = trained
    whole = Path(ckpts[1]).read_bytes()
    broken = {"empty.pt": b"", "truncated.pt": whole[: len(whole) // 2],
              "text.pt": b"not a checkpoint at all\n", "flipped.pt": whole[:100] + b"\0" * 64
              + whole[164:]}
    monkeypatch.chdir(tmp_path)
    for name, content in broken.items():
        (tmp_path / name).write_bytes(content)
        with pytest.raises(ValueError, match=name):
            load_model(tmp_path / name)
        out = tmp_path / "runs" / f"closed-{name}"
        code = main(["eval-closed", "--planner", str(tmp_path / name), "--scenarios",
                     "adversarial", "--episodes", "1", "--quiet", "--out", str(out)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and name in err[0], (name, err)
        assert "weights_only" not in err[0] and "Traceback" not in err[0]
        assert not out.exists(), f"{name}: {sorted(p.name for p in out.rglob('*'))}"


def test_box_prefilter_agrees_with_the_separating_axis_test():
    from sim.geometry import _separating_axes, box_corners

    rng = np.random.default_rng(0)
    a = box_corners(rng.uniform(-6, 6, (2000, 2)), rng.uniform(-np.pi, np.pi, 2000),
                    rng.uniform(1, 12, 2000), rng.uniform(1, 3, 2000))
    b = box_corners(np.zeros((2000, 2)), rng.uniform(-np.pi, np.pi, 2000), 4.5, 1.9)
    fast = boxes_overlap(a, b)
    assert np.array_equal(fast, _separating_axes(a, b))
    assert 0.2 < fast.mean() < 0.8  # both outcomes are exercised


def test_rce_and_t_interval_on_given_numbers():
    assert rce(0.8, 0.6) == pytest.approx(25.0)  # PDMS fell by a quarter
    assert rce(0.5, 0.75, higher_is_better=False) == pytest.approx(50.0)  # L2 grew by half
    assert rce(0.5, 0.4, higher_is_better=False) == pytest.approx(-20.0)  # noise helped
    with pytest.raises(ValueError, match="non-zero"):
        rce(0.0, 0.1)
    mean, half = t_interval([0.7, 1.0])
    assert mean == pytest.approx(0.85) and half == pytest.approx(12.706 * 0.21213 / 2**0.5,
                                                                  rel=1e-3)
    mean, half = t_interval([0.6, 0.8, 1.0])  # t(0.975, 2) = 4.303, std 0.2
    assert half == pytest.approx(4.303 * 0.2 / 3**0.5, rel=1e-3)
    assert math.isnan(t_interval([0.5])[1])


def test_error_bars_are_cut_at_the_metric_range():
    from experiments.stages.open_metrics import bounded_yerr

    yerr, cut = bounded_yerr([0.9, 0.5, 0.05, math.nan], [0.3, 0.1, math.nan, 0.2])
    # 0.9 ± 0.3: down by 0.3, up only to 1; 0.5 ± 0.1 whole; nan half-width or mean: none.
    assert yerr[0].tolist() == pytest.approx([0.3, 0.1, 0.0, 0.0])
    assert yerr[1].tolist() == pytest.approx([0.1, 0.1, 0.0, 0.0])
    assert cut
    yerr, cut = bounded_yerr([0.3, 0.2], [0.25, 0.1], hi=math.inf)  # L2 [m]: no top
    assert yerr.ravel().tolist() == pytest.approx([0.25, 0.1, 0.25, 0.1]) and not cut
    assert bounded_yerr([0.1], [0.3], hi=math.inf)[0][:, 0].tolist() == pytest.approx([0.1, 0.3])
