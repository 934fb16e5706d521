"""End-to-end smoke tests of the command line with tiny settings."""

import json

from experiments.cli import main


def test_demo_writes_png_json_and_config(tmp_path):
    out = tmp_path / "demo"
    rc = main(["demo", "--quiet", "--family", "intersection", "--vehicles", "4",
               "--set", "duration=3.0", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["vehicles"]) == 4 and summary["upright"]
    assert (out / "topdown.png").stat().st_size > 10_000
    assert "family = \"intersection\"" in (out / "config.toml").read_text()


def test_demo_bad_override_is_a_clear_error(tmp_path, capsys):
    rc = main(["demo", "--quiet", "--set", "map.colour=3", "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "colour" in capsys.readouterr().err
