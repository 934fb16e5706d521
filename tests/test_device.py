"""--device: CPU runs go through the device code; a missing GPU is a one-line error; a
checkpoint stores CPU tensors and loads on the CPU with the same outputs; the GPU
benchmark runs (on the CPU here)."""

import numpy as np
import pytest
import torch

from experiments.bench.gpu import bench_gpu, markdown
from experiments.cli import main
from experiments.stages.eval_closed import EvalClosedConfig
from experiments.stages.train import TrainConfig, train
from models.checkpoint import load_checkpoint
from models.device import resolve_device
from models.fump import ModelConfig
from planners.learned import LearnedPlanner
from sim.dataset import SAMPLE_KEYS, DatasetReader

NO_GPU = not torch.cuda.is_available()


def test_device_names_are_checked_and_auto_falls_back_to_the_cpu():
    with pytest.raises(ValueError, match="device must be one of"):
        resolve_device("tpu")
    with pytest.raises(ValueError, match="TrainConfig.device"):
        TrainConfig(device="gpu")
    with pytest.raises(ValueError, match="EvalClosedConfig.device"):
        EvalClosedConfig(device="gpu")
    if NO_GPU:
        assert resolve_device("auto") == torch.device("cpu")


@pytest.mark.skipif(not NO_GPU, reason="a GPU is visible")
def test_cuda_without_a_gpu_is_a_one_line_error(tiny_data, tmp_path, capsys):
    code = main(["train", "--data", str(tiny_data), "--steps", "2", "--device", "cuda",
                 "--out", str(tmp_path / "run"), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1, err
    assert "no CUDA GPU is visible" in err and "--device cpu" in err
    assert not (tmp_path / "run" / "last.pt").exists()


def test_a_checkpoint_holds_cpu_tensors_and_loads_with_the_same_outputs(tiny_data, tmp_path):
    cfg = TrainConfig(data=str(tiny_data), steps=4, batch_size=4, warmup=1, log_every=2,
                      val_every=2, device="cpu",
                      model=ModelConfig(variant="fump", d_model=16, heads=2,
                                        memory_capacity=50))
    summary = train(cfg, tmp_path / "run", progress=False)
    assert summary["device"] == "cpu"
    ck = torch.load(tmp_path / "run" / "last.pt", map_location="cpu", weights_only=True)

    def tensors(x):
        if isinstance(x, torch.Tensor):
            yield x
        elif isinstance(x, dict):
            for v in x.values():
                yield from tensors(v)
        elif isinstance(x, (list, tuple)):
            for v in x:
                yield from tensors(v)

    assert all(t.device.type == "cpu" for t in tensors({k: ck[k] for k in ("model",
                                                                              "optimizer")}))
    model, _ = load_checkpoint(tmp_path / "run" / "last.pt", map_location="cpu")
    samples = DatasetReader(tiny_data, "val").arrays(SAMPLE_KEYS)
    samples = {k: np.asarray(v)[:3] for k, v in samples.items()}
    a = LearnedPlanner(tmp_path / "run" / "last.pt", device="cpu").outputs(samples)
    b = LearnedPlanner(model).outputs(samples)  # a model object stays on its device
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    # A rerun on the same folder with device auto is another config only by name: refused
    # like any other change (the device is part of the recipe).
    with pytest.raises(ValueError, match="device"):
        train(TrainConfig(**{**cfg.__dict__, "device": "auto"}), tmp_path / "run",
              progress=False)


def test_gpu_benchmark_runs_on_the_cpu():
    res = bench_gpu("cpu", scenes=2, duration=8.0, train_steps=1, calls=2)
    assert res["devices"] == ["cpu"] and not res["gpu"]
    rows = {r["variant"]: r for r in res["rows"]}
    assert set(rows) == {"ego_only", "fump"}
    for r in rows.values():
        assert r["train_sps_32"] > 0 and 0 < r["latency_ms_1"] < r["latency_ms_64"]
    assert rows["fump"]["real_time_factor"] > 0 and 0 < rows["fump"]["planner_share"] < 1
    md = markdown(res)
    assert "no GPU visible" in md and "| cpu | fump |" in md


def test_batching_benchmark_measures_the_batch_difference():
    """fump bench batching's first part on two real closed-loop samples: the rows are there
    and the difference is small (torch's CPU kernels are not batch-invariant, so it need not
    be zero, but it is far below a millimetre)."""
    from experiments.bench.batching import batch_invariance

    (row,) = batch_invariance(batch=2, variants=("ego_only",))
    assert row["variant"] == "ego_only" and row["ms_per_sample_1"] > 0
    assert 0 <= row["max_abs_diff"]["plan"] < 1e-4


def test_time_to_driver_projects_each_shipped_recipe():
    """bench model's time to a driver: each recipe's parts from costs measured here with its
    own model (v2 and v3 share one, v4's is smaller, v5 adds the drivable-area loss); v3 (a
    third of the steps, no selection rounds) comes out faster than v2."""
    from experiments.bench.models import time_to_driver, time_to_driver_markdown

    res = time_to_driver(variants=("ego_only",), steps=1)
    rows = {r["recipe"]: r for r in res["rows"]}
    assert set(rows) == {"train-v2", "train-v3", "train-v4", "train-v5"}
    assert [rows[f"train-v{i}"]["model"] for i in (2, 3, 4, 5)] == [0, 0, 1, 2]
    assert rows["train-v3"]["step_s"] == rows["train-v2"]["step_s"]
    assert rows["train-v2"]["select_rounds"] == 6 and rows["train-v3"]["select_rounds"] == 0
    assert rows["train-v3"]["parts_s"]["selection"] == 0.0
    assert all(v > 0 for v in rows["train-v2"]["parts_s"].values())
    assert rows["train-v3"]["speedup_vs_train-v2"] > 2.5
    assert "| train-v3 | ego_only | 1000 × 32 | 0 |" in time_to_driver_markdown(res)
