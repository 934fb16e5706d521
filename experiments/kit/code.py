"""The project's source as one hash: what decides a result's numbers (the protocol's units
carry it; the closed-loop store keys PDM-Closed's reference episodes on it)."""

from __future__ import annotations

import functools
import hashlib
from pathlib import Path

CODE_PARTS = ("sim", "models", "planners", "mpc", "experiments")
"""The packages whose source decides a unit's numbers (every file of them is hashed, so a
change anywhere in them keeps the units before it apart from the ones after it)."""


CODE_ROOT = Path(__file__).resolve().parents[2]
"""The repository: the folder that holds :data:`CODE_PARTS`."""


def hashed_files() -> list[Path]:
    """The source files (``*.py``, ``*.toml``, ``*.json``) of :data:`CODE_PARTS`, by path."""
    return [f for part in CODE_PARTS for f in sorted((CODE_ROOT / part).rglob("*"))
            if f.suffix in (".py", ".toml", ".json") and "__pycache__" not in f.parts]


def code_hash() -> str:
    """sha256 of :func:`hashed_files`, each with its path: the units of one protocol run must
    come from the same code."""
    h = hashlib.sha256()
    for f in hashed_files():
        h.update(f.relative_to(CODE_ROOT).as_posix().encode() + b"\0" + f.read_bytes())
    return h.hexdigest()


@functools.lru_cache(maxsize=1)
def code_hash_once() -> str:
    """:func:`code_hash`, read once per process (for a worker that keys many entries)."""
    return code_hash()
