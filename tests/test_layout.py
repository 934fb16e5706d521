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


def test_sim_and_mpc_never_import_torch():
    for pkg in ("sim", "mpc"):
        for f in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                         [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                assert not any(n.split(".")[0] == "torch" for n in names), f


def test_markdown_tables_have_one_writer():
    """A table's rule is written by experiments.tables.header only, so it cannot be counted
    wrong by hand (a string literal that starts with a rule, anywhere else, fails)."""
    found = []
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            if f.relative_to(ROOT).as_posix() == "experiments/tables.py":
                continue
            for node in ast.walk(ast.parse(f.read_text())):
                if (isinstance(node, ast.Constant) and isinstance(node.value, str)
                        and (node.value.lstrip().startswith("|---")
                             or node.value.strip() == "---|")):
                    found.append(f"{f.relative_to(ROOT)}:{node.lineno}")
    assert found == []
