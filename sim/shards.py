"""Dataset files: deterministic shards, splits, the manifest and the reader.

Shards are zip files of ``.npy`` arrays (readable by ``numpy.load(allow_pickle=False)``)
written with fixed timestamps, so the same scenes give the same bytes, and written to a
temporary file then renamed, so an interrupted run leaves no torn shard. This module needs
only numpy and the sample schema: models read datasets without importing the simulator.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.files import sha256_file, write_atomic
from sim.schema import FORMAT_VERSION, META_KEYS, SAMPLE_KEYS


class DatasetError(ValueError):
    """A dataset file is missing, torn, corrupted or of another format; names the file."""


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


def split_scenes(root_seed: int, scenes: int, fractions: tuple[float, float, float]
                 ) -> dict[str, list[int]]:
    """The scene indices of every split (``scene_split`` of each scene)."""
    out: dict[str, list[int]] = {s: [] for s in SPLITS}
    for i in range(scenes):
        out[scene_split(root_seed, i, fractions)].append(i)
    return out


def scenes_for_every_split(root_seed: int, fractions: tuple[float, float, float],
                           limit: int = 100_000) -> int:
    """The smallest scene count that puts at least one scene in every split with a positive
    fraction (the splits are fixed per scene by the seed, so a larger dataset keeps them)."""
    need = {s for s, f in zip(SPLITS, fractions, strict=True) if f > 0}
    for i in range(limit):
        need.discard(scene_split(root_seed, i, fractions))
        if not need:
            return i + 1
    raise ValueError(f"no {limit} scenes of seed {root_seed} fill the splits {fractions}")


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
    """D_ego and D_agent: ego and other-vehicle future trajectories with a full future; and
    the same for recovery windows (a disturbance in the history, sim.episode.Disturbances)."""
    a = reader.arrays(("agent_fut_valid", "agent_mask", "agent_recovering"))
    full = a["agent_fut_valid"].all(axis=2) & a["agent_mask"]
    rec = a["agent_recovering"] & full
    return {"samples": int(len(full)), "d_ego": int(full[:, 0].sum()),
            "d_agent": int(full[:, 1:].sum()), "d_ego_recovery": int(rec[:, 0].sum()),
            "d_agent_recovery": int(rec[:, 1:].sum())}
