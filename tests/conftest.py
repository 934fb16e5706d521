import sim  # noqa: F401, I001  (first: its SIMD pin, sim/__init__.py, precedes numpy)

# isort: split
import numpy as np
import pytest

from sim.roads import MapConfig, build_map


@pytest.fixture(scope="session", autouse=True)
def reference_store(tmp_path_factory):
    """The reference-run store (experiments.closedloop.cache) in a folder of this test
    session, not the working directory's runs/: the closed-loop tests read and write it as
    the commands do."""
    import os

    from experiments.closedloop.cache import ENV

    path = tmp_path_factory.mktemp("reference-store")
    old = os.environ.get(ENV)
    os.environ[ENV] = str(path)
    yield path
    if old is None:
        os.environ.pop(ENV, None)
    else:
        os.environ[ENV] = old


@pytest.fixture(scope="session")
def long_straight():
    """A long straight road for single-vehicle physics tests."""
    return build_map(MapConfig(family="straight", length=1000.0, lanes_per_direction=2))


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory):
    """Four short scenes, half train and half validation (a real generated dataset, shared
    by the training, device and guard tests)."""
    from experiments.stages.generate import GenerateConfig, generate
    from sim.scenarios import ScenarioConfig

    out = tmp_path_factory.mktemp("tiny") / "data"
    generate(GenerateConfig(scenes=4, scenes_per_shard=2, seed=2, split=(0.5, 0.5, 0.0),
                            scenario=ScenarioConfig(duration=7.0)), out, progress=False)
    return out


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
