"""The reference-run store (experiments.closedloop.cache): a hit gives the run computed, a
changed config or code misses, a corrupt or misplaced entry is refused and computed again,
two writers of one key leave one valid entry, and eval-closed drives the same episodes from
the store as without it."""
from __future__ import annotations

import dataclasses
import json
import multiprocessing as mp

import numpy as np
import pytest

from experiments.closedloop import cache as store
from experiments.closedloop.cache import ReferenceCache, load_log, reference_key
from sim.episode import run_episode
from sim.scenarios import ScenarioConfig, sample_scenario

CFG = ScenarioConfig(duration=5.0)


def _scene(seed: int = 3, family: str = "follow"):
    return sample_scenario(CFG, seed, family)


def _same(a, b) -> None:
    for k in store.ARRAYS:
        x, y = getattr(a, k), getattr(b, k)
        assert x.dtype == y.dtype and np.array_equal(x, y), k
    assert a.routes == b.routes and a.ego_routes == b.ego_routes
    assert [(v, k) for v, k, _ in a.events] == [(v, k) for v, k, _ in b.events]
    assert np.array_equal([t for *_, t in a.events], [t for *_, t in b.events], equal_nan=True)
    assert (a.disturbed is None) == (b.disturbed is None)
    if a.disturbed is not None:
        assert np.array_equal(a.disturbed, b.disturbed)


def test_a_hit_is_the_run_computed(tmp_path):
    scn = _scene()
    c = ReferenceCache(tmp_path)
    first = c.reference(scn, CFG)
    again = ReferenceCache(tmp_path).reference(scn, CFG)
    assert c.counts()["computed"] == 1 and c.hits == 0
    _same(first, again)
    _same(first, run_episode(scn, CFG))
    assert len(list(tmp_path.rglob("*.npz"))) == 1 and not list(tmp_path.rglob("*.tmp"))


def test_the_store_off_computes_every_time(tmp_path, monkeypatch):
    monkeypatch.setenv(store.ENV, "off")
    c = ReferenceCache.from_env()
    assert c.root is None
    c.reference(_scene(), CFG)
    c.reference(_scene(), CFG)
    assert c.counts() == {"hits": 0, "computed": 2, "refused": 0, "store": None}


def test_a_changed_config_scene_or_code_misses(tmp_path, monkeypatch):
    scn = _scene()
    key = reference_key(scn, CFG)
    assert reference_key(scn, dataclasses.replace(CFG, duration=6.0)) != key
    assert reference_key(_scene(4), CFG) != key
    monkeypatch.setattr(store, "sim_code", lambda: "other code")
    assert reference_key(scn, CFG) != key
    monkeypatch.undo()
    assert reference_key(scn, CFG) == key  # and the key is stable
    # PDM-Closed's EP-reference episode: keyed on the whole closed-loop config and all code.
    from experiments.closedloop.cache import ep_reference_key
    from experiments.closedloop.loop import ClosedLoopConfig

    cl = ClosedLoopConfig(scenario=CFG, goal_time=4.0)
    ep = ep_reference_key(scn, cl)
    assert ep_reference_key(scn, dataclasses.replace(cl, tracker="pure_pursuit")) != ep
    monkeypatch.setattr(store, "code_hash_once", lambda: "other code")
    assert ep_reference_key(scn, cl) != ep


def test_a_corrupt_entry_is_refused_and_computed_again(tmp_path):
    scn = _scene()
    c = ReferenceCache(tmp_path)
    good = c.reference(scn, CFG)
    path = c.path(reference_key(scn, CFG))
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) // 2])  # cut short
    c2 = ReferenceCache(tmp_path)
    _same(c2.reference(scn, CFG), good)
    assert c2.hits == 0 and len(c2.refused) == 1 and "unreadable" in c2.refused[0]
    assert ReferenceCache(tmp_path).reference(scn, CFG) is not None  # repaired: a hit now
    # An array edited in place (a valid file whose digest no longer matches).
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    data["states"] = data["states"] + 1e-9
    np.savez(path, **data)
    c3 = ReferenceCache(tmp_path)
    _same(c3.reference(scn, CFG), good)
    assert len(c3.refused) == 1 and "digest" in c3.refused[0]


def test_an_entry_under_another_keys_name_is_refused(tmp_path):
    a, b = _scene(3), _scene(4)
    c = ReferenceCache(tmp_path)
    c.reference(a, CFG)
    src, dst = c.path(reference_key(a, CFG)), c.path(reference_key(b, CFG))
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes())
    with pytest.raises(store.RefusedEntry, match="holds the entry"):
        load_log(dst, reference_key(b, CFG), b)
    c2 = ReferenceCache(tmp_path)
    _same(c2.reference(b, CFG), run_episode(b, CFG))
    assert len(c2.refused) == 1


def _write_one(args):
    root, seed = args
    c = ReferenceCache(root)
    c.reference(_scene(seed), CFG)
    return c.counts()


def test_two_writers_of_one_key_leave_one_valid_entry(tmp_path):
    with mp.get_context("spawn").Pool(2) as pool:
        got = pool.map(_write_one, [(tmp_path, 5), (tmp_path, 5)])
    assert sum(g["computed"] + g["hits"] for g in got) == 2
    entries = list(tmp_path.rglob("*.npz"))
    assert len(entries) == 1 and not list(tmp_path.rglob("*.tmp"))
    scn = _scene(5)
    _same(load_log(entries[0], reference_key(scn, CFG), scn), run_episode(scn, CFG))


def test_eval_closed_drives_the_same_episodes_from_the_store(tmp_path, monkeypatch, capsys):
    """Two runs on one store (the second reads every reference from it) and one with the
    store off give the same episode files, timings aside; the run says what it read."""
    from experiments.closedloop.loop import ClosedLoopConfig
    from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed

    cl = ClosedLoopConfig(scenario=ScenarioConfig(duration=8.0), goal_time=6.0)
    cfg = EvalClosedConfig(planners=("idm",), splits=("must_act",), episodes=1, closed_loop=cl)
    monkeypatch.setenv(store.ENV, str(tmp_path / "store"))
    first = run_eval_closed(cfg, tmp_path / "a", progress=False)
    second = run_eval_closed(cfg, tmp_path / "b", progress=True)
    scenes = len(cfg.families)
    assert first.run["reference_cache"] == {"hit": 0, "computed": scenes, "refused": 0,
                                        "pdm_closed_stored": 0, "pdm_closed_driven": scenes}
    assert second.run["reference_cache"] == {"hit": scenes, "computed": 0, "refused": 0,
                                         "pdm_closed_stored": scenes, "pdm_closed_driven": 0}
    out = capsys.readouterr().out
    assert f"reference runs: {scenes} of {scenes} from the store" in out
    assert f"PDM-Closed's EP-reference episodes: {scenes} from the store, 0 driven" in out
    # PDM-Closed's stored episodes are the files of the first run, byte for byte.
    for f in (tmp_path / "a" / "episodes").glob("*pdm_closed.json"):
        assert (tmp_path / "b" / "episodes" / f.name).read_bytes() == f.read_bytes()
    # A corrupt stored episode is refused and driven again.
    (entry,) = list((tmp_path / "store" / "episodes").rglob("*.json"))[:1]
    entry.write_text(entry.read_text()[:-40])
    third = run_eval_closed(cfg, tmp_path / "d", progress=False)
    assert third.run["reference_cache"]["pdm_closed_driven"] == 1
    monkeypatch.setenv(store.ENV, "off")
    run_eval_closed(cfg, tmp_path / "c", progress=False)
    names = sorted(p.name for p in (tmp_path / "a" / "episodes").iterdir())
    assert len(names) == 2 * scenes  # idm and pdm_closed (the EP reference)
    for run in ("b", "c"):
        for n in names:
            x = json.loads((tmp_path / "a" / "episodes" / n).read_text())
            y = json.loads((tmp_path / run / "episodes" / n).read_text())
            x.pop("timings"), y.pop("timings")
            assert x == y, (run, n)
