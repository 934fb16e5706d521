"""DAgger: closed-loop samples labelled by the privileged expert, aggregated fine-tuning."""

import dataclasses
import json

import numpy as np
import pytest
import torch

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.stages.train import init_weights
from experiments.studies.dagger import DaggerConfig, collect_scene, round_scenes, run_dagger
from models.fump import FUMP, ModelConfig
from planners.base import ConstantVelocity
from sim.dataset import DatasetError, DatasetReader, episode_samples
from sim.episode import run_episode
from sim.scenarios import ScenarioConfig, sample_scenario

SHORT = ClosedLoopConfig(scenario=ScenarioConfig(duration=8.0), goal_time=6.0)


@pytest.fixture(scope="module")
def cruise():
    scn = sample_scenario(SHORT.scenario, 4, "cruise")
    return scn, episode_samples(run_episode(scn, SHORT.scenario), SHORT.sample, 0)


def test_labels_are_the_experts_plan_from_the_policys_states(cruise):
    scn, logged = cruise
    smp, rec = collect_scene(scn, ConstantVelocity(), SHORT, 0, 0.0, np.random.default_rng(0))
    # Every replanning instant of the sample window (2 s .. 5 s at 2 Hz) is a sample, with
    # the expert's plan as the ego's (valid) future.
    assert list(smp["frame"]) == [20, 25, 30, 35, 40, 45, 50] == list(logged["frame"])
    assert rec["samples"] == 7 and rec["expert_steps"] == 0 and rec["policy_steps"] == 12
    assert smp["agent_fut_valid"][:, 0].all()
    # At the hand-over the closed loop is the logged episode: same observation, and the
    # expert's plan (a kinematic rollout) is close to what the expert then did on MuJoCo.
    for k in ("agent_hist", "map_polylines", "ego_state", "command"):
        assert np.array_equal(smp[k][0], logged[k][0]), k
    assert np.abs(smp["agent_fut"][0, 0, :, :2] - logged["agent_fut"][0, 0, :, :2]).max() < 0.5
    # Later, the observations are the policy's own states (constant velocity drifts off the
    # expert's path), not the expert's.
    assert not np.allclose(smp["agent_hist"][-1, 0], logged["agent_hist"][-1, 0], atol=0.05)


def test_beta_one_executes_the_expert(cruise):
    scn, _ = cruise
    _, rec = collect_scene(scn, ConstantVelocity(), SHORT, 0, 1.0, np.random.default_rng(0))
    assert rec["expert_steps"] == 12 and rec["policy_steps"] == 0
    assert rec["scores"]["nc"] == 1.0 and rec["scores"]["dac"] == 1.0


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory):
    """A 4-scene, 8 s dataset and an ego_only checkpoint trained on it for 4 steps."""
    from experiments.cli import main

    root = tmp_path_factory.mktemp("dagger")
    data = root / "data"
    assert main(["generate", "--quiet", "--out", str(data), "--set", "scenes=4",
                 "--set", "scenes_per_shard=2", "--set", "split=[0.75, 0.25, 0.0]",
                 "--set", "scenario.duration=8.0"]) == 0
    assert main(["train", "--quiet", "--variant", "ego_only", "--data", str(data),
                 "--steps", "4", "--out", str(root / "bc"), "--set", "batch_size=4",
                 "--set", "log_every=2", "--set", "val_every=4"]) == 0
    return root, data, root / "bc" / "best.pt"


def test_dagger_rounds_aggregate_fine_tune_and_resume(tiny_run):
    root, data, ck = tiny_run
    cfg = DaggerConfig(data=str(data), checkpoint=str(ck), rounds=2, scenes=2, steps=2,
                       lr=1e-9, warmup=0, scenes_per_shard=1)
    out = root / "run"
    res = run_dagger(cfg, out, progress=False)
    base = len(DatasetReader(data, "train"))
    n = [len(DatasetReader(out / f"round-{r}" / "data", "train")) for r in range(2)]
    assert all(k > 0 for k in n)
    # Round r trains on the expert data plus every closed-loop dataset so far.
    assert [r["train_samples"] for r in res["rounds"]] == [base + n[0], base + n[0] + n[1]]
    assert res["rounds"][1]["policy"] == str(out / "round-0" / "train" / "last.pt")
    assert res["final_policy"] == str(out / "round-1" / "train" / "last.pt")
    # Fine-tuning starts from the policy's weights (lr ~ 0: they barely move).
    start = torch.load(ck, weights_only=True)["model"]
    tuned = torch.load(out / "round-0" / "train" / "last.pt", weights_only=True)["model"]
    assert all(torch.allclose(start[k].float(), tuned[k].float(), atol=1e-5) for k in start)
    for name in ("dagger.json", "dagger.md", "dagger.png"):
        assert (out / name).stat().st_size > 0
    assert "| 1 |" in (out / "dagger.md").read_text()
    man = json.loads((out / "round-0" / "data" / "manifest.json").read_text())
    assert man["splits"]["val"] == [] and len(man["episodes"]) == 2
    with pytest.raises(DatasetError, match="no scene logs"):  # samples only, said clearly
        DatasetReader(out / "round-0" / "data").scenes()
    # Resume: nothing is recomputed; another config is refused.
    shard = out / "round-0" / "data" / "shard-00000.npz"
    stamp = shard.stat().st_mtime_ns
    assert run_dagger(cfg, out, progress=False)["rounds"] == res["rounds"]
    assert shard.stat().st_mtime_ns == stamp
    with pytest.raises(ValueError, match=r"another config \(fields \['beta'\]"):
        run_dagger(dataclasses.replace(cfg, beta=0.5), out, progress=False)
    # More rounds extend the run.
    more = run_dagger(dataclasses.replace(cfg, rounds=3), out, progress=False)
    assert more["rounds"][:2] == res["rounds"] and len(more["rounds"]) == 3
    assert shard.stat().st_mtime_ns == stamp


def test_round_scenes_are_fresh_draws(tiny_run):
    _, data, ck = tiny_run
    man = DatasetReader(data).manifest
    cfg = DaggerConfig(data=str(data), checkpoint=str(ck), scenes=2)
    idx, seeds = round_scenes(cfg, man, 0)
    assert set(idx) <= set(man["splits"]["train"])
    assert seeds == [man["scene_seeds"][i] for i in idx]
    new = dataclasses.replace(cfg, scenes_from="new")
    a, b = round_scenes(new, man, 0)[1], round_scenes(new, man, 1)[1]
    assert len(set(a) | set(b)) == 4 and not set(a) & set(man["scene_seeds"])
    assert round_scenes(new, man, 0)[1] == a  # seeded


def test_bad_input(tmp_path, tiny_run):
    _, _, ck = tiny_run
    with pytest.raises(ValueError, match="checkpoint is empty"):
        DaggerConfig()
    with pytest.raises(ValueError, match="beta"):
        DaggerConfig(checkpoint="x.pt", beta=1.5)
    with pytest.raises(ValueError, match="scenes_from"):
        DaggerConfig(checkpoint="x.pt", scenes_from="somewhere")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        run_dagger(DaggerConfig(checkpoint=str(tmp_path / "nope.pt")), tmp_path / "o",
                   progress=False)
    other = FUMP(ModelConfig(variant="ego_only", d_model=32))
    with pytest.raises(ValueError, match="d_model"):
        init_weights(other, ck)
