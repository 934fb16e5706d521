import numpy as np
import pytest

from sim.roads import MapConfig, build_map


@pytest.fixture(scope="session")
def long_straight():
    """A long straight road for single-vehicle physics tests."""
    return build_map(MapConfig(family="straight", length=1000.0, lanes_per_direction=2))


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
