"""Who may import whom (docs/design.md): read from the source, function-local imports
included, so a circle cannot hide inside a function."""
from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sim", "models", "planners", "mpc", "experiments")


def import_graph() -> dict[str, set[str]]:
    """Module -> the project modules it imports anywhere in its source."""
    mods = {}
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            name = ".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            mods[name] = f
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for m, f in mods.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            graph[m] |= {n for n in names if n in mods and n != m}
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_import_circle():
    assert cycles(import_graph()) == []


def test_the_cycle_finder_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_the_layers_import_downwards():
    """experiments/ is the composition root; planners/ imports models/ and sim/, never
    experiments/; sim/ and mpc/ know nothing of learning, and mpc/ nothing of sim/."""
    graph = import_graph()

    def imports(prefix: str, target: str) -> list[tuple[str, str]]:
        return sorted((m, t) for m, ts in graph.items() if m.split(".")[0] == prefix
                      for t in ts if t.split(".")[0] == target)

    for low, high in (("planners", "experiments"), ("models", "experiments"),
                      ("models", "planners"), ("sim", "experiments"), ("sim", "models"),
                      ("sim", "planners"), ("mpc", "experiments"), ("mpc", "models"),
                      ("mpc", "planners"), ("mpc", "sim")):
        assert imports(low, high) == [], f"{low}/ imports {high}/"


ROOMS = {"kit": 0, "closedloop": 1, "stages": 2, "studies": 3, "bench": 3, "": 4}
"""experiments/'s rooms, lowest first (docs/design.md): a module imports its own room or a
lower one; studies and bench, on one floor, never each other. "" is the top: the CLI."""
TOP = {"experiments.cli", "experiments.cli_reference"}


def room_of(module: str) -> str:
    parts = module.split(".")
    if module in TOP:
        return ""
    assert len(parts) >= 2 and parts[1] in ROOMS, f"{module} lies in no room of {set(ROOMS)}"
    return parts[1]


def upward_arrows(graph: dict[str, set[str]]) -> list[tuple[str, str]]:
    """Imports between experiments/'s modules that go up a floor or sideways into another
    room (the package itself, which only pins the SIMD, is below every room)."""
    out = []
    for m, ts in graph.items():
        if not m.startswith("experiments."):
            continue
        for t in ts:
            if t == "experiments" or not t.startswith("experiments."):
                continue
            a, b = room_of(m), room_of(t)
            if a != b and ROOMS[b] >= ROOMS[a]:
                out.append((m, t))
    return sorted(out)


def test_experiments_is_in_rooms_with_no_upward_arrow():
    graph = import_graph()
    for m in graph:
        if m.startswith("experiments.") and m.count(".") == 1 and m not in TOP:
            assert m.split(".")[1] in ROOMS, f"{m}: a flat module outside the rooms"
    assert upward_arrows(graph) == []


def test_the_room_check_finds_an_upward_arrow():
    graph = {"experiments.kit.tables": {"experiments.stages.train"},
             "experiments.studies.guard": {"experiments.bench.main", "experiments.kit.stats"},
             "experiments.stages.train": {"experiments.kit.config", "experiments"},
             "experiments.cli": {"experiments.studies.guard"}}
    assert upward_arrows(graph) == [("experiments.kit.tables", "experiments.stages.train"),
                                    ("experiments.studies.guard", "experiments.bench.main")]


def test_the_protocol_code_hash_covers_every_module_that_can_change_a_score():
    """Every module the protocol reaches (its imports, transitively: the closed loop, the
    scorer, training, the planners, the physics) is a file that code_hash reads, so a change
    to any of them keeps the units before it apart from the ones after it."""
    from experiments.kit.code import hashed_files

    graph = import_graph()
    seen, todo = set(), ["experiments.studies.protocol"]
    while todo:
        m = todo.pop()
        if m not in seen:
            seen.add(m)
            todo += sorted(graph[m])
    assert {"sim.metrics", "experiments.stages.eval_closed", "mpc.tracking"} <= seen
    files = {f.relative_to(ROOT).as_posix() for f in hashed_files()}
    for m in seen:
        path = m.replace(".", "/")
        assert f"{path}.py" in files or f"{path}/__init__.py" in files, f"{m} is not hashed"


def test_sim_and_mpc_never_import_torch():
    for pkg in ("sim", "mpc"):
        for f in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                assert not any(n.split(".")[0] == "torch" for n in names), f


def test_markdown_tables_have_one_writer():
    """A table's rule is written by experiments.kit.tables.header only, so it cannot be counted
    wrong by hand (a string literal that starts with a rule, anywhere else, fails)."""
    found = []
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            if f.relative_to(ROOT).as_posix() == "experiments/kit/tables.py":
                continue
            for node in ast.walk(ast.parse(f.read_text())):
                if (isinstance(node, ast.Constant) and isinstance(node.value, str)
                        and (node.value.lstrip().startswith("|---")
                             or node.value.strip() == "---|")):
                    found.append(f"{f.relative_to(ROOT)}:{node.lineno}")
    assert found == []
