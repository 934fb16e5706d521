"""End-to-end smoke tests of the command line with tiny settings."""

import json
from pathlib import Path

import pytest

from experiments.cli import main


def test_demo_writes_png_json_and_config(tmp_path):
    out = tmp_path / "demo"
    rc = main(["demo", "--quiet", "--family", "intersection", "--vehicles", "4",
               "--set", "duration=5.0", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary["vehicles"]) == 4 and summary["upright"]
    assert (out / "topdown.png").stat().st_size > 10_000
    assert "family = \"intersection\"" in (out / "config.toml").read_text()


def test_demo_bad_override_is_a_clear_error(tmp_path, capsys):
    rc = main(["demo", "--quiet", "--set", "map.colour=3", "--out", str(tmp_path / "x")])
    assert rc == 2
    assert "colour" in capsys.readouterr().err
    # Shorter than a scene rollout allows: the demo's own field is named, nothing written.
    rc = main(["demo", "--quiet", "--set", "duration=3.0", "--out", str(tmp_path / "y")])
    assert rc == 2
    assert "DemoConfig.duration" in capsys.readouterr().err
    assert not (tmp_path / "y").exists()


def test_study_runs_every_stage_end_to_end(tmp_path):
    """A miniature `fump study`: data, training, open and closed loop, one report."""
    from experiments.cli import main

    toml = tmp_path / "tiny.toml"
    toml.write_text('scenes = 4\nsplit = [0.5, 0.5, 0.0]\nvariants = ["ego_only"]\n'
                    'steps = 4\nbatch_size = 4\n'
                    'rule_planners = ["idm"]\nsplits = ["adversarial"]\nworkers = 1\n'
                    'animate_family = "cut_in"\n'
                    '[closed_loop]\ngoal_time = 6.0\n[closed_loop.scenario]\nduration = 8.0\n')
    out = tmp_path / "study"
    assert main(["study", "--config", str(toml), "--out", str(out), "--quiet"]) == 0
    report = (out / "report.md").read_text()
    for part in ("## Findings", "## Demonstrations", "## Training", "## Open-loop evaluation",
                 "## Closed-loop evaluation", "## Stage times", "## Glossary", "| ego_only |",
                 "| idm |", "cut_in-0-ego_only.gif", "cut_in-0-ego_only.mp4"):
        assert part in report, part
    assert report.index("## Findings") < report.index("## Demonstrations")
    assert "nan" not in report.lower()
    heads = [ln for ln in report.splitlines() if ln.startswith("#")]
    assert heads[0].startswith("# ") and not any(h.startswith("# ") for h in heads[1:])
    assert (out / "eval-closed" / "cut_in-0-ego_only.gif").is_file()
    assert (out / "eval-closed" / "cut_in-0-ego_only.mp4").is_file()
    assert (out / "train" / "ego_only" / "last.pt").is_file()
    # A rerun resumes: the first run's stage times are kept beside the resume's.
    assert main(["study", "--config", str(toml), "--out", str(out), "--quiet"]) == 0
    runs = json.loads((out / "stage_times.json").read_text())
    assert len(runs) == 2 and runs[0]["seconds"]["train"] > runs[1]["seconds"]["train"]
    assert "| resume 1 |" in (out / "report.md").read_text()
    # --until stops after a stage (here on the finished folder: only the data stage runs).
    assert main(["study", "--config", str(toml), "--out", str(out), "--quiet",
                 "--until", "data"]) == 0
    assert list(json.loads((out / "stage_times.json").read_text())[-1]["seconds"]) == ["data"]


def test_study_bad_preset_and_field(tmp_path, capsys):
    from experiments.cli import main

    assert main(["study", "--preset", "huge", "--out", str(tmp_path)]) == 2
    assert "unknown preset" in capsys.readouterr().err
    assert main(["study", "--set", "episodes=0", "--out", str(tmp_path)]) == 2
    assert "StudyConfig.episodes" in capsys.readouterr().err


def test_missing_checkpoint_and_interrupt_are_one_line(tmp_path, capsys, monkeypatch):
    """A user error (a checkpoint that is not there) and Ctrl-C end in one line on stderr
    with exit codes 2 and 130, no traceback."""
    from experiments import cli

    missing = tmp_path / "missing.pt"
    assert cli.main(["eval-closed", "--planner", str(missing), "--out",
                     str(tmp_path / "ev")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing.pt" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "ev").exists()  # no empty run folder left behind
    assert cli.main(["train", "--data", str(tmp_path / "nodata"), "--out",
                     str(tmp_path / "tr")]) == 2
    assert "nodata" in capsys.readouterr().err and not (tmp_path / "tr").exists()
    (tmp_path / "kept").mkdir()  # a folder that existed before is never removed
    assert cli.main(["eval-closed", "--planner", str(missing), "--out",
                     str(tmp_path / "kept")]) == 2
    assert (tmp_path / "kept").is_dir()
    capsys.readouterr()

    def interrupted(cfg, out):
        raise KeyboardInterrupt

    monkeypatch.setattr("experiments.stages.probe.run_probe", interrupted)
    assert cli.main(["probe", "--data", str(tmp_path)]) == 130
    assert "rerun the same command to resume" in capsys.readouterr().err


def test_every_subcommand_has_a_description_an_example_and_help_for_every_flag():
    from experiments.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, sp in sub.choices.items():
        assert sp.description, name
        assert sp.epilog and sp.epilog.startswith("example:") and f"fump {name}" in sp.epilog
        for action in sp._actions:
            if action.dest != "help":
                assert action.help, f"{name} {action.option_strings or action.dest}"
        text = sp.format_help()
        assert "(default: None)" not in text and "(default: False)" not in text


def test_study_presets_are_the_shipped_toml_files():
    from experiments.kit.config import load_config
    from experiments.studies.study import CONFIG_DIR, PRESETS, StudyConfig

    assert sorted(p.name for p in CONFIG_DIR.glob("study-*.toml")) == [
        "study-full.toml", "study-quick.toml"]
    assert PRESETS["quick"] == StudyConfig()  # the quick preset is the defaults, spelt out
    full = load_config(StudyConfig, CONFIG_DIR / "study-full.toml")
    assert full == PRESETS["full"] and full.train_seeds == 3 and len(full.variants) == 5


@pytest.mark.parametrize("recipe", ["train-v2.toml", "train-v5.toml"])
def test_shipped_training_recipe_is_the_command_it_documents(recipe):
    """experiments/configs/train-v2.toml, which the sweeps start from, and train-v5.toml
    are the configs that the `fump train` command written in their own headers builds (read
    from the file, so editing either one alone fails here)."""
    import shlex

    from experiments.cli import _overrides, build_parser
    from experiments.kit.config import load_config
    from experiments.stages.train import TrainConfig
    from experiments.studies.study import CONFIG_DIR

    path = CONFIG_DIR / recipe
    header = [line[1:].strip() for line in path.read_text().splitlines()
              if line.startswith("#")]
    start = next(i for i, line in enumerate(header) if line.startswith("fump train"))
    command = ""
    for line in header[start:]:
        command += " " + line.removesuffix("\\").strip()
        if not line.endswith("\\"):
            break
    argv = shlex.split(command)[1:]
    assert argv[0] == "train" and "--steps" in argv
    shipped = load_config(TrainConfig, path)
    assert shipped == load_config(TrainConfig, None, _overrides(build_parser().parse_args(argv)))
    assert shipped.steps == 3000 and shipped.model.variant == "fump"


def test_config_field_flags_come_from_the_dataclasses():
    """A flag of a config field takes its type, help and default from the dataclass (read
    from the source: building the parser imports neither torch nor MuJoCo) and sets that
    field, nested ones included."""
    import argparse
    import subprocess
    import sys

    from experiments.cli import _field, _overrides, build_parser

    args = build_parser().parse_args(["train", "--steps", "5", "--variant", "ego_only",
                                      "--set", "lr=0.01"])
    assert _overrides(args) == ["lr=0.01", 'model.variant="ego_only"', "steps=5"]
    train = build_parser()._subparsers._group_actions[0].choices["train"]
    helps = {a.option_strings[0]: a.help for a in train._actions if a.option_strings}
    assert helps["--steps"] == "Optimiser steps. (config default: 2000)"
    args = build_parser().parse_args(["eval-closed", "--planner", "idm", "--planner", "expert",
                                      "--tracker", "stanley"])
    assert _overrides(args) == ['planners=["idm", "expert"]', 'closed_loop.tracker="stanley"']
    with pytest.raises(KeyError, match="no field 'stepz'"):
        _field(argparse.ArgumentParser(), "--stepz", "experiments.stages.train:TrainConfig",
               "stepz")
    code = ("import sys; from experiments.cli import build_parser; build_parser(); "
            "print(sorted(m for m in ('torch', 'mujoco') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"


@pytest.mark.parametrize("argv", [["demo"], ["generate", "--set", "scenes=30"],
                                  ["train", "--variant", "ego_only"],
                                  ["eval-closed", "--planner", "idm"], ["study"]],
                         ids=lambda a: a[0])
def test_out_naming_an_existing_file_is_one_line_and_leaves_it(argv, tmp_path, capsys,
                                                              monkeypatch):
    """Defect 3: --out pointing at an existing file is refused before any work (exit 2, one
    line naming it), and the file is left as it was."""
    from experiments.cli import main

    monkeypatch.chdir(tmp_path)
    target = tmp_path / "notes.txt"
    target.write_text("keep me\n")
    assert main([*argv, "--out", str(target), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "notes.txt" in err[0] and "existing file" in err[0]
    assert target.read_text() == "keep me\n"
    assert not (tmp_path / "runs").exists()


def test_sysid_never_writes_into_the_package_by_default():
    """Defect 7 (sysid): without --out the fit goes to a run folder; the MPC's own
    mpc/params/<vehicle>.json changes only when it is named."""
    from experiments.stages.sysid import default_out
    from mpc.model import PARAMS_DIR

    out = default_out("car")
    assert out == Path("runs/sysid/car.json")
    assert not out.resolve().is_relative_to(PARAMS_DIR.resolve())


def test_animate_workers_and_leftover_folders_fail_at_the_start(tmp_path, capsys,
                                                               monkeypatch):
    """Defect 6: --animate naming no planner of the run, a family outside the splits or an
    episode index out of range, and --workers below 1, are one-line errors before any
    episode; a failing command leaves neither runs/ nor --out's missing parents behind."""
    import time

    from experiments.cli import main

    monkeypatch.chdir(tmp_path)
    cases = [
        (["eval-closed", "--planner", "idm", "--scenarios", "adversarial", "--episodes", "1",
          "--animate", "fump:cut_in"], "no planner of this run"),
        (["eval-closed", "--planner", "idm", "--scenarios", "adversarial",
          "--animate", "idm:uturn"], "in none of the splits"),
        (["eval-closed", "--planner", "idm", "--scenarios", "adversarial", "--episodes", "1",
          "--animate", "idm:cut_in:3"], "episode index"),
        (["eval-closed", "--planner", "idm", "--workers", "0"], "--workers must be >= 1"),
        (["generate", "--workers", "-2", "--set", "scenes=30"], "--workers must be >= 1"),
        (["eval-closed", "--planner", str(tmp_path / "missing.pt")], "missing.pt"),
    ]
    for argv, message in cases:
        t0 = time.perf_counter()
        assert main([*argv, "--quiet"]) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and message in err[0], (argv, err)
        assert time.perf_counter() - t0 < 60, argv  # refused at the start, not after episodes
        assert not (tmp_path / "runs").exists(), argv
    assert main(["eval-closed", "--planner", str(tmp_path / "missing.pt"), "--out",
                 str(tmp_path / "new" / "deeper" / "ev")]) == 2
    assert not (tmp_path / "new").exists()


def test_pictures_say_what_they_draw():
    """Defect 8: the data-stats legend counts every future, not only the drawn ones; the
    demo's zoomed panel centres on the densest group of final positions."""
    import numpy as np

    from experiments.stages.data_tools import legend_label
    from experiments.stages.demo import ZOOM_M, zoom_centre

    assert legend_label("turn_left", 300, 4512) == "turn_left (300 drawn of 4,512)"
    assert legend_label("uturn", 117, 117) == "uturn (117)"
    xy = np.array([[200.0, 0.0], [0.0, 0.0], [10.0, 5.0], [-12.0, 3.0], [-150.0, 40.0]])
    assert np.array_equal(zoom_centre(xy), [0.0, 0.0])
    assert (np.abs(xy[1:4] - zoom_centre(xy)) < ZOOM_M / 2).all()


def test_every_row_of_the_command_table_names_functions_the_runner_can_call():
    """The command table's strings resolve, and every function it names asks only for
    arguments the runner gives (a typo in a row, or a renamed parameter, fails here and not
    in a user's run)."""
    import dataclasses
    import inspect

    from experiments.cli import COMMANDS, _plain_dests, _resolve, build_parser

    base = {"cfg", "out", "progress", "workers", "backend", "address"}
    assert [c.name for c in COMMANDS] == list(
        build_parser()._subparsers._group_actions[0].choices)
    for cmd in COMMANDS:
        plain = set(_plain_dests(cmd))
        if cmd.config:
            assert dataclasses.is_dataclass(_resolve(cmd.config)), cmd.name
        given = {"run": base | plain, "load": {"path", "overrides"} | base | plain,
                 "text": {"res", "cfg", "out", "minutes"} | plain,
                 "out": {"cfg"} | plain}
        if cmd.out and ":" not in cmd.out and cmd.config:  # a format: of the default config
            try:
                cfg = _resolve(cmd.config)()
            except ValueError:  # a config with a required field (sweep's grid)
                cfg = None
            if cfg is not None:
                cmd.out.format(cfg=cfg, **{d: "x" for d in plain})
        for role in given:
            name = getattr(cmd, role)
            if name is None or (role == "out" and ":" not in name):
                continue
            params = inspect.signature(_resolve(name)).parameters.values()
            needed = {p.name for p in params if p.default is inspect.Parameter.empty}
            assert needed <= given[role], (cmd.name, role, needed - given[role])
