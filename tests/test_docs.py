"""The README and docs/: links that resolve inside the repository, a command reference that
is the parser's own --help, a README short enough to be read, and a record whose index
names every entry."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")),
        *sorted((ROOT / "docs" / "results").glob("*.md"))]
RECORD = ROOT / "docs" / "results.md"
ENTRIES = ROOT / "docs" / "results"
LINK = re.compile(r"\]\(([^)\s]+)\)")
PACKAGES = ("sim", "models", "planners", "mpc", "experiments", "tests")
OUTSIDE = "../" + "shared"
"""The folder beside the repository that a clone does not have (spelt so this file passes)."""


def links(path: Path) -> list[str]:
    return LINK.findall(path.read_text())


def test_the_docs_exist():
    names = {p.name for p in DOCS}
    assert {"design.md", "metrics.md", "cli.md", "results.md", "performance.md",
            "integrations.md"} <= names


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_relative_links_resolve_inside_the_repository(doc: Path):
    for target in links(doc):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        path = (doc.parent / target.split("#")[0]).resolve()
        assert path.is_relative_to(ROOT), f"{doc.name}: link {target} leaves the repository"
        assert path.exists(), f"{doc.name}: dead link {target}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_no_path_outside_the_repository_and_no_first_person(doc: Path):
    text = doc.read_text()
    assert OUTSIDE not in text, f"{doc.name} points outside"
    first = re.findall(r"(?<![`\w])(I|I've|I'm|my|we|our|We|Our)(?![`\w'])", text)
    assert not first, f"{doc.name}: first person {sorted(set(first))}"


def test_the_link_check_catches_a_dead_link(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("see [the design](design.md) and [a site](https://example.org)\n")
    assert links(doc) == ["design.md", "https://example.org"]
    assert not (doc.parent / "design.md").exists()


def long_prose_lines(text: str, width: int = 100) -> list[str]:
    """Lines of prose longer than `width` characters: tables (lines that start with `|`)
    and fenced code blocks aside."""
    out, code = [], False
    for line in text.splitlines():
        if line.startswith("```"):
            code = not code
        elif not code and not line.startswith("|") and len(line) > width:
            out.append(line)
    return out


def test_readme_is_for_users():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert "runs/guard/" not in text and "session" not in text
    assert long_prose_lines(text) == []


def test_the_prose_line_check_skips_tables_and_code():
    long = "x" * 101
    assert long_prose_lines(f"short\n{long}\n") == [long]
    assert long_prose_lines(f"| {long} |\n```\n{long}\n```\n") == []


def index_rows(text: str) -> list[list[str]]:
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in text.splitlines() if line.startswith("| [")]
    return rows


def test_the_record_is_an_index_over_one_file_per_entry():
    """docs/results.md lists every file of docs/results/ once, newest first, each row with
    its question, split and status (standing, superseded by a named entry, or historical);
    each entry links back to the index, and the README links the standing answer's entry."""
    rows = index_rows(RECORD.read_text())
    linked = [re.search(r"\]\(results/([^)]+)\)", r[0]).group(1) for r in rows]
    assert sorted(linked) == sorted(p.name for p in ENTRIES.glob("*.md"))
    assert len(set(linked)) == len(linked)
    dated = [n[:10] for n in linked if n[0].isdigit()]
    assert dated == sorted(dated, reverse=True)
    for row, name in zip(rows, linked, strict=True):
        assert len(row) == 4 and all(row), f"index row of {name} lacks a column"
        status = row[3].strip("*")
        assert status.startswith(("standing", "superseded by [", "partly superseded",
                                  "historical")), f"{name}: status {row[3]!r}"
        entry = (ENTRIES / name).read_text().splitlines()
        assert entry[0].startswith("# ") and "](../results.md)" in entry[2], name
    answer = [n for r, n in zip(rows, linked, strict=True) if "the answer" in r[3]]
    assert len(answer) == 1
    assert f"](docs/results/{answer[0]})" in (ROOT / "README.md").read_text()


def test_cli_reference_is_the_parsers_help():
    """docs/cli.md is what `python -m experiments.cli_reference` writes from the parser: a
    flag or command added without rewriting it fails here."""
    from experiments.cli import build_parser
    from experiments.cli_reference import DOC, _subcommands, reference

    text = DOC.read_text()
    assert text == reference(), "docs/cli.md is stale: run python -m experiments.cli_reference"
    for name, sub in _subcommands(build_parser()).items():
        assert f"## fump {name}\n" in text
        for action in sub._actions:
            for flag in action.option_strings:
                assert flag in text, f"fump {name} {flag} missing from docs/cli.md"


def test_code_cites_the_in_repository_design_and_metrics():
    """Docstrings cite docs/design.md, docs/metrics.md and docs/results.md, which a clone
    has, never the founding drafts beside the repository (DESIGN, METRICS, FACTS, STYLE)."""
    bad = []
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            text = f.read_text()
            for m in re.finditer(r"(?<![/\w])(DESIGN|METRICS|FACTS|STYLE)\.md|"
                                 + re.escape(OUTSIDE), text):
                bad.append(f"{f.relative_to(ROOT)}: {m.group(0)}")
    assert not bad, bad
