"""Frozen-dataclass configs loaded from TOML with ``section.field=value`` overrides."""

from __future__ import annotations

import dataclasses
import functools
import json
import re
import tomllib
import typing
from pathlib import Path
from typing import Any, TypeVar

from sim.files import write_atomic  # noqa: F401  (the project's one atomic write)

T = TypeVar("T")
CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"


def _coerce(value: Any, tp: Any, where: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ValueError(f"{where}: expected a table, got {value!r}")
        return from_dict(tp, value, where)
    if origin in (tuple, list):
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ValueError(f"{where}: expected a list, got {value!r}")
        inner = args[0] if args else Any
        out = [_coerce(v, inner, f"{where}[{i}]") for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if tp is bool:
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0"):
            return value.lower() in ("true", "1")
        if not isinstance(value, bool):
            raise ValueError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, (int, str)):
            raise ValueError(f"{where}: expected an integer, got {value!r}")
        try:
            return int(value)
        except ValueError as e:
            raise ValueError(f"{where}: expected an integer, got {value!r}") from e
    if tp is float:
        if isinstance(value, bool):
            raise ValueError(f"{where}: expected a number, got {value!r}")
        try:
            return float(value)
        except (TypeError, ValueError) as e:
            raise ValueError(f"{where}: expected a number, got {value!r}") from e
    if tp is str:
        return str(value)
    return value


def from_dict(cls: type[T], data: dict, where: str | None = None) -> T:
    """Build dataclass ``cls`` from a dict, rejecting unknown keys by name."""
    where = where or cls.__name__
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.init}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown}; known: {sorted(names)}")
    kwargs = {k: _coerce(v, hints[k], f"{where}.{k}") for k, v in data.items()}
    return cls(**kwargs)


def to_dict(cfg: Any) -> dict:
    """A JSON/TOML-friendly dict of a (nested) dataclass."""
    return json.loads(json.dumps(dataclasses.asdict(cfg), default=str))


def apply_overrides(data: dict, overrides: list[str]) -> dict:
    """Apply ``a.b=value`` strings to a nested dict (values parsed as TOML when possible)."""
    out = json.loads(json.dumps(data))
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r} must look like section.field=value")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        node = out
        parts = key.strip().split(".")
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {p} is not a section")
        node[parts[-1]] = value
    return out


def _merge(base: dict, top: dict) -> dict:
    """``base`` with ``top``'s values over it, table by table."""
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_config(cls: type[T], path: str | Path | None = None,
                overrides: list[str] | None = None, base: Any = None) -> T:
    """Defaults of ``cls`` (or the config ``base``, e.g. a preset), updated by the config
    file at ``path`` (TOML, or the JSON a run folder stores: every saved config is accepted
    back), then by ``overrides``."""
    data: dict = to_dict(base) if base is not None else {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ValueError(f"config file {path} does not exist")
        try:
            text = path.read_text()
            loaded = json.loads(text) if path.suffix == ".json" else tomllib.loads(text)
        except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"config file {path}: {e}") from e
        if not isinstance(loaded, dict):
            raise ValueError(f"config file {path}: expected a table of fields")
        data = _merge(data, loaded)
    data = apply_overrides(data, overrides or [])
    return from_dict(cls, data)


def default_dict(cls: type) -> dict:
    """The defaults of a config dataclass as a dict (fields without a default left out),
    without building an instance (whose validation may need fields to be set)."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            v = f.default
        elif f.default_factory is not dataclasses.MISSING:
            v = f.default_factory()
        else:
            continue
        out[f.name] = to_dict(v) if dataclasses.is_dataclass(v) else json.loads(
            json.dumps(v, default=str))
    return out


def check_resume(old: dict | None, new: dict, what: str, ignore: tuple[str, ...] = (),
                 fix: str = "use a new --out", defaults: dict | None = None) -> None:
    """The one resume check: a run folder (or checkpoint) ``what`` written with config ``old``
    may only be continued with ``new``, the fields in ``ignore`` aside (those a resume may
    change, e.g. planners added to an evaluation). ``defaults`` (the config class's
    defaults as a dict) fill the fields ``old`` lacks -- fields added to the config since it
    was written -- so older runs resume. ValueError naming the differing fields."""
    if old is None:
        return
    if defaults is not None:
        old = _merge(defaults, old)
    a = {k: v for k, v in old.items() if k not in ignore}
    b = {k: v for k, v in new.items() if k not in ignore}
    if a != b:
        diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
        raise ValueError(f"{what} was written with another config (fields {diff} differ); "
                         f"{fix}")


def write_json(path: str | Path, obj: Any) -> None:
    write_atomic(path, json.dumps(obj, indent=2, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    return str(o)


ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("fump-physics", "mujoco", "dm-control", "torch", "casadi", "osqp", "numpy")
"""The packages whose versions a run records (mujoco's version changes results)."""


@functools.cache
def provenance() -> dict[str, Any]:
    """What produced a run: the project's git commit (and whether the work tree had
    uncommitted changes to tracked files), Python's and the key packages' versions, and the
    SIMD level numpy and torch ran at (sim/__init__.py)."""
    import importlib.metadata
    import platform
    import subprocess

    def git(*a: str) -> str | None:
        try:
            r = subprocess.run(["git", "-C", str(ROOT), *a], capture_output=True, text=True,
                               timeout=10)
        except (OSError, subprocess.SubprocessError):
            return None
        return r.stdout.strip() if r.returncode == 0 else None

    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            versions[name] = None
    import os

    import sim

    status = git("status", "--porcelain", "--untracked-files=no")
    return {"commit": git("rev-parse", "HEAD"), "dirty": bool(status) if status is not None
            else None, "versions": versions,
            "simd": {"level": sim.SIMD_LEVEL, "machine": platform.machine(),
                     **{k: os.environ.get(k) for k in ("NPY_DISABLE_CPU_FEATURES",
                                                       "ATEN_CPU_CAPABILITY")}}}


def provenance_comment() -> str:
    """``provenance()`` as TOML comment lines (a saved config stays loadable by --config)."""
    p = provenance()
    v = ", ".join(f"{k} {x}" for k, x in p["versions"].items() if x)
    commit = (p["commit"] or "unknown") + (" (uncommitted changes)" if p["dirty"] else "")
    return f"# written at commit {commit}\n# with {v}\n"


def save_toml(path: str | Path, cfg: Any) -> None:
    """Save a resolved (nested) dataclass config as TOML, headed by the commit and package
    versions that wrote it (as comments: ``--config`` reads the file back)."""
    write_atomic(path, provenance_comment() + dumps_toml(to_dict(cfg)))


def write_provenance(folder: str | Path) -> None:
    """``provenance.json`` in a run folder: the commit and versions of the run."""
    write_json(Path(folder) / "provenance.json", provenance())


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def dumps_toml(data: dict) -> str:
    """TOML of a config dict: its sub-dicts as tables, a dict inside a list (a list of
    tables, e.g. a protocol's cells) as an inline table."""
    def key(k: str) -> str:
        return k if _BARE_KEY.match(k) else json.dumps(k)

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{key(k)} = {val(x)}" for k, x in v.items()) + " }"
        return json.dumps(str(v))

    lines, tables = [], []
    for k, v in data.items():
        (tables if isinstance(v, dict) else lines).append((k, v))
    out = [f"{k} = {val(v)}" for k, v in lines]

    def emit(prefix: str, d: dict) -> None:
        flat = [(k, v) for k, v in d.items() if not isinstance(v, dict)]
        out.append(f"\n[{prefix}]")
        out.extend(f"{k} = {val(v)}" for k, v in flat)
        for k, v in d.items():
            if isinstance(v, dict):
                emit(f"{prefix}.{k}", v)

    for k, v in tables:
        emit(k, v)
    return "\n".join(out).strip() + "\n"


# -- config fields read from the source, for the command line ---------------------------------


def field_source(where: str, path: str) -> tuple[str, str, str]:
    """(annotation, docstring, default) of config field ``path`` (dotted through nested config
    dataclasses) of the dataclass ``where`` = ``"module:Class"``, read from the source with
    ``ast``: nothing is imported, so the CLI builds its flags without loading torch or
    MuJoCo. A KeyError names a field that does not exist."""
    module, cls = where.split(":")
    *parents, name = path.split(".")
    for part in parents:
        ann = _class_fields(module, cls).get(part)
        if ann is None:
            raise KeyError(f"{where} has no field {part!r} (flag for {path!r})")
        module, cls = _resolve(module, ann[0])
    fields_ = _class_fields(module, cls)
    if name not in fields_:
        raise KeyError(f"{module}:{cls} has no field {name!r} (flag for {path!r})")
    return fields_[name]


@functools.cache
def _module_ast(module: str):
    import ast
    import importlib.util

    spec = importlib.util.find_spec(module)
    if spec is None or spec.origin is None:
        raise KeyError(f"no module {module!r}")
    return ast.parse(Path(spec.origin).read_text())


@functools.cache
def _class_fields(module: str, cls: str) -> dict[str, tuple[str, str, str]]:
    """{field: (annotation, docstring, default), as source text} of class ``cls`` of
    ``module``."""
    import ast

    tree = _module_ast(module)
    node = next((n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls), None)
    if node is None:
        raise KeyError(f"{module} has no class {cls!r}")
    out = {}
    body = node.body
    for i, stmt in enumerate(body):
        if isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name):
            nxt = body[i + 1] if i + 1 < len(body) else None
            doc = (nxt.value.value if isinstance(nxt, ast.Expr)
                   and isinstance(nxt.value, ast.Constant)
                   and isinstance(nxt.value.value, str) else "")
            out[stmt.target.id] = (ast.unparse(stmt.annotation), " ".join(doc.split()),
                                   "" if stmt.value is None else ast.unparse(stmt.value))
    return out


def _resolve(module: str, name: str) -> tuple[str, str]:
    """Where the class ``name`` used in ``module`` is defined: (module, class)."""
    import ast

    tree = _module_ast(module)
    if any(isinstance(n, ast.ClassDef) and n.name == name for n in tree.body):
        return module, name
    for n in tree.body:
        if isinstance(n, ast.ImportFrom) and n.level == 0:
            if any((a.asname or a.name) == name for a in n.names):
                return n.module, name
    raise KeyError(f"{module}: cannot find the class {name!r}")
