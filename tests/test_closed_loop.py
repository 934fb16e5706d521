"""Closed loop: planner -> tracker -> MuJoCo among expert traffic, scored by sim.metrics.

The expert gate runs the default 20 s episodes; the other tests use short ones.
"""

import dataclasses
import json

import numpy as np
import pytest
import torch

from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop
from experiments.closedloop.splits import SPLITS
from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed
from mpc.tracking import Command
from planners.base import ConstantVelocity, PlanContext, Planner, Trajectory
from planners.registry import make_planner
from planners.rules import ExpertPlanner, LaneFollower, PDMClosed
from sim.episode import EpisodeLog, run_episode
from sim.metrics import route_arclength, route_polyline
from sim.perception import History, build_sample
from sim.roads import MapConfig, build_map
from sim.scenarios import ScenarioConfig, graph_for, sample_scenario

SHORT = ClosedLoopConfig(scenario=ScenarioConfig(duration=8.0), goal_time=6.0)


def test_expert_through_the_pipeline_passes_the_gate():
    """The privileged expert, driving the ego through planner -> MPC -> MuJoCo, scores
    PDMS >= 0.9 and success >= 0.9 on the non-adversarial families."""
    cfg = ClosedLoopConfig()
    res = [run_closed_loop(sample_scenario(cfg.scenario, 11, fam, ), ExpertPlanner(), cfg)
           for fam in SPLITS["held_out"]]
    pdms = np.mean([r.scores.pdms for r in res])
    success = np.mean([r.scores.success for r in res])
    detail = {r.family: (round(r.scores.pdms, 2), r.scores.infractions) for r in res}
    assert pdms >= 0.9 and success >= 0.9, detail
    assert all(not r.planner_failures and r.tracker_fallbacks == 0 for r in res), detail


def test_closed_loop_is_deterministic():
    scn = sample_scenario(SHORT.scenario, 3, "follow")
    a = run_closed_loop(scn, LaneFollower(), SHORT)
    b = run_closed_loop(scn, LaneFollower(), SHORT)
    assert np.array_equal(a.states, b.states)
    assert a.scores == b.scores


def test_hand_over_starts_from_the_reference_run():
    """Up to the hand-over the closed loop replays the reference episode exactly."""
    scn = sample_scenario(SHORT.scenario, 4, "cruise")
    ref = run_episode(scn, SHORT.scenario)
    r = run_closed_loop(scn, ConstantVelocity(), SHORT, reference=ref)
    f0 = r.start_frame
    assert f0 == 20
    assert np.array_equal(r.states[:f0 + 1], ref.states[:f0 + 1])


def test_log_replay_others_follow_the_reference():
    cfg = dataclasses.replace(SHORT, mode="log_replay")
    scn = sample_scenario(cfg.scenario, 5, "intersection_straight")
    ref = run_episode(scn, cfg.scenario)
    r = run_closed_loop(scn, ConstantVelocity(), cfg, reference=ref)
    n = len(r.states)  # the episode ends at the goal
    err = np.linalg.norm(r.states[:, 1:, :2] - ref.states[:n, 1:, :2], axis=-1)
    assert err.max() < 0.5, err.max()


class Broken(Planner):
    """Fails on every other call: NaN poses, then a one-pose plan."""

    name = "broken"

    def __init__(self):
        self.calls = 0

    def plan(self, sample, context=None):
        self.calls += 1
        if self.calls <= 2:
            return ConstantVelocity().plan(sample)
        if self.calls % 2:
            return Trajectory(np.full((6, 3), np.nan), 0.5)  # raises: non-finite poses
        return Trajectory(np.zeros((1, 3)), 0.5)  # too short for a reference


def test_planner_failure_falls_back_to_a_safe_stop():
    scn = sample_scenario(SHORT.scenario, 6, "cruise")
    r = run_closed_loop(scn, Broken(), SHORT)
    reasons = [why for _, why in r.planner_failures]
    assert len(reasons) == 10 and r.scores.planner_failures == 10
    assert any("non-finite" in w for w in reasons) and any("too short" in w for w in reasons)
    speed = r.states[:, 0, 5]
    assert speed[-1] < 0.3 < speed[r.start_frame]  # braked to a stop, comfortably
    assert np.all(np.isfinite(r.states))


class Buggy(Planner):
    """Drives, then hits a programming error (a KeyError) on its third call."""

    name = "buggy"

    def __init__(self):
        self.calls = 0

    def plan(self, sample, context=None):
        self.calls += 1
        if self.calls == 3:
            return sample["no such key"]
        return ConstantVelocity().plan(sample)


def test_a_planner_bug_stops_the_run_naming_planner_and_scene():
    """Defect 9: only declared PlanningFailures are scored; a KeyError in a planner stops
    the run with the planner, the scene and the time named, instead of reading as bad
    driving."""
    from experiments.closedloop.loop import PlannerError

    scn = sample_scenario(SHORT.scenario, 6, "cruise")
    with pytest.raises(PlannerError, match=r"planner buggy raised KeyError on scene cruise "
                                           r"\(seed \d+\) at t = \d+\.\d s"):
        run_closed_loop(scn, Buggy(), SHORT)


def test_rule_planners_stop_behind_a_stopped_car():
    """On a straight road with a stopped car 30 m ahead in the ego's lane, the IDM lane
    follower and PDM-Closed plan to slow down without reaching it."""
    graph = build_map(MapConfig(family="straight", length=200.0, lanes_per_direction=2))
    lane = graph.lanes[0]
    pose = np.r_[lane.to_xy(np.array(50.0)), lane.heading_at(np.array(50.0))]
    A, H = 16, 5
    hist = np.zeros((A, H, 7), np.float32)
    t = np.arange(-H + 1, 1) * 0.5
    hist[0, :, 0], hist[0, :, 2], hist[0, :, 4], hist[0, :, 6] = 10.0 * t, 1, 10.0, 1
    hist[1, :, 0], hist[1, :, 2], hist[1, :, 6] = 30.0, 1, 1
    sample = {"agent_hist": hist, "agent_mask": np.r_[True, True, np.zeros(A - 2, bool)],
              "agent_size": np.tile([4.5, 1.9], (A, 1)).astype(np.float32),
              "agent_class": np.zeros(A, np.int64),  # cars
              "ego_state": np.array([10.0, 0, 0, 0], np.float32)}
    ctx = PlanContext(graph=graph, route=[0], pose=pose)
    for planner in (LaneFollower(), PDMClosed()):
        planner.reset()
        plan = planner.plan(sample, ctx).poses
        assert plan.shape == (6, 3)
        step = np.diff(np.r_[[[0.0, 0.0]], plan[:, :2]], axis=0)
        assert np.all(step[1:, 0] <= step[:-1, 0] + 1e-6), planner.name  # slowing down
        assert plan[-1, 0] < 30.0 - 4.5 and np.abs(plan[:, 1]).max() < 1.2, planner.name
    scores = PDMClosed()
    poses, info = scores.proposals(sample, ctx)
    sc = scores.scores(poses, info, ctx)
    assert sc.shape == (15,) and np.all((0 <= sc) & (sc <= 1))
    # Given plans are scored the same way: into the stopped car is worst, off the road
    # (7 m to the right) is zero, stopping short in the lane is best.
    t = np.arange(1, 7) * 0.5
    plans = np.stack([np.c_[10 * t, np.zeros(6), np.zeros(6)],  # through the car
                      np.c_[10 * t, -1.2 * t ** 2, -0.3 * t],  # off the road
                      np.c_[np.minimum(10 * t - 1.7 * t ** 2, 15.0), np.zeros(6),
                            np.zeros(6)]])  # braking to a stop behind it
    got = scores.score_plans(sample, plans, 0.5, ctx)
    assert got[2] > got[0] and got[1] == 0.0 and got[2] > 0.5, got


def test_route_goal_comes_from_the_reference_run():
    scn = sample_scenario(SHORT.scenario, 7, "cruise")
    ref = run_episode(scn, SHORT.scenario)
    r = run_closed_loop(scn, ExpertPlanner(), SHORT, reference=ref)
    line = route_polyline(graph_for(scn.map), scn.routes[0])
    s = route_arclength(line, ref.states[:, 0, :2], ref.states[:, 0, 2])
    assert r.goal_s == pytest.approx(s[60])
    assert r.scores.route_completion == pytest.approx(100.0) and r.scores.success


def _tiny_checkpoint(path, variant="fump", fmt=1, nan=False):
    from experiments.kit.config import to_dict
    from models.fump import ModelConfig, build

    model = build(ModelConfig(variant=variant, d_model=16, heads=2))
    weights = model.state_dict()
    if nan:  # a broken model: every plan it makes is NaN
        weights = {k: torch.full_like(v, float("nan")) if v.is_floating_point() else v
                   for k, v in weights.items()}
    torch.save({"format": fmt, "model_config": to_dict(model.cfg), "model": weights,
                "sample_route": "road"}, path)
    return str(path)


def test_eval_closed_is_worker_count_independent(tmp_path):
    ck = _tiny_checkpoint(tmp_path / "fump.pt")
    cfg = EvalClosedConfig(planners=("idm", "constant_velocity", ck), splits=("adversarial",),
                           episodes=1, closed_loop=SHORT, animate=("idm:cut_in",))
    one = run_eval_closed(cfg, tmp_path / "w1", workers=1, progress=False)
    two = run_eval_closed(cfg, tmp_path / "w2", workers=2, progress=False)
    assert one.splits == two.splits and one.abilities == two.abilities
    assert one.split == "dev" and one.run["root_seed"] == 7000  # every result says its split
    assert "the **dev** split" in (tmp_path / "w1" / "eval_closed.md").read_text()
    assert one.adversarial_collisions == two.adversarial_collisions
    files = sorted(p.name for p in (tmp_path / "w1" / "episodes").iterdir())
    assert len(files) == 4 * 4  # 4 scenes x (idm, constant_velocity, fump, pdm_closed)
    for name in files:
        a = json.loads((tmp_path / "w1" / "episodes" / name).read_text())
        b = json.loads((tmp_path / "w2" / "episodes" / name).read_text())
        a.pop("timings"), b.pop("timings")
        assert a == b, name
    assert set(one.splits["adversarial"]) == {"idm", "constant_velocity", "fump"}
    assert (tmp_path / "w1" / "cut_in-0-idm.gif").stat().st_size > 10_000
    mp4 = (tmp_path / "w1" / "cut_in-0-idm.mp4").read_bytes()
    assert len(mp4) > 5_000 and mp4[4:8] == b"ftyp"  # an MP4 container beside the GIF
    md = (tmp_path / "w1" / "eval_closed.md").read_text()
    assert "| fump |" in md and "Abilities" in md
    # Every adversarial episode records its threat's event; the adversarial table has a row
    # per planner over the four families.
    rec = json.loads((tmp_path / "w1" / "episodes" / files[0]).read_text())
    assert rec["events"] and rec["events"][0]["vehicle"] != 0 and rec["plan_dt"] > 0
    adv = one.adversarial_collisions
    assert adv["families"] == ["cut_in", "hard_brake", "blind_spot", "lane_weave"]
    assert set(adv["table"]) == {"idm", "constant_velocity", "fump"}
    assert "Adversarial collisions" in md
    # Defect 5: both saved configs are accepted back by --config and are the run's config.
    from experiments.kit.config import load_config

    for name in ("config.json", "config.toml"):
        assert load_config(EvalClosedConfig, tmp_path / "w1" / name) == cfg, name
    assert "# written at commit" in (tmp_path / "w1" / "config.toml").read_text()
    # Resume: a rerun finds every episode done; another config is refused.
    again = run_eval_closed(cfg, tmp_path / "w1", workers=1, progress=False)
    assert again.splits == one.splits
    with pytest.raises(ValueError, match="another config"):
        run_eval_closed(dataclasses.replace(cfg, episodes=2), tmp_path / "w1", progress=False)
    # A planner added to the run is run alone: the stored episodes stay as they were.
    before = {n: (tmp_path / "w1" / "episodes" / n).read_text() for n in files}
    more = run_eval_closed(dataclasses.replace(cfg, planners=cfg.planners + ("expert",)),
                           tmp_path / "w1", workers=2, progress=False)
    assert {n: (tmp_path / "w1" / "episodes" / n).read_text() for n in files} == before
    assert more.splits["adversarial"]["idm"] == one.splits["adversarial"]["idm"]
    assert len(list((tmp_path / "w1" / "episodes").iterdir())) == 4 * 5


def test_eval_closed_counts_planner_failures(tmp_path):
    """A model that plans NaN: every episode records its failures, the ego stops safely,
    the run goes on and the report counts them."""
    ck = _tiny_checkpoint(tmp_path / "nan.pt", variant="ego_only", nan=True)
    cfg = EvalClosedConfig(planners=(ck,), splits=("adversarial",), episodes=1,
                           closed_loop=SHORT)
    res = run_eval_closed(cfg, tmp_path / "nan", progress=False)
    row = res.splits["adversarial"]["ego_only"]
    assert row.episodes == 4 and row.planner_failure_episodes == 4  # one per family
    assert row.planner_failures == 4 * 12  # every replan of 6 s at 2 Hz
    assert "48 (4 ep.)" in (tmp_path / "nan" / "eval_closed.md").read_text()


def test_eval_closed_bad_input(tmp_path):
    with pytest.raises(ValueError, match="format 99"):
        run_eval_closed(EvalClosedConfig(planners=(_tiny_checkpoint(tmp_path / "f.pt", fmt=99),),
                                         splits=("adversarial",), episodes=1,
                                         closed_loop=SHORT), tmp_path / "bad", progress=False)
    with pytest.raises(ValueError, match="neither a rule-based"):
        EvalClosedConfig(planners=("magic",))
    with pytest.raises(ValueError, match="unknown split"):
        EvalClosedConfig(splits=("everything",))
    with pytest.raises(ValueError, match="tracker"):
        ClosedLoopConfig(tracker="lqr")
    with pytest.raises(ValueError, match="warmup"):
        ClosedLoopConfig(warmup=1.0)


def test_scored_learned_planner_picks_the_best_pdm_mode(tmp_path):
    planner = make_planner(_tiny_checkpoint(tmp_path / "f.pt") + "+pdm")
    assert planner.name == "fump+pdm" and planner.needs_context
    scn = sample_scenario(SHORT.scenario, 8, "cruise")
    ref = run_episode(scn, SHORT.scenario)
    graph = graph_for(scn.map)
    hist = History(ref.states, ref.valid, ref.size, ref.cls, 0.1)
    sample = build_sample(hist, 20, 0, graph, SHORT.sample, route=list(scn.routes[0]))
    pose = ref.states[20, 0, :3]
    ctx = PlanContext(graph=graph, route=list(scn.routes[0]), pose=pose)
    planner.reset()
    plan = planner.plan(sample, ctx).poses
    modes = planner.learned.outputs({k: v[None] for k, v in sample.items()})["plan"][0]
    pdm = planner.scorer.score_plans(sample, modes, 0.5, ctx)
    k = [i for i in range(len(modes)) if np.allclose(modes[i], plan)]
    assert k and pdm[k[0]] == pdm.max()


def test_a_learned_planner_trained_here_keeps_its_lane_on_a_straight_road(tmp_path):
    """The smallest honest "it drives" check: an ego_only model trained for 600 steps on
    twelve short cruise/follow scenes, through the MPC in MuJoCo on a straight road for 10 s,
    stays on the drivable area with its body inside its lane (|offset| + half its width <=
    half the lane width), and keeps moving. (Six scenes and 300 steps sufficed until the
    must-act catalogue changed one of the six: the model then swayed 0.99 m, over the
    0.83 m margin; with twelve and 600 it stays within 0.12-0.55 m on four test scenes.)"""
    from experiments.stages.generate import GenerateConfig, generate
    from experiments.stages.train import TrainConfig, train
    from models.fump import ModelConfig

    sc = ScenarioConfig(duration=12.0, ego_mix={"cruise": 1.0, "follow": 1.0})
    data = tmp_path / "data"
    generate(GenerateConfig(scenes=12, scenes_per_shard=6, seed=5, split=(0.84, 0.16, 0.0),
                            scenario=sc), data, progress=False)
    cfg = TrainConfig(data=str(data), steps=600, batch_size=16, warmup=20, log_every=50,
                      val_every=150, model=ModelConfig(variant="ego_only", d_model=32, heads=4))
    train(cfg, tmp_path / "run", progress=False)
    planner = make_planner(str(tmp_path / "run" / "best.pt"))
    seed = next(s for s in range(100, 200)
                if sample_scenario(sc, s, "cruise").map.family == "straight")
    scn = sample_scenario(sc, seed, "cruise")
    cl = ClosedLoopConfig(scenario=sc, goal_time=10.0)
    res = run_closed_loop(scn, planner, cl)
    f0 = res.start_frame
    xy, yaw = res.states[f0:, 0, :2], res.states[f0:, 0, 2]
    graph = graph_for(scn.map)
    lane, _, d = graph.project(xy, yaw, lanes=list(scn.routes[0]))
    assert res.scores.drivable_area == 1.0 and not res.planner_failures
    margin = np.array([graph.lanes[k].width for k in lane]) / 2 - res.size[0, 1] / 2
    assert (np.abs(d) <= margin).all(), (np.abs(d).max(), margin.min())
    assert res.states[f0:, 0, 5].mean() > 3.0  # it drives, not parks


def test_perfect_tracker_puts_the_ego_on_the_plan():
    """--tracker perfect: the ego is placed on each plan's reference, so the driven path
    follows the plans to centimetres; the expert still completes the scene."""
    scn = sample_scenario(SHORT.scenario, 4, "cruise")
    cfg = dataclasses.replace(SHORT, tracker="perfect")
    res = run_closed_loop(scn, ExpertPlanner(), cfg)
    assert not res.planner_failures and res.scores.drivable_area == 1.0
    t_plan, poses = res.plans[2]
    f = int(round(t_plan * 10)) + 5  # half a second into that plan: its first pose
    assert np.linalg.norm(res.states[f, 0, :2] - poses[1, :2]) < 0.15
    with pytest.raises(ValueError, match="tracker"):
        ClosedLoopConfig(tracker="teleport")


def test_over_seeds_gives_mean_and_t_interval_of_per_seed_means():
    """Hand-made records: two training seeds of one variant on two held-out scenes each."""
    from experiments.stages.closed_scores import over_seeds

    def rec(name, seed, fam, pdms, success):
        return {"planner": name, "train_seed": seed, "family": fam,
                "scores": {"pdms": pdms, "success": success, "dac": 1.0}}

    records = [rec("fump@runs/a", 0, "cruise", 0.8, True),
               rec("fump@runs/a", 0, "merge", 0.6, False),
               rec("fump@runs/b", 1, "cruise", 1.0, True),
               rec("fump@runs/b", 1, "merge", 1.0, True),
               rec("expert", None, "cruise", 1.0, True)]
    res = over_seeds(records, EvalClosedConfig(splits=("held_out",)))["held_out"]
    assert set(res) == {"fump"} and res["fump"].seeds == (0, 1)
    pd = res["fump"].stat("pdms")
    assert pd.values == pytest.approx([0.7, 1.0]) and pd.mean == pytest.approx(0.85)
    # t(0.975, 1) = 12.706; std of (0.7, 1.0) with ddof 1 = 0.2121; / sqrt(2)
    assert pd.ci95 == pytest.approx(12.706 * 0.21213 / 2 ** 0.5, rel=1e-3)
    assert res["fump"].stat("success").mean == pytest.approx(0.75)


def test_over_seeds_keeps_recipes_and_checkpoint_files_apart():
    """Seeds group only within one training recipe and one checkpoint file: another
    dataset's model of the same variant, or last.pt beside best.pt, is its own row."""
    from experiments.stages.closed_scores import over_seeds

    def rec(seed, recipe, spec, pdms):
        return {"planner": "ego_only@x", "train_seed": seed, "recipe": recipe, "spec": spec,
                "family": "cruise", "scores": {"pdms": pdms, "success": True, "dac": 1.0}}

    records = [rec(0, "aaa", "r/a0/best.pt", 0.5), rec(1, "aaa", "r/a1/best.pt", 0.7),
               rec(0, "bbb", "r/b0/best.pt", 0.9), rec(1, "bbb", "r/b1/best.pt", 1.0),
               rec(0, "aaa", "r/a0/last.pt", 0.2), rec(1, "aaa", "r/a1/last.pt", 0.4)]
    res = over_seeds(records, EvalClosedConfig(splits=("held_out",)))["held_out"]
    assert len(res) == 3
    means = sorted(round(row.stat("pdms").mean, 3) for row in res.values())
    assert means == [0.3, 0.6, 0.95]
    assert "ego_only (last)" in res
    assert "ego_only [recipe 1 of 2: aaa]" in res  # records without the recipes' fields
    # With them, a recipe is named by what sets it apart from the name's other recipes.
    fields = {"aaa": {"train_scenes": 100, "model.variant": "ego_only"},
              "bbb": {"train_scenes": 200, "model.variant": "ego_only"}}
    for r in records:
        r["recipe_fields"] = fields[r["recipe"]]
    res = over_seeds(records, EvalClosedConfig(splits=("held_out",)))["held_out"]
    assert {"ego_only [train_scenes=100]", "ego_only [train_scenes=200]",
            "ego_only (last)"} == set(res)


class ContextRecorder(Planner):
    """Constant velocity; keeps every context it was given."""

    name = "context_recorder"
    dt = 0.5

    def __init__(self):
        self.contexts = []

    def plan(self, sample, context=None):
        self.contexts.append(context)
        return ConstantVelocity().plan(sample)


def test_each_call_gets_a_frozen_context_without_the_experts_unless_privileged():
    scn = sample_scenario(SHORT.scenario, 4, "cruise")
    rec = ContextRecorder()
    run_closed_loop(scn, rec, SHORT)
    ctx = rec.contexts
    assert len(ctx) > 2 and len({id(c) for c in ctx}) == len(ctx)  # a new one per call
    assert all(c.privileged is None for c in ctx)  # not a privileged planner
    assert np.all(np.diff([c.time for c in ctx]) > 0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        ctx[0].time = 0.0
    with pytest.raises(ValueError, match="read-only"):
        ctx[0].pose[0] = 1.0
    with pytest.raises(ValueError, match="needs a PlanContext"):
        PDMClosed().plan({})


class SteerLeft(Planner):
    """Full left lock and throttle: leaves any road."""

    name = "steer_left"
    dt = 0.5

    def plan(self, sample, context=None):
        return Command(steer=0.5, accel=1.0)


def test_the_closed_loop_writes_the_datasets_log_type():
    """The closed loop's log is an EpisodeLog like a dataset episode's, with the off-road
    flags and lanes recorded at every frame (DAgger builds its samples from it)."""
    scn = sample_scenario(SHORT.scenario, 4, "cruise")
    res = run_closed_loop(scn, SteerLeft(), SHORT)
    log = res.log
    assert isinstance(log, EpisodeLog) and log.states is res.states
    assert log.offroad.shape == log.valid.shape == log.lanes.shape == log.states.shape[:2]
    assert res.scores.drivable_area < 1.0 and log.offroad[res.start_frame:, 0].any()
    assert not log.offroad[: res.start_frame, 0].any()  # the ego too, before hand-over


class RouteRecorder(Planner):
    """The privileged expert's plans; records the route it was given at every call."""

    name = "route_recorder"
    needs_context = True
    privileged = True

    def __init__(self):
        from planners.rules import ExpertPlanner

        self.inner, self.routes, self.first_points = ExpertPlanner(), [], []

    def reset(self):
        self.inner.reset()

    def plan(self, sample, context=None):
        r = context.route
        self.routes.append(r)
        self.first_points.append(np.asarray(sample["route_ref"])[0, :2].copy())
        return self.inner.plan(sample, context)


def test_each_route_mode_tells_the_planner_what_it_says():
    """expert_lane: the planner's route (context and the sample's route_ref) switches when
    the ego's own expert changes lanes on the live state; initial_lane: it stays the scene's
    initial route; road: the context holds the same roadblocks at every call, and the
    reference line follows the lane the ego is in (it moves over once the ego has)."""
    from sim.routes import RoadRoute, road_route

    cfg = ClosedLoopConfig(scenario=ScenarioConfig(duration=10.0), goal_time=8.0,
                           stop_at_goal=False)
    scn = next(sample_scenario(cfg.scenario, s, "lane_change") for s in range(40)
               if run_episode(sample_scenario(cfg.scenario, s, "lane_change"),
                              cfg.scenario).ego_routes[1:])
    live, fixed, road = RouteRecorder(), RouteRecorder(), RouteRecorder()
    run_closed_loop(scn, live, dataclasses.replace(cfg, route="expert_lane"))
    run_closed_loop(scn, fixed, dataclasses.replace(cfg, route="initial_lane"))
    run_closed_loop(scn, road, cfg)
    assert len(set(fixed.routes)) == 1 and fixed.routes[0] == tuple(scn.routes[0])
    assert len(set(live.routes)) >= 2 and live.routes[0] == tuple(scn.routes[0])
    switch = next(i for i, r in enumerate(live.routes) if r != live.routes[0])
    # After the switch the route reference starts on the other lane, about a lane away.
    lateral = np.linalg.norm(live.first_points[switch] - fixed.first_points[switch])
    assert 2.0 < lateral < 5.0, lateral
    graph = graph_for(scn.map)
    assert all(isinstance(r, RoadRoute) and r == road_route(graph, scn.routes[0])
               for r in road.routes)
    # The same expert drives: by the end it is in the other lane, and so is the reference.
    end = np.linalg.norm(road.first_points[-1] - fixed.first_points[-1])
    assert 2.0 < end < 5.0, end
    assert np.linalg.norm(road.first_points[0] - fixed.first_points[0]) < 0.5


def test_ego_vehicle_perturbation_changes_the_ego_only():
    """A perturbed ego vehicle (less grip, heavier, late and biased steering) changes the
    ego's driven path; the clean default is the reference-identical hand-over."""
    from sim.vehicle import VehiclePerturbation

    scn = sample_scenario(SHORT.scenario, 4, "cruise")
    clean = run_closed_loop(scn, ConstantVelocity(), SHORT)
    pert = VehiclePerturbation(friction=0.6, mass=1.3, delay=0.1, steer_bias=0.02)
    bad = run_closed_loop(scn, ConstantVelocity(), dataclasses.replace(SHORT, ego_vehicle=pert))
    n = min(len(clean.states), len(bad.states))
    lateral = np.abs(bad.states[:n, 0, 1] - clean.states[:n, 0, 1])
    assert lateral.max() > 0.2
    assert np.all(np.isfinite(bad.states))
    with pytest.raises(ValueError, match="friction"):
        VehiclePerturbation(friction=0.0)


def test_planner_names_are_unique_for_checkpoints_in_look_alike_folders():
    """Display names (and so episode files) of checkpoints sharing a variant: two parent
    folders where they tell them apart, more where not (DAgger's round-1/train/last.pt)."""
    from planners.registry import display_names

    specs = ["runs/dagger/ego_only/round-1/train/last.pt",
             "runs/dagger/ego_only-s1/round-1/train/last.pt", "runs/v2/fump/best.pt",
             "runs/v2/fump-s1/best.pt", "runs/v2/ego_only/best.pt+pdm", "expert"]
    names = display_names(specs, ["ego_only", "ego_only", "fump", "fump", "ego_only+pdm",
                                  "expert"])
    assert len(set(names)) == len(names)
    assert names[2:] == ["fump@v2/fump", "fump@v2/fump-s1", "ego_only+pdm", "expert"]
    assert names[0] == "ego_only@ego_only/round-1/train/last"


def test_oracle_suffix_gives_fumps_refinement_the_true_ego_state(tmp_path):
    from planners.registry import split_spec

    ck = _tiny_checkpoint(tmp_path / "fump.pt")
    assert split_spec(ck + "+oracle+pdm") == (ck, ("+oracle", "+pdm"))
    stp, oracle = make_planner(ck), make_planner(ck + "+oracle")
    assert stp.model.cfg.stp_at_eval and not oracle.model.cfg.stp_at_eval
    assert oracle.name == "fump+oracle"
    assert "ego_state" in oracle.model.input_keys() and "ego_state" not in stp.model.input_keys()
    assert make_planner(ck + "+oracle+pdm").name == "fump+oracle+pdm"
    with pytest.raises(ValueError, match="oracle"):
        make_planner(_tiny_checkpoint(tmp_path / "ego.pt", variant="ego_only") + "+oracle")
    EvalClosedConfig(planners=(ck + "+oracle",))  # a valid spec
    with pytest.raises(ValueError, match="suffixes"):
        EvalClosedConfig(planners=(ck + "+sunspots",))


def test_a_planner_without_plan_or_plan_batch_is_refused_at_definition():
    from planners.base import Planner

    with pytest.raises(TypeError, match="plan or plan_batch"):
        class Lazy(Planner):  # noqa: F841 -- defining it is the test
            name = "lazy"
