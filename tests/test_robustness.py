"""The noise-injection study end to end, in miniature, and its conditions."""

import json
import math

import numpy as np
import pytest

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.stages.generate import GenerateConfig, generate
from experiments.stages.train import TrainConfig, train
from experiments.studies.robustness import (
    NOISES,
    RobustnessConfig,
    conditions,
    corrupted,
    run_robustness,
)
from models.fump import ModelConfig
from sim.scenarios import ScenarioConfig


def test_conditions_and_corruptions():
    cfg = RobustnessConfig(noises=("gaussian", "latency", "friction"), levels=2)
    conds = conditions(cfg)
    assert conds[0] == ("clean", None) and len(conds) == 1 + 3 * 2
    cl = ClosedLoopConfig()
    assert corrupted(cl, "clean", None) is cl
    assert corrupted(cl, "gaussian", 0.5).noise.gaussian == 0.5
    assert corrupted(cl, "latency", 3.0).noise.latency == 3  # frames stay integers
    assert corrupted(cl, "friction", 0.6).ego_vehicle.friction == 0.6
    assert corrupted(cl, "friction", 0.6).noise.clean
    assert all(len(v[1]) == 3 for v in NOISES.values())
    with pytest.raises(ValueError, match="noises"):
        RobustnessConfig(noises=("sunspots",))
    with pytest.raises(ValueError, match="levels"):
        RobustnessConfig(levels=4)


def test_miniature_robustness_study(tmp_path):
    data = tmp_path / "data"
    generate(GenerateConfig(scenes=4, scenes_per_shard=2, seed=5, split=(0.25, 0.25, 0.5),
                            scenario=ScenarioConfig(duration=7.0)), data, progress=False)
    tc = TrainConfig(data=str(data), steps=2, batch_size=4, warmup=1, log_every=1, val_every=2,
                     model=ModelConfig(variant="ego_only", d_model=16, heads=2))
    train(tc, tmp_path / "m", progress=False)
    ckpt = str(tmp_path / "m" / "last.pt")
    cl = ClosedLoopConfig(scenario=ScenarioConfig(duration=8.0), goal_time=6.0)
    cfg = RobustnessConfig(planners=(ckpt, "constant_velocity"), noises=("gaussian", "friction"),
                           levels=1, splits=("adversarial",), episodes=1, data=str(data),
                           open_scenes=1, closed_loop=cl)
    res = run_robustness(cfg, tmp_path / "rob", progress=False)
    for f in ("robustness.json", "robustness.md", "robustness.png", "config.toml"):
        assert (tmp_path / "rob" / f).exists(), f
    assert set(res["closed"]) == {"clean", "gaussian-0.25", "friction-0.8"}
    assert set(res["open"]) == {"clean", "gaussian-0.25"}  # physics: no open-loop cell
    assert set(res["rce"]["closed/pdms"]) == {"gaussian", "friction"}
    # Perception noise touches only the others: constant velocity's open-loop plans, made
    # from the ego's own state, do not change at all.
    cv = res["rce"]["open/l2_avg"]["gaussian"]["constant_velocity"]
    assert cv["levels"] == [pytest.approx(0.0)]
    # The tables list the planners as given (not as their episode files sort), then
    # eval-closed's PDM-Closed reference.
    assert list(res["closed"]["clean"]["adversarial"]) == [
        "ego_only", "constant_velocity", "pdm_closed"]
    clean = res["closed"]["clean"]["adversarial"]["constant_velocity"]
    assert clean["n"] == 4 and 0.0 <= clean["pdms"][0] <= 1.0  # one scene per family
    md = (tmp_path / "rob" / "robustness.md").read_text()
    assert "RCE" in md and "nan" not in md.lower() and "| friction |" in md
    stored = json.loads((tmp_path / "rob" / "robustness.json").read_text())
    assert math.isfinite(stored["closed"]["clean"]["adversarial"]["constant_velocity"]
                         ["success"][0])
    # Resuming finds every episode done and gives the same numbers.
    again = run_robustness(cfg, tmp_path / "rob", progress=False)
    assert again["closed"] == res["closed"]
    # RCE divides by the clean score: defined exactly where the clean PDMS is above 0.
    friction = again["rce"]["closed/pdms"]["friction"]["constant_velocity"]["mean"]
    assert bool(np.isfinite(friction)) == (clean["pdms"][0] > 0)
    # The noise draws are seeded by the scene: two workers give the same numbers (the
    # perception noise's conditions, closed loop only, to keep the test short).
    from dataclasses import replace

    two = run_robustness(replace(cfg, noises=("gaussian",), data=""), tmp_path / "rob2",
                         workers=2, progress=False)
    assert two["closed"] == {k: res["closed"][k] for k in ("clean", "gaussian-0.25")}
    assert two["rce"]["closed/pdms"]["gaussian"] == res["rce"]["closed/pdms"]["gaussian"]
    # The RCE cells carry paired bootstrap intervals around their point values.
    checked = 0
    for part in ("closed/pdms", "open/l2_avg"):
        for rows in res["rce"][part].values():
            for r in rows.values():
                lo, hi = r["mean_ci"]
                if np.isfinite(r["mean"]):
                    assert lo - 1e-9 <= r["mean"] <= hi + 1e-9
                    checked += 1
    assert checked >= 2  # the open-loop cells at least (constant velocity's is 0 %)


def test_rce_interval_is_paired_and_brackets_the_point_value():
    from experiments.stages.open_metrics import rce, rce_interval

    rng = np.random.default_rng(0)
    clean = rng.uniform(0.5, 1.0, 40)
    noisy = np.stack([clean * 0.9, clean * 0.5])  # exactly 10 % and 50 % worse per scene
    r = rce_interval(clean, noisy)
    # Paired: the scene-to-scene spread cancels, so the interval collapses on the value.
    assert r["levels"][0] == pytest.approx([10.0] * 3) and r["mean"] == pytest.approx([30.0] * 3)
    shuffled = rce_interval(clean, noisy[:, rng.permutation(40)])
    lo, hi = shuffled["mean"][1:]
    assert lo < 30.0 < hi and hi - lo > 1.0  # unpaired noise widens it
    assert shuffled["mean"][0] == pytest.approx(rce(clean.mean(), noisy.mean(1).mean()))
    low = rce_interval([2.0, 2.0], [[3.0, 3.0]], higher_is_better=False)  # L2: up is worse
    assert low["mean"][0] == pytest.approx(50.0)
    assert math.isnan(rce_interval([0.0, 0.0], [[1.0, 1.0]])["mean"][0])
    nan_pair = rce_interval([1.0, math.nan, 1.0], [[0.5, 0.5, 0.5]])
    assert nan_pair["n"] == 2 and nan_pair["mean"][0] == pytest.approx(50.0)


def test_open_only_study_over_two_training_seeds(tmp_path):
    data = tmp_path / "data"
    generate(GenerateConfig(scenes=4, scenes_per_shard=2, seed=5, split=(0.25, 0.25, 0.5),
                            scenario=ScenarioConfig(duration=7.0)), data, progress=False)
    ckpts = []
    for seed in (0, 1):
        tc = TrainConfig(data=str(data), steps=2, batch_size=4, warmup=1, log_every=1,
                         val_every=2, seed=seed,
                         model=ModelConfig(variant="ego_only", d_model=16, heads=2))
        train(tc, tmp_path / f"m{seed}", progress=False)
        ckpts.append(str(tmp_path / f"m{seed}" / "last.pt"))
    with pytest.raises(ValueError, match="open_only needs data"):
        RobustnessConfig(open_only=True)
    cfg = RobustnessConfig(planners=("constant_velocity", *ckpts), noises=("blur", "friction"),
                           levels=1, data=str(data), open_scenes=1, open_only=True)
    res = run_robustness(cfg, tmp_path / "rob", progress=False)
    assert res["closed"] == {} and not (tmp_path / "rob" / "closed").exists()
    assert set(res["open"]) == {"clean", "blur-0.3"}
    assert (tmp_path / "rob" / "robustness-open.png").exists()
    assert not (tmp_path / "rob" / "robustness.png").exists()  # no closed loop to draw
    # The two checkpoints are one recipe's two training seeds: one row over them, named as
    # eval-closed names its seed groups (the variant and the checkpoint file).
    assert sorted(i["train_seed"] for i in res["planners"].values()) == [0, 1]
    assert len({i["recipe"] for i in res["planners"].values()}) == 1
    row = res["rce_seeds"]["open/l2_avg"]["blur"]
    per = [r["mean"] for name, r in res["rce"]["open/l2_avg"]["blur"].items()
           if name.startswith("ego_only")]
    assert set(row["variants"]) == {"ego_only (last)"}
    assert row["variants"]["ego_only (last)"]["n"] == 2
    assert row["variants"]["ego_only (last)"]["mean"] == pytest.approx(np.mean(per))
    assert row["compare"] is None  # no fump to compare with
    md = (tmp_path / "rob" / "robustness.md").read_text()
    assert "Closed loop: not run" in md and "Over training seeds" in md
    assert "nan" not in md.lower()


def test_over_seeds_groups_checkpoints_by_variant_and_compares_them():
    from experiments.studies.robustness import over_seeds, over_seeds_markdown

    def r(mean):
        return {"mean": mean, "levels": [mean], "levels_ci": [[0, 0]], "mean_ci": [0, 0], "n": 5}

    rce = {"open/l2_avg": {
        "blur": {"constant_velocity": r(0.0), "ego_only@a/last": r(10.0),
                 "ego_only@b/last": r(14.0), "ego_only@c/last": r(12.0),
                 "fump@a/last": r(2.0), "fump@b/last": r(4.0), "fump@c/last": r(math.nan),
                 "ump@a/last": r(7.0)},
        "ghost": {"ego_only@a/last": r(1.0), "fump@a/last": r(1.0)}}}
    seeds = over_seeds(rce)
    assert set(seeds["open/l2_avg"]) == {"blur"}  # ghost: one checkpoint per variant
    blur = seeds["open/l2_avg"]["blur"]
    # constant velocity and ump have one checkpoint each; fump's nan one is left out.
    assert set(blur["variants"]) == {"ego_only", "fump"}
    assert blur["variants"]["ego_only"]["values"] == [10.0, 14.0, 12.0]
    assert blur["variants"]["fump"]["n"] == 2 and blur["variants"]["fump"]["mean"] == 3.0
    c = blur["compare"]
    assert c["diff"] == pytest.approx(-9.0) and c["better"]  # lower RCE is better
    assert c["p"] < 0.05 and c["significant"]
    md = "\n".join(over_seeds_markdown(seeds))
    assert "| blur | +12.0 ± " in md and "fump − ego_only [pp]" in md and "nan" not in md
    # One test in the table: Holm's p is the raw p, and the chance line says so.
    assert c["p_holm"] == pytest.approx(c["p"])
    assert f"| {c['p']:.3f}, p_Holm {c['p_holm']:.3f} (significant) |" in md
    assert "1 test(s) in this family: 0.05 would have p < 0.05 by chance alone" in md
    assert over_seeds({"open/l2_avg": {"blur": {"ego_only@a/last": r(1.0)}}}) == {}
    # Two noises in one table: one family, each p multiplied up by Holm.
    rce["open/l2_avg"]["ghost"] = dict(rce["open/l2_avg"]["blur"])
    rce["open/l2_avg"]["ghost"]["fump@b/last"] = r(9.0)
    two = over_seeds(rce)["open/l2_avg"]
    ps = sorted((two[n]["compare"]["p"], two[n]["compare"]["p_holm"]) for n in two)
    assert ps[0][1] == pytest.approx(min(1.0, 2 * ps[0][0]))
    assert ps[1][1] == pytest.approx(max(ps[0][1], ps[1][0]))


def test_over_seeds_keeps_training_recipes_apart():
    """Checkpoints of one variant from two recipes (say 100 and 200 training scenes) are two
    experiments, not four seeds of one; the comparison takes each variant's largest group."""
    from experiments.studies.robustness import over_seeds

    def r(mean):
        return {"mean": mean, "levels": [mean], "levels_ci": [[0, 0]], "mean_ci": [0, 0], "n": 5}

    means = {"ego_only@100/a/last": 10.0, "ego_only@100/b/last": 12.0,
             "ego_only@200/a/last": 30.0, "ego_only@200/b/last": 32.0,
             "ego_only@200/c/last": 31.0, "fump@200/a/last": 1.0, "fump@200/b/last": 3.0,
             "constant_velocity": 5.0}
    info = {n: {"spec": f"{n.split('@')[1]}.pt", "train_seed": k, "recipe": n.split("/")[0]}
            for k, n in enumerate(means) if "@" in n}
    rce = {"open/l2_avg": {"blur": {n: r(m) for n, m in means.items()}}}
    blur = over_seeds(rce, info)["open/l2_avg"]["blur"]
    assert set(blur["variants"]) == {"ego_only (last) [recipe 1 of 2: ego_only@100]",
                                     "ego_only (last) [recipe 2 of 2: ego_only@200]",
                                     "fump (last)"}
    assert blur["variants"]["ego_only (last) [recipe 2 of 2: ego_only@200]"]["values"] == [
        30.0, 32.0, 31.0]
    c = blur["compare"]
    assert c["baseline"].endswith("ego_only@200]") and c["treatment"] == "fump (last)"
    assert c["diff"] == pytest.approx(2.0 - 31.0)
    # Without the checkpoints' records (an older robustness.json) the variant alone groups.
    assert over_seeds(rce)["open/l2_avg"]["blur"]["variants"]["ego_only"]["n"] == 5
