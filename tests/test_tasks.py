"""The task runner: local and Ray backends give the same results; a killed Ray worker's task
is retried; a task that raises stops the run naming it, keeping what finished."""

import hashlib
import os
from pathlib import Path

import pytest

from experiments.closedloop.tasks import TaskError, run_tasks
from experiments.stages.generate import GenerateConfig, generate
from sim.scenarios import ScenarioConfig


def _square(x):
    return x * x


def _fail_on_three(x):
    if x == 3:
        raise ValueError("three is bad")
    return x


def _die_once(args):
    """Kills its own worker process the first time (a marker file remembers), then works."""
    marker, x = args
    if not Path(marker).exists():
        Path(marker).write_text("died")
        os._exit(1)
    return x + 100


def _digest(folder: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.glob("*.npz"))}


def test_local_backend_results_and_errors():
    assert sorted(run_tasks(_square, range(5), workers=1)) == [0, 1, 4, 9, 16]
    assert sorted(run_tasks(_square, range(5), workers=2)) == [0, 1, 4, 9, 16]
    for workers in (1, 2):
        with pytest.raises(TaskError, match="task #3 failed: ValueError: three is bad"):
            list(run_tasks(_fail_on_three, range(5), workers=workers,
                           describe=lambda t: f"#{t}"))
    with pytest.raises(ValueError, match="backend"):
        list(run_tasks(_square, [1], backend="slurm"))


@pytest.fixture(scope="module")
def ray_cluster():
    ray = pytest.importorskip("ray")
    # The workers import this test module by name, as pytest does (tests/ on their path).
    here = Path(__file__).parent
    path = os.pathsep.join([str(here), str(here.parent), os.environ.get("PYTHONPATH", "")])
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False,
             runtime_env={"env_vars": {"PYTHONPATH": path}})
    yield ray
    ray.shutdown()


def test_ray_backend_matches_local_and_retries_a_killed_worker(ray_cluster, tmp_path):
    assert sorted(run_tasks(_square, range(6), workers=2, backend="ray")) == [
        0, 1, 4, 9, 16, 25]
    with pytest.raises(TaskError, match="task #3 failed: ValueError: three is bad"):
        list(run_tasks(_fail_on_three, range(5), workers=2, backend="ray",
                       describe=lambda t: f"#{t}"))
    # A worker process that dies mid-task: Ray replaces it and retries the task.
    marker = tmp_path / "died"
    assert sorted(run_tasks(_die_once, [(str(marker), 1), (str(marker), 2)], workers=2,
                            backend="ray")) == [101, 102]
    assert marker.read_text() == "died"


def test_generation_is_byte_identical_on_ray_and_resumes(ray_cluster, tmp_path):
    cfg = GenerateConfig(scenes=2, scenes_per_shard=1, seed=3,
                         scenario=ScenarioConfig(duration=6.0))
    generate(cfg, tmp_path / "local", workers=1, progress=False)
    generate(cfg, tmp_path / "ray", workers=2, progress=False, backend="ray")
    assert _digest(tmp_path / "local") == _digest(tmp_path / "ray") and len(
        _digest(tmp_path / "ray")) == 2
    # Resume on Ray: only the missing shard is built again, the same bytes; the shard that
    # was there is not rewritten (its file time is unchanged).
    kept = tmp_path / "ray" / "shard-00000.npz"
    before = kept.stat().st_mtime_ns
    (tmp_path / "ray" / "shard-00001.npz").unlink()
    (tmp_path / "ray" / "shard-00001.json").unlink()
    generate(cfg, tmp_path / "ray", workers=2, progress=False, backend="ray")
    assert _digest(tmp_path / "local") == _digest(tmp_path / "ray")
    assert kept.stat().st_mtime_ns == before
    assert (tmp_path / "ray" / "shard-00001.npz").stat().st_mtime_ns > before
