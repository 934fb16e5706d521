"""fump train: on generated data, deterministic, exactly resumable, safe checkpoints; the
open-loop metrics on hand-built cases."""

import csv
import math
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch

from experiments.cli import main
from experiments.kit.config import save_toml
from experiments.stages.generate import GenerateConfig, generate
from experiments.stages.open_metrics import motion_metrics, plan_l2
from experiments.stages.train import TrainConfig, _train, batch_indices, lr_at, train
from models.checkpoint import load_model
from models.fump import ModelConfig
from models.parallel import BatchGenerator, rand
from sim.scenarios import ScenarioConfig


def tiny_cfg(data, **kw):
    model = ModelConfig(variant=kw.pop("variant", "fump"), d_model=16, heads=2,
                        memory_capacity=50)
    return TrainConfig(data=str(data), steps=8, batch_size=4, warmup=2, log_every=2,
                       val_every=4, model=model, **kw)


def read_csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_resume_continues_exactly(tiny_data, tmp_path):
    cfg = tiny_cfg(tiny_data)
    full = train(cfg, tmp_path / "full", progress=False)
    assert full["finished"]
    part = tmp_path / "part"
    first = train(cfg, part, progress=False, stop_after=6)  # interrupted after step 6
    assert not first["finished"]
    second = train(cfg, part, progress=False)  # resumes from the step-4 checkpoint
    assert second["finished"]
    assert read_csv(tmp_path / "full" / "metrics.csv") == read_csv(part / "metrics.csv")
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(part / "last.pt", weights_only=True)
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert int(a["model"]["memory.size"]) > 0  # the memory queue is in the checkpoint
    rows = read_csv(part / "metrics.csv")
    assert [int(r["step"]) for r in rows] == [2, 4, 6, 8]
    assert all(r["val/l2_avg"] for r in rows if int(r["step"]) % 4 == 0)
    for name in ("config.toml", "loss_curve.png", "summary.json", "best.pt"):
        assert (part / name).is_file(), name


def test_checkpoint_rebuilds_the_model(tiny_data, tmp_path):
    cfg = tiny_cfg(tiny_data, variant="ump")
    train(cfg, tmp_path / "run", progress=False)
    model = load_model(tmp_path / "run" / "last.pt")
    assert model.cfg.variant == "ump" and model.cfg.d_model == 16
    assert not model.training


def test_resume_with_another_config_is_refused(tiny_data, tmp_path):
    train(tiny_cfg(tiny_data), tmp_path / "run", progress=False, stop_after=4)
    with pytest.raises(ValueError, match="another config"):
        train(replace(tiny_cfg(tiny_data), lr=0.5), tmp_path / "run", progress=False)


def test_training_reduces_the_loss(tiny_data, tmp_path):
    cfg = replace(tiny_cfg(tiny_data, variant="ego_only"), steps=40, val_every=20, lr=3e-3)
    train(cfg, tmp_path / "run", progress=False)
    rows = read_csv(tmp_path / "run" / "metrics.csv")
    assert float(rows[-1]["train/loss"]) < 0.5 * float(rows[0]["train/loss"])


def test_two_ddp_processes_continue_a_run_as_one_process_would(tiny_data, tmp_path):
    """torchrun, 2 CPU processes (gloo), global batch 4 = 2 x 2: resuming a one-process
    run's step-4 checkpoint, steps 5-8 (memory queue filling, perturbation, state mask)
    give one process's loss curve, validation and weights up to float rounding."""
    cfg = tiny_cfg(tiny_data)
    train(cfg, tmp_path / "one", progress=False)
    two = tmp_path / "two"
    train(cfg, two, progress=False, stop_after=4)
    save_toml(tmp_path / "cfg.toml", cfg)
    run = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
         "-m", "experiments.cli", "train", "--config", str(tmp_path / "cfg.toml"), "--out",
         str(two), "--quiet"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    a, b = read_csv(tmp_path / "one" / "metrics.csv"), read_csv(two / "metrics.csv")
    assert [r["step"] for r in a] == [r["step"] for r in b] == ["2", "4", "6", "8"]
    for ra, rb in zip(a, b, strict=True):
        for k, v in ra.items():
            if v and k != "step":
                assert float(rb[k]) == pytest.approx(float(v), rel=1e-5, abs=1e-6), (ra["step"], k)
    wa = torch.load(tmp_path / "one" / "last.pt", weights_only=True)["model"]
    wb = torch.load(two / "last.pt", weights_only=True)["model"]
    assert int(wa["memory.size"]) == int(wb["memory.size"]) > 0
    # Biases that shift a softmax's logits (attention keys, the folded relative encoding,
    # the mode-score head) have an exact gradient of 0: Adam turns its rounding noise into
    # lr-sized steps, so they are held to the Adam bound (lr per step), the rest to 5e-5.
    shift = ("wk.bias", "rel.3.bias", "score.3.bias")
    for k, v in wa.items():
        tol = 4 * cfg.lr if k.endswith(shift) else 5e-5
        assert torch.allclose(v.double(), wb[k].double(), atol=tol), k
    assert '"processes": 2' in (two / "summary.json").read_text()


def test_a_split_batch_draws_each_sample_the_numbers_of_the_whole_batch():
    full = rand(torch.Generator().manual_seed(3), 6, 2)
    halves = [rand(BatchGenerator(torch.Generator().manual_seed(3), 6, start), 3, 2)
              for start in (0, 3)]
    assert torch.equal(torch.cat(halves), full)
    with pytest.raises(ValueError, match="rows 4:7"):
        rand(BatchGenerator(torch.Generator(), 6, 4), 3)


def test_ddp_batch_must_split_evenly(tiny_data, tmp_path):
    with pytest.raises(ValueError, match="batch_size .4. must be a multiple of the number of "
                                         "processes .3."):
        _train(tiny_cfg(tiny_data), tmp_path / "x", False, None, None, rank=0, size=3)
    assert not (tmp_path / "x").exists()


def test_batches_cover_each_epoch_once():
    idx = torch.cat([batch_indices(10, 4, 0, s) for s in range(5)])  # 20 draws = 2 epochs
    assert sorted(idx[:10].tolist()) == list(range(10))
    assert sorted(idx[10:].tolist()) == list(range(10))
    assert torch.equal(batch_indices(10, 4, 0, 3), batch_indices(10, 4, 0, 3))


def test_schedule_warms_up_then_decays_to_zero():
    cfg = TrainConfig(steps=100, warmup=10, lr=1e-3)
    assert lr_at(cfg, 0) == pytest.approx(1e-4)
    assert lr_at(cfg, 9) == pytest.approx(1e-3)
    assert lr_at(cfg, 55) == pytest.approx(5e-4)
    assert lr_at(cfg, 100) == pytest.approx(0.0, abs=1e-12)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="val_every"):
        TrainConfig(val_every=30, log_every=25)
    with pytest.raises(ValueError, match="steps"):
        TrainConfig(steps=0)


def test_cli_train_smoke(tiny_data, tmp_path, capsys):
    rc = main(["train", "--variant", "ad_mlp", "--data", str(tiny_data), "--steps", "4",
               "--set", "log_every=2", "--set", "val_every=4", "--set", "batch_size=4",
               "--out", str(tmp_path / "cli"), "--quiet"])
    assert rc == 0
    assert "ad_mlp" in capsys.readouterr().out
    assert main(["train", "--variant", "nope", "--data", str(tiny_data), "--quiet",
                 "--out", str(tmp_path / "bad")]) == 2


# -- open-loop metrics on hand-built cases -----------------------------------------------------


def test_plan_l2_is_the_mean_of_steps_up_to_t():
    gt = np.zeros((2, 6, 2))
    plan = np.zeros((2, 6, 2))
    plan[:, :, 1] = np.arange(1, 7)  # error k at step k
    valid = np.ones((2, 6), bool)
    valid[1, 5] = False  # incomplete future: skipped
    r = plan_l2(plan, gt, valid)
    assert r["n"] == 1 and r["skipped"] == 1
    assert r["l2_1s"] == pytest.approx(1.5)
    assert r["l2_2s"] == pytest.approx(2.5)
    assert r["l2_3s"] == pytest.approx(3.5)
    assert r["l2_avg"] == pytest.approx(2.5)
    assert r["l2_at_3s"] == pytest.approx(6.0)


def test_motion_metrics_on_hand_built_modes():
    gt = np.zeros((1, 6, 2))
    modes = np.zeros((1, 2, 6, 2))
    modes[0, 0, :, 0] = 1.0  # 1 m off everywhere
    modes[0, 1, :, 0] = np.linspace(0, 3, 6)  # 0 .. 3 m off, FDE 3
    r = motion_metrics(modes, gt, np.ones((1, 6), bool))
    assert r["min_ade"] == pytest.approx(1.0)
    assert r["min_fde"] == pytest.approx(1.0)
    assert r["miss_rate"] == 0.0
    assert math.isclose(motion_metrics(modes[:, 1:], gt, np.ones((1, 6), bool))["miss_rate"], 1.0)


def test_closed_loop_selection_keeps_the_best_closed_loop_checkpoint(tiny_data, tmp_path):
    """best.pt follows the selection score (a hand-made sequence here), not validation L2;
    best_l2.pt keeps the L2 choice; the scores are logged beside the losses."""
    scores = iter([0.3, 0.8, 0.5, 0.6])
    seen = []

    def selector(model):
        seen.append(model.training)
        return {"pdms": next(scores), "dac": 1.0, "success": 0.5}

    cfg = replace(tiny_cfg(tiny_data, variant="ego_only", select_every=4), steps=16)
    summary = train(cfg, tmp_path, progress=False, selector=selector)
    rows = read_csv(tmp_path / "metrics.csv")
    picked = [float(r["select/pdms"]) for r in rows if r["select/pdms"]]
    assert picked == [0.3, 0.8, 0.5, 0.6]
    best = torch.load(tmp_path / "best.pt", weights_only=True)
    assert best["step"] == 8 and best["best_cl"] == 0.8
    assert (tmp_path / "best_l2.pt").is_file() and summary["best_select_pdms"] == 0.8
    with pytest.raises(ValueError, match="select_every"):
        tiny_cfg(tiny_data, select_every=3)


def test_closed_loop_selector_drives_training_scenes(tiny_data):
    """The real selector: scenes of the dataset's training split, one per family."""
    import json

    from experiments.stages.selection import ClosedLoopSelector
    from models.fump import FUMP
    from sim.scenarios import sample_scenario, scene_seed

    sel = ClosedLoopSelector(tiny_data, n=1)
    man = json.loads((tiny_data / "manifest.json").read_text())
    train_seeds = {scene_seed(man["generator"]["seed"], i) for i in man["splits"]["train"]}
    assert {s.seed for s in sel.scenes} <= train_seeds
    assert sample_scenario(sel.cl.scenario, sel.scenes[0].seed).family == sel.scenes[0].family
    res = sel(FUMP(ModelConfig(variant="ego_only", d_model=16, heads=2)).train())
    assert set(res) == {"pdms", "dac", "success"} and 0.0 <= res["pdms"] <= 1.0


def test_train_scenes_keeps_the_first_scenes_of_the_train_split(tmp_path):
    from experiments.stages.train import Split
    from sim.dataset import DatasetReader

    data = tmp_path / "data"
    generate(GenerateConfig(scenes=3, scenes_per_shard=3, seed=4, split=(1.0, 0.0, 0.0),
                            scenario=ScenarioConfig(duration=6.0)), data, progress=False)
    meta = DatasetReader(data, "train").arrays(("scene",))["scene"]
    ids = np.unique(meta)
    whole, first = Split(data, "train"), Split(data, "train", scenes=2)
    assert whole.scenes == len(ids) == 3 and first.scenes == 2
    assert first.n == int(np.isin(meta, ids[:2]).sum()) < whole.n
    with pytest.raises(ValueError, match="train_scenes"):
        Split(data, "train", scenes=4)
    with pytest.raises(ValueError, match="train_scenes"):
        TrainConfig(train_scenes=-1)


def test_recipe_ignores_fields_at_their_default(tiny_data, tmp_path):
    # A checkpoint written before a TrainConfig field existed has the same recipe as one
    # with that field at its default; a non-default value is another recipe.
    from experiments.stages.recipes import recipe_identity
    from planners.learned import LearnedPlanner

    a = train(replace(tiny_cfg(tiny_data), steps=2, val_every=2), tmp_path / "a",
              progress=False)
    b = train(replace(tiny_cfg(tiny_data), steps=2, val_every=2, train_scenes=1),
              tmp_path / "b", progress=False)
    assert a["train_scenes"] >= 1 and b["train_scenes"] == 1
    ck = torch.load(tmp_path / "a" / "last.pt", weights_only=True)
    old = dict(ck["train_config"])
    old.pop("train_scenes")
    ck["train_config"] = old
    torch.save(ck, tmp_path / "old.pt")
    def recipe(path):
        return recipe_identity(LearnedPlanner(str(path)).train_config)[0]

    ra = recipe(tmp_path / "a" / "last.pt")
    assert recipe(tmp_path / "old.pt") == ra
    assert recipe(tmp_path / "b" / "last.pt") != ra
    # Extra data sets make another recipe (more training scenes) -- unless the run is a
    # fine-tune (init), whose start checkpoint and collected data differ from seed to seed;
    # fine-tunes are not seeds of the run from scratch.
    recipes = []
    for extra, init in (((), ""), (("more",), ""), (("more",), "p0.pt"), (("other",), "p1.pt")):
        tc = dict(ck["train_config"], extra_data=list(extra), init=init)
        torch.save(dict(ck, train_config=tc), tmp_path / "x.pt")
        recipes.append(recipe(tmp_path / "x.pt"))
    assert recipes[0] == ra and recipes[1] != ra and recipes[2] == recipes[3]
    assert recipes[2] not in (ra, recipes[1])
    # ... and such a run resumes: the missing field is read at its default.
    import shutil

    shutil.copytree(tmp_path / "a", tmp_path / "c")
    torch.save(ck, tmp_path / "c" / "last.pt")
    again = train(replace(tiny_cfg(tiny_data), steps=2, val_every=2), tmp_path / "c",
                  progress=False)
    assert again["steps_done"] == 2


def test_resume_check_fills_fields_added_since_and_names_the_differing_ones():
    from experiments.kit.config import check_resume, default_dict
    from experiments.stages.eval_closed import EvalClosedConfig
    from experiments.studies.dagger import DaggerConfig

    d = default_dict(EvalClosedConfig)
    old = {k: v for k, v in d.items() if k != "closed_loop"} | {
        "closed_loop": {k: v for k, v in d["closed_loop"].items() if k != "ego_vehicle"}}
    check_resume(old, d, "run", defaults=d)  # a field added since: read at its default
    with pytest.raises(ValueError, match="another config"):
        check_resume(old, d, "run")  # without the defaults it differs
    changed = dict(d, episodes=d["episodes"] + 1)
    with pytest.raises(ValueError, match=r"\['episodes'\]"):
        check_resume(old, changed, "run", defaults=d)
    check_resume(dict(d, planners=["x"]), d, "run", ignore=("planners",))
    assert "checkpoint" in default_dict(DaggerConfig)  # no instance (it needs a checkpoint)


def test_ctrl_c_saves_the_steps_done_and_a_rerun_resumes_exactly(tiny_data, tmp_path,
                                                                  monkeypatch, capsys):
    """Defect 4: Ctrl-C (SIGINT) at step 3, before any checkpoint step, stops after that
    step and saves last.pt at step 3; the rerun says where it resumes and ends with the
    uninterrupted run's weights and loss curve; a third run says it has finished."""
    import signal

    import experiments.stages.train as tr

    cfg = tiny_cfg(tiny_data)
    train(cfg, tmp_path / "full", progress=False)
    lr_at = tr.lr_at

    def ctrl_c_at_step_2(c, step):
        if step == 2:  # during the third step
            signal.raise_signal(signal.SIGINT)
        return lr_at(c, step)

    monkeypatch.setattr(tr, "lr_at", ctrl_c_at_step_2)
    part = tmp_path / "part"
    handler = signal.getsignal(signal.SIGINT)  # pytest-xdist's workers ignore SIGINT
    with pytest.raises(KeyboardInterrupt):
        train(cfg, part, progress=False)
    assert "saved last.pt at step 3" in capsys.readouterr().err
    assert torch.load(part / "last.pt", weights_only=True)["step"] == 3
    assert signal.getsignal(signal.SIGINT) == handler  # restored
    monkeypatch.setattr(tr, "lr_at", lr_at)
    assert train(cfg, part, progress=False)["finished"]
    assert "resuming from step 3 of 8" in capsys.readouterr().err
    assert read_csv(tmp_path / "full" / "metrics.csv") == read_csv(part / "metrics.csv")
    a = torch.load(tmp_path / "full" / "last.pt", weights_only=True)
    b = torch.load(part / "last.pt", weights_only=True)
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    train(cfg, part, progress=False)
    assert "already finished" in capsys.readouterr().err


def test_a_run_records_its_commit_and_versions_and_its_config_loads_back(tiny_data, tmp_path):
    """Defect 5: config.toml is headed by the commit and package versions (mujoco's changes
    results) and loads back as the run's config; the CLI writes provenance.json beside it."""
    import json

    from experiments.cli import main
    from experiments.kit.config import load_config, provenance

    out = tmp_path / "run"
    assert main(["train", "--quiet", "--data", str(tiny_data), "--variant", "ego_only",
                 "--steps", "2", "--set", "batch_size=4", "--set", "log_every=1",
                 "--set", "val_every=2", "--set", "model.d_model=16", "--set", "model.heads=2",
                 "--out", str(out)]) == 0
    text = (out / "config.toml").read_text()
    p = provenance()
    assert p["versions"]["mujoco"] and p["versions"]["torch"]
    assert f"mujoco {p['versions']['mujoco']}" in text and "written at commit" in text
    cfg = load_config(TrainConfig, out / "config.toml")
    assert cfg.steps == 2 and cfg.model.variant == "ego_only"
    assert json.loads((out / "provenance.json").read_text()) == json.loads(json.dumps(p))
    if p["commit"] is not None:
        assert len(p["commit"]) == 40
