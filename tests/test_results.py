"""Every number of the README's results table is recomputed from a committed result file
(results/), so the table cannot drift from its data."""
from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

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


def test_the_committed_protocol_units_are_one_run_of_the_committed_protocol():
    """results/final-v1/units (results/README.md): every unit is of the protocol as it
    resolved at the run's commit (the copy results/final-v1/protocol.toml, hashed as
    written: later catalogue and config defaults do not enter it), from one commit, one
    code and one set of demonstrations; every planner drove every scene of every condition
    (test, test-dense, dev); and the README names the commit and counts the units there."""
    import hashlib
    import tomllib

    from experiments.studies.protocol import conditions, load_protocol, protocol_units

    cfg = load_protocol()
    folder = ROOT / "results" / cfg.name / "units"
    units = {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}
    assert units, f"{folder}: the committed units are missing"
    assert set(units) <= set(protocol_units(cfg))
    written = tomllib.loads((folder.parent / "protocol.toml").read_text())
    resolved = hashlib.sha256(json.dumps(written, sort_keys=True, default=str).encode())
    assert {u["protocol_sha256"] for u in units.values()} == {resolved.hexdigest()}
    assert len({u["code_sha256"] for u in units.values()}) == 1
    assert len({u["provenance"]["commit"] for u in units.values()}) == 1
    assert not any(u["provenance"]["dirty"] for u in units.values())
    assert len({u["data_sha256"] for u in units.values() if u["unit"] != "references"}) <= 1
    scenes = 14 * cfg.episodes
    for name, u in units.items():
        assert u["unit"] == name and sorted(u["conditions"]) == sorted(
            c for c, *_ in conditions(cfg))
        for cond, records in u["conditions"].items():
            per_planner: dict[str, set] = {}
            for r in records:
                per_planner.setdefault(r["planner"], set()).add((r["family"], r["k"]))
            assert per_planner and all(len(s) == scenes for s in per_planner.values()), (
                name, cond)
    commit = next(iter(units.values()))["provenance"]["commit"]
    readme = " ".join((ROOT / "README.md").read_text().split())  # prose, however wrapped
    assert f"at commit `{commit[:7]}`" in readme
    every = len(protocol_units(cfg))
    count = (f"all {every} units" if len(units) == every else f"({len(units)} of {every} so")
    assert count in readme
    assert f"add --detach <worktree> {commit[:7]}" in (ROOT / "results" / "README.md").read_text()


def test_the_protocol_dev_scenes_reproduce_the_committed_dev_runs():
    """The protocol trains recipe v5 on the same demonstrations (the same manifest sha256
    as data/road-n400) with the same seeds as results/dev-2026-12-21-v5: on the 30 held-out
    dev scenes both drove, its dev condition gives those runs' per-scene scores exactly."""
    from experiments.stages.closed_scores import ClosedResult
    from experiments.studies.guard import per_seed_scene_of_results
    from experiments.studies.protocol import load_protocol

    cfg = load_protocol()
    dev = ROOT / "results" / "dev-2026-12-21-v5"
    old = per_seed_scene_of_results(ClosedResult.read(dev / "eval_closed.json"),
                                    json.loads((dev / "config.json").read_text()))
    checked, units = 0, 0
    for path in sorted((ROOT / "results" / cfg.name / "units").glob("*-s*.json")):
        variant, _, seed = path.stem.rpartition("-s")
        if variant not in old or int(seed) not in old[variant]:
            continue
        units += 1
        unit = json.loads(path.read_text())
        new = {(r["family"], r["k"]): r["scores"] for r in unit["conditions"]["dev"]}
        for scene, values in old[variant][int(seed)].items():
            assert {k: new[scene][k] for k in values} == values, (path.stem, scene)
            checked += 1
    assert checked == 30 * units


def test_the_readme_test_results_are_the_protocol_findings(tmp_path):
    """Once every unit of the protocol is in, its findings (results/<name>/findings.json)
    are in the README as the protocol prints them (the Findings paragraph and the tables of
    experiments.studies.protocol.results_tables), so a table cannot drift from its data; before
    that, the README reports no test figure."""
    from experiments.studies.protocol import load_protocol, protocol_units, results_tables

    cfg = load_protocol()
    folder = ROOT / "results" / cfg.name
    readme = (ROOT / "README.md").read_text()
    units = sorted(p.stem for p in (folder / "units").glob("*.json"))
    if not (folder / "findings.json").exists():
        assert units != sorted(protocol_units(cfg))  # the last unit brings the findings
        assert "### Test results" not in readme
        return
    found = json.loads((folder / "findings.json").read_text())
    section = readme.split("### Test results", 1)[1].split("\n## ", 1)[0]
    quoted = section.replace("\n> ", "\n")  # the paragraph is a blockquote, wrapped
    assert found["findings"] in " ".join(quoted.split())
    assert results_tables(found) in section


def test_the_protocol_findings_are_recomputed_from_its_units():
    """findings.json's answer (fump against ego_only on the test scenes, Holm over the
    primary endpoints) and findings.md are what the committed units give: the bootstrap is
    seeded, so recomputing them with this checkout's statistics reproduces every figure."""
    from experiments.studies.protocol import (
        findings_paragraph,
        load_protocol,
        primary_endpoints,
        protocol_units,
        results_tables,
    )

    cfg = load_protocol()
    folder = ROOT / "results" / cfg.name
    if not (folder / "findings.json").exists():
        return
    every = protocol_units(cfg)
    units = {u: json.loads((folder / "units" / f"{u}.json").read_text()) for u in every}
    records = [r for u in every for r in units[u]["conditions"]["test"]]
    prim = primary_endpoints(records, cfg)
    found = json.loads((folder / "findings.json").read_text())
    assert (json.dumps(prim, sort_keys=True)
            == json.dumps(found["conditions"]["test"]["primary"], sort_keys=True))
    assert found["findings"] == findings_paragraph(prim)
    assert sorted(found["units"]) == sorted(every)
    assert (folder / "findings.md").read_text() == (
        "# Findings\n\n" + found["findings"] + "\n\n" + results_tables(found))


def test_the_v2_statistics_on_final_v1s_units():
    """ProtocolConfig.statistics = "v2" on the committed units of final-v1 (a reading, not
    its findings, which stay v1's): held-out success's detectable difference on the t line
    is 15 % above the normal line (0.122 against 0.106: the seed term dominates, about 7.5
    degrees of freedom), PDMS's barely moves (the scene term dominates); +0.027 PDMS is
    said to be out of reach by seeds at 100 scenes, with what would reach it, where v1
    printed None; IQM and the probability of improvement stand beside the mean."""
    import dataclasses

    from experiments.studies.protocol import (
        findings_paragraph,
        load_protocol,
        primary_endpoints,
        protocol_units,
    )

    cfg = load_protocol()
    folder = ROOT / "results" / cfg.name
    every = protocol_units(cfg)
    records = [r for u in every
               for r in json.loads((folder / "units" / f"{u}.json").read_text())
               ["conditions"]["test"]]
    v1 = {r["endpoint"]: r for r in primary_endpoints(records, cfg, n_boot=500)["endpoints"]}
    prim = primary_endpoints(records, dataclasses.replace(cfg, statistics="v2"), n_boot=500)
    v2 = {r["endpoint"]: r for r in prim["endpoints"]}
    assert v2["held_out/success"]["detectable"] == pytest.approx(0.1225, abs=5e-4)
    assert v1["held_out/success"]["detectable"] == pytest.approx(0.1064, abs=5e-4)
    assert v2["held_out/pdms"]["detectable"] == pytest.approx(
        v1["held_out/pdms"]["detectable"], rel=0.02)
    pdms = v2["held_out/pdms"]["reach"]
    assert pdms["seeds_needed"] is None and pdms["combination"] is not None
    assert pdms["text"].startswith("not reachable by seeds at 100 scenes")
    assert pdms["seed_term_detects"] > 0.027 and pdms["scene_term_detects"] > 0.027
    text = findings_paragraph(prim)
    assert "None" not in text and "P(improvement)" in text and "IQM" in text
    for r in v2.values():
        poi = r["stratified"]["probability_of_improvement"]
        assert 0.0 <= poi["ci95"][0] <= poi["point"] <= poi["ci95"][1] <= 1.0
    with pytest.raises(ValueError, match="ProtocolConfig.statistics: 'v3'"):
        dataclasses.replace(cfg, statistics="v3")


def test_the_restatement_prints_one_row_per_primary_endpoint():
    from experiments.studies.restate import table

    lines = table(n_boot=200)
    assert lines[0].startswith("| endpoint | detectable, z (v1) | detectable, t (v2) | df")
    rows = lines[2:]
    assert [r.split(" | ")[0] for r in rows] == ["| held_out/success", "| held_out/pdms",
                                                  "| long_tail/success", "| long_tail/pdms"]
    assert "not reachable by seeds at 100 scenes" in rows[1]


def test_the_final_v2_units_are_one_run_of_protocol_v2():
    """results/final-v2/units (results/README.md): every committed unit is of
    protocol-v2.toml as it resolves (its copy results/final-v2/protocol.toml, written at
    c30d64b, holds the cells as strings: a save_toml bug fixed since), from one commit,
    one code and one set of demonstrations, planned in the protocol's lock-step batches;
    every planner of a unit drove every scene its unit drives (the main units and the
    references: every condition on the protocol's scenes; a cell's: the test condition on
    its own family's scenes), and results/README.md names the commit."""
    import tomllib

    from experiments.kit.config import CONFIG_DIR
    from experiments.stages.eval_closed import EvalClosedConfig
    from experiments.studies.protocol import (
        REFERENCES_UNIT,
        learned_units,
        load_protocol,
        protocol_hash,
        protocol_units,
        scene_set,
    )

    cfg = load_protocol(CONFIG_DIR / "protocol-v2.toml")
    folder = ROOT / "results" / cfg.name / "units"
    units = {p.stem: json.loads(p.read_text()) for p in sorted(folder.glob("*.json"))}
    assert units and set(units) <= set(protocol_units(cfg))
    # A field added to ProtocolConfig since changes this hash: then hash the file as it
    # resolved at the units' commit instead.
    assert {u["protocol_sha256"] for u in units.values()} == {protocol_hash(cfg)}
    written = tomllib.loads((folder.parent / "protocol.toml").read_text())
    assert written["test_seed"] == cfg.test_seed and written["name"] == cfg.name
    assert len({u["code_sha256"] for u in units.values()}) == 1
    assert len({u["provenance"]["commit"] for u in units.values()}) == 1
    assert not any(u["provenance"]["dirty"] for u in units.values())
    assert len({u["data_sha256"] for u in units.values() if u["unit"] != REFERENCES_UNIT}) <= 1
    assert {u["batch_scenes"] for u in units.values()} == {cfg.batch_scenes}
    spec = learned_units(cfg)
    for name, u in units.items():
        cell = cfg.cell(spec[name].cell) if name in spec and spec[name].cell else None
        conds = ["test"] if cell else list(cfg.conditions)
        scenes = set(EvalClosedConfig(**scene_set(cfg, cell)).scenes)
        assert u["unit"] == name and sorted(u["conditions"]) == sorted(conds), name
        for cond, records in u["conditions"].items():
            per_planner: dict[str, set] = {}
            for r in records:
                per_planner.setdefault(r["planner"], set()).add((r["family"], r["k"]))
            assert per_planner and all(s == scenes for s in per_planner.values()), (name, cond)
    commit = next(iter(units.values()))["provenance"]["commit"]
    assert f"add --detach <worktree> {commit[:7]}" in (ROOT / "results" / "README.md").read_text()
