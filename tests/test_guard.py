"""fump guard on hand-made per-seed, per-scene outcomes with known answers; and the fact the
v3 recipe rests on: closed-loop selection rounds leave last.pt unchanged."""

import json

import pytest
import torch

from experiments.stages.train import TrainConfig, train
from experiments.studies.guard import GuardConfig, compare, markdown, run_guard
from models.fump import ModelConfig

SCENES = [("cruise", 0), ("cruise", 1), ("merge", 0), ("merge", 1)]


def side(pdms_rows, success_rows):
    """{seed: {scene: scores}} from per-seed rows of per-scene values (DAC = 1)."""
    return {s: {sc: {"pdms": p, "success": x, "dac": 1.0}
                for sc, p, x in zip(SCENES, pr, sr, strict=True)}
            for s, (pr, sr) in enumerate(zip(pdms_rows, success_rows, strict=True))}


REF = side([[0.8, 0.9, 0.7, 1.0], [0.6, 0.8, 0.8, 0.6], [0.9, 0.9, 0.9, 0.9]],
           [[1, 1, 0, 1], [0, 1, 1, 0], [1, 1, 1, 1]])
# per-seed PDMS means 0.85, 0.70, 0.90 -> mean 0.8167, worst 0.70;
# success 0.75, 0.50, 1.00 -> mean 0.75, worst 0.50


def test_a_recipe_within_the_margins_passes_with_the_paired_differences():
    cand = side([[0.8, 0.8, 0.7, 0.9], [0.7, 0.8, 0.8, 0.7], [0.8, 0.9, 0.8, 0.9]],
                [[1, 1, 0, 1], [1, 1, 1, 0], [1, 1, 1, 1]])
    # per-seed PDMS 0.80, 0.75, 0.85 -> mean 0.80 >= 0.8167 - 0.03; worst 0.75 >= 0.70;
    # success 0.75, 0.75, 1.0 -> mean 0.8333 >= 0.70; worst 0.75 >= 0.50
    r = compare(REF, cand)
    assert r["mean"]["reference"]["pdms"] == pytest.approx(0.8166667)
    assert r["mean"]["candidate"]["pdms"] == pytest.approx(0.80)
    assert r["checks"]["pdms_mean"]["bound"] == pytest.approx(0.7866667)
    assert r["checks"]["pdms_worst_seed"] == {"candidate": pytest.approx(0.75),
                                              "bound": pytest.approx(0.70), "ok": True}
    assert r["passed"]
    # Paired per scene: seed-mean of candidate minus seed-mean of reference.
    # scene means ref: 0.7667, 0.8667, 0.8, 0.8333; cand: 0.7667, 0.8333, 0.7667, 0.8333
    per = r["paired"]["pdms"]["per_scene"]
    assert per == pytest.approx([0.0, -1 / 30, -1 / 30, 0.0])
    assert r["paired"]["pdms"]["mean"] == pytest.approx(-1 / 60)
    assert r["paired"]["dac"]["mean"] == 0.0
    # The same difference over seeds and scenes (the bootstrap's observed value), and a
    # detectable difference for this 3 x 4 design.
    assert r["paired"]["pdms"]["bootstrap"]["diff"] == pytest.approx(-1 / 60)
    assert r["paired"]["pdms"]["power"]["detectable"] > 0


def test_a_worse_mean_or_a_worse_worst_seed_fails():
    low_mean = side([[0.7, 0.8, 0.7, 0.8]] * 3, [[1, 1, 1, 1]] * 3)  # 0.75 < 0.7867
    r = compare(REF, low_mean)
    assert not r["checks"]["pdms_mean"]["ok"] and r["checks"]["success_mean"]["ok"]
    assert not r["passed"]
    # Good on average, but one seed below the reference's worst (0.70): fails.
    one_bad = side([[1.0] * 4, [1.0] * 4, [0.6, 0.7, 0.6, 0.7]], [[1] * 4] * 3)
    r = compare(REF, one_bad)
    assert r["checks"]["pdms_mean"]["ok"] and not r["checks"]["pdms_worst_seed"]["ok"]
    assert not r["passed"]
    # Margins are the config's: a looser PDMS margin lets the low mean through.
    assert compare(REF, low_mean, GuardConfig(pdms_margin=0.1))["checks"]["pdms_mean"]["ok"]


def test_scenes_must_match():
    other = {s: {("uturn", 0): v[SCENES[0]], **{sc: v[sc] for sc in SCENES[1:]}}
             for s, v in REF.items()}
    with pytest.raises(ValueError, match="other scenes"):
        compare(REF, other)


def _run(folder, cfg, recipe_steps, values):
    (folder / "episodes").mkdir(parents=True)
    (folder / "config.json").write_text(json.dumps(cfg))
    for seed, cells in values.items():
        for (fam, k), sc in cells.items():
            rec = {"planner": "fump", "family": fam, "k": k, "train_seed": seed,
                   "spec": f"runs/x-s{seed}/last.pt", "recipe": f"r{recipe_steps}",
                   "recipe_fields": {"steps": recipe_steps},
                   "scores": sc}
            (folder / "episodes" / f"{fam}-{k}-fump-s{seed}.json").write_text(json.dumps(rec))


def test_run_guard_reads_two_runs_and_refuses_other_scenes(tmp_path):
    cfg = {"seed": 7000, "episodes": 2, "splits": ["held_out"], "closed_loop": {},
           "use_command": True, "device": "cpu"}
    _run(tmp_path / "old", cfg, 3000, REF)
    _run(tmp_path / "new", cfg, 1000, REF)
    res = run_guard(tmp_path / "old", tmp_path / "new", tmp_path / "out")
    assert res["passed"] and set(res["variants"]) == {"fump"}
    assert res["variants"]["fump"]["paired"]["pdms"]["mean"] == 0.0
    md = (tmp_path / "out" / "guard.md").read_text()
    assert md == markdown(res) and "| fump | candidate | 0, 1, 2 |" in md
    _run(tmp_path / "other", {**cfg, "seed": 7001}, 1000, REF)
    with pytest.raises(ValueError, match="differ in 'seed'"):
        run_guard(tmp_path / "old", tmp_path / "other", tmp_path / "out2")


def test_a_committed_result_folder_is_a_guard_side():
    """results/dev-2026-12-18-road (no episodes): its per-seed means are its own over_seeds
    values, and guarded against itself every paired difference is 0 and it passes."""
    from pathlib import Path

    from experiments.studies.guard import _sides

    root = Path(__file__).resolve().parents[1] / "results" / "dev-2026-12-18-road"
    cfg, sides = _sides(root)
    rows = json.loads((root / "eval_closed.json").read_text())["over_seeds"]["held_out"]
    for variant, group in (("ego_only", "ego_only (last)"), ("fump", "fump (last)")):
        per_seed = compare(sides[variant], sides[variant])["per_seed"]["reference"]
        for k in ("pdms", "success", "dac"):
            assert per_seed[k] == pytest.approx(rows[group][k]["values"], abs=1e-12)
        assert len(sides[variant][0]) == 30 and cfg["seed"] == 7000


def test_run_guard_of_a_result_folder_against_itself(tmp_path):
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "results" / "dev-2026-12-18-road"
    res = run_guard(root, root, tmp_path / "out")
    assert res["passed"] and set(res["variants"]) == {"ego_only", "fump"}
    assert all(r["paired"][k]["mean"] == 0.0 for r in res["variants"].values()
               for k in ("pdms", "success", "dac"))


def test_selection_rounds_leave_last_pt_unchanged(tiny_data, tmp_path):
    """The v3 recipe drops closed-loop selection (select_every) because the studies
    evaluate last.pt: selection drives the model in eval mode and changes none of its
    weights, memory or random draws."""
    base = dict(data=str(tiny_data), steps=4, batch_size=4, warmup=1, log_every=2, val_every=2,
                select_scenes=1, model=ModelConfig(variant="fump", d_model=16, heads=2,
                                                   memory_capacity=50))
    train(TrainConfig(**base, select_every=2), tmp_path / "sel", progress=False)
    train(TrainConfig(**base), tmp_path / "plain", progress=False)
    a = torch.load(tmp_path / "sel" / "last.pt", weights_only=True)
    b = torch.load(tmp_path / "plain" / "last.pt", weights_only=True)
    assert "select/pdms" in a["rows"][-1]  # the selection rounds did run
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
