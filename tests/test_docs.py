"""The README and docs/: links that resolve inside the repository, a command reference that
is the parser's own --help, and a README short enough to be read."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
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
    assert OUTSIDE not in text and "](../" not in text, f"{doc.name} points outside"
    first = re.findall(r"(?<![`\w])(I|I've|I'm|my|we|our|We|Our)(?![`\w'])", text)
    assert not first, f"{doc.name}: first person {sorted(set(first))}"


def test_the_link_check_catches_a_dead_link(tmp_path):
    doc = tmp_path / "x.md"
    doc.write_text("see [the design](design.md) and [a site](https://example.org)\n")
    assert links(doc) == ["design.md", "https://example.org"]
    assert not (doc.parent / "design.md").exists()


def test_readme_is_for_users():
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 250
    assert "runs/guard/" not in text and "session" not in text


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
