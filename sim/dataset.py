"""Demonstration datasets: samples from logged episodes, shards, manifest, reader.

Layout of a dataset folder::

    manifest.json          format version, generator config, seeds, counts, checksums, splits
    config.json            the generator config (written first; resume checks it)
    shard-00000.npz        samples and scene logs of scenes [0, k)
    shard-00000.json       the shard's checksum and counts (written after the shard)
    ...

Shards are zip files of ``.npy`` arrays (readable by ``numpy.load(allow_pickle=False)``)
written with fixed timestamps, so the same scenes give the same bytes, and written to a
temporary file then renamed, so an interrupted run leaves no torn shard.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.episode import COL, EpisodeLog, classify, episode_labels, episode_quality, vehicle_lanes
from sim.files import sha256_file, write_atomic
from sim.perception import History, SampleConfig, build_sample, route_polyline
from sim.scenarios import FAMILIES, MANOEUVRES, graph_for

FORMAT_VERSION = 1
SAMPLE_KEYS = ("agent_hist", "agent_size", "agent_class", "agent_fut", "agent_fut_valid",
               "agent_mask", "map_polylines", "map_type", "map_mask", "ego_state", "command",
               "agent_state")
META_KEYS = ("scene", "family", "agent_label", "agent_id", "time", "seed", "frame")
FAMILY_NAMES = tuple(sorted(FAMILIES))


class DatasetError(ValueError):
    """A dataset file is missing, torn, corrupted or of another format; names the file."""


# --- samples from an episode ---------------------------------------------------------------


def episode_samples(log: EpisodeLog, cfg: SampleConfig, scene: int,
                    sample_hz: float = 2.0, only: np.ndarray | None = None
                    ) -> dict[str, np.ndarray]:
    """Every ego sample of a logged episode, stacked: sample keys + meta keys. ``only``
    keeps the sampling instants at those frames (a closed-loop log's replanning frames)."""
    graph = graph_for(log.scenario.map)
    dt = float(log.time[1] - log.time[0])
    hist = History(log.states, log.valid, log.size, log.cls, dt)
    every = int(round(1.0 / (sample_hz * dt)))
    first = int(round(cfg.history * cfg.step / dt))
    last = len(log.time) - 1 - int(round(cfg.future * cfg.step / dt))
    frames = list(range(first, last + 1, every))
    if only is not None:
        keep = set(np.asarray(only, int).tolist())
        frames = [f for f in frames if f in keep]
    route_xy = route_polyline(graph, log.routes[0])
    _, lanes = vehicle_lanes(log, every=int(round(cfg.step / dt)))
    step = int(round(cfg.step / dt))
    out: dict[str, list] = {k: [] for k in SAMPLE_KEYS + META_KEYS}
    family = FAMILY_NAMES.index(log.scenario.family)
    for f in frames:
        smp = build_sample(hist, f, 0, graph, cfg, route_xy=route_xy)
        # Each agent's manoeuvre over the sample's window (history and future).
        lo, hi = (f - cfg.history * step) // step, (f + cfg.future * step) // step
        labels = np.full(cfg.max_agents, -1, np.int8)
        for a, vid in enumerate(smp["agent_id"]):
            if vid < 0:
                break
            w = slice(lo * step, hi * step + 1, step)
            labels[a] = MANOEUVRES.index(classify(
                graph, log.states[w, vid, :2], log.states[w, vid, COL["yaw"]],
                log.states[w, vid, COL["speed"]], lanes[lo:hi + 1, vid]))
        for k in SAMPLE_KEYS:
            out[k].append(smp[k])
        out["agent_id"].append(smp["agent_id"])
        out["agent_label"].append(labels)
        out["scene"].append(scene)
        out["family"].append(family)
        out["time"].append(log.time[f])
        out["seed"].append(log.scenario.seed)
        out["frame"].append(f)
    dtypes = {"scene": np.int32, "family": np.int8, "time": np.float32, "seed": np.uint64,
              "frame": np.int16}
    return {k: np.asarray(v, dtype=dtypes.get(k)) if k in dtypes else np.stack(v)
            for k, v in out.items()}


def scene_record(log: EpisodeLog) -> dict:
    """Scene-level arrays of one episode: its log, labels and quality figures."""
    q = episode_quality(log)
    return {
        "json": json.dumps(log.scenario.to_dict() | {"final_routes": log.routes},
                           sort_keys=True),
        "states": log.states.astype(np.float32), "valid": log.valid, "size": log.size,
        "cls": log.cls, "labels": np.array([MANOEUVRES.index(x) for x in episode_labels(log)],
                                           np.int8),
        "collision": q["collision"], "offroad": len(q["offroad_vehicles"]),
        "comfort": q["comfort_fraction"],
    }


def pack_scenes(scenes: list[dict], index: list[int]) -> dict[str, np.ndarray]:
    """Scene records padded to the largest vehicle count, as ``scene_*`` arrays."""
    n_max = max(s["states"].shape[1] for s in scenes)
    F = max(s["states"].shape[0] for s in scenes)
    k = len(scenes)
    C = scenes[0]["states"].shape[2]
    states = np.zeros((k, F, n_max, C), np.float32)
    valid = np.zeros((k, F, n_max), bool)
    size = np.zeros((k, n_max, 2), np.float32)
    cls = np.full((k, n_max), -1, np.int8)
    labels = np.full((k, n_max), -1, np.int8)
    for i, s in enumerate(scenes):
        f, n = s["states"].shape[:2]
        states[i, :f, :n], valid[i, :f, :n] = s["states"], s["valid"]
        size[i, :n], cls[i, :n], labels[i, :n] = s["size"], s["cls"], s["labels"]
    return {
        "scene_index": np.asarray(index, np.int32), "scene_json": np.array([s["json"] for s in
                                                                             scenes]),
        "scene_states": states, "scene_valid": valid, "scene_size": size, "scene_cls": cls,
        "scene_labels": labels,
        "scene_collision": np.array([s["collision"] for s in scenes], bool),
        "scene_offroad": np.array([s["offroad"] for s in scenes], np.int16),
        "scene_comfort": np.array([s["comfort"] for s in scenes], np.float32),
    }


# --- files ---------------------------------------------------------------------------------


def write_arrays(path: Path, arrays: dict[str, np.ndarray]) -> str:
    """Write arrays as a deterministic zip of .npy files, atomically; returns its sha256."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in sorted(arrays):
            a = np.asarray(arrays[name])
            a = a if a.flags.c_contiguous else a.copy(order="C")  # keeps 0-d arrays 0-d
            if a.dtype == object:
                raise TypeError(f"write_arrays: {name} is an object array")
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            member = io.BytesIO()
            np.lib.format.write_array(member, a, allow_pickle=False)
            zf.writestr(info, member.getvalue(), compresslevel=6)
    data = buf.getvalue()
    write_atomic(path, data)
    return hashlib.sha256(data).hexdigest()


def read_arrays(path: Path) -> dict[str, np.ndarray]:
    """Load a shard; a torn or corrupted file raises :class:`DatasetError` naming it."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: shard file missing")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError, KeyError) as e:
        raise DatasetError(f"{path}: not a readable shard ({type(e).__name__}: {e})") from e


# --- splits --------------------------------------------------------------------------------

SPLITS = ("train", "val", "test")


def scene_split(root_seed: int, scene: int, fractions: tuple[float, float, float]) -> str:
    """The split of a scene: fixed by (seed, scene index), independent of the dataset size."""
    u = np.random.default_rng([int(root_seed), int(scene), 7]).uniform()
    edges = np.cumsum(fractions) / np.sum(fractions)
    return SPLITS[int(np.searchsorted(edges, u, side="right"))] if u < edges[-1] else "test"


# --- reading ---------------------------------------------------------------------------------


@dataclass
class ShardInfo:
    file: str
    scenes: tuple[int, int]
    samples: int
    scene_samples: list[int]
    """Samples of each scene of the shard, stored scene after scene."""
    sha256: str


class DatasetReader:
    """A generated dataset: checks the manifest, the format version and every shard's
    checksum on open; then gives samples of one split as dicts of numpy arrays."""

    def __init__(self, root: Path | str, split: str | None = None, verify: bool = True) -> None:
        self.root = Path(root)
        man = self.root / "manifest.json"
        if not man.is_file():
            raise DatasetError(f"{man}: no manifest (is the dataset complete? `fump generate` "
                               f"writes it last)")
        try:
            self.manifest = json.loads(man.read_text())
        except json.JSONDecodeError as e:
            raise DatasetError(f"{man}: not valid JSON ({e})") from e
        version = self.manifest.get("format_version")
        if version != FORMAT_VERSION:
            raise DatasetError(f"{man}: format version {version}, this code reads "
                               f"{FORMAT_VERSION}; regenerate the dataset")
        if split is not None and split not in SPLITS:
            raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
        try:
            self.shards = [ShardInfo(s["file"], tuple(s["scenes"]), s["samples"],
                                     list(s["scene_samples"]), s["sha256"])
                           for s in self.manifest["shards"]]
        except (KeyError, TypeError) as e:
            raise DatasetError(f"{man}: shard entry without {e}") from e
        if verify:
            for s in self.shards:
                path = self.root / s.file
                if not path.is_file():
                    raise DatasetError(f"{path}: listed in the manifest but missing")
                got = sha256_file(path)
                if got != s.sha256:
                    raise DatasetError(f"{path}: checksum mismatch (manifest {s.sha256[:12]}..., "
                                       f"file {got[:12]}...): the file is corrupted or replaced")
        self.split = split
        splits = self.manifest["splits"]
        keep = None if split is None else set(splits[split])
        self._index: list[tuple[int, int]] = []  # (shard, row)
        self._cache: dict[int, dict[str, np.ndarray]] = {}
        for k, s in enumerate(self.shards):  # from the manifest: no shard is read here
            row = 0
            for scene, count in zip(range(*s.scenes), s.scene_samples, strict=True):
                if keep is None or scene in keep:
                    self._index.extend((k, r) for r in range(row, row + count))
                row += count

    def _load(self, k: int) -> dict[str, np.ndarray]:
        if k not in self._cache:
            if len(self._cache) >= 8:
                self._cache.pop(next(iter(self._cache)))
            arrays = read_arrays(self.root / self.shards[k].file)
            version = int(arrays.get("format_version", np.array(-1)))
            if version != FORMAT_VERSION:
                raise DatasetError(f"{self.root / self.shards[k].file}: format version "
                                   f"{version}, expected {FORMAT_VERSION}")
            missing = [key for key in SAMPLE_KEYS + META_KEYS if key not in arrays]
            if missing:
                raise DatasetError(f"{self.root / self.shards[k].file}: missing arrays "
                                   f"{missing}")
            self._cache[k] = arrays
        return self._cache[k]

    def __len__(self) -> int:
        return len(self._index)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} out of range ({len(self)} samples)")
        k, r = self._index[i]
        a = self._load(k)
        return {key: a[key][r] for key in SAMPLE_KEYS + META_KEYS}

    def arrays(self, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Stacked arrays of this split for ``keys`` (for statistics and the LT split)."""
        out: dict[str, list] = {k: [] for k in keys}
        by_shard: dict[int, list[int]] = {}
        for k, r in self._index:
            by_shard.setdefault(k, []).append(r)
        for k, rows in by_shard.items():
            a = self._load(k)
            for key in keys:
                out[key].append(a[key][rows])
        return {k: (np.concatenate(v) if v else np.zeros(0)) for k, v in out.items()}

    def scenes(self) -> dict[str, np.ndarray]:
        """The scene-level arrays of every shard (logs, labels, quality), concatenated
        along the scene axis, padded to the largest vehicle count."""
        parts = [self._load(k) for k in range(len(self.shards))]
        for k, p in enumerate(parts):
            if "scene_states" not in p:
                raise DatasetError(f"{self.root / self.shards[k].file}: no scene logs (a "
                                   f"closed-loop dataset of `fump dagger` holds samples only; "
                                   f"scene statistics need one of `fump generate`)")
        n_max = max(p["scene_states"].shape[2] for p in parts)
        out: dict[str, list] = {}
        for p in parts:
            for key, v in p.items():
                if not key.startswith("scene_"):
                    continue
                if key in ("scene_states", "scene_valid"):
                    pad = [(0, 0)] * v.ndim
                    pad[2] = (0, n_max - v.shape[2])
                    v = np.pad(v, pad)
                elif key in ("scene_size", "scene_cls", "scene_labels"):
                    pad = [(0, 0)] * v.ndim
                    pad[1] = (0, n_max - v.shape[1])
                    v = np.pad(v, pad, constant_values=-1 if v.dtype == np.int8 else 0)
                out.setdefault(key, []).append(v)
        return {k: np.concatenate(v) for k, v in out.items()}


def demonstration_counts(reader: DatasetReader) -> dict[str, int]:
    """D_ego and D_agent: ego and other-vehicle future trajectories with a full future."""
    a = reader.arrays(("agent_fut_valid", "agent_mask"))
    full = a["agent_fut_valid"].all(axis=2) & a["agent_mask"]
    return {"samples": int(len(full)), "d_ego": int(full[:, 0].sum()),
            "d_agent": int(full[:, 1:].sum())}
