"""The noise-injection study end to end, in miniature, and its conditions."""

import json
import math

import numpy as np
import pytest

from experiments.closed_loop import ClosedLoopConfig
from experiments.generate import GenerateConfig, generate
from experiments.robustness import NOISES, RobustnessConfig, conditions, corrupted, run_robustness
from experiments.train import TrainConfig, train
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
    cfg = RobustnessConfig(planners=("constant_velocity", ckpt), noises=("gaussian", "friction"),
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
    clean = res["closed"]["clean"]["adversarial"]["constant_velocity"]
    assert clean["n"] == 3 and 0.0 <= clean["pdms"][0] <= 1.0
    md = (tmp_path / "rob" / "robustness.md").read_text()
    assert "RCE" in md and "nan" not in md.lower() and "| friction |" in md
    stored = json.loads((tmp_path / "rob" / "robustness.json").read_text())
    assert math.isfinite(stored["closed"]["clean"]["adversarial"]["constant_velocity"]
                         ["success"][0])
    # Resuming finds every episode done and gives the same numbers.
    again = run_robustness(cfg, tmp_path / "rob", progress=False)
    assert again["closed"] == res["closed"]
    assert np.isfinite(again["rce"]["closed/pdms"]["friction"]["constant_velocity"]["mean"]) or \
        clean["pdms"][0] == 0
