"""Gymnasium, dm_env and PettingZoo environments over the closed loop.

``fump/Drive-v0`` (Gymnasium): the ego is the agent, the other vehicles are the reactive
expert drivers; ``DmDriveEnv``: the same environment as a ``dm_env.Environment`` (the
interface of dm-control, which the project pins; its specs are the Gymnasium spaces'
bounds, its steps the same steps); ``MultiDrive`` (PettingZoo, parallel API): every vehicle
is an agent. All
drive :func:`experiments.closedloop.loop.episode_steps`, the one closed-loop simulation loop, so
an environment step is exactly a closed-loop replanning step (``ClosedLoopConfig.replan_hz``,
default 2 Hz; up to the 10 Hz log rate).

- **Observation**: the sample (``sim.schema.SAMPLE``, the planners' input), a
  ``gymnasium.spaces.Dict`` of one ``Box`` per array (boolean masks as 0/1 ``int8``).
- **Action** (``action_mode``): ``"plan"`` -- ego-frame poses (T, 3) = x [m], y [m], yaw
  [rad] at the sample's 0.5 s step, tracked by the MPC; or ``"control"`` -- (steer [rad],
  accel [m/s^2]) held until the next step.
- **Reward**: 0.1 per metre of route progress in the step; -1 and termination on an ego
  collision or when the ego box leaves the drivable area; at the episode's end (goal reached
  or time limit) the episode's PDMS (0-1, sim.metrics) is added.
- **Termination**: collision, off-road, or the route goal reached; **truncation**: the
  scenario's duration elapsed.
- ``reset(seed=s)`` is deterministic: the scene is ``sample_scenario(.., s, family)``, the
  family drawn from the held-out families with the env's seeded generator unless given.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from experiments.closedloop.loop import ClosedLoopConfig, PlanRequest, episode_steps
from mpc.tracking import Command
from planners.base import Trajectory
from sim.geometry import box_corners, boxes_overlap
from sim.metrics import route_arclength
from sim.perception import route_polyline
from sim.scenarios import ADVERSARIAL, FAMILIES, graph_for, sample_scenario
from sim.schema import SAMPLE, SAMPLE_KEYS

ACTION_MODES = ("plan", "control")
MAX_STEER = 0.6
"""Steering bound of the low-level action [rad] (the car's actuator limit is below it)."""
ACCEL_RANGE = (-8.0, 4.0)
"""Acceleration bounds of the low-level action [m/s^2]."""


def _dims(cfg: ClosedLoopConfig) -> dict[str, int]:
    from sim.schema import EGO_STATE

    s = cfg.sample
    return {"A": s.max_agents, "H": s.history + 1, "T": s.future, "M": s.max_polylines,
            "P": s.points_per_polyline, "R": s.route_points, "S": len(EGO_STATE)}


def observation_space(cfg: ClosedLoopConfig):
    """The Dict space of one sample (SAMPLE_KEYS) under ``cfg.sample``."""
    from gymnasium import spaces

    dims = _dims(cfg)
    out = {}
    for k in SAMPLE_KEYS:
        f = SAMPLE[k]
        shape = tuple(dims[d] if isinstance(d, str) else d for d in f.shape)
        if f.dtype == "bool":
            out[k] = spaces.Box(0, 1, shape, np.int8)
        elif f.dtype.startswith("int"):
            info = np.iinfo(f.dtype)
            out[k] = spaces.Box(info.min, info.max, shape, np.dtype(f.dtype))
        else:
            out[k] = spaces.Box(-np.inf, np.inf, shape, np.dtype(f.dtype))
    return spaces.Dict(out)


def to_observation(sample: dict) -> dict:
    """A sample as an observation of :func:`observation_space` (masks as int8)."""
    return {k: (np.asarray(sample[k]).astype(np.int8) if SAMPLE[k].dtype == "bool"
                else np.asarray(sample[k], dtype=SAMPLE[k].dtype)) for k in SAMPLE_KEYS}


def parse_action(action, mode: str, future: int, dt: float):
    """A Trajectory or a Command from an action; ValueError naming what is wrong (shape,
    non-finite values) -- a bad action never reaches the simulation."""
    a = np.asarray(action, dtype=float)
    want = (future, 3) if mode == "plan" else (2,)
    if a.shape != want:
        raise ValueError(f"action for action_mode={mode!r} must have shape {want}, got "
                         f"{a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"action has non-finite values: {a.tolist()}")
    if mode == "plan":
        return Trajectory(a, dt)
    return Command(float(np.clip(a[0], -MAX_STEER, MAX_STEER)),
                   float(np.clip(a[1], *ACCEL_RANGE)))


class _Episode:
    """One closed-loop episode driven step by step: the shared part of both environments
    (``multi``: every vehicle is an agent)."""

    def __init__(self, cfg: ClosedLoopConfig, family: str, seed: int, multi: bool = False):
        self.scn = sample_scenario(cfg.scenario, seed, family)
        self.graph = graph_for(self.scn.map)
        n = len(self.scn.classes)
        self.lines = [route_polyline(self.graph, list(r)) for r in self.scn.routes[:n if multi
                                                                                  else 1]]
        self.steps = episode_steps(self.scn, cfg, name="env",
                                   agents=tuple(range(1, n)) if multi else ())
        next(self.steps)  # the planner context (an environment's agent keeps no state here)
        self.request: PlanRequest = next(self.steps)
        self.result = None
        self.s = self.progress()

    def progress(self) -> np.ndarray:
        """(agents,) each agent's arclength along its initial route [m]."""
        st = self.request.state
        return np.array([route_arclength(line, st.xy[j:j + 1], st.yaw[j:j + 1])[0]
                         for j, line in enumerate(self.lines)])

    def failed(self, j: int = 0) -> str | None:
        """"collision" / "off-road" for vehicle j at the current state, else None."""
        st, size = self.request.state, self.request.size
        corners = box_corners(st.xy, st.yaw, size[:, 0], size[:, 1])
        others = np.arange(len(corners)) != j
        if boxes_overlap(corners[j:j + 1], corners[others]).any():
            return "collision"
        if not self.graph.is_drivable(corners[j]).all():
            return "off-road"
        return None

    def observation(self, j: int) -> dict:
        return to_observation(self.request.sample if j == 0 else self.request.others[j])

    def advance(self, answer) -> bool:
        """Send the answer; False when the episode has ended (self.result set)."""
        try:
            self.request = self.steps.send(answer)
            return True
        except StopIteration as done:
            self.result = done.value
            return False

    def close(self) -> None:
        self.steps.close()


try:  # gymnasium is an optional dependency: the environments need it, nothing else does
    import gymnasium as gym
except ImportError:  # pragma: no cover -- without the extra only this module is unusable
    gym = None


class DriveEnv(gym.Env if gym is not None else object):
    """The ego drives one closed-loop scene among reactive expert traffic (module doc)."""

    metadata = {"render_modes": []}

    def __init__(self, action_mode: str = "plan", family: str | None = None,
                 config: ClosedLoopConfig | None = None, replan_hz: float | None = None):
        if gym is None:
            raise ImportError("the environments need gymnasium: pip install -e '.[env]'")
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if family is not None and family not in FAMILIES:
            raise ValueError(f"unknown family {family!r}; known: {sorted(FAMILIES)}")
        cfg = config or ClosedLoopConfig()
        if replan_hz is not None:
            cfg = replace(cfg, replan_hz=replan_hz)
        self.cfg, self.action_mode, self.family = cfg, action_mode, family
        self.families = tuple(sorted(f for f in FAMILIES if f not in ADVERSARIAL))
        self.observation_space = observation_space(cfg)
        from gymnasium import spaces

        if action_mode == "plan":
            self.action_space = spaces.Box(
                np.tile(np.array([-100.0, -100.0, -math.pi], np.float32), (cfg.sample.future, 1)),
                np.tile(np.array([100.0, 100.0, math.pi], np.float32), (cfg.sample.future, 1)),
                dtype=np.float32)
        else:
            self.action_space = spaces.Box(np.array([-MAX_STEER, ACCEL_RANGE[0]], np.float32),
                                           np.array([MAX_STEER, ACCEL_RANGE[1]], np.float32),
                                           dtype=np.float32)
        self.episode: _Episode | None = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if self.episode is not None:
            self.episode.close()
        family = (options or {}).get("family", self.family) or self.families[
            int(self.np_random.integers(len(self.families)))]
        scene_seed = int(self.np_random.integers(2**31 - 1))
        self.episode = _Episode(self.cfg, family, scene_seed)
        return to_observation(self.episode.request.sample), {"family": family,
                                                             "scene_seed": scene_seed}

    def step(self, action):
        if self.episode is None or self.episode.result is not None:
            raise RuntimeError("call reset() before step() (and after an episode ended)")
        ep = self.episode
        answer = parse_action(action, self.action_mode, self.cfg.sample.future,
                              self.cfg.sample.step)
        alive = ep.advance(answer)
        if not alive:  # goal reached (stop_at_goal) or the time limit
            r = ep.result
            goal = r.scores.route_completion >= 99.0
            reward = float(r.scores.pdms)
            obs = to_observation(ep.request.sample)
            return obs, reward, goal, not goal, {"scores": r.scores, "end": "goal" if goal
                                                 else "time limit"}
        s = ep.progress()
        reward = float(0.1 * (s[0] - ep.s[0]))
        ep.s = s
        failed = ep.failed(0)
        obs = to_observation(ep.request.sample)
        if failed:
            ep.close()
            ep.result = failed
            return obs, reward - 1.0, True, False, {"end": failed}
        return obs, float(reward), False, False, {}

    def close(self) -> None:
        if self.episode is not None:
            self.episode.close()
            self.episode = None


def _dm_spec(box, name: str):
    """The dm_env spec of a Gymnasium Box (bounded where the Box is)."""
    from dm_env import specs

    if np.isfinite(box.low).all() and np.isfinite(box.high).all():
        return specs.BoundedArray(box.shape, box.dtype, box.low, box.high, name=name)
    return specs.Array(box.shape, box.dtype, name=name)


class DmDriveEnv:
    """:class:`DriveEnv` as a ``dm_env.Environment`` (dm-control's interface; it passes
    ``dm_env.test_utils.EnvironmentTestMixin``). The observation is the same dict of
    arrays, the action the same plan or command; a termination (collision, off-road, goal)
    ends with discount 0, the time limit with discount 1 (a truncation). ``reset`` draws
    the next scene from the env's generator seeded by ``seed``; a step after the last one,
    or on a fresh environment, starts the next episode (dm_env's contract).

    Built by :func:`dm_drive_env` so that importing this module needs no dm_env."""


def dm_drive_env(action_mode: str = "plan", family: str | None = None,
                 config: ClosedLoopConfig | None = None, seed: int = 0):
    """A :class:`DmDriveEnv` (a ``dm_env.Environment`` subclass made here, as dm_env is
    imported only when one is asked for)."""
    import dm_env

    class _Env(dm_env.Environment, DmDriveEnv):
        def __init__(self) -> None:
            self.gym = DriveEnv(action_mode, family, config)
            self._seed: int | None = seed
            self._fresh = True

        def reset(self) -> dm_env.TimeStep:
            obs, _ = self.gym.reset(seed=self._seed)
            self._seed = None  # later resets go on with the seeded generator
            self._fresh = False
            return dm_env.restart(obs)

        def step(self, action) -> dm_env.TimeStep:
            if self._fresh:
                return self.reset()
            obs, reward, term, trunc, _ = self.gym.step(action)
            if term or trunc:
                self._fresh = True
                return (dm_env.termination(reward, obs) if term else
                        dm_env.truncation(reward, obs))
            return dm_env.transition(reward, obs)

        def observation_spec(self):
            return {k: _dm_spec(b, k) for k, b in self.gym.observation_space.spaces.items()}

        def action_spec(self):
            return _dm_spec(self.gym.action_space, "action")

        def close(self) -> None:
            self.gym.close()

    return _Env()


try:
    from pettingzoo import ParallelEnv
except ImportError:  # pragma: no cover
    ParallelEnv = object


class MultiDriveEnv(ParallelEnv):
    """Every vehicle of a closed-loop scene is an agent ("vehicle_0" the ego), PettingZoo's
    parallel API. Observations: each vehicle's own sample (its frame, its route); actions:
    low-level Controls (steer [rad], accel [m/s^2]) for all (no MPC per agent); reward: 0.1
    per metre along the agent's route, -1 and its end on a collision or leaving the road --
    its vehicle is then driven by its expert again. The episode runs to the scenario's
    duration (truncation); the same loop as the single-agent environment."""

    metadata = {"name": "fump_multidrive_v0", "render_modes": []}

    def __init__(self, family: str | None = None, config: ClosedLoopConfig | None = None,
                 replan_hz: float | None = None):
        if gym is None:
            raise ImportError("the environments need gymnasium and pettingzoo: pip install "
                              "-e '.[env]'")
        cfg = replace(config or ClosedLoopConfig(), stop_at_goal=False)
        if replan_hz is not None:
            cfg = replace(cfg, replan_hz=replan_hz)
        if family is not None and family not in FAMILIES:
            raise ValueError(f"unknown family {family!r}; known: {sorted(FAMILIES)}")
        self.cfg, self.family = cfg, family
        self.families = tuple(sorted(f for f in FAMILIES if f not in ADVERSARIAL))
        self.possible_agents = [f"vehicle_{j}" for j in range(cfg.scenario.vehicles[1])]
        self.agents: list[str] = []
        self._obs_space = observation_space(cfg)
        from gymnasium import spaces

        self._act_space = spaces.Box(np.array([-MAX_STEER, ACCEL_RANGE[0]], np.float32),
                                     np.array([MAX_STEER, ACCEL_RANGE[1]], np.float32),
                                     dtype=np.float32)
        self.episode: _Episode | None = None
        self._rng = np.random.default_rng()

    def observation_space(self, agent: str):
        return self._obs_space

    def action_space(self, agent: str):
        return self._act_space

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        if self.episode is not None:
            self.episode.steps.close()
        family = (options or {}).get("family", self.family) or self.families[
            int(self._rng.integers(len(self.families)))]
        self.episode = _Episode(self.cfg, family, int(self._rng.integers(2**31 - 1)),
                                multi=True)
        self.agents = [f"vehicle_{j}" for j in range(len(self.episode.lines))]
        obs = {a: self.episode.observation(int(a.split("_")[1])) for a in self.agents}
        return obs, {a: {"family": family} for a in self.agents}

    def step(self, actions: dict):
        if self.episode is None or not self.agents:
            raise RuntimeError("call reset() before step() (and after an episode ended)")
        ep = self.episode
        unknown = [a for a in actions if a not in self.agents]
        if unknown:
            raise ValueError(f"actions for agents not in the episode: {unknown}")
        answer = {int(a.split("_")[1]): parse_action(actions[a], "control", 0, 0.0)
                  for a in self.agents if a in actions}
        if 0 not in answer:  # the ego without an action brakes gently
            answer[0] = Command(0.0, -1.0)
        alive = ep.advance(answer)
        live = [int(a.split("_")[1]) for a in self.agents]
        s = ep.progress()
        rewards = {f"vehicle_{j}": float(0.1 * (s[j] - ep.s[j])) for j in live}
        ep.s = s
        terms = {f"vehicle_{j}": False for j in live}
        truncs = {f"vehicle_{j}": not alive for j in live}
        infos = {f"vehicle_{j}": {} for j in live}
        for j in live:
            why = ep.failed(j)
            if why and alive:
                rewards[f"vehicle_{j}"] -= 1.0
                terms[f"vehicle_{j}"] = True
                infos[f"vehicle_{j}"] = {"end": why}
        obs = {f"vehicle_{j}": ep.observation(j) for j in live}
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def close(self) -> None:
        if self.episode is not None:
            self.episode.steps.close()
            self.episode = None


def register_envs() -> None:
    """Register ``fump/Drive-v0`` with Gymnasium (idempotent)."""
    if gym is None:
        return
    if "fump/Drive-v0" not in gym.registry:
        gym.register("fump/Drive-v0", entry_point="experiments.closedloop.env:DriveEnv",
                     max_episode_steps=None)


register_envs()


def bench_env(seconds: float = 10.0) -> dict:
    """Steps per second of DriveEnv.step with the MPC (plan) and the low-level (control)
    action paths on cruise scenes, beside the bare closed-loop episode loop driven by
    constant-velocity plans in the same run (the reference: env overhead = ratio - 1)."""
    import time

    from planners.base import ConstantVelocity

    out = {}
    for mode in ("plan", "control"):
        env = DriveEnv(mode, family="cruise")
        steps, seed, busy = 0, 0, 0.0
        while busy < seconds:
            obs, _ = env.reset(seed=seed)
            seed += 1
            done = False
            while not done and busy < seconds:
                cur = obs["agent_hist"][0, -1]
                t = np.arange(1, 7)[:, None] * 0.5
                a = (np.c_[cur[4] * t, cur[5] * t, np.zeros((6, 1))] if mode == "plan"
                     else np.array([0.0, 0.0]))
                t0 = time.perf_counter()
                obs, _, term, trunc, _ = env.step(a)
                busy += time.perf_counter() - t0
                steps += 1
                done = term or trunc
        out[mode] = steps / busy
    # The reference: the same loop driven directly (episode_steps), constant-velocity plans,
    # only the steps timed -- what an environment step costs without the wrapper.
    cfg, n, busy, seed = ClosedLoopConfig(), 0, 0.0, 0
    cv = ConstantVelocity()
    while busy < seconds:
        steps = episode_steps(sample_scenario(cfg.scenario, seed, "cruise"), cfg)
        seed += 1
        next(steps)
        req = next(steps)
        try:
            while busy < seconds:
                plan = cv.plan(req.sample)
                t0 = time.perf_counter()
                req = steps.send(plan)
                busy += time.perf_counter() - t0
                n += 1
        except StopIteration:
            pass
    ref = n / busy
    out["reference_loop"] = ref
    print(f"env.step, plan (MPC-tracked) actions: {out['plan']:.1f} steps/s "
          f"(time per step {ref / out['plan']:.2f}x the bare loop's)")
    print(f"env.step, control actions:           {out['control']:.1f} steps/s "
          f"({ref / out['control']:.2f}x; no MPC solve)")
    print(f"bare loop (episode_steps, constant-velocity plans): {ref:.1f} steps/s; one step "
          f"is {1 / cfg.replan_hz:g} s simulated")
    return out
