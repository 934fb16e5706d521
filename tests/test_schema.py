"""Sample format v2: one schema, validated; the lane- and route-relative arrays on real
generated samples; old shards refused; models read datasets without the simulator."""

import json
import subprocess
import sys

import numpy as np
import pytest

from sim.dataset import DatasetError, DatasetReader, episode_samples
from sim.episode import run_episode
from sim.perception import SampleConfig
from sim.scenarios import ScenarioConfig, sample_scenario
from sim.schema import FORMAT_VERSION, SAMPLE, SAMPLE_KEYS, SchemaError, validate

CFG = ScenarioConfig(duration=9.0)


@pytest.fixture(scope="module")
def follow():
    """Real samples of a follow scene (a slow leader ahead of the ego on a straight road)."""
    log = run_episode(sample_scenario(CFG, 3, "follow"), CFG)
    return log, episode_samples(log, SampleConfig(), 0)


def test_real_samples_follow_the_schema(follow):
    _, smp = follow
    sizes = validate(smp, batch_dims=1)
    assert sizes == {"A": 16, "H": 5, "T": 6, "M": 64, "P": 11, "R": 64, "S": 4}
    for k in SAMPLE_KEYS:
        assert np.dtype(SAMPLE[k].dtype).kind == smp[k].dtype.kind, k


@pytest.mark.parametrize("breakage, name", [
    (lambda s: s.pop("route_ref"), "route_ref"),
    (lambda s: s.__setitem__("map_speed", s["map_speed"][..., :1]), "map_speed"),
    (lambda s: s.__setitem__("agent_lead", s["agent_lead"].astype(np.int32)), "agent_lead"),
    (lambda s: s.__setitem__("route_mask", s["route_mask"][:-1]), "route_mask"),
])
def test_validate_names_the_bad_key(follow, breakage, name):
    smp = {k: v[0].copy() for k, v in follow[1].items()}
    breakage(smp)
    with pytest.raises(SchemaError, match=name):
        validate(smp)


def test_validate_rejects_non_finite_values(follow):
    smp = {k: v[0].copy() for k, v in follow[1].items()}
    smp["agent_frenet"][0, 0] = np.nan
    with pytest.raises(SchemaError, match="agent_frenet.*non-finite"):
        validate(smp)


def test_ego_lane_offsets_and_lead_on_real_data(follow):
    log, smp = follow
    # The expert drives on its route's centreline: offsets of centimetres.
    fr = smp["agent_frenet"][:, 0]
    assert fr[:, 2].all() and np.abs(fr[:, 0]).max() < 0.3 and np.abs(fr[:, 1]).max() < 0.05
    # The lead: the nearest agent ahead in the ego's lane; on a straight road its gap is the
    # distance between the two minus half of each length.
    lead = smp["agent_lead"][:, 0]
    assert lead[:, 2].all()
    for i in range(len(lead)):
        xy = smp["agent_hist"][i, :, -1, :2]
        ahead = smp["agent_mask"][i] & (xy[:, 0] > 0) & (np.abs(xy[:, 1]) < 1.5)
        ahead[0] = False
        j = np.flatnonzero(ahead)[np.argmin(xy[ahead, 0])]
        length = smp["agent_size"][i, :, 0]
        expect = xy[j, 0] - (length[0] + length[j]) / 2
        assert abs(lead[i, 0] - expect) < 0.3, (i, lead[i], expect)
        speed = np.linalg.norm(smp["agent_hist"][i, :, -1, 4:6], axis=1)
        assert abs(lead[i, 1] - (speed[j] - speed[0])) < 0.05


def test_route_reference_starts_at_the_ego_foot_point(follow):
    _, smp = follow
    ref = smp["route_ref"]
    d = smp["agent_frenet"][:, 0, 0]
    # The first point is the ego's projection: straight to its left/right by its offset.
    assert np.allclose(ref[:, 0, 0], 0.0, atol=0.05)
    assert np.allclose(ref[:, 0, 1], -d, atol=0.02)
    step = np.linalg.norm(np.diff(ref[:, :, :2], axis=1), axis=2)
    assert np.allclose(step, 1.5, atol=0.02)
    assert (smp["route_speed"] > 0).all() and (smp["map_route"] == 1).any(axis=1).all()


def test_old_format_is_refused_with_a_clear_error(tmp_path):
    (tmp_path / "manifest.json").write_text(json.dumps({"format_version": 1, "shards": []}))
    with pytest.raises(DatasetError, match=rf"format version 1, this code reads "
                                           rf"{FORMAT_VERSION}; regenerate"):
        DatasetReader(tmp_path)


def test_models_read_samples_without_the_simulator():
    code = ("import sys, models.data, models.fump; "
            "bad = [m for m in ('mujoco', 'sim.world', 'sim.perception', 'sim.roads') "
            "if m in sys.modules]; print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
