"""A content-addressed store of reference runs, shared by every command that drives a scene.

A scene's reference run (its expert-driven episode, ``sim.episode.run_episode``: the route
goal, the replayed traffic and the lane changes a planner is compared with) is a pure function
of the scene, the scenario config and the simulator's code. Every closed-loop command drives it
again for each scene, and a protocol drives each scene in every unit; the store keeps it once.

An entry's name is its key: the sha256 of the scene's record, the scenario config, and the
source of ``sim/`` with the versions of the packages that move the vehicles (MuJoCo, numpy) and
the SIMD level (:func:`reference_key`). The file holds the key again and a digest of its
arrays, so an entry that is corrupt (unreadable, cut short, edited) or is not the scene's
(copied under another name) is refused, counted, and computed again; a change to the code or
the config changes the key, so an entry of older code is never read. Writers write to a
temporary file and rename it into place, so two workers that compute one key at once leave
one valid entry.

The store keeps PDM-Closed's episode on a scene too, where eval-closed drives it as the EP
reference (:func:`ep_reference_key`: the scene, the whole closed-loop config and the source
of every package, experiments.kit.code), as the JSON record eval-closed writes, with its
key and digest.

Where: ``$FUMP_REFERENCE_CACHE`` (``off`` turns the store off), by default
``runs/cache/references`` below the working directory.
"""

from __future__ import annotations

import functools
import hashlib
import io
import json
import math
import os
import platform
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.kit.code import code_hash_once
from experiments.kit.config import to_dict
from sim.episode import EpisodeLog, run_episode
from sim.files import write_atomic
from sim.scenarios import Scenario, ScenarioConfig

ENV = "FUMP_REFERENCE_CACHE"
DEFAULT = Path("runs") / "cache" / "references"
ARRAYS = ("time", "states", "size", "cls", "valid", "offroad", "contacts", "lanes",
          "lane_changes")
"""The log's arrays an entry stores (``disturbed`` too where the log has it)."""


@functools.lru_cache(maxsize=1)
def sim_code() -> str:
    """sha256 of what a reference run depends on beyond its scene and config: the source of
    ``sim/`` (by path), the MuJoCo and numpy versions, the SIMD level and the machine kind."""
    import mujoco

    import sim

    root = Path(sim.__file__).resolve().parent
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        if "__pycache__" not in f.parts:
            h.update(f.relative_to(root.parent).as_posix().encode() + b"\0" + f.read_bytes())
    h.update(json.dumps([mujoco.__version__, np.__version__, sim.SIMD_LEVEL,
                         platform.machine()]).encode())
    return h.hexdigest()


def reference_key(scn: Scenario, cfg: ScenarioConfig) -> str:
    """The entry name of a scene's reference run under a scenario config."""
    blob = json.dumps({"scene": scn.to_dict(), "config": to_dict(cfg), "code": sim_code()},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def ep_reference_key(scn: Scenario, cl) -> str:
    """The entry name of PDM-Closed's episode on a scene under a closed-loop config
    (experiments.closedloop.loop.ClosedLoopConfig): any change to the code changes it."""
    blob = json.dumps({"scene": scn.to_dict(), "closed_loop": to_dict(cl),
                       "code": code_hash_once()}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def _digest(arrays: dict[str, np.ndarray], meta: bytes) -> str:
    h = hashlib.sha256(meta)
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(k.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
    return h.hexdigest()


def _meta(log: EpisodeLog) -> bytes:
    return json.dumps({
        "routes": log.routes,
        "events": [[v, k, None if math.isnan(t) else t] for v, k, t in log.events],
        "ego_routes": [[f, r] for f, r in log.ego_routes],
    }, sort_keys=True).encode()


def save_log(path: Path, key: str, log: EpisodeLog) -> None:
    """Write an entry atomically (a temporary file in the same folder, renamed into place)."""
    arrays = {k: getattr(log, k) for k in ARRAYS}
    if log.disturbed is not None:
        arrays["disturbed"] = log.disturbed
    meta = _meta(log)
    head = json.dumps({"key": key, "digest": _digest(arrays, meta)}).encode()
    buf = io.BytesIO()
    np.savez(buf, **arrays, _meta=np.frombuffer(meta, np.uint8),
             _head=np.frombuffer(head, np.uint8))
    write_atomic(path, buf.getvalue())


def _json_digest(record: dict) -> str:
    return hashlib.sha256(json.dumps(record, sort_keys=True).encode()).hexdigest()


class RefusedEntry(Exception):
    """An entry that cannot be used: unreadable, not the key's, or not what was written."""


def load_log(path: Path, key: str, scn: Scenario) -> EpisodeLog:
    """Read an entry back as the scene's log; :class:`RefusedEntry` names what is wrong."""
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as e:
        raise RefusedEntry(f"{path.name}: unreadable ({type(e).__name__}: {e})") from e
    try:
        head = json.loads(data.pop("_head").tobytes())
        meta_bytes = data.pop("_meta").tobytes()
    except (KeyError, ValueError) as e:
        raise RefusedEntry(f"{path.name}: no header") from e
    if head.get("key") != key:
        raise RefusedEntry(f"{path.name}: holds the entry {str(head.get('key'))[:12]}…, "
                           f"not {key[:12]}…")
    if head.get("digest") != _digest(data, meta_bytes):
        raise RefusedEntry(f"{path.name}: its arrays are not what was written (digest)")
    missing = [k for k in ARRAYS if k not in data]
    if missing:
        raise RefusedEntry(f"{path.name}: lacks {missing}")
    meta = json.loads(meta_bytes)
    return EpisodeLog(
        scenario=scn, **{k: data[k] for k in ARRAYS},
        routes=[list(r) for r in meta["routes"]],
        events=[(int(v), k, math.nan if t is None else float(t)) for v, k, t in meta["events"]],
        ego_routes=[(int(f), list(r)) for f, r in meta["ego_routes"]],
        disturbed=data.get("disturbed"))


@dataclass
class ReferenceCache:
    """The store at ``root`` (None: off, every reference run is computed); counts what each
    call did."""

    root: Path | None
    hits: int = 0
    misses: int = 0
    refused: list[str] = field(default_factory=list)
    last: str = ""
    """Where the last :meth:`reference` came from: hit, computed or refused."""

    @classmethod
    def from_env(cls) -> ReferenceCache:
        where = os.environ.get(ENV, "")
        return cls(None if where == "off" else Path(where) if where else DEFAULT)

    def path(self, key: str) -> Path:
        assert self.root is not None
        return self.root / key[:2] / f"{key}.npz"

    def reference(self, scn: Scenario, cfg: ScenarioConfig) -> EpisodeLog:
        """The scene's reference run: from the store where a valid entry is there, else run
        (and stored). :attr:`last` says which: hit, computed, or refused (and computed)."""
        self.last = "computed"
        if self.root is None:
            self.misses += 1
            return run_episode(scn, cfg)
        key = reference_key(scn, cfg)
        path = self.path(key)
        if path.exists():
            try:
                log = load_log(path, key, scn)
                self.hits += 1
                self.last = "hit"
                return log
            except RefusedEntry as e:
                self.refused.append(str(e))
                self.last = "refused"
        self.misses += 1
        log = run_episode(scn, cfg)
        save_log(path, key, log)
        return log

    def episode_path(self, key: str) -> Path:
        assert self.root is not None
        return self.root / "episodes" / key[:2] / f"{key}.json"

    def episode(self, key: str) -> dict | None:
        """A stored episode record (PDM-Closed's, :func:`ep_reference_key`), or None: off,
        not there, or refused (unreadable, another key's, or not what was written)."""
        if self.root is None:
            return None
        path = self.episode_path(key)
        if not path.exists():
            return None
        try:
            entry = json.loads(path.read_text())
            rec = entry["record"]
            ok = entry["key"] == key and entry["digest"] == _json_digest(rec)
        except (OSError, ValueError, KeyError, TypeError) as e:
            self.refused.append(f"{path.name}: unreadable ({type(e).__name__}: {e})")
            return None
        if not ok:
            self.refused.append(f"{path.name}: not the entry {key[:12]}… as written")
            return None
        return rec

    def keep_episode(self, key: str, record: dict) -> None:
        """Store an episode record atomically (off: nothing)."""
        if self.root is None:
            return
        write_atomic(self.episode_path(key), json.dumps(
            {"key": key, "digest": _json_digest(record), "record": record}))

    def counts(self) -> dict:
        return {"hits": self.hits, "computed": self.misses, "refused": len(self.refused),
                "store": None if self.root is None else str(self.root)}
