"""Every number of the README's results table is recomputed from a committed result file
(results/), so the table cannot drift from its data."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def readme_rows(text: str) -> list[dict]:
    """The rows of the first table under '## Results': planner, PDMS, DAC, success and the
    result folder they come from (the last column, a link into results/)."""
    section = text.split("## Results", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 5 or cells[0] in ("planner", "") or set(cells[1]) <= {"-"}:
            continue
        link = re.search(r"\((results/[^)]+)\)", cells[4])
        assert link, f"README results row {cells[0]!r} names no results/ folder"
        rows.append({"planner": cells[0], "pdms": float(cells[1]), "dac": float(cells[2]),
                     "success": float(cells[3]), "source": link.group(1)})
    return rows


def recomputed(row: dict, root: Path = ROOT) -> dict[str, float]:
    """The row's PDMS, DAC and success from its folder's eval_closed.json: a learned
    variant's mean over its training seeds (over_seeds, held-out split), a rule-based
    planner's held-out row."""
    res = json.loads((root / row["source"] / "eval_closed.json").read_text())
    name = row["planner"].split(" (")[0]
    if name in res["splits"]["held_out"]:
        r = res["splits"]["held_out"][name]
        return {k: float(r[k]) for k in ("pdms", "dac", "success")}
    groups = res["over_seeds"]["held_out"]
    g = next(g for g in groups if g.split(" ")[0] == name)
    return {k: float(np.mean(groups[g][k]["values"])) for k in ("pdms", "dac", "success")}


def mismatches(text: str, root: Path = ROOT) -> list[str]:
    out = []
    for row in readme_rows(text):
        got = recomputed(row, root)
        for k, nd in (("pdms", 3), ("dac", 2), ("success", 2)):
            if round(got[k], nd) != row[k]:
                out.append(f"{row['planner']} {k}: README {row[k]}, {row['source']} "
                           f"{got[k]:.{nd}f}")
    return out


def test_the_readme_results_are_the_committed_result_files():
    text = (ROOT / "README.md").read_text()
    rows = readme_rows(text)
    assert len(rows) >= 4
    assert mismatches(text) == []
    for row in rows:
        cfg = json.loads((ROOT / row["source"] / "config.json").read_text())
        assert cfg["seed"] == 7000  # these are dev-scene results, and say so
    assert "dev" in text.split("## Results", 1)[1].split("\n## ", 1)[0]


def test_an_edited_number_or_result_file_fails(tmp_path):
    import shutil

    text = (ROOT / "README.md").read_text()
    row = readme_rows(text)[0]
    edited = text.replace(f"| {row['planner']} | {row['pdms']:.3f} |",
                          f"| {row['planner']} | {row['pdms'] + 0.01:.3f} |", 1)
    assert edited != text and len(mismatches(edited)) == 1
    # The result file edited instead: the README's number no longer matches it.
    shutil.copytree(ROOT / "results", tmp_path / "results")
    path = tmp_path / row["source"] / "eval_closed.json"
    res = json.loads(path.read_text())
    res["splits"]["held_out"][row["planner"]]["pdms"] -= 0.02
    path.write_text(json.dumps(res))
    found = mismatches(text, tmp_path)
    assert len(found) == 1 and found[0].startswith(f"{row['planner']} pdms: README")
