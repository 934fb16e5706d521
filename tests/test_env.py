"""The Gymnasium and dm_env environments over the closed loop: API checks, determinism,
bad actions."""

import unittest

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from experiments.closedloop.env import DriveEnv  # noqa: E402  (importing it registers fump/Drive-v0)
from experiments.closedloop.loop import ClosedLoopConfig  # noqa: E402
from sim.scenarios import ScenarioConfig  # noqa: E402

SHORT = ClosedLoopConfig(scenario=ScenarioConfig(duration=8.0), goal_time=6.0)


def test_drive_env_passes_gymnasiums_checker_in_both_action_modes():
    from gymnasium.utils.env_checker import check_env

    for mode in ("control", "plan"):
        env = gym.make("fump/Drive-v0", action_mode=mode, config=SHORT, family="cruise")
        check_env(env.unwrapped, skip_render_check=True)
        env.close()


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs["agent_hist"].copy()]
    rewards = []
    for a in actions:
        obs, r, term, trunc, _ = env.step(a)
        out.append(obs["agent_hist"].copy())
        rewards.append(r)
        if term or trunc:
            break
    return info, out, rewards


def test_reset_with_a_seed_is_deterministic_and_seeds_differ():
    actions = [np.array([0.0, 0.3])] * 4
    a = _rollout(DriveEnv("control", config=SHORT), 11, actions)
    b = _rollout(DriveEnv("control", config=SHORT), 11, actions)
    assert a[0] == b[0] and a[2] == b[2]
    assert all(np.array_equal(x, y) for x, y in zip(a[1], b[1], strict=True))
    c = _rollout(DriveEnv("control", config=SHORT), 12, actions)
    assert c[0] != a[0] or not np.array_equal(c[1][0], a[1][0])


def test_plan_actions_are_tracked_and_progress_is_rewarded():
    env = DriveEnv("plan", config=SHORT, family="cruise")
    obs, _ = env.reset(seed=5)
    v = float(np.hypot(*obs["agent_hist"][0, -1, 4:6]))  # the ego's speed in its frame
    t = np.arange(1, 7) * 0.5
    keep_lane = np.c_[v * t, np.zeros(6), np.zeros(6)]  # straight ahead at its speed
    obs, r, term, trunc, info = env.step(keep_lane)
    assert r > 0.2 and not term  # 0.1 per metre: about a second of driving
    while not (term or trunc):
        # The closed loop has no future yet: nothing in the observation is a valid future.
        assert not obs["agent_fut_valid"].any() and not obs["agent_fut"].any()
        obs, r, term, trunc, info = env.step(keep_lane)
    # Straight ahead at its own speed on this cruise scene reaches the goal cleanly.
    assert info["end"] == "goal" and term and not trunc
    assert info["scores"].success and info["scores"].pdms > 0.9


def test_bad_actions_are_refused_and_leave_the_episode_running():
    env = DriveEnv("control", config=SHORT, family="cruise")
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2))
    env.reset(seed=1)
    with pytest.raises(ValueError, match="non-finite"):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(3))
    obs, r, term, trunc, _ = env.step(np.zeros(2))  # the episode goes on unharmed
    assert np.isfinite(obs["agent_hist"]).all() and np.isfinite(r)
    with pytest.raises(ValueError, match="action_mode"):
        DriveEnv("teleport")


def test_multi_agent_env_passes_pettingzoos_parallel_api_test():
    pytest.importorskip("pettingzoo")
    from pettingzoo.test import parallel_api_test

    from experiments.closedloop.env import MultiDriveEnv

    short = ClosedLoopConfig(scenario=ScenarioConfig(duration=6.0), goal_time=5.0)
    env = MultiDriveEnv(family="cruise", config=short)
    parallel_api_test(env, num_cycles=20)
    obs, _ = env.reset(seed=2)
    again, _ = MultiDriveEnv(family="cruise", config=short).reset(seed=2)
    assert obs.keys() == again.keys() and len(obs) > 2  # every vehicle is an agent
    assert all(np.array_equal(obs[a]["agent_hist"], again[a]["agent_hist"]) for a in obs)
    # Each agent sees the scene from its own frame: itself at the origin, heading +x.
    for a in obs:
        assert np.allclose(obs[a]["agent_hist"][0, -1, :2], 0.0, atol=1e-4)
    with pytest.raises(ValueError, match="non-finite"):
        env.step({"vehicle_1": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="not in the episode"):
        env.step({"vehicle_99": np.zeros(2)})
    obs, rew, term, trunc, _ = env.step({a: np.array([0.0, 0.0]) for a in env.agents})
    assert set(rew) == set(obs) and all(np.isfinite(r) for r in rew.values())


dm_env = pytest.importorskip("dm_env")
from dm_env import test_utils  # noqa: E402


class TestDmDriveEnv(test_utils.EnvironmentTestMixin, unittest.TestCase):
    """The closed loop as a dm_env.Environment (dm-control's interface) passes dm_env's own
    contract tests: specs, reset, step on a fresh env, FIRST only after LAST; the mixin's
    action (every pose at the action spec's minimum) ends episodes by leaving the road."""

    def make_object_under_test(self):
        from experiments.closedloop.env import dm_drive_env

        return dm_drive_env("plan", family="cruise", config=SHORT, seed=3)


def test_dm_env_steps_are_the_gymnasium_steps():
    """The dm_env adapter's transitions carry the Gymnasium env's observations and rewards
    for the same seed and actions, and its termination has discount 0."""
    from experiments.closedloop.env import dm_drive_env

    actions = [np.array([0.0, 0.3])] * 3
    dm = dm_drive_env("control", family="cruise", config=SHORT, seed=11)
    first = dm.reset()
    assert first.first() and first.reward is None
    gym_env = DriveEnv("control", family="cruise", config=SHORT)
    obs, _ = gym_env.reset(seed=11)
    assert np.array_equal(first.observation["agent_hist"], obs["agent_hist"])
    for a in actions:
        ts = dm.step(a)
        obs, r, term, trunc, _ = gym_env.step(a)
        assert ts.reward == r and np.array_equal(ts.observation["agent_hist"], obs["agent_hist"])
        assert ts.discount == (0.0 if term else 1.0)
    dm.close()
    gym_env.close()
