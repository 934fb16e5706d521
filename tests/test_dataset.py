"""Samples, shards, manifest, reader, torch Dataset: format, determinism, resume, bad files."""

import json
import math
import shutil
from dataclasses import replace

import numpy as np
import pytest
import torch

from experiments.stages.generate import GenerateConfig, generate
from models.data import DemoDataset, collate
from sim.dataset import FORMAT_VERSION, DatasetError, DatasetReader, demonstration_counts
from sim.episode import run_episode
from sim.geometry import wrap_angle
from sim.perception import History, NoiseConfig, SampleConfig, build_sample
from sim.scenarios import ScenarioConfig, graph_for, sample_scenario

SHORT = GenerateConfig(scenes=3, scenes_per_shard=1, seed=5,
                       scenario=ScenarioConfig(duration=8.0))


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds") / "short"
    generate(SHORT, out, progress=False)
    return out


@pytest.fixture(scope="module")
def default_mix(tmp_path_factory):
    """Six full-length scenes of the default mix."""
    out = tmp_path_factory.mktemp("ds") / "mix"
    generate(GenerateConfig(scenes=6, scenes_per_shard=3, seed=0), out, progress=False)
    return out


def _checksums(root):
    return [s["sha256"] for s in json.loads((root / "manifest.json").read_text())["shards"]]


def test_samples_are_in_the_ego_frame(default_mix):
    r = DatasetReader(default_mix)
    cfg = SampleConfig()
    for i in range(0, len(r), 7):
        s = r[i]
        ego_now = s["agent_hist"][0, -1]
        assert np.allclose(ego_now[:4], [0, 0, 1, 0], atol=1e-5) and ego_now[6] == 1
        assert s["agent_mask"][0] and s["agent_id"][0] == 0
        n = s["agent_mask"].sum()
        assert not s["agent_mask"][n:].any() and (s["agent_id"][n:] == -1).all()
        assert np.allclose(np.hypot(*s["agent_hist"][:n, -1, 2:4].T), 1, atol=1e-5)
        assert np.all(np.hypot(*s["agent_hist"][:n, -1, :2].T) <= cfg.agent_radius + 1e-3)
        pts = s["map_polylines"][s["map_mask"]]
        assert len(pts) and np.allclose(np.hypot(pts[:, 2], pts[:, 3]), 1, atol=1e-4)
        assert s["ego_state"][0] == pytest.approx(s["agent_state"][0, 0])
        assert s["command"] in (0, 1, 2)
        assert s["agent_fut_valid"][:n].all()
        # The ego's first future point is about 0.5 s of driving ahead.
        v = float(s["ego_state"][0])
        assert abs(s["agent_fut"][0, 0, 0] - 0.5 * v) < 0.5 * 4.0 * 0.5 + 0.2


def test_other_vehicle_demonstrations_outnumber_ego_ones(default_mix):
    c = demonstration_counts(DatasetReader(default_mix))
    assert c["d_ego"] == c["samples"] > 0
    assert c["d_agent"] >= 5 * c["d_ego"], c


def test_same_seed_same_bytes_with_one_and_two_workers(small, tmp_path):
    generate(SHORT, tmp_path / "two", workers=2, progress=False)
    assert _checksums(tmp_path / "two") == _checksums(small)


def test_interrupted_generation_resumes_to_the_same_dataset(small, tmp_path):
    out = tmp_path / "resumed"
    assert generate(SHORT, out, progress=False, stop_after=1) == {}  # "killed" after 1 shard
    assert not (out / "manifest.json").exists()
    (out / "shard-00001.npz.x1.tmp").write_bytes(b"torn")  # a write cut short
    with pytest.raises(DatasetError, match="did not finish|no manifest"):
        DatasetReader(out)
    built = {p.name: p.stat().st_mtime_ns for p in out.glob("shard-*.npz")}
    assert len(built) == 1
    generate(SHORT, out, progress=False)
    # Only the missing shards were built: the one already there was not rewritten.
    assert all((out / n).stat().st_mtime_ns == t for n, t in built.items())
    assert len(list(out.glob("shard-*.npz"))) == SHORT.n_shards > len(built)
    assert _checksums(out) == _checksums(small)
    assert not list(out.glob("*.tmp"))
    assert json.loads((out / "manifest.json").read_text())["counts"] == json.loads(
        (small / "manifest.json").read_text())["counts"]


def test_resume_with_another_config_is_refused(small, tmp_path):
    out = tmp_path / "other"
    shutil.copytree(small, out)
    with pytest.raises(ValueError, match="seed"):
        generate(replace(SHORT, seed=6), out, progress=False)


def test_corrupted_truncated_and_foreign_files_name_the_file(small, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(small, bad)
    shard = bad / "shard-00001.npz"
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])  # truncated
    with pytest.raises(DatasetError, match="shard-00001.npz.*checksum"):
        DatasetReader(bad)
    with pytest.raises(DatasetError, match="shard-00001.npz.*not a readable shard"):
        reader = DatasetReader(bad, verify=False)
        reader[reader.shards[0].samples]  # the first sample of shard 1
    flipped = bytearray(data)
    flipped[len(data) // 2] ^= 0xFF  # corrupted, same length
    shard.write_bytes(bytes(flipped))
    with pytest.raises(DatasetError, match="shard-00001.npz.*checksum"):
        DatasetReader(bad)
    shard.write_bytes(data)
    man = json.loads((bad / "manifest.json").read_text())
    man["format_version"] = FORMAT_VERSION + 1
    (bad / "manifest.json").write_text(json.dumps(man))
    with pytest.raises(DatasetError, match="manifest.json.*format version"):
        DatasetReader(bad)
    (bad / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="manifest.json"):
        DatasetReader(bad)


def test_splits_are_by_scene(default_mix):
    man = json.loads((default_mix / "manifest.json").read_text())
    scenes = [set(DatasetReader(default_mix, s).arrays(("scene",))["scene"].tolist())
              for s in ("train", "val", "test")]
    assert sum(len(x) for x in scenes) == len(set().union(*scenes))  # disjoint
    for name, s in zip(("train", "val", "test"), scenes, strict=True):
        assert s <= set(man["splits"][name])
    with pytest.raises(ValueError, match="split"):
        DatasetReader(default_mix, "holdout")


def test_torch_dataset_and_collate(small):
    ds = DemoDataset(small, split=None)
    batch = collate([ds[i] for i in range(4)])
    cfg = SampleConfig()
    assert batch["agent_hist"].shape == (4, cfg.max_agents, cfg.H, 7)
    assert batch["agent_hist"].dtype == torch.float32
    assert batch["map_polylines"].shape == (4, cfg.max_polylines, cfg.points_per_polyline, 4)
    assert batch["agent_mask"].dtype == torch.bool and batch["command"].dtype == torch.int64
    loader = torch.utils.data.DataLoader(ds, batch_size=8, collate_fn=collate)
    assert sum(b["scene"].shape[0] for b in loader) == len(ds)


@pytest.fixture(scope="module")
def cruise_scene():
    """A logged cruise episode's history, graph, sample config and clean sample at frame 40:
    the first seed from 3 whose cruise scene is a busy highway (the noise statistics need
    many agents; a road with one lane per direction holds few)."""
    cfg = ScenarioConfig(duration=8.0)
    scn = next(s for s in (sample_scenario(cfg, seed, "cruise") for seed in range(3, 40))
               if s.map.family in ("straight", "curve") and s.map.lanes_per_direction > 1
               and len(s.classes) >= 11)
    log = run_episode(scn, cfg)
    hist = History(log.states, log.valid, log.size, log.cls, 0.1)
    g = graph_for(log.scenario.map)
    scfg = SampleConfig()
    return hist, g, scfg, build_sample(hist, 40, 0, g, scfg)


def test_noise_touches_only_the_other_agents(cruise_scene):
    hist, g, scfg, clean = cruise_scene
    assert clean["agent_mask"].sum() >= 2
    for noise in (NoiseConfig(gaussian=0.5), NoiseConfig(scale=0.1), NoiseConfig(shear=0.1),
                  NoiseConfig(blur=0.5), NoiseConfig(latency=3)):
        noisy = build_sample(hist, 40, 0, g, scfg, noise=noise, rng=np.random.default_rng(0))
        assert np.array_equal(noisy["agent_hist"][0], clean["agent_hist"][0])
        assert np.array_equal(noisy["agent_fut"], clean["agent_fut"])  # targets untouched
        assert not np.allclose(noisy["agent_hist"][1:], clean["agent_hist"][1:])
    dropped = build_sample(hist, 40, 0, g, scfg, noise=NoiseConfig(drop=1.0))
    n = clean["agent_mask"].sum()
    assert dropped["agent_hist"][0, :, 6].all() and not dropped["agent_hist"][1:n, :, 6].any()
    with pytest.raises(ValueError, match="blur"):
        NoiseConfig(blur=1.0)
    with pytest.raises(ValueError, match="gaussian"):
        NoiseConfig(gaussian=-1.0)
    assert math.isfinite(float(clean["agent_fut"][0, -1, 0]))


def test_each_noise_at_level_zero_is_the_identity_and_its_level_is_what_it_claims(cruise_scene):
    """Robustness levels (issue: noise injection): every noise at 0 gives bit-equal samples;
    position and heading noise have the set standard deviation (within 5 %, 4000+ draws),
    box scaling scales the others' boxes exactly, drops remove the set share, ghosts add the
    set mean number of still, future-less boxes in their annulus and leave the real agents."""
    from dataclasses import fields

    hist, g, scfg, clean = cruise_scene
    n = int(clean["agent_mask"].sum())
    for f in fields(NoiseConfig):
        zero = build_sample(hist, 40, 0, g, scfg, noise=NoiseConfig(**{f.name: 0}),
                            rng=np.random.default_rng(1))
        for k, v in clean.items():
            assert np.array_equal(zero[k], v), (f.name, k)

    def draws(noise, reps):
        return [build_sample(hist, 40, 0, g, scfg, noise=noise, rng=np.random.default_rng(r))
                for r in range(reps)]

    ok = clean["agent_hist"][1:n, :, 6] > 0
    dp = np.concatenate([(d["agent_hist"][1:n, :, :2] - clean["agent_hist"][1:n, :, :2])[ok]
                         for d in draws(NoiseConfig(gaussian=0.5), 60)])
    assert dp.size > 4000 and abs(dp.std() / 0.5 - 1) < 0.05
    yaw = lambda h: np.arctan2(h[..., 3], h[..., 2])  # noqa: E731
    dy = np.concatenate([wrap_angle(yaw(d["agent_hist"][1:n]) - yaw(clean["agent_hist"][1:n]))[ok]
                         for d in draws(NoiseConfig(heading=0.05), 100)])
    assert dy.size > 4000 and abs(dy.std() / 0.05 - 1) < 0.05
    boxed = build_sample(hist, 40, 0, g, scfg, noise=NoiseConfig(box=0.2))
    assert np.allclose(boxed["agent_size"][1:n], 1.2 * clean["agent_size"][1:n], rtol=1e-6)
    assert np.array_equal(boxed["agent_size"][0], clean["agent_size"][0])  # the ego's own
    kept = np.mean([d["agent_hist"][1:n, :, 6][ok].mean()
                    for d in draws(NoiseConfig(drop=0.3), 40)])
    assert abs(kept - 0.7) < 0.03
    ghosted = draws(NoiseConfig(ghost=2.0), 200)
    extra = np.array([d["agent_mask"].sum() - n for d in ghosted])
    assert abs(extra.mean() - 2.0) < 0.3  # Poisson mean; its standard error is 0.1
    for d in ghosted[:20]:
        m = int(d["agent_mask"].sum())
        for k in ("agent_hist", "agent_size", "agent_fut", "agent_id", "agent_state"):
            assert np.array_equal(d[k][:n], clean[k][:n]), k  # the real agents untouched
        r = np.linalg.norm(d["agent_hist"][n:m, :, :2], axis=-1)
        assert np.all((r >= 4.0 - 1e-4) & (r <= 30.0 + 1e-4))
        assert np.all(d["agent_id"][n:m] == -1) and not d["agent_fut_valid"][n:m].any()
        assert np.all(d["agent_hist"][n:m, :, 6] == 1) and np.all(d["agent_hist"][n:m, :, 4:6] == 0)


@pytest.mark.parametrize("bad, field", [(dict(scenes=0), "scenes"),
                                        (dict(split=(0.5, -0.1, 0.6)), "split"),
                                        (dict(scenes_per_shard=0), "scenes_per_shard")])
def test_invalid_generate_config_names_the_field(bad, field):
    with pytest.raises(ValueError, match=field):
        GenerateConfig(**bad)


def test_disturbances_are_deterministic_and_their_windows_are_not_labels():
    """DART-style bursts: the same scene gives the same disturbed run; future steps after a
    burst touched the vehicle are invalid labels; recovery windows are flagged; rate 0 is
    the undisturbed run bit for bit."""
    from sim.dataset import episode_samples
    from sim.episode import Disturbances, run_episode
    from sim.scenarios import ScenarioConfig, sample_scenario

    sc = ScenarioConfig(duration=9.0)
    scn = sample_scenario(sc, 5, "cruise")
    d = Disturbances(rate=0.4, steer=0.05, accel=0.5)
    a, b = run_episode(scn, sc, d), run_episode(scn, sc, d)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.disturbed, b.disturbed)
    clean = run_episode(scn, sc)
    assert np.array_equal(run_episode(scn, sc, Disturbances()).states, clean.states)
    assert a.disturbed.any() and not clean.disturbed.any()
    assert not np.allclose(a.states, clean.states)
    smp = episode_samples(a, SampleConfig(), 0)
    step = 5
    for i, f in enumerate(smp["frame"]):
        for j, vid in enumerate(smp["agent_id"][i]):
            if vid < 0:
                break
            for k in range(6):
                g = f + step * (k + 1)
                touched = a.disturbed[f + 1:min(g, len(a.time) - 1) + 1, vid].any()
                if touched:
                    assert not smp["agent_fut_valid"][i, j, k]
            hist = a.disturbed[max(f - 4 * step, 0):f + 1, vid].any()
            assert smp["agent_recovering"][i, j] == (hist and smp["agent_fut_valid"][i, j].all())
    assert smp["agent_recovering"].any()
    with pytest.raises(ValueError, match="Disturbances.rate"):
        Disturbances(rate=-1.0)


def test_every_split_needs_a_scene_and_the_count_needed_is_the_smallest():
    """A split with a positive fraction and no scene cannot train (no validation samples):
    the check says how many scenes the seed needs, and that count is the smallest."""
    from experiments.stages.generate import GenerateConfig, check_splits
    from sim.shards import scenes_for_every_split, split_scenes

    for seed in (0, 1, 7):
        n = scenes_for_every_split(seed, (0.8, 0.1, 0.1))
        assert all(split_scenes(seed, n, (0.8, 0.1, 0.1)).values())
        assert not all(split_scenes(seed, n - 1, (0.8, 0.1, 0.1)).values())
        check_splits(GenerateConfig(scenes=n, seed=seed))
        with pytest.raises(ValueError, match=f"at least {n} scenes"):
            check_splits(GenerateConfig(scenes=n - 1, seed=seed))
    # a fraction of 0 asks for no scene
    assert scenes_for_every_split(0, (1.0, 0.0, 0.0)) == 1


def test_generate_refuses_too_few_scenes_before_simulating(tmp_path, capsys):
    from experiments.cli import main
    from sim.shards import scenes_for_every_split

    n = scenes_for_every_split(0, (0.8, 0.1, 0.1))
    out = tmp_path / "few"
    assert main(["generate", "--quiet", "--set", "scenes=3", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "split" in err[0] and f"at least {n} scenes" in err[0]
    assert not out.exists()


def test_split_counts_are_printed_from_the_manifest(small):
    from experiments.stages.generate import split_counts_text

    man = json.loads((small / "manifest.json").read_text())
    text = split_counts_text(man)
    per_split = {s: len(v) for s, v in man["splits"].items()}
    assert text.startswith(", ".join(f"{s} {n}" for s, n in per_split.items()) + " scenes")
    samples = [int(x) for x in text.split("(")[1].split(" samples")[0].split(", ")]
    assert sum(samples) == man["counts"]["samples"]
    assert samples == [len(DatasetReader(small, s)) for s in per_split]


def test_the_default_data_folders_meet():
    """`fump generate` without --out writes where `fump train`, `eval-open` and `probe`
    look without --data."""
    from experiments.stages.eval_open import EvalOpenConfig
    from experiments.stages.generate import GenerateConfig, default_out
    from experiments.stages.probe import ProbeConfig
    from experiments.stages.train import TrainConfig

    default = str(default_out(GenerateConfig()))
    assert TrainConfig().data == EvalOpenConfig().data == ProbeConfig().data == default


def test_a_datasets_saved_config_is_accepted_back(small):
    """Defect 5: generate's config.json is a --config file that gives the same dataset."""
    from experiments.kit.config import load_config

    assert load_config(GenerateConfig, small / "config.json") == SHORT
