"""``fump eval-closed``: planners driven through the tracking MPC in MuJoCo, scored.

Every planner drives the ego of the same held-out scenes (seeds derived from ``seed``,
never from a dataset's seeds); the scenes are grouped into the splits of the issue:

- ``held_out``: every non-adversarial family;
- ``long_tail``: with ``tail_data``, the held-out scenes whose reference expert's ego
  trajectory falls in the k smallest OPTICS clusters of that dataset's training futures
  (experiments.stages.long_tail; docs/metrics.md); without it, the families of the rare ego
  manoeuvres (``LONG_TAIL``, the definition of the runs before the OPTICS split);
- ``adversarial``: cut-ins, hard brakes ahead, blind-spot intrusions, lane weaves;
- ``must_act``: the families whose success needs the manoeuvre (a required-manoeuvre
  check, sim.scenarios.Family.check: staying in lane fails them).

A scene is one task: its reference run, then PDM-Closed (whose progress is every
planner's EP reference on that scene, docs/metrics.md), then each planner. Tasks run in a
process pool; every episode depends only on its scene seed (and torch runs one thread per
process), so the results are the same with any number of workers. Each episode is written
to ``episodes/<family>-<k>-<planner>.json`` as it finishes; a rerun on the same folder
with the same config skips the scenes already done.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from experiments.closedloop.cache import ReferenceCache, ep_reference_key
from experiments.closedloop.loop import (
    ClosedLoopConfig,
    batchable,
    check_route,
    run_closed_loop_batch,
)
from experiments.closedloop.splits import SPLITS, scene_seed, scene_split
from experiments.kit.config import (
    _json_default,
    check_resume,
    default_dict,
    save_toml,
    to_dict,
    write_json,
)
from experiments.kit.tables import cell, header
from experiments.stages import long_tail as tails
from experiments.stages.closed_scores import SEED_KEYS, ClosedResult, aggregate
from experiments.stages.recipes import recipe_identity
from models.device import DEVICES
from planners.registry import (
    RULE_PLANNERS,
    SPEC_SUFFIXES,
    is_spec,
    make_planners,
    variant_of,
)
from sim.files import write_atomic
from sim.routes import lane_changes, road_route
from sim.scenarios import (
    ABILITIES,
    FAMILIES,
    graph_for,
    sample_scenario,
)
from sim.schema import COL
from sim.scores import DECIMALS, FIELD, LABEL, TABLE_KEYS, scores_of

REFERENCE = "pdm_closed"


@dataclass(frozen=True)
class EvalClosedConfig:
    """What is evaluated closed-loop, on which scenes."""

    planners: tuple[str, ...] = ("expert", "pdm_closed", "idm", "constant_velocity")
    """Rule-based planner names (expert, pdm_closed, pdm_closed_all_lanes, idm,
    constant_velocity) or model checkpoints (fump train's last.pt, which the studies and the
    protocol evaluate, or best.pt; ``last.pt+pdm``: its modes chosen by the PDM score)."""
    splits: tuple[str, ...] = ("held_out", "long_tail", "adversarial", "must_act")
    """Scenario splits driven: held_out, long_tail, adversarial, must_act (SPLITS)."""
    episodes: int = 2
    """Scenes per family."""
    family_episodes: dict[str, int] = field(default_factory=dict)
    """Scenes of a family where it is not ``episodes`` (``{uturn = 20}``): the k-th scene of
    a family is the same scene whatever the count."""
    only_families: tuple[str, ...] = ()
    """Drive only these families of the splits (empty: every family of them): a unit of
    the protocol that needs one family's scenes."""
    seed: int = 7_000
    """Root seed of the test scenes."""
    use_command: bool = True
    """Learned planners pick the best-scored mode that agrees with the navigation command."""
    device: str = "cpu"
    """Where the learned planners run (physics and MPC stay on the CPU): auto (CUDA where a
    GPU is visible, else the CPU), cpu or cuda (bf16 autocast; models.device)."""
    closed_loop: ClosedLoopConfig = ClosedLoopConfig()
    tail_data: str = ""
    """A dataset whose training split's ego futures define the long-tail clusters: the
    long_tail split is then the held-out scenes in the tail (experiments.stages.long_tail); empty:
    the long_tail split is the rare families (LONG_TAIL)."""
    tail: tails.TailConfig = tails.TailConfig()
    """How the long-tail clusters are found (with tail_data)."""
    animate: tuple[str, ...] = ()
    """Episodes drawn as GIFs, as "planner:family[:k]" (k = 0 when left out)."""
    batch_scenes: int = 1
    """Scenes a worker drives in lock-step, a learned planner's plans for all of them in one
    forward (1: one scene at a time). An episode then depends on the scenes beside it
    (torch's CPU kernels are not batch-invariant): the scenes are grouped in fixed order, so
    a rerun, or a resumed run, at the same value gives the same episodes; another value
    gives equivalent ones (docs/results.md, the batching check), not the same."""

    def __post_init__(self) -> None:
        if not self.planners:
            raise ValueError("EvalClosedConfig.planners is empty")
        for p in self.planners:
            if not is_spec(p):
                raise ValueError(f"EvalClosedConfig.planners: {p!r} is neither a rule-based "
                                 f"planner {RULE_PLANNERS} nor a checkpoint (*.pt, with "
                                 f"optional suffixes {SPEC_SUFFIXES})")
        for s in self.splits:
            if s not in SPLITS:
                raise ValueError(f"EvalClosedConfig.splits: unknown split {s!r}; known: "
                                 f"{sorted(SPLITS)}")
        if self.device not in DEVICES:
            raise ValueError(f"EvalClosedConfig.device must be one of {DEVICES}, got "
                             f"{self.device!r}")
        if not 1 <= self.batch_scenes <= 256:
            raise ValueError(f"EvalClosedConfig.batch_scenes must be in [1, 256], got "
                             f"{self.batch_scenes}")
        if not 1 <= self.episodes <= 10_000:
            raise ValueError(f"EvalClosedConfig.episodes must be >= 1, got {self.episodes}")
        driven = set(self._split_families())
        for f, n in self.family_episodes.items():
            if f not in driven:
                raise ValueError(f"EvalClosedConfig.family_episodes: {f!r} is no family of the "
                                 f"splits {list(self.splits)}")
            if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 10_000:
                raise ValueError(f"EvalClosedConfig.family_episodes.{f} must be a count >= 1, "
                                 f"got {n!r}")
        for f in self.only_families:
            if f not in driven:
                raise ValueError(f"EvalClosedConfig.only_families: {f!r} is no family of the "
                                 f"splits {list(self.splits)}")
        for a in self.animate:
            parts = a.split(":")
            if len(parts) not in (2, 3) or parts[1] not in FAMILIES:
                raise ValueError(f"EvalClosedConfig.animate: {a!r} is not planner:family[:k]")
            if parts[1] not in self.families:
                raise ValueError(f"EvalClosedConfig.animate: {a!r}: family {parts[1]!r} is in "
                                 f"none of the splits {list(self.splits)}")
            if len(parts) == 3 and not (parts[2].isdigit()
                                        and int(parts[2]) < self.episodes_of(parts[1])):
                raise ValueError(f"EvalClosedConfig.animate: {a!r}: k must be an episode "
                                 f"index below {self.episodes_of(parts[1])}")

    def _split_families(self) -> list[str]:
        optics = self.tail_data and "long_tail" in self.splits
        return sorted({f for s in self.splits for f in SPLITS[s]}
                      | (set(SPLITS["held_out"]) if optics else set()))

    @property
    def families(self) -> list[str]:
        """The families driven: every split's, the held-out ones for the OPTICS tail (those
        of ``only_families`` where it is set)."""
        every = self._split_families()
        return [f for f in every if f in self.only_families] if self.only_families else every

    def episodes_of(self, family: str) -> int:
        """Scenes of ``family`` (``family_episodes``, else ``episodes``)."""
        return int(self.family_episodes.get(family, self.episodes))

    @property
    def scenes(self) -> list[tuple[str, int]]:
        """(family, k) of every scene driven, in order."""
        return [(f, k) for f in self.families for k in range(self.episodes_of(f))]


_WORKER: dict = {}


def _init_worker(cfg: EvalClosedConfig, tail: tails.TailModel | None = None) -> None:
    import torch

    _WORKER["tail"] = tail
    if _WORKER.get("cfg") == cfg:  # this process has the planners already
        return

    torch.set_num_threads(1)
    specs = list(dict.fromkeys([REFERENCE, *cfg.planners]))
    planners = make_planners(specs, cfg.use_command, cfg.device)
    _WORKER.update(cfg=cfg, planners=planners, specs=specs, cache=ReferenceCache.from_env())


def _lockstep_groups(tasks: list[tuple[str, int]], todo: list[tuple], size: int,
                     names: list[str], planners: list, progress_of: Callable) -> list[list]:
    """The work of a run: groups of ``size`` consecutive scenes of ``tasks`` (the whole
    scene list, so that a resumed run groups a scene with the same others), those with a
    scene in ``todo`` (family, k, missing planners, PDM-Closed's progress or None). In a
    group of more than one scene a learned (batchable) planner missing on any of its scenes
    drives on all of them, as the batch it first drove in; a one-at-a-time planner only
    where it is missing. ``progress_of(f, k)``: PDM-Closed's stored progress on a scene
    whose episodes are all kept."""
    rows = {(t[0], t[1]): t for t in todo}
    lockstep = {p.name for p in planners if batchable(p)}
    work = []
    for g in range(0, len(tasks), size):
        group = tasks[g:g + size]
        if not any(fk in rows for fk in group):
            continue
        if size == 1:
            work.append([rows[group[0]]])
            continue
        batch = {n for fk in group if fk in rows for n in rows[fk][2] if n in lockstep}
        out = []
        for f, k in group:
            missing, prog = ((rows[(f, k)][2], rows[(f, k)][3]) if (f, k) in rows else
                             ((), progress_of(f, k)))
            drive = set(missing) | batch
            out.append((f, k, tuple(n for n in names if n in drive), prog))
        work.append(out)
    return work


def _run_scenes(tasks: list[tuple[str, int, tuple[str, ...], float | None]]) -> dict:
    """The planners named in each task on its scene: {"records": [episode summary], "cache":
    {where the reference runs came from: hit, computed, refused}}. PDM-Closed first on each
    scene (the EP reference) unless its progress there is given (from its stored episode);
    then every planner on the scenes that want it, a learned one on all of them in one
    lock-step batch (:func:`run_closed_loop_batch`; one scene: the one-at-a-time loop)."""
    cfg: EvalClosedConfig = _WORKER["cfg"]
    cl = cfg.closed_loop
    cache: ReferenceCache = _WORKER["cache"]
    came: Counter = Counter()
    scenes = []
    for family, k, todo, ref_progress in tasks:
        scn = sample_scenario(cl.scenario, scene_seed(cfg.seed, family, k), family)
        ref = cache.reference(scn, cl.scenario)
        came[cache.last] += 1
        graph = graph_for(scn.map)
        road = road_route(graph, scn.ego_route)
        f0 = int(round(cl.warmup * cl.scenario.log_hz))  # the hand-over frame (EpisodeResult)
        every = int(round(cl.sample.step * cl.scenario.log_hz))
        scenes.append({
            "at": len(scenes), "family": family, "k": k, "todo": todo,
            "ref_progress": ref_progress, "scn": scn,
            "ref": ref, "graph": graph, "road": road, "f0": f0,
            "ref_changes": lane_changes(graph, road, ref.states[f0:, 0, :2],
                                        ref.states[f0:, 0, COL["yaw"]]),
            "windows": tails.ego_windows(ref.states, f0, every, cl.sample.future)})
    tail = _WORKER.get("tail")
    out: dict[tuple[int, int], dict] = {}
    for pi, (p, spec) in enumerate(zip(_WORKER["planners"], _WORKER["specs"], strict=True)):
        mine = [c for c in scenes if p.name in c["todo"]]
        if not mine:
            continue
        stored: dict[int, dict] = {}
        if p.name == REFERENCE:  # the EP reference's episode may be in the store
            for n, c in enumerate(mine):
                c["ep_key"] = ep_reference_key(c["scn"], cl)
                rec = cache.episode(c["ep_key"])
                if rec is not None:
                    stored[n] = rec
            came["pdm_closed_stored"] += len(stored)
            came["pdm_closed_driven"] += len(mine) - len(stored)
        for n, rec in stored.items():
            c = mine[n]
            c["ref_progress"] = scores_of(rec).progress
            if tail is not None:
                rec["long_tail"] = tail.in_tail(c["windows"])
            out[(c["at"], pi)] = rec
        mine = [c for n, c in enumerate(mine) if n not in stored]
        results = run_closed_loop_batch([c["scn"] for c in mine], p, cl,
                                        [c["ref"] for c in mine],
                                        [c["ref_progress"] for c in mine])
        recipe, recipe_fields = recipe_identity(getattr(p, "train_config", None))
        for c, r in zip(mine, results, strict=True):
            if p.name == REFERENCE and c["ref_progress"] is None:  # its own EP is 1
                c["ref_progress"] = r.scores.progress
            f0, graph, road = c["f0"], c["graph"], c["road"]
            rec = r.summary()
            if r.start_frame != f0:
                raise RuntimeError(f"hand-over at frame {r.start_frame}, expected {f0}")
            rec.update(lane_changes=lane_changes(graph, road, r.log.states[f0:, 0, :2],
                                                 r.log.states[f0:, 0, COL["yaw"]]),
                       reference_lane_changes=c["ref_changes"])  # from the hand-over on
            rec.update(k=c["k"], reference_progress=c["ref_progress"], train_seed=p.seed,
                       recipe=recipe, recipe_fields=recipe_fields, spec=spec,
                       predictions=[{"time": t, "xy": np.round(x, 2).tolist()}
                                    for t, x in r.predictions[::5]],
                       reference_windows=np.round(c["windows"], 2).tolist())
            if p.name == REFERENCE:
                cache.keep_episode(c["ep_key"], json.loads(json.dumps(rec, default=_json_default)))
            if tail is not None:
                rec["long_tail"] = tail.in_tail(c["windows"])
            out[(c["at"], pi)] = rec
    return {"records": [out[key] for key in sorted(out)], "cache": dict(came)}


# --- the report ------------------------------------------------------------------------------


def adversarial_markdown(adv: dict) -> list[str]:
    """The adversarial collision table as markdown lines (empty without episodes)."""
    if not adv.get("table"):
        return []
    fams = [*adv["families"], "all"]
    lines = ["## Adversarial collisions (closed loop)", "",
             "Plan collision rate [%] at 1 / 2 / 3 s (their mean in brackets): the share of "
             f"the plans made in the {adv['threat_window_s']:g} s after the threat's onset "
             "(the adversary's scripted lane change or brake firing) whose ego box, moved "
             "along the plan, overlaps another vehicle as it really moved within that "
             "horizon; the paper's metric, against the closed loop's futures. "
             "**ep.**: the share of episodes [%] with an ego collision after the onset. "
             "Learned planners pool their training seeds (± 95 % t-interval over the "
             "per-seed means where there are two or more).", "",
             *header("planner", *(f"{f}: 1 / 2 / 3 s (avg), ep. [%]" for f in fams),
                     "episodes (all)")]
    for g, row in adv["table"].items():
        cells = []
        for f in fams:
            c = row.get(f)
            if c is None:
                cells.append("–")
                continue
            ci = f" ± {100 * c['avg_ci95']:.1f}" if "avg_ci95" in c else ""
            cells.append(f"{100 * c['1s']:.1f} / {100 * c['2s']:.1f} / {100 * c['3s']:.1f} "
                         f"({100 * c['avg']:.1f}{ci}), {100 * c['episodes_collided']:.0f}")
        n = row["all"]["n"] if "all" in row else 0
        lines.append(f"| {g} | " + " | ".join(cells) + f" | {n} |")
    for name, red in adv.get("reduction", {}).items():
        lines += ["", f"Relative reduction of the mean plan collision rate, {name} "
                  "(positive: fewer collisions; – where the reference has none): "
                  + ", ".join(f"{f} {'–' if v is None else f'{v:+.0f} %'}"
                              for f, v in red.items()) + "."]
    return lines + [""]


ROUTE_NOTES = {
    "road": "the route's roadblocks; every planner but the expert chooses its own lanes",
    "expert_lane": "**the expert's lane route, an oracle**: MOBIL, on every vehicle's true "
                   "state, chooses each lane change, and the planner is handed the new lane",
    "initial_lane": "the scene's initial lane route for the whole episode",
}
"""What each closed_loop.route tells the planners, as the reports say it."""


def labelled(planner: str, res: ClosedResult) -> str:
    """A table's planner cell: with the expert-lane route every contestant is an oracle
    row (the expert is the reference either way)."""
    oracle = res.route == "expert_lane" and variant_of(planner) != "expert"
    return f"{planner} (expert-lane oracle)" if oracle else planner


def lane_change_markdown(res: ClosedResult) -> list[str]:
    """How often each planner changed lanes (sim.routes.lane_changes, from the hand-over
    on), and how often the reference run's expert did: where a change was needed."""
    lines = []
    for split, table in res.splits.items():
        rows = {p: r.lane_changes for p, r in table.items() if r.lane_changes is not None}
        if not rows:
            continue
        lines += [f"## {split}: lane changes (episodes)", "",
                  *header("planner", "changed lanes", "the reference's expert did", "both",
                          "changed where the expert did not")]
        for p, c in rows.items():
            n = table[p].episodes
            lines.append(f"| {labelled(p, res)} | {round(c.lane_change_rate * n)} of {n} | "
                         f"{c.needed} | {c.changed_when_needed} | {c.changed_unneeded} |")
        lines.append("")
    return lines


def must_act_markdown(res: ClosedResult) -> list[str]:
    """Per must-act family and planner: success, the required-manoeuvre check, PDMS (the
    family table that a benchmark check reads: the expert must solve the family, the
    trivial baselines must fail what they cannot do)."""
    fams = res.must_act_families
    if not fams:
        return []
    lines = ["## Must-act families (success needs the manoeuvre)", "",
             *header("family", "planner", "n", "success", "manoeuvre", "PDMS", "RC [%]",
                     "collisions")]
    for fam, table in fams.items():
        for p, r in table.items():
            lines.append(f"| {fam} | {labelled(p, res)} | {r.episodes} | "
                         f"{cell(r.success, 2)} | {cell(r.manoeuvre, 2)} | "
                         f"{cell(r.pdms, 3)} | {cell(r.route_completion, 1)} | "
                         f"{cell(r.collision_rate, 2)} |")
    return lines + [""]


def split_note(res: ClosedResult, split: str) -> str:
    """What a split's heading says it holds: its families, or for the OPTICS long tail its
    size, share and family mix."""
    lt = res.long_tail or {}
    if split != "long_tail" or lt.get("definition") != "optics":
        return ", ".join(SPLITS[split])
    share = f"{100 * lt['share']:.0f} %" if lt["share"] is not None else "–"
    mix = ", ".join(f"{f} {n}" for f, n in lt["families"].items()) or "none"
    return (f"OPTICS tail: {lt['scenes']} of {lt['held_out_scenes']} held-out scenes, "
            f"{share}; {mix}")


def markdown(res: ClosedResult) -> str:
    lines = ["# Closed-loop evaluation", ""]
    if res.split is not None:
        lines += [f"Scenes: the **{res.split}** split (root seed {res.run['root_seed']}).", ""]
    if res.route is not None:
        lines += [f"Route: `{res.route}`, {ROUTE_NOTES[res.route]}.", ""]
    lines += ["Scores (PDMS and its sub-scores NC, DAC, TTC, EP, C, LK, DDC; C run, the whole "
             "run's comfort, beside C, the mean of each plan's own comfort; the required "
             "manoeuvre's check, man.; success and the collision rates as shares of the "
             "episodes) are in [0, 1]; RC in % and DS in 0-100; n: episodes. man. is the "
             "mean over the episodes of must-act families (– where the split has "
             "none); success includes it.", ""]
    for split, table in res.splits.items():
        lines += [f"## {split} ({split_note(res, split)})", "",
                  *header("planner", "n", *(LABEL[k] for k in TABLE_KEYS), "collisions",
                          "at fault", "planner failures")]
        for p, r in table.items():
            vals = " | ".join([*(cell(getattr(r, FIELD[k]), DECIMALS.get(k, 2))
                                 for k in TABLE_KEYS),
                               cell(r.collision_rate, 2), cell(r.at_fault_rate, 2)])
            lines.append(f"| {labelled(p, res)} | {r.episodes} | {vals} | "
                         f"{r.planner_failures} ({r.planner_failure_episodes} ep.) |")
        lines.append("")
    for split, table in res.over_seeds.items():
        lines += [f"## {split}: learned planners over training seeds (mean ± 95 % t-interval "
                  f"of the per-seed means)", "",
                  *header("planner", "seeds", "scenes per seed", "PDMS", "success", "DAC")]
        for g, r in table.items():
            cells = " | ".join(f"{r.stat(k).mean:.3f} ± {r.stat(k).ci95:.3f}"
                               for k in SEED_KEYS)
            lines.append(f"| {labelled(g, res)} | {', '.join(map(str, r.seeds))} | "
                         f"{r.episodes_per_seed} | {cells} |")
        lines.append("")
    lines += must_act_markdown(res)
    lines += lane_change_markdown(res)
    lines += adversarial_markdown(res.adversarial_collisions)
    names = list(ABILITIES) + ["mean"]
    lines += ["## Abilities (success rate)", "", *header("planner", *names)]
    for p, ab in res.abilities.items():
        lines.append(f"| {labelled(p, res)} | "
                     + " | ".join(cell(ab.get(n), 2) for n in names) + " |")
    lines += ["", "## Throughput (simulated s per wall s, one worker) and time shares", "",
              *header("planner", "× real time", "physics", "traffic", "observation", "planner",
                      "tracker", "scoring")]
    for p, t in res.timing.items():
        sh = t["shares"]
        lines.append(f"| {p} | {t['real_time_factor']:.1f} | " + " | ".join(
            f"{100 * sh[k]:.0f} %" for k in ("physics", "traffic", "observation", "planner",
                                              "tracker", "scoring")) + " |")
    return "\n".join(lines) + "\n"


def plot(res: ClosedResult, path: Path) -> None:
    """PDMS and success per split: one bar per planner, learned planners with two or more
    training seeds pooled into one bar (mean of the per-seed means, 95 % t-interval over the
    seeds), the others with a 95 % t-interval over the scenes; a zero bar is labelled "0",
    a planner without episodes in a split "n/a"."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.stages.open_metrics import bounded_yerr, t_interval

    splits = list(res.splits)
    seeded = {s: res.over_seeds.get(s, {}) for s in splits}
    members = {m for s in splits for r in seeded[s].values() for m in r.members}
    bars: list[tuple[str, dict]] = []  # (label, {split: {key: (mean, half)}})
    for g in dict.fromkeys(g for s in splits for g in seeded[s]):
        k_seeds = max(len(seeded[s][g].seeds) for s in splits if g in seeded[s])
        bars.append((f"{g} ({k_seeds} seeds)",
                     {s: {k: (seeded[s][g].stat(k).mean, seeded[s][g].stat(k).ci95)
                          for k in ("pdms", "success")} for s in splits if g in seeded[s]}))
    for p in dict.fromkeys(p for s in splits for p in res.splits[s]):
        if p in members:
            continue  # drawn pooled over its seeds
        cells = {}
        for s in splits:
            row = res.splits[s].get(p)
            if row:
                cells[s] = {k: (row.value(k), t_interval(row.values(k))[1]
                                if row.per_episode else math.nan) for k in ("pdms", "success")}
        bars.append((p, cells))
    n = {s: max((r.episodes for r in res.splits[s].values()), default=0) for s in splits}
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.2))
    w = 0.8 / max(len(bars), 1)
    clipped = False
    for ax, key, title in ((axes[0], "pdms", "PDMS (0-1)"),
                           (axes[1], "success", "success rate (0-1)")):
        for i, (label, cells) in enumerate(bars):
            x = np.arange(len(splits)) + (i - (len(bars) - 1) / 2) * w
            m = np.array([cells.get(s, {}).get(key, (np.nan, np.nan))[0] for s in splits])
            e = np.array([cells.get(s, {}).get(key, (np.nan, np.nan))[1] for s in splits])
            yerr, cut = bounded_yerr(m, e)
            clipped |= cut
            bar = ax.bar(x, np.nan_to_num(m), w, yerr=yerr, capsize=2, label=label,
                         error_kw={"lw": 0.8})
            colour = bar.patches[0].get_facecolor()
            for xi, mi in zip(x, m, strict=True):
                if not np.isfinite(mi):
                    ax.text(xi, 0.02, "n/a", ha="center", va="bottom", fontsize=6,
                            rotation=90, color="0.4")
                elif mi == 0:
                    ax.text(xi, 0.02, "0", ha="center", va="bottom", fontsize=7, color=colour)
        ax.set_xticks(np.arange(len(splits)), [f"{s}\n(n = {n[s]} scenes)" for s in splits])
        ax.set_ylim(0, 1.08)
        ax.set_ylabel(title)
        ax.grid(axis="y", alpha=0.3)
    axes[1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    route = {"road": "road route (the planners choose their lanes)",
             "expert_lane": "expert-lane route (an oracle: MOBIL's lane on the true state)",
             "initial_lane": "the initial lane route"}.get(res.route or "", "")
    fig.suptitle("Closed loop through the MPC in MuJoCo" + (f", {route}" if route else "")
                 + "; error bars: 95 % t-interval over the training seeds (pooled bars) or "
                 "the scenes" + (", cut at the metric's range (0-1)" if clipped else ""),
                 fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --- the run -----------------------------------------------------------------------------------


def check_names(out: Path, named: dict[str, str]) -> None:
    """A run folder keeps its episodes by planner name (:func:`_episode_path`), and a name is
    the checkpoint's variant unless two of one variant drive together: a name that meant
    another spec in an earlier call on this folder would take that planner's episodes for
    this one's. Refused; ``planners.json`` keeps every name's spec."""
    path = out / "planners.json"
    known = json.loads(path.read_text()) if path.exists() else {}
    for n, s in named.items():
        if known.get(n, s) != s:
            raise ValueError(f"the closed-loop run {out}: the planner name {n!r} is {s} now "
                             f"and was {known[n]} in an earlier call, whose episodes are kept "
                             f"under that name: use a new --out")
    write_atomic(path, json.dumps({**known, **named}, indent=1, sort_keys=True))


def _episode_path(out: Path, family: str, k: int, planner: str) -> Path:
    safe = "".join(c if c.isalnum() or c in "-_@." else "_" for c in planner)
    return out / "episodes" / f"{family}-{k:03d}-{safe}.json"


def run_eval_closed(cfg: EvalClosedConfig, out: Path, workers: int = 1,
                    progress: bool = True, backend: str = "local",
                    address: str | None = None, sealed: bool = False,
                    reference_progress: dict[tuple[str, int], float] | None = None
                    ) -> ClosedResult:
    """Run every planner on every scene (resumable), aggregate, write the report;
    ``backend`` / ``address``: where the scenes run (experiments.closedloop.tasks). The sealed test
    root is refused unless ``sealed`` (``fump protocol``); the result records its split.
    ``reference_progress``: PDM-Closed's progress on scenes (family, k) from an earlier run
    of the same scenes and closed loop (the protocol's references unit); where one is given
    and PDM-Closed is not among the planners, it is not driven again."""
    from tqdm import tqdm

    split = scene_split(cfg.seed)
    if split == "test" and not sealed:
        raise ValueError(f"EvalClosedConfig.seed {cfg.seed} is the sealed test split "
                         f"(experiments/configs/protocol.toml): only fump protocol runs it")
    out = Path(out)
    (out / "episodes").mkdir(parents=True, exist_ok=True)
    cfg_json = json.dumps(to_dict(cfg), sort_keys=True, default=str)
    stored = out / "config.json"

    # What decides an episode is all but the planner list: planners may be added.
    check_resume(json.loads(stored.read_text()) if stored.exists() else None,
                 json.loads(cfg_json), f"the closed-loop run {out}",
                 ignore=("planners", "animate"), fix="use a new --out (only planners may be "
                                                     "added to a run)",
                 defaults=default_dict(EvalClosedConfig))
    write_atomic(stored, cfg_json)
    save_toml(out / "config.toml", cfg)
    # Names are resolved once here (checkpoints are read to know their variants).
    _init_worker(cfg)
    for p in _WORKER["planners"]:  # before any episode: a checkpoint of the other route
        check_route(p, cfg.closed_loop)
    names = [p.name for p in _WORKER["planners"]]
    for spec in cfg.animate:  # before any episode: a name no planner has fails at once
        if spec.split(":")[0] not in names:
            raise ValueError(f"animate {spec!r}: no planner of this run is called "
                             f"{spec.split(':')[0]!r}; the run's planners: {names}")
    tasks = cfg.scenes
    given = reference_progress if REFERENCE not in cfg.planners and reference_progress else {}

    def wanted(f: str, k: int, n: str) -> bool:  # PDM-Closed is not driven where given
        return not (n == REFERENCE and (f, k) in given)

    todo = []  # per scene the planners without a stored episode (a planner added to a run
    for f, k in tasks:  # runs on the scenes alone; the others are kept)
        missing = tuple(n for n in names if wanted(f, k, n)
                        and not _episode_path(out, f, k, n).exists())
        if missing:
            ref = _episode_path(out, f, k, REFERENCE)
            ref_progress = (given[(f, k)] if (f, k) in given else
                            scores_of(json.loads(ref.read_text())).progress
                            if REFERENCE not in missing else None)
            todo.append((f, k, missing, ref_progress))
    work = _lockstep_groups(tasks, todo, cfg.batch_scenes, names, _WORKER["planners"],
                            lambda f, k: (given[(f, k)] if (f, k) in given else scores_of(
                                json.loads(_episode_path(out, f, k, REFERENCE).read_text())
                            ).progress))
    need = {(f, k): set(m) for f, k, m, _ in todo}
    # Before any episode, after every check of the arguments (a refused command leaves
    # nothing behind).
    check_names(out, dict(zip(names, _WORKER["specs"], strict=True)))
    t0 = time.perf_counter()
    bar = tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc="closed loop",
               unit="scene", disable=not progress)

    def save(recs: list[dict]) -> None:
        for r in recs:
            write_json(_episode_path(out, r["family"], r["k"], r["planner"]), r)
        bar.update(len({(r["family"], r["k"]) for r in recs}))

    from experiments.closedloop.tasks import run_tasks

    tail = None
    if cfg.tail_data and "long_tail" in cfg.splits and todo:
        tail = tails.fit_on_data(cfg.tail_data, cfg.tail)
        _init_worker(cfg, tail)
        write_json(out / "tail.json", tail.info())
    came = Counter()
    for done in run_tasks(_run_scenes, work, workers, init=_init_worker, initargs=(cfg, tail),
                          backend=backend, address=address,
                          describe=lambda c: ", ".join(
                              f"scene {t[0]} #{t[1]} (seed {scene_seed(cfg.seed, t[0], t[1])})"
                              for t in c)):
        save([r for r in done["records"] if r["planner"] in need.get((r["family"], r["k"]), ())])
        came.update(done["cache"])
    bar.close()
    store = ReferenceCache.from_env().root
    if progress and todo:
        print(f"reference runs: {came['hit']} of {came['hit'] + came['computed'] + came['refused']}"
              f" from the store ({store if store is not None else 'off'}), "
              f"{came['computed'] + came['refused']} simulated"
              + (f" ({came['refused']} refused entries)" if came["refused"] else "")
              + (f"; PDM-Closed's EP-reference episodes: {came['pdm_closed_stored']} from the "
                 f"store, {came['pdm_closed_driven']} driven"
                 if came["pdm_closed_stored"] + came["pdm_closed_driven"] else ""), flush=True)
    wall = time.perf_counter() - t0
    records = [json.loads(_episode_path(out, f, k, n).read_text())
               for f, k in tasks for n in names if wanted(f, k, n)]
    shown = [n for n, s in zip(names, _WORKER["specs"], strict=True) if s in cfg.planners]
    res = aggregate([r for r in records if r["planner"] in shown], cfg,
                    wall_s=wall, reference_cache={k: came[k] for k in (
                        "hit", "computed", "refused", "pdm_closed_stored", "pdm_closed_driven")},
                    workers=workers, scenes=len(tasks), split=split, root_seed=cfg.seed,
                    route=cfg.closed_loop.route)
    if (out / "tail.json").exists() and res.long_tail is not None:
        res = dataclasses.replace(res, long_tail={
            **res.long_tail, "clusters": json.loads((out / "tail.json").read_text())})
    write_json(out / "eval_closed.json", res.to_json())
    write_atomic(out / "eval_closed.md", markdown(res))
    plot(res, out / "eval_closed.png")
    for spec in cfg.animate:
        planner, family, *k = spec.split(":")
        k = int(k[0]) if k else 0
        path = _episode_path(out, family, k, planner)
        if not path.exists():
            raise ValueError(f"animate {spec!r}: no episode {path.name} in this run")
        from experiments.closedloop.animate import animate_episode

        animate_episode(json.loads(path.read_text()), cfg.closed_loop,
                        out / f"{family}-{k}-{planner}.gif")
    return res
