"""The one simulation loop (sim.episode.rollout) and its log writer (Recorder): hooks,
early stop, and that the expert rollout is the loop with no hooks."""

import dataclasses

import numpy as np
import pytest

from sim.episode import EpisodeLog, Recorder, finish, make_experts, rollout, run_episode
from sim.scenarios import ScenarioConfig, graph_for, sample_scenario
from sim.world import World

CFG = ScenarioConfig(duration=6.0)


def _setup(scn):
    world = World(graph_for(scn.map), scn.classes, CFG.world)
    st = world.reset(scn.spawns)
    experts = make_experts(scn, world, CFG, np.random.default_rng([scn.seed, 1]))
    every = int(round(1.0 / (CFG.log_hz * CFG.world.dt_ctrl)))
    n_steps = int(round(CFG.duration / CFG.world.dt_ctrl))
    return world, st, experts, Recorder(world, n_steps, every), n_steps


def test_rollout_without_hooks_is_the_expert_episode():
    scn = sample_scenario(CFG, 11, "cruise")
    world, st, experts, rec, n_steps = _setup(scn)
    frames = finish(rollout(world, experts, rec, st, n_steps))
    ref = run_episode(scn, CFG)
    log = rec.log(scn, experts, ref.ego_routes)
    assert frames == len(ref.time) == len(log.time)
    assert np.array_equal(log.states, ref.states) and np.array_equal(log.lanes, ref.lanes)
    with pytest.raises(dataclasses.FrozenInstanceError):
        log.states = None  # a log is a record


def test_override_drives_the_ego_and_on_frame_stops_the_episode():
    scn = sample_scenario(CFG, 11, "cruise")
    world, st, experts, rec, n_steps = _setup(scn)
    seen = []

    def brake(i, st, cmds):
        cmds[0] = (0.0, -3.0)
        return cmds

    def stop_after_two_seconds(i, st):
        seen.append(i)
        return i * CFG.world.dt_ctrl >= 2.0 - 1e-9

    frames = finish(rollout(world, experts, rec, st, n_steps, on_frame=stop_after_two_seconds,
                            override=brake))
    assert frames == 21 and seen[-1] == 20 * rec.every  # frames 0..20 at 10 Hz
    log = rec.log(scn, experts, [], frames=frames)
    assert isinstance(log, EpisodeLog) and log.states.shape[0] == 21
    assert np.all(log.contacts[:, 0] < 21) if len(log.contacts) else True
    # The truncation itself, on contacts put on both sides of the cut (this braking scene
    # has none of its own): the later one is dropped, the earlier one kept.
    rec.contacts += [(5, 0, 1), (30, 0, 2)]
    cut = rec.log(scn, experts, [], frames=frames)
    assert [tuple(c) for c in cut.contacts.tolist()][-1:] == [(5, 0, 1)]
    assert len(rec.log(scn, experts, []).contacts) == len(cut.contacts) + 1
    ref = run_episode(scn, CFG)
    # The braked ego is slower than its expert was; the first frame is the same.
    assert log.col("speed")[0, 0] == ref.col("speed")[0, 0]
    assert log.col("speed")[20, 0] < ref.col("speed")[20, 0] - 2.0


def test_before_hook_yields_pass_through_and_finish_refuses_them():
    scn = sample_scenario(CFG, 11, "cruise")
    world, st, experts, rec, n_steps = _setup(scn)

    def ask(i, st):
        if i % 10 == 0:
            answer = yield ("plan?", i)
            assert answer == i

    steps = rollout(world, experts, rec, st, 40, before=ask)
    req = next(steps)
    asked = []
    try:
        while True:
            asked.append(req[1])
            req = steps.send(req[1])
    except StopIteration as done:
        assert done.value == 40 // rec.every + 1  # frames logged
    assert asked == [0, 10, 20, 30]
    world, st, experts, rec, n_steps = _setup(scn)
    with pytest.raises(RuntimeError, match="yielded"):
        finish(rollout(world, experts, rec, st, 40, before=ask))
