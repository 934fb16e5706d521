"""``fump generate``: simulate scenes with experts driving every vehicle and write the
demonstration dataset (shards + manifest), with a worker pool and resume.

Scene ``i`` of a dataset with seed ``s`` is a pure function of (config, s, i), so shards
computed by any worker, in any order, in any run, are byte-identical. A shard is done when
its file and its sidecar (checksum, counts) are there and agree; a rerun with the same
config and folder skips done shards and computes the others.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from tqdm import tqdm

from experiments.kit.config import check_resume, default_dict, to_dict
from sim.dataset import (
    FORMAT_VERSION,
    episode_samples,
    pack_scenes,
    scene_record,
    write_arrays,
)
from sim.episode import Disturbances, run_episode
from sim.files import sha256_file, write_json_atomic
from sim.perception import SampleConfig
from sim.routes import check_mode
from sim.scenarios import FAMILY_NAMES, MANOEUVRES, ScenarioConfig, sample_scenario, scene_seed
from sim.shards import scenes_for_every_split, split_scenes


@dataclass(frozen=True)
class GenerateConfig:
    """Arguments of ``fump generate``."""

    scenes: int = 200
    """Number of scenes (episodes)."""
    scenes_per_shard: int = 10
    """Scenes per shard file (the unit of work and of resume)."""
    seed: int = 0
    """Root seed: scene i uses scene_seed(seed, i)."""
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)
    """Train / validation / test fractions, drawn per scene."""
    sample_hz: float = 2.0
    """Planning samples per second of episode."""
    scenario: ScenarioConfig = field(default_factory=ScenarioConfig)
    sample: SampleConfig = field(default_factory=SampleConfig)
    disturbances: Disturbances = field(default_factory=Disturbances)
    """DART-style bursts on every expert's executed commands (off by default); future steps
    after a burst starts are not labels (sim.dataset.episode_samples)."""
    route: str = "road"
    """What each sample is told of the ego's route (sim.routes.ROUTE_MODES): ``road`` (the
    roadblocks; the samples reveal no lane choice), ``expert_lane`` (the lane route the
    expert follows, the format-v2 samples) or ``initial_lane``."""

    def __post_init__(self) -> None:
        check_mode(self.route, "GenerateConfig.route")
        if self.scenes < 1:
            raise ValueError(f"GenerateConfig.scenes must be >= 1, got {self.scenes}")
        if self.scenes_per_shard < 1:
            raise ValueError("GenerateConfig.scenes_per_shard must be >= 1, got "
                             f"{self.scenes_per_shard}")
        if len(self.split) != 3 or min(self.split) < 0 or sum(self.split) <= 0:
            raise ValueError(f"GenerateConfig.split must be three fractions >= 0, got "
                             f"{self.split}")
        if self.sample_hz <= 0 or self.sample_hz > self.scenario.log_hz:
            raise ValueError("GenerateConfig.sample_hz must be in (0, scenario.log_hz]")
        span = self.sample.history * self.sample.step + self.sample.future * self.sample.step
        if span >= self.scenario.duration:
            raise ValueError(f"GenerateConfig: scenario.duration ({self.scenario.duration} s) "
                             f"must exceed the sample window ({span} s)")

    @property
    def n_shards(self) -> int:
        return -(-self.scenes // self.scenes_per_shard)

    def shard_scenes(self, k: int) -> range:
        return range(k * self.scenes_per_shard, min((k + 1) * self.scenes_per_shard,
                                                    self.scenes))


def shard_name(k: int) -> str:
    return f"shard-{k:05d}"


def build_shard(cfg: GenerateConfig, k: int, out: Path) -> dict:
    """Simulate the scenes of shard k and write it; returns its sidecar record."""
    samples, scenes, index = [], [], []
    sim_time = 0.0
    t0 = time.perf_counter()
    for i in cfg.shard_scenes(k):
        scn = sample_scenario(cfg.scenario, scene_seed(cfg.seed, i))
        log = run_episode(scn, cfg.scenario, cfg.disturbances)
        sim_time += float(log.time[-1])
        samples.append(episode_samples(log, cfg.sample, i, cfg.sample_hz, route=cfg.route))
        scenes.append(scene_record(log))
        index.append(i)
    arrays = {key: np.concatenate([s[key] for s in samples]) for key in samples[0]}
    arrays.update(pack_scenes(scenes, index))
    return write_shard(out, k, arrays, index[0], [int(len(s["scene"])) for s in samples],
                       sim_seconds=sim_time, wall_seconds=time.perf_counter() - t0)


SHARD_ENTRY = ("file", "scenes", "samples", "scene_samples", "sha256", "bytes", "d_ego",
               "d_agent", "d_ego_recovery", "d_agent_recovery")
"""The sidecar fields a manifest lists per shard."""


def write_shard(out: Path, k: int, arrays: dict[str, np.ndarray], first_scene: int,
                scene_samples: list[int], **extra) -> dict:
    """Write shard k (the arrays and the format version) and then its sidecar (checksum,
    counts, ``extra``); returns the sidecar record."""
    arrays["format_version"] = np.array(FORMAT_VERSION)
    path = out / f"{shard_name(k)}.npz"
    digest = write_arrays(path, arrays)
    full = arrays["agent_fut_valid"].all(axis=2) & arrays["agent_mask"]
    recovery = full & arrays["agent_recovering"]
    rec = {"file": path.name, "scenes": [first_scene, first_scene + len(scene_samples)],
           "samples": int(len(arrays["scene"])), "sha256": digest,
           "scene_samples": scene_samples, "bytes": path.stat().st_size,
           "d_ego": int(full[:, 0].sum()), "d_agent": int(full[:, 1:].sum()),
           "d_ego_recovery": int(recovery[:, 0].sum()),
           "d_agent_recovery": int(recovery[:, 1:].sum()), **extra}
    write_json_atomic(out / f"{shard_name(k)}.json", rec)
    return rec


def shard_counts(shards: list[dict]) -> dict:
    """Manifest counts summed over shard records."""
    return {"shards": len(shards), **{k: sum(s.get(k, 0) for s in shards)
                                      for k in ("samples", "d_ego", "d_agent",
                                                "d_ego_recovery", "d_agent_recovery")}}


def _worker(args: tuple[GenerateConfig, int, str]) -> tuple[int, dict]:
    cfg, k, out = args
    return k, build_shard(cfg, k, Path(out))


def _describe(args: tuple[GenerateConfig, int, str]) -> str:
    cfg, k, _ = args
    scenes = cfg.shard_scenes(k)
    return (f"shard {k} (scenes {list(scenes)}, scene seeds "
            f"{[scene_seed(cfg.seed, i) for i in scenes]})")


def _done(out: Path, k: int) -> dict | None:
    """The sidecar of shard k if the shard is complete and its checksum matches."""
    side, path = out / f"{shard_name(k)}.json", out / f"{shard_name(k)}.npz"
    if not (side.is_file() and path.is_file()):
        return None
    try:
        rec = json.loads(side.read_text())
    except json.JSONDecodeError:
        return None
    return rec if rec.get("sha256") == sha256_file(path) else None


def generate(cfg: GenerateConfig, out: Path, workers: int = 1, progress: bool = True,
             stop_after: int | None = None, backend: str = "local",
             address: str | None = None) -> dict:
    """Generate (or resume) the dataset in ``out``; returns the manifest. ``backend`` /
    ``address``: where the shards are built (experiments.closedloop.tasks: the same bytes either
    way).

    ``stop_after`` stops after that many new shards without writing the manifest (what a
    killed run leaves behind; used by the resume tests).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    resolved = to_dict(cfg)
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        check_resume(json.loads(cfg_path.read_text()), resolved, f"the dataset {out}",
                     fix="use another --out or delete it",
                     defaults=default_dict(GenerateConfig))
    else:
        write_json_atomic(cfg_path, resolved)
    for stale in out.glob("*.tmp"):  # temp files of an interrupted write
        stale.unlink()
    records: dict[int, dict] = {}
    todo = []
    for k in range(cfg.n_shards):
        rec = _done(out, k)
        if rec is None:
            todo.append(k)
        else:
            records[k] = rec
    if stop_after is not None:
        todo = todo[:stop_after]
    bar = tqdm(total=cfg.scenes, initial=sum(len(cfg.shard_scenes(k)) for k in records),
               unit="scene", desc="generate", disable=not progress)
    from experiments.closedloop.tasks import run_tasks

    for k, rec in run_tasks(_worker, [(cfg, k, str(out)) for k in todo], workers,
                            backend=backend, address=address, describe=_describe):
        records[k] = rec
        bar.update(len(cfg.shard_scenes(k)))
    bar.close()
    if len(records) < cfg.n_shards:
        return {}
    return write_manifest(cfg, out, [records[k] for k in range(cfg.n_shards)])


def default_out(cfg: GenerateConfig) -> Path:
    """``fump generate``'s folder without ``--out``; the default config's is the ``data``
    default of ``fump train``, ``eval-open`` and ``probe`` (tested)."""
    return Path("data") / f"demos-seed{cfg.seed}-n{cfg.scenes}"


def check_splits(cfg: GenerateConfig) -> dict[str, list[int]]:
    """The scenes of every split, or a ValueError saying how many scenes the seed needs when
    a split with a positive fraction would get none (training needs its val split)."""
    splits = split_scenes(cfg.seed, cfg.scenes, cfg.split)
    empty = [s for s, f in zip(splits, cfg.split, strict=True) if f > 0 and not splits[s]]
    if empty:
        need = scenes_for_every_split(cfg.seed, cfg.split)
        raise ValueError(f"GenerateConfig: {cfg.scenes} scenes at seed {cfg.seed} put no scene "
                         f"in the {' and '.join(empty)} split (split {list(cfg.split)}): "
                         f"generate at least {need} scenes, or give that split a fraction of 0")
    return splits


def split_counts_text(manifest: dict) -> str:
    """'train 160, val 21, test 19 scenes (5000, 650, 590 samples)' of a manifest."""
    splits = manifest["splits"]
    per_scene = {}
    for sh in manifest["shards"]:
        first = sh["scenes"][0]
        for j, n in enumerate(sh["scene_samples"]):
            per_scene[first + j] = n
    scenes = ", ".join(f"{s} {len(v)}" for s, v in splits.items())
    samples = ", ".join(str(sum(per_scene.get(i, 0) for i in v)) for v in splits.values())
    return f"{scenes} scenes ({samples} samples)"


def write_manifest(cfg: GenerateConfig, out: Path, shards: list[dict]) -> dict:
    splits = split_scenes(cfg.seed, cfg.scenes, cfg.split)
    manifest = {
        "format_version": FORMAT_VERSION,
        "generator": to_dict(cfg),
        "seed": cfg.seed,
        "scene_seeds": [scene_seed(cfg.seed, i) for i in range(cfg.scenes)],
        "counts": {"scenes": cfg.scenes, **shard_counts(shards),
                   "sim_seconds": sum(s["sim_seconds"] for s in shards)},
        "families": list(FAMILY_NAMES),
        "manoeuvres": list(MANOEUVRES),
        "ego_mix": cfg.scenario.ego_mix,
        "splits": splits,
        "shards": [{k: s[k] for k in SHARD_ENTRY} for s in shards],
    }
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def load_generate(path: Path | None, overrides: list[str]) -> GenerateConfig:
    """``fump generate``'s config, refused before any simulation when a split would get no
    scene (training needs its val split)."""
    from experiments.kit.config import load_config

    cfg = load_config(GenerateConfig, path, overrides)
    check_splits(cfg)
    return cfg


def summary_text(res: dict) -> str:
    """What ``fump generate`` prints of a dataset's manifest."""
    c = res["counts"]
    lines = [f"{c['scenes']} scenes, {c['samples']} samples, D_ego {c['d_ego']}, D_agent "
             f"{c['d_agent']} ({c['d_agent'] / max(c['d_ego'], 1):.1f} : 1)",
             f"splits: {split_counts_text(res)}"]
    if c.get("d_ego_recovery") or c.get("d_agent_recovery"):
        lines.append(f"recovery windows (a disturbance in the history): D_ego "
                     f"{c['d_ego_recovery']}, D_agent {c['d_agent_recovery']} "
                     f"({c['d_agent_recovery'] / max(c['d_ego_recovery'], 1):.1f} : 1)")
    return "\n".join(lines)
