"""``fump dagger``: closed-loop data for a learned planner (DAgger, Ross et al. 2011).

A planner trained on expert demonstrations only sees states the experts visit; in closed
loop its own small errors take it elsewhere and it has never learned to recover
(README, closed-loop notes). Each DAgger round:

1. **collect** -- the current policy drives training scenes of the expert dataset in closed
   loop (``experiments.closedloop.loop``: the same runner, observation builder and tracker as
   ``eval-closed``). At every replanning instant the privileged expert
   (``planners.rules.ExpertPlanner``: the ego's own rule-based driver rolled forward from
   the true state) says what it would do from *there*: that plan is the ego's label. With
   probability ``beta`` per replanning step the expert's plan is executed instead of the
   policy's (beta-mixing). After the episode the samples are rebuilt from the closed-loop
   log by ``sim.dataset.episode_samples`` -- exactly the observations the policy acted on,
   with the other vehicles' futures from the log (they are experts: their futures are
   demonstrations too) and the ego's future replaced by the expert's label. They are
   written as a dataset in the usual format (shards, manifest, checksums; train split only).
2. **train** -- the policy is fine-tuned from its weights on the expert dataset plus every
   round's closed-loop samples so far (``TrainConfig.extra_data``, ``init``); validation
   stays on the expert dataset's val split. The next policy is the run's ``last.pt`` (the
   open-loop validation that picks ``best.pt`` is on expert states, the distribution DAgger
   moves away from).

Every stage resumes: shards with their sidecars, training from ``last.pt``; a rerun with more
``rounds`` extends the run (any other change of config is refused). The round
figures (the policy's own closed-loop scores on its collection scenes) go to
``dagger.json`` / ``dagger.md`` / ``dagger.png``; the held-out evaluation is
``fump eval-closed --planner <out>/round-<R-1>/train/last.pt``.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from experiments.closedloop.loop import ClosedLoopConfig, run_closed_loop
from experiments.kit.config import (
    check_resume,
    default_dict,
    from_dict,
    save_toml,
    to_dict,
    write_atomic,
    write_json,
)
from experiments.kit.tables import header
from experiments.stages.generate import (
    SHARD_ENTRY,
    GenerateConfig,
    _done,
    shard_counts,
    write_shard,
)
from models.device import DEVICES
from planners.base import PlanContext, Planner, Trajectory, unprivileged
from planners.rules import ExpertPlanner
from sim.dataset import (
    FORMAT_VERSION,
    DatasetReader,
    episode_samples,
)
from sim.episode import run_episode
from sim.files import write_json_atomic
from sim.metrics import route_arclength
from sim.perception import route_polyline
from sim.scenarios import FAMILY_NAMES, MANOEUVRES, graph_for, sample_scenario
from sim.schema import COL
from sim.scores import KEY, LABEL, keys, scores_of

SCORE_KEYS = keys("pdms", "no_collision", "drivable_area", "time_to_collision", "ego_progress",
                  "route_completion", "success")
"""The mean scores of a round's collection episodes (by JSON key)."""
SCORE_FORMATS = (".3f", ".2f", ".2f", ".2f", ".2f", ".1f", ".2f")
"""How the round table prints each of SCORE_KEYS."""


@dataclass(frozen=True)
class DaggerConfig:
    """Arguments of ``fump dagger`` (saved with the run)."""

    data: str = "data/demos-seed0-n400"
    """The expert dataset the policy was trained on: its train scenes are driven, its
    scenario and sample settings are used, its val split validates."""
    checkpoint: str = ""
    """The starting policy (``fump train``'s best.pt)."""
    rounds: int = 2
    """Collect + fine-tune rounds."""
    scenes: int = 40
    """Training scenes driven per round (a fresh draw each round)."""
    beta: float = 0.0
    """Probability, per replanning step, that the expert's plan is executed instead of the
    policy's (0: pure on-policy collection)."""
    steps: int = 500
    """Fine-tuning steps per round."""
    lr: float = 3e-4
    """Peak learning rate of the fine-tuning."""
    warmup: int = 25
    """Warm-up steps of the fine-tuning."""
    seed: int = 0
    """Seeds the scene draw and the beta coin."""
    scenes_from: str = "dataset"
    """``dataset``: the expert dataset's train scenes (a fresh draw each round); ``new``:
    new scenes from the same scenario sampler, new seeds every round (disjoint from the
    dataset's and from eval-closed's test scenes)."""
    scenes_per_shard: int = 4
    """Scenes per shard (the unit of work and of resume)."""
    tracker: str = "mpc"
    """Tracker of the collection episodes (mpc, pure_pursuit, stanley)."""
    use_command: bool = True
    """The policy picks the best-scored mode that agrees with the navigation command."""
    device: str = "cpu"
    """Where the policy drives and fine-tunes: auto (CUDA where a GPU is visible, else the
    CPU), cpu or cuda (bf16 autocast; models.device)."""

    def __post_init__(self) -> None:
        if not self.checkpoint:
            raise ValueError("DaggerConfig.checkpoint is empty: give the policy to start from")
        for name in ("rounds", "scenes", "steps", "scenes_per_shard"):
            if getattr(self, name) < 1:
                raise ValueError(f"DaggerConfig.{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.beta <= 1.0:
            raise ValueError(f"DaggerConfig.beta must be in [0, 1], got {self.beta}")
        if not self.lr > 0:
            raise ValueError(f"DaggerConfig.lr must be > 0, got {self.lr}")
        if self.warmup < 0:
            raise ValueError(f"DaggerConfig.warmup must be >= 0, got {self.warmup}")
        if self.device not in DEVICES:
            raise ValueError(f"DaggerConfig.device must be one of {DEVICES}, got "
                             f"{self.device!r}")
        if self.scenes_from not in ("dataset", "new"):
            raise ValueError(f"DaggerConfig.scenes_from must be 'dataset' or 'new', got "
                             f"{self.scenes_from!r}")


class DaggerPlanner(Planner):
    """Drives with ``policy`` -- or, with probability ``beta`` per call, with the expert --
    and keeps the privileged expert's plan of every call as the label, by time."""

    needs_context = True
    privileged = True  # its labels come from the privileged expert

    def __init__(self, policy: Planner, beta: float, rng: np.random.Generator,
                 future: int, dt: float) -> None:
        self.policy, self.beta, self.rng = policy, beta, rng
        self.expert = ExpertPlanner(future, dt)
        self.name, self.dt = policy.name, dt
        self.labels: dict[float, np.ndarray] = {}
        self.expert_steps = 0

    def reset(self) -> None:
        self.policy.reset()
        self.expert.reset()
        self.labels, self.expert_steps = {}, 0

    def plan(self, sample: dict, context: PlanContext | None = None) -> Trajectory:
        label = self.expert.plan(sample, context)
        self.labels[round(float(context.time), 6)] = label.poses
        if self.beta > 0 and self.rng.random() < self.beta:
            self.expert_steps += 1
            return label
        # The policy sees what any planner of its kind would: no privileged snapshot.
        return self.policy.plan(sample, unprivileged(self.policy, context))


def collect_scene(scn, policy: Planner, cl: ClosedLoopConfig, index: int, beta: float,
                  rng: np.random.Generator) -> tuple[dict[str, np.ndarray] | None, dict]:
    """One closed-loop episode of ``policy`` on scene ``scn``: its samples with the
    expert's labels as the ego future (None if it has none), and the episode's record."""
    sc = cl.scenario
    planner = DaggerPlanner(policy, beta, rng, cl.sample.future, cl.sample.step)
    reference = run_episode(scn, sc)
    # EP against the expert's own progress in the reference run (eval-closed reads it
    # against PDM-Closed's, which would cost one more episode per scene).
    line = route_polyline(graph_for(scn.map), list(scn.routes[0]))
    s_ref = route_arclength(line, reference.states[:, 0, :2],
                            reference.states[:, 0, COL["yaw"]])
    f0 = int(round(cl.warmup * sc.log_hz))
    # The whole episode (not stopped at the goal): the others' futures of late samples
    # come from the log's remaining seconds.
    res = run_closed_loop(scn, planner, replace(cl, stop_at_goal=False), reference=reference,
                          reference_progress=float(s_ref[-1] - s_ref[f0]))
    log = res.log  # with the routes the policy was given (ego_routes)
    log_dt = 1.0 / sc.log_hz
    labels = {int(round(t / log_dt)): poses for t, poses in planner.labels.items()}
    record = {"scene": index, "family": scn.family, "seed": int(scn.seed),
              "scores": res.scores.to_json(), "collisions": list(res.scores.collisions),
              "planner_failures": len(res.planner_failures),
              "tracker_fallbacks": int(res.tracker_fallbacks),
              "expert_steps": planner.expert_steps, "policy_steps": len(labels)
              - planner.expert_steps, "samples": 0}
    smp = episode_samples(log, cl.sample, index, cl.replan_hz, only=np.array(sorted(labels)),
                          route=cl.route)
    if len(smp["frame"]) == 0:
        return None, record
    for i, f in enumerate(smp["frame"]):
        smp["agent_fut"][i, 0] = labels[int(f)]
        smp["agent_fut_valid"][i, 0] = True
    record["samples"] = int(len(smp["frame"]))
    return smp, record


# --- collection ------------------------------------------------------------------------------

_WORKER: dict = {}


def _init_worker(policy_path: str, use_command: bool, device: str = "cpu") -> None:
    import torch

    from planners.registry import make_planner

    if (_WORKER.get("path"), _WORKER.get("use_command"), _WORKER.get("device")) == (
            policy_path, use_command, device):
        return  # this process has the policy already
    torch.set_num_threads(1)
    _WORKER.update(use_command=use_command, device=device,
                   policy=make_planner(policy_path, use_command, device), path=policy_path)


def _collect_shard(task: tuple) -> tuple[int, dict]:
    """Drive the scenes of one shard and write it; returns (shard, its sidecar record)."""
    cfg, cl, r, k, scenes, out = task
    out = Path(out)
    samples, episodes = [], []
    t0 = time.perf_counter()
    for j, seed in scenes:
        scn = sample_scenario(cl.scenario, seed)
        rng = np.random.default_rng([cfg.seed, r, j])
        smp, rec = collect_scene(scn, _WORKER["policy"], cl, j, cfg.beta, rng)
        episodes.append(rec)
        samples.append(smp)
    kept = [s for s in samples if s is not None]
    if not kept:
        raise RuntimeError(f"shard {k}: no closed-loop samples (episodes too short?)")
    arrays = {key: np.concatenate([s[key] for s in kept]) for key in kept[0]}
    rec = write_shard(out, k, arrays, scenes[0][0], [e["samples"] for e in episodes],
                      episodes=episodes, wall_seconds=time.perf_counter() - t0)
    return k, rec


def round_scenes(cfg: DaggerConfig, manifest: dict, r: int) -> tuple[list[int], list[int]]:
    """The scenes driven in round r: (base dataset scene indices or -1, scene seeds)."""
    if cfg.scenes_from == "new":
        seeds = [int(np.random.SeedSequence([cfg.seed, 31337, r, j]).generate_state(
            1, np.uint64)[0]) for j in range(cfg.scenes)]
        return [-1] * cfg.scenes, seeds
    train = np.array(manifest["splits"]["train"], int)
    if len(train) == 0:
        raise ValueError(f"{cfg.data}: no train scenes to drive")
    perm = np.random.default_rng([cfg.seed, 7, r]).permutation(train)
    picked = [int(i) for i in perm[:min(cfg.scenes, len(train))]]
    return picked, [int(manifest["scene_seeds"][i]) for i in picked]


def collect(cfg: DaggerConfig, r: int, policy: str, out: Path, workers: int = 1,
            backend: str = "local", address: str | None = None,
            progress: bool = True) -> dict:
    """Round r's closed-loop dataset in ``out`` (resumable); returns its manifest."""
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    base = DatasetReader(cfg.data, verify=False).manifest
    gen = from_dict(GenerateConfig, base["generator"], f"{cfg.data} generator config")
    # The route goal as eval-closed sets it (15 s of a 20 s episode), scaled to the dataset's
    # episode length.
    cl = ClosedLoopConfig(scenario=gen.scenario, sample=gen.sample, tracker=cfg.tracker,
                          replan_hz=gen.sample_hz,
                          goal_time=0.75 * gen.scenario.duration)
    picked, seeds = round_scenes(cfg, base, r)
    per = cfg.scenes_per_shard
    shards = [list(enumerate(seeds))[k:k + per] for k in range(0, len(seeds), per)]
    for stale in out.glob("*.tmp"):
        stale.unlink()
    records = {k: rec for k in range(len(shards)) if (rec := _done(out, k)) is not None}
    todo = [(cfg, cl, r, k, shards[k], str(out)) for k in range(len(shards)) if k not in records]
    bar = tqdm(total=len(seeds), initial=sum(len(shards[k]) for k in records), unit="scene",
               desc=f"dagger round {r}: collect", disable=not progress)
    from experiments.closedloop.tasks import run_tasks

    for k, rec in run_tasks(_collect_shard, todo, workers, init=_init_worker,
                            initargs=(policy, cfg.use_command, cfg.device), backend=backend,
                            address=address,
                            describe=lambda t: f"DAgger round {t[2]} shard {t[3]} (scene "
                                               f"seeds {[sd for _, sd in t[4]]})"):
        records[k] = rec
        bar.update(len(shards[k]))
    bar.close()
    recs = [records[k] for k in range(len(shards))]
    episodes = [e for rec in recs for e in rec["episodes"]]
    manifest = {
        "format_version": FORMAT_VERSION,
        "generator": {"dagger": to_dict(cfg), "round": r, "policy": policy,
                      "base": base["generator"]},
        "seed": cfg.seed,
        "scene_seeds": seeds,
        "base_scenes": picked,
        "counts": {"scenes": len(seeds), **shard_counts(recs)},
        "families": list(FAMILY_NAMES),
        "manoeuvres": list(MANOEUVRES),
        "splits": {"train": list(range(len(seeds))), "val": [], "test": []},
        "shards": [{k: s[k] for k in SHARD_ENTRY} for s in recs],
        "episodes": episodes,
        "policy_scores": summarise(episodes),
    }
    write_json_atomic(out / "manifest.json", manifest)
    return manifest


def summarise(episodes: list[dict]) -> dict:
    """Mean closed-loop scores of a round's collection episodes."""
    scores = [scores_of(e) for e in episodes]
    out = {k: float(np.mean([s.value(k) for s in scores])) for k in SCORE_KEYS}
    out["collision_rate"] = float(np.mean([s.no_collision < 1 for s in scores]))
    out["planner_failures"] = int(sum(e["planner_failures"] for e in episodes))
    out["episodes"] = len(episodes)
    out["samples"] = int(sum(e["samples"] for e in episodes))
    return out


# --- the rounds ------------------------------------------------------------------------------


def round_train_config(cfg: DaggerConfig, policy: str, data_dirs: list[str]):
    """The fine-tuning config of a round: the policy's own training config (model, loss,
    augmentation) with the aggregated data, its weights as the start, and the round's
    schedule."""
    from experiments.stages.train import TrainConfig
    from models.checkpoint import load_checkpoint

    _, meta = load_checkpoint(policy)
    if "train_config" not in meta:
        raise ValueError(f"{policy}: not a checkpoint of `fump train` (no train_config)")
    base = from_dict(TrainConfig, meta["train_config"], f"{policy} train_config")
    log_every = math.gcd(base.log_every, cfg.steps)
    val_every = log_every * max(1, cfg.steps // 4 // log_every)  # checkpoints to resume from
    return replace(base, data=cfg.data, extra_data=tuple(data_dirs), init=str(policy),
                   steps=cfg.steps, lr=cfg.lr, warmup=cfg.warmup, log_every=log_every,
                   val_every=val_every, device=cfg.device)


def default_out(cfg: DaggerConfig) -> Path:
    """``fump dagger``'s folder without ``--out``: named after the start run."""
    return Path("runs") / f"dagger-{Path(cfg.checkpoint).parent.name}"


def run_dagger(cfg: DaggerConfig, out: Path, workers: int = 1, progress: bool = True,
               backend: str = "local", address: str | None = None) -> dict:
    """Every round (resumable): collect with the current policy, fine-tune on all data."""
    from experiments.stages.train import train

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # More rounds extend a run (its earlier rounds are the same); any other change is refused.
    stored = out / "config.json"
    check_resume(json.loads(stored.read_text()) if stored.exists() else None, to_dict(cfg),
                 f"the DAgger run {out}", ignore=("rounds",),
                 defaults=default_dict(DaggerConfig))
    write_atomic(stored, json.dumps(to_dict(cfg), sort_keys=True))
    if not Path(cfg.checkpoint).is_file():
        raise FileNotFoundError(f"DaggerConfig.checkpoint: {cfg.checkpoint} not found")
    policy, data_dirs, rounds = str(cfg.checkpoint), [], []
    for r in range(cfg.rounds):
        rdir = out / f"round-{r}"
        man = collect(cfg, r, policy, rdir / "data", workers, progress=progress,
                      backend=backend, address=address)
        data_dirs.append(str(rdir / "data"))
        tcfg = round_train_config(cfg, policy, data_dirs)
        summary = train(tcfg, rdir / "train", progress=progress)
        rounds.append({"round": r, "policy": policy, "collection": man["policy_scores"],
                       "train_samples": summary["train_samples"],
                       "val_l2_avg": summary["final"].get("val/l2_avg")})
        policy = str(rdir / "train" / "last.pt")
    res = {"config": to_dict(cfg), "rounds": rounds, "final_policy": policy}
    save_toml(out / "config.toml", cfg)
    write_json(out / "dagger.json", res)
    write_atomic(out / "dagger.md", markdown(res))
    plot(res, out / "dagger.png")
    return res


def markdown(res: dict) -> str:
    lines = header("round", "policy", "episodes", *(LABEL[k] for k in SCORE_KEYS),
                   "collision rate", "planner failures", "closed-loop samples",
                   "train samples", "val L2 avg [m]")
    for r in res["rounds"]:
        c = r["collection"]
        scores = " | ".join(f"{c[k]:{f}}" for k, f in zip(SCORE_KEYS, SCORE_FORMATS,
                                                           strict=True))
        lines.append(f"| {r['round']} | `{r['policy']}` | {c['episodes']} | {scores} | "
                     f"{c['collision_rate']:.2f} | "
                     f"{c['planner_failures']} | {c['samples']} | {r['train_samples']} | "
                     f"{r['val_l2_avg']:.3f} |")
    lines.append("")
    lines.append("Scores: the round's policy driving its collection scenes (training scenes of "
                 "the expert dataset) before that round's fine-tuning; EP against the expert's "
                 f"progress in the scene's reference run. Final policy: `{res['final_policy']}`"
                 " (score it with `fump eval-closed`).")
    return "\n".join(lines) + "\n"


def plot(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rounds = [r["round"] for r in res["rounds"]]
    fig, ax = plt.subplots(figsize=(6.5, 3.5))
    for field, label, scale in (("pdms", "PDMS", 1), ("drivable_area", "DAC", 1),
                                ("success", "success", 1),
                                ("route_completion", "route completion", 0.01)):
        key = KEY[field]
        ax.plot(rounds, [scale * r["collection"][key] for r in res["rounds"]], "o-",
                label=label)
    ax.set_xlabel("DAgger round (policy before fine-tuning)")
    ax.set_ylabel("mean over collection episodes")
    ax.set_ylim(-0.02, 1.02)
    ax.set_xticks(rounds)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("On-policy closed-loop scores per round")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
