"""The long tail (experiments.stages.long_tail): OPTICS clusters on hand-made futures with a known
answer, the assignment of new trajectories, the model's file, the closed loop's reference
windows against the samples' futures on a real log, and the split built from the flags."""

import numpy as np
import pytest

from experiments.closedloop.splits import SPLITS, in_split
from experiments.stages import long_tail as lt
from experiments.stages.closed_scores import ClosedResult, split_tables, tail_summary
from experiments.stages.eval_closed import EvalClosedConfig, split_note
from sim.dataset import episode_samples
from sim.episode import run_episode
from sim.scenarios import ScenarioConfig, sample_scenario


def _futures(rng, n, kind):
    """n ego futures (n, 6, 2) at 0.5 s steps: straight on at 10 m/s, a left turn, or a
    stop, each with 0.1 m of noise."""
    t = 0.5 * np.arange(1, 7)
    if kind == "straight":
        base = np.stack([10.0 * t, 0.0 * t], -1)
    elif kind == "left":
        a = t / 3.0 * np.pi / 2
        base = 15.0 * np.stack([np.sin(a), 1 - np.cos(a)], -1)
    else:
        base = np.stack([4.0 * t - 0.6 * t ** 2, 0.0 * t], -1)
    return base[None] + 0.1 * rng.standard_normal((n, 6, 2))


def test_the_tail_is_the_smallest_clusters_and_new_windows_join_their_nearest(tmp_path, rng):
    fut = np.concatenate([_futures(rng, 300, "straight"), _futures(rng, 40, "stop"),
                          _futures(rng, 12, "left")])
    labels, model = lt.fit(fut, lt.TailConfig(clusters=1, min_samples=5, eps=2.0))
    left = set(labels[-12:])
    assert len(left) == 1 and model.kept == tuple(left)  # the turn is the tail
    assert set(labels[:300]).isdisjoint(left) and set(labels[300:340]).isdisjoint(left)
    # New windows: a turn is in the tail, straight on is not, nothing near is noise.
    new = np.concatenate([_futures(rng, 1, "left"), _futures(rng, 1, "straight"),
                          _futures(rng, 1, "straight") + 50.0])
    got = model.assign(new)
    assert got[0] in model.kept and got[1] not in model.kept and got[2] == -1
    assert model.in_tail(new) and not model.in_tail(new[1:])
    # Never the largest cluster, whatever k asks.
    _, all_but = lt.fit(fut, lt.TailConfig(clusters=10, min_samples=5, eps=2.0))
    assert len(all_but.kept) == all_but.info()["clusters"] - 1
    assert max(all_but.sizes.values()) not in all_but.info()["kept_sizes"]
    model.save(tmp_path / "tail.npz")
    back = lt.TailModel.load(tmp_path / "tail.npz")
    assert back.kept == model.kept and np.array_equal(back.assign(new), got)
    with pytest.raises(ValueError, match="eps"):
        lt.TailConfig(eps=0.0)


def test_reference_windows_are_the_samples_ego_futures_on_a_real_log():
    cfg = ScenarioConfig(duration=8.0)
    log = run_episode(sample_scenario(cfg, 11, "intersection_left"), cfg)
    sc = EvalClosedConfig().closed_loop.sample
    every = int(round(sc.step * cfg.log_hz))
    start = int(round(sc.history * sc.step * cfg.log_hz))
    win = lt.ego_windows(log.states, start, every, sc.future)
    smp = episode_samples(log, sc, scene=0)
    assert len(win) == len(smp["frame"]) and smp["frame"][0] == start
    np.testing.assert_allclose(win, smp["agent_fut"][:, 0, :, :2], atol=1e-4)


def _rec(family, k, planner, success, tail=None):
    r = {"family": family, "k": k, "planner": planner, "collisions": [],
         "planner_failures": [], "tracker_fallbacks": 0,
         "scores": {**dict.fromkeys(("pdms", "nc", "dac", "ttc", "ep", "c", "lk", "ddc"), 1.0),
                    "rc": 100.0, "ds": 100.0, "success": success}}
    if tail is not None:
        r["long_tail"] = tail
    return r


def test_the_long_tail_split_reads_the_flags_and_old_records_their_families():
    flagged = [_rec("cruise", 0, "idm", True, tail=False),
               _rec("uturn", 0, "idm", False, tail=True),
               _rec("cruise", 1, "idm", False, tail=True)]
    assert [in_split(r, "long_tail") for r in flagged] == [False, True, True]
    tab = split_tables(flagged, ("long_tail", "held_out"))
    assert tab["long_tail"]["idm"].episodes == 2 and tab["long_tail"]["idm"].success == 0
    assert tab["held_out"]["idm"].episodes == 3
    cfg = EvalClosedConfig(splits=("long_tail",), tail_data="data")
    assert set(SPLITS["held_out"]) <= set(cfg.families)  # the tail is found among them
    summary = tail_summary(flagged, cfg)
    assert summary["scenes"] == 2 and summary["held_out_scenes"] == 3
    assert summary["families"] == {"uturn": 1, "cruise": 1}
    assert split_note(ClosedResult(splits={}, abilities={}, long_tail=summary),
                      "long_tail").startswith(
        "OPTICS tail: 2 of 3 held-out scenes, 67 %")
    # A record without the flag (a run before the OPTICS split) is read by its family.
    old = [_rec("uturn", 0, "idm", True), _rec("cruise", 0, "idm", True)]
    assert [in_split(r, "long_tail") for r in old] == [True, False]
    assert set(EvalClosedConfig(splits=("long_tail",)).families) == set(SPLITS["long_tail"])
