"""Closed-loop scores aggregated: one home for the tables eval-closed, the studies and the
protocol read (docs/metrics.md). Episode records (the JSON eval-closed writes per episode, or
a protocol unit's subset of it) are read through :class:`EpisodeRecord` and their scores
through sim.scores; a table row is a :class:`ClosedRow` (the mean sub-scores of its episodes
with the episode counts, collision rates and failures beside them), a row over training seeds
a :class:`SeedRow`, and a run's whole result (its ``eval_closed.json``) a
:class:`ClosedResult`: built here, written by their ``to_json`` under the documented keys and
read back everywhere through their ``from_json``."""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from experiments.closedloop.splits import SPLITS, in_split
from planners.registry import variant_of
from sim.metrics import event_onset
from sim.scenarios import ABILITIES, ADVERSARIAL, CATALOGUE, MUST_ACT
from sim.scores import ENDPOINT_KEYS, FIELD, KEY, MEAN_KEYS, EpisodeScores, mean_row, scores_of


@dataclass(frozen=True)
class EpisodeRecord:
    """One closed-loop episode as eval-closed records it (its ``episodes/*.json``; a protocol
    unit keeps a subset of the keys), as far as the tables read it."""

    planner: str
    """The planner's name in the run (a learned one's variant, or its label)."""
    family: str
    """The scene's family."""
    k: int
    """The scene's index in its family (its seed: experiments.closedloop.splits.scene_seed)."""
    scores: EpisodeScores
    """Its scores (sim.scores), the collision events with them."""
    planner_failures: tuple[dict, ...] = ()
    """Each failed plan: its time [s] and reason."""
    tracker_fallbacks: int = 0
    """Control steps at which the tracker fell back (its solver failed)."""
    train_seed: int | None = None
    """A learned planner's training seed (None: a rule-based planner)."""
    lane_changes: int | None = None
    """Lane changes the ego made from the hand-over on (None in runs before road routes)."""
    reference_lane_changes: int | None = None
    """Lane changes the scene's expert made from the hand-over on."""
    long_tail: bool | None = None
    """In the OPTICS long tail (a run with tail data), else None."""
    extra: dict[str, Any] | None = None
    """The rest of the JSON record (log, plans, events, recipe, ...), as it is."""

    @classmethod
    def from_json(cls, r: dict) -> EpisodeRecord:
        named = {"planner", "family", "k", "scores", "collisions", "planner_failures",
                 "tracker_fallbacks", "train_seed", "lane_changes", "reference_lane_changes",
                 "long_tail"}
        return cls(planner=r["planner"], family=r["family"], k=int(r["k"]),
                   scores=scores_of(r),
                   planner_failures=tuple(r.get("planner_failures", ())),
                   tracker_fallbacks=int(r.get("tracker_fallbacks", 0)),
                   train_seed=r.get("train_seed"), lane_changes=r.get("lane_changes"),
                   reference_lane_changes=r.get("reference_lane_changes"),
                   long_tail=r.get("long_tail"),
                   extra={k: v for k, v in r.items() if k not in named})


LANE_KEYS = ("lane_change_rate", "needed_rate", "changed_when_needed", "needed",
             "changed_unneeded")
"""The lane-change counts of a row (episodes since road routes record them)."""


@dataclass(frozen=True)
class LaneChanges:
    """How often a planner changed lanes over a row's episodes, and where the scene's
    expert did (sim.routes.lane_changes, from the hand-over on)."""

    lane_change_rate: float
    """Share of the episodes in which the ego changed lanes."""
    needed_rate: float
    """Share in which the reference run's expert changed lanes."""
    changed_when_needed: int
    """Episodes in which both did."""
    needed: int
    """Episodes in which the expert did."""
    changed_unneeded: int
    """Episodes in which the ego did and the expert did not."""


@dataclass(frozen=True)
class ClosedRow:
    """One planner's row of a closed-loop table: the means of its episodes' sub-scores
    (the fields of sim.scores.EpisodeScores, as means over the episodes, same units), the
    per-episode endpoints, counts and rates. JSON: the sub-scores under their short keys
    (sim.scores.SUB_SCORES), the per-episode endpoints under ``values``, the rest by field
    name. A key an older result lacks reads as None."""

    episodes: int
    """Episodes in the row."""
    pdms: float
    no_collision: float
    drivable_area: float
    time_to_collision: float
    ego_progress: float
    comfort: float
    lane_keeping: float | None
    driving_direction: float | None
    route_completion: float
    """RC [%], 0-100."""
    driving_score: float
    """DS, 0-100."""
    success: float
    """Share of successful episodes."""
    comfort_run: float | None = None
    """The whole run's comfort (None unless every episode has it)."""
    manoeuvre: float | None = None
    """The manoeuvre check's mean over the checked episodes (None without any)."""
    manoeuvre_episodes: int | None = None
    """How many episodes had a manoeuvre check."""
    per_episode: dict[str, tuple[float, ...]] = field(default_factory=dict)
    """Per episode, in (family, k) order, of sim.scores.ENDPOINT_KEYS: what single-seed
    comparisons test over (empty in a summary without them)."""
    collision_rate: float | None = None
    """Share of the episodes with any collision."""
    at_fault_rate: float | None = None
    """Share with an at-fault collision."""
    planner_failure_episodes: int | None = None
    """Episodes with at least one failed plan."""
    planner_failures: int | None = None
    """Failed plans in all."""
    tracker_fallbacks: int | None = None
    """Control steps at which the tracker fell back."""
    lane_changes: LaneChanges | None = None
    """Lane changes (None where an episode predates them)."""

    def value(self, key: str) -> float:
        """A mean sub-score by its JSON key (``pdms``, ``dac``, ``success``, ...)."""
        name = FIELD.get(key)
        if name is None or not hasattr(self, name):
            raise KeyError(f"ClosedRow: no sub-score {key!r}; known: {sorted(ROW_SCORES)}")
        v = getattr(self, name)
        if v is None:
            raise KeyError(f"ClosedRow: the sub-score {key!r} is not in this row")
        return float(v)

    def values(self, key: str) -> list[float]:
        """The per-episode values of an endpoint (sim.scores.ENDPOINT_KEYS)."""
        if key not in self.per_episode:
            raise KeyError(f"ClosedRow: no per-episode {key!r}; the row has "
                           f"{sorted(self.per_episode)}")
        return list(self.per_episode[key])

    @classmethod
    def of(cls, eps: list[EpisodeRecord]) -> ClosedRow:
        """The row of ``eps`` (in the given order: the per-episode values')."""
        row = mean_row([e.scores for e in eps])
        row.update(
            episodes=len(eps),
            success=float(np.mean([e.scores.success for e in eps])),
            collision_rate=float(np.mean([bool(e.scores.collisions) for e in eps])),
            at_fault_rate=float(np.mean([any(c["at_fault"] for c in e.scores.collisions)
                                         for e in eps])),
            planner_failure_episodes=int(sum(bool(e.planner_failures) for e in eps)),
            planner_failures=int(sum(len(e.planner_failures) for e in eps)),
            tracker_fallbacks=int(sum(e.tracker_fallbacks for e in eps)))
        if all(e.lane_changes is not None for e in eps):  # episodes since road routes
            changed = np.array([e.lane_changes > 0 for e in eps])
            needed = np.array([e.reference_lane_changes > 0 for e in eps])
            row.update(lane_change_rate=float(changed.mean()),
                       needed_rate=float(needed.mean()),
                       changed_when_needed=int((changed & needed).sum()),
                       needed=int(needed.sum()),
                       changed_unneeded=int((changed & ~needed).sum()))
        return cls.from_json(row)

    def to_json(self) -> dict:
        """The row as eval_closed.json holds it (the keys :meth:`of` has always written)."""
        out: dict = {k: getattr(self, FIELD[k]) for k in MEAN_KEYS}
        if self.comfort_run is not None:
            out[KEY["comfort_run"]] = self.comfort_run
        out["values"] = {k: list(v) for k, v in self.per_episode.items()}
        out.update(manoeuvre=self.manoeuvre, manoeuvre_episodes=self.manoeuvre_episodes,
                   episodes=self.episodes, success=self.success,
                   collision_rate=self.collision_rate, at_fault_rate=self.at_fault_rate,
                   planner_failure_episodes=self.planner_failure_episodes,
                   planner_failures=self.planner_failures,
                   tracker_fallbacks=self.tracker_fallbacks)
        if self.lane_changes is not None:
            out.update({k: getattr(self.lane_changes, k) for k in LANE_KEYS})
        return out

    @classmethod
    def from_json(cls, row: dict) -> ClosedRow:
        """A row of eval_closed.json (or of a findings summary, which keeps a few of its
        sub-scores) read back; an unknown key is an error that names it."""
        unknown = sorted(set(row) - set(ROW_KEYS))
        if unknown:
            raise ValueError(f"closed-loop row: unknown keys {unknown}; known: "
                             f"{sorted(ROW_KEYS)}")
        kw = {FIELD[k]: row.get(k) for k in ROW_SCORES}
        kw.update({k: row.get(k) for k in ("episodes", "success", "manoeuvre",
                                           "manoeuvre_episodes", "collision_rate",
                                           "at_fault_rate", "planner_failure_episodes",
                                           "planner_failures", "tracker_fallbacks")})
        kw["per_episode"] = {k: tuple(v) for k, v in row.get("values", {}).items()}
        if all(k in row for k in LANE_KEYS):
            kw["lane_changes"] = LaneChanges(**{k: row[k] for k in LANE_KEYS})
        return cls(**kw)


ROW_SCORES = (*MEAN_KEYS, KEY["comfort_run"])
"""The sub-scores a row holds, by JSON key (success beside them)."""
ROW_KEYS = (*ROW_SCORES, "values", "manoeuvre", "manoeuvre_episodes", "episodes", "success",
            "collision_rate", "at_fault_rate", "planner_failure_episodes", "planner_failures",
            "tracker_fallbacks", *LANE_KEYS)
"""Every key a row's JSON may hold."""


@dataclass(frozen=True)
class SeedStat:
    """An endpoint over training seeds: the per-seed means, their mean and the 95 %
    t-interval's half-width (docs/metrics.md, Statistics)."""

    mean: float
    ci95: float
    values: tuple[float, ...]

    def to_json(self) -> dict:
        return {"mean": self.mean, "ci95": self.ci95, "values": list(self.values)}


@dataclass(frozen=True)
class SeedRow:
    """One learned planner over its training seeds (:func:`over_seeds`). JSON: ``seeds``,
    ``episodes_per_seed``, ``members`` and one ``{mean, ci95, values}`` per endpoint under
    its JSON key."""

    seeds: tuple[int, ...]
    """The training seeds."""
    episodes_per_seed: int
    members: tuple[str, ...]
    """The planner names (one per seed) pooled in the row."""
    endpoints: dict[str, SeedStat]
    """Per endpoint (sim.scores.ENDPOINT_KEYS, by JSON key)."""

    def stat(self, key: str) -> SeedStat:
        if key not in self.endpoints:
            raise KeyError(f"SeedRow: no endpoint {key!r}; the row has "
                           f"{sorted(self.endpoints)}")
        return self.endpoints[key]

    def to_json(self) -> dict:
        return {"seeds": list(self.seeds), "episodes_per_seed": self.episodes_per_seed,
                "members": list(self.members),
                **{k: v.to_json() for k, v in self.endpoints.items()}}

    @classmethod
    def from_json(cls, row: dict) -> SeedRow:
        named = ("seeds", "episodes_per_seed", "members")
        return cls(seeds=tuple(row["seeds"]), episodes_per_seed=int(row["episodes_per_seed"]),
                   members=tuple(row.get("members", ())),
                   endpoints={k: SeedStat(float(v["mean"]), float(v["ci95"]),
                                          tuple(v["values"]))
                              for k, v in row.items() if k not in named})


def _tables(t: dict, read: Callable) -> dict:
    return {a: {b: read(r) for b, r in rows.items()} for a, rows in t.items()}


@dataclass(frozen=True)
class ClosedResult:
    """A closed-loop run's result, as eval-closed writes it to ``eval_closed.json``. Tables
    are nested by name: ``splits[split][planner]`` and ``must_act_families[family][planner]``
    are rows, ``over_seeds[split][group]`` rows over training seeds. A key an older result
    lacks reads as empty or None."""

    splits: dict[str, dict[str, ClosedRow]]
    """Per split and planner."""
    abilities: dict[str, dict[str, float]]
    """Per planner, the success rate per ability (sim.scenarios.ABILITIES) and their mean."""
    split_families: dict[str, list[str]] = field(default_factory=dict)
    """The families each split held in this run."""
    split_scenes: dict[str, list[list]] = field(default_factory=dict)
    """The scenes (family, k) of each split, sorted: the order of the rows' values."""
    must_act_families: dict[str, dict[str, ClosedRow]] = field(default_factory=dict)
    over_seeds: dict[str, dict[str, SeedRow]] = field(default_factory=dict)
    adversarial_collisions: dict = field(default_factory=dict)
    """The adversarial plan-collision table (:func:`adversarial_collisions`)."""
    timing: dict = field(default_factory=dict)
    """Per planner: real_time_factor and the shares of wall time."""
    long_tail: dict | None = None
    """The long_tail split's definition and size (:func:`tail_summary`), its clusters."""
    run: dict = field(default_factory=dict)
    """How the run went: wall_s, reference_cache, workers, scenes, split, root_seed,
    route (written at the top level of the JSON)."""

    RUN_KEYS = ("wall_s", "reference_cache", "workers", "scenes", "split", "root_seed",
                "route")

    @property
    def split(self) -> str | None:
        """The scenes' split (dev, test): every result records it."""
        return self.run.get("split")

    @property
    def route(self) -> str | None:
        return self.run.get("route")

    def to_json(self) -> dict:
        out: dict = {"splits": _tables(self.splits, ClosedRow.to_json),
                     "abilities": self.abilities, "split_families": self.split_families,
                     "split_scenes": self.split_scenes}
        if self.long_tail is not None:
            out["long_tail"] = self.long_tail
        out.update(must_act_families=_tables(self.must_act_families, ClosedRow.to_json),
                   over_seeds=_tables(self.over_seeds, SeedRow.to_json),
                   adversarial_collisions=self.adversarial_collisions, timing=self.timing,
                   **self.run)
        return out

    @classmethod
    def from_json(cls, res: dict) -> ClosedResult:
        known = {"splits", "abilities", "split_families", "split_scenes", "long_tail",
                 "must_act_families", "over_seeds", "adversarial_collisions", "timing",
                 *cls.RUN_KEYS}
        unknown = sorted(set(res) - known)
        if unknown:
            raise ValueError(f"eval_closed.json: unknown keys {unknown}; known: "
                             f"{sorted(known)}")
        return cls(splits=_tables(res.get("splits", {}), ClosedRow.from_json),
                   abilities=res.get("abilities", {}),
                   split_families=res.get("split_families", {}),
                   split_scenes=res.get("split_scenes", {}),
                   must_act_families=_tables(res.get("must_act_families", {}),
                                             ClosedRow.from_json),
                   over_seeds=_tables(res.get("over_seeds", {}), SeedRow.from_json),
                   adversarial_collisions=res.get("adversarial_collisions", {}),
                   timing=res.get("timing", {}), long_tail=res.get("long_tail"),
                   run={k: res[k] for k in cls.RUN_KEYS if k in res})

    @classmethod
    def read(cls, path: Path) -> ClosedResult:
        """A run's ``eval_closed.json``; a file that is not one is an error naming it."""
        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{path}: not a closed-loop result ({e})") from e


class RunConfig(Protocol):
    """What aggregation reads of a run's config (experiments.stages.eval_closed's
    EvalClosedConfig): the splits driven and the long-tail data."""

    splits: tuple[str, ...]
    tail_data: str


def aggregate(records: list[dict], cfg: RunConfig, **run: Any) -> ClosedResult:
    """Per planner and split: mean sub-scores, success and collision rates, failures; per
    planner: abilities and their mean. ``run``: how the run went (ClosedResult.RUN_KEYS)."""
    planners = list(dict.fromkeys(r["planner"] for r in records))
    abilities = {}
    for p in planners:
        ab = {}
        for name, fams in ABILITIES.items():
            rs = [r for r in records if r["planner"] == p and r["family"] in fams]
            if rs:
                ab[name] = float(np.mean([scores_of(r).success for r in rs]))
        ab["mean"] = float(np.mean(list(ab.values()))) if ab else float("nan")
        abilities[p] = ab
    timing = {}
    for p in planners:
        rs = [r for r in records if r["planner"] == p]
        tot = {k: sum(r["timings"][k] for r in rs) for k in rs[0]["timings"]}
        sim_s = tot.pop("simulated")
        wall = sum(tot.values())
        timing[p] = {"real_time_factor": sim_s / max(wall, 1e-9),
                     "shares": {k: v / max(wall, 1e-9) for k, v in tot.items()}}
    return ClosedResult(
        splits=split_tables(records, cfg.splits), abilities=abilities,
        split_families={s: list(SPLITS[s]) for s in cfg.splits},
        split_scenes={s: sorted({(r["family"], r["k"]) for r in records if in_split(r, s)})
                      for s in cfg.splits},
        long_tail=tail_summary(records, cfg) if "long_tail" in cfg.splits else None,
        must_act_families=must_act_families(records), over_seeds=over_seeds(records, cfg),
        adversarial_collisions=adversarial_collisions(records), timing=timing, run=run)


def tail_summary(records: list[dict], cfg: RunConfig) -> dict:
    """The long_tail split's definition, size (scenes, and their share of the held-out
    scenes driven) and family mix."""
    held = {(r["family"], r["k"]) for r in records if r["family"] in SPLITS["held_out"]}
    tail = {(r["family"], r["k"]) for r in records if in_split(r, "long_tail")}
    mix = Counter(f for f, _ in sorted(tail))
    return {"definition": "optics" if cfg.tail_data else "families",
            "data": cfg.tail_data or None, "scenes": len(tail), "held_out_scenes": len(held),
            "share": len(tail) / len(held) if held else None,
            "families": dict(mix.most_common())}


def run_split_families(res: ClosedResult, cfg: dict, split: str) -> tuple[str, ...]:
    """The families of ``split`` in a finished run (its ``eval_closed.json`` and
    ``config.json``): as the run recorded them (``split_families``), or, for a run from
    before that record, the split's families that its catalogue had: those of its ego mix
    and the test-only ones (weight 0), so a family added since is not read into it."""
    if split in res.split_families:
        return tuple(res.split_families[split])
    mix = cfg.get("closed_loop", {}).get("scenario", {}).get("ego_mix")
    if mix is None:
        return SPLITS[split]
    return tuple(f for f in SPLITS[split] if f in mix or CATALOGUE[f].weight == 0)


def split_tables(records: list[dict], splits: tuple[str, ...]
                 ) -> dict[str, dict[str, ClosedRow]]:
    """{split: {planner: row}}: per planner the mean sub-scores, success and collision rates,
    failures and lane changes over the split's episodes (the records need their scores,
    collisions, planner_failures and tracker_fallbacks)."""
    return {split: rows_of(records, lambda r, s=split: in_split(r, s)) for split in splits}


def family_rows(records: list[dict], families: tuple[str, ...]) -> dict[str, ClosedRow]:
    """{planner: row} over the episodes of ``families`` (split_tables' rows)."""
    fams = set(families)
    return rows_of(records, lambda r: r["family"] in fams)


def rows_of(records: list[dict], keep: Callable[[dict], bool]) -> dict[str, ClosedRow]:
    """{planner: row} over the episodes that ``keep`` selects (split_tables' rows), each
    row's episodes in (family, k) order."""
    planners = list(dict.fromkeys(r["planner"] for r in records))
    table = {}
    for p in planners:
        eps = sorted((EpisodeRecord.from_json(r) for r in records
                      if r["planner"] == p and keep(r)), key=lambda e: (e.family, e.k))
        if eps:
            table[p] = ClosedRow.of(eps)
    return table


SEED_KEYS = ENDPOINT_KEYS


def seed_grouping(records: list[dict]) -> Callable[[dict], str]:
    """The name of an episode's planner with its training seeds pooled: a learned planner's
    variant up to ``@`` (``+pdm`` kept apart), its checkpoint file unless best.pt, and its
    training recipe (the training config without the seed) where one name has several,
    written as the fields that differ between them (``fump [train_scenes=100]``); a
    rule-based planner's own name."""
    def base(r: dict) -> str:
        name = variant_of(r["planner"])
        file = Path(r.get("spec") or "").stem
        return name if file in ("best", "") else f"{name} ({file})"

    recipes: dict[str, list] = {}
    fields: dict[str, dict | None] = {}
    for r in records:
        if r.get("train_seed") is None:
            continue
        recipes.setdefault(base(r), [])
        if r.get("recipe") is not None and r["recipe"] not in recipes[base(r)]:
            recipes[base(r)].append(r["recipe"])
            fields[r["recipe"]] = r.get("recipe_fields")

    def label(name: str, recipe: str) -> str:
        """What sets the recipe apart from its name's others ("train_scenes=100"), or its
        hash where a record predates the recipes' fields."""
        rs = recipes[name]
        fs = [fields.get(x) for x in rs]
        if all(f is not None for f in fs):
            keys = sorted({k for f in fs for k in f})
            diff = [k for k in keys if len({json.dumps(f.get(k), sort_keys=True)
                                            for f in fs}) > 1]
            own = fields[recipe]
            if diff:
                return ", ".join(f"{k}={json.dumps(own.get(k), default=str)}" for k in diff)
        return f"recipe {rs.index(recipe) + 1} of {len(rs)}: {recipe}"

    def group(r: dict) -> str:  # recipes of one name told apart: "fump [train_scenes=100]"
        if r.get("train_seed") is None:
            return r["planner"]
        # An episode without a recorded recipe (an older run) joins its name's only recipe.
        if len(recipes[base(r)]) <= 1 or r.get("recipe") is None:
            return base(r)
        return f"{base(r)} [{label(base(r), r['recipe'])}]"

    return group


def group_of_variant(sizes: dict[str, int], variant: str) -> str | None:
    """Of seed_grouping's groups (name: its number of seeds), the variant's with the most
    seeds: ``fump (last)`` for ``fump``, never ``fump+pdm``'s; None if it has none."""
    cands = [g for g in sizes if g.split(" ")[0] == variant]
    return max(cands, key=lambda g: sizes[g]) if cands else None


THREAT_WINDOW = 3.0
"""Plans emitted within this many seconds after a threat's onset are the adversarial
table's plans [s]."""


def threat_plan_collisions(r: dict) -> np.ndarray:
    """(P, 3) sim.metrics.plan_collisions at 1 / 2 / 3 s of an adversarial episode's plans
    emitted within THREAT_WINDOW of the threat's onset (sim.metrics.event_onset)."""
    from sim.metrics import plan_collisions

    onset = event_onset(r["events"])
    plans = [(p["time"], np.asarray(p["poses"])) for p in r.get("plans", [])
             if onset - 1e-9 <= p["time"] <= onset + THREAT_WINDOW + 1e-9]
    log = r["log"]
    return plan_collisions(plans, float(r.get("plan_dt") or 0.0), np.asarray(log["time"]),
                           np.asarray(log["xy"]), np.asarray(log["yaw"]),
                           np.asarray(log["size"]))


def adversarial_collisions(records: list[dict]) -> dict:
    """The adversarial collision table: per planner (training seeds pooled, see
    :func:`seed_grouping`) and adversarial family, the plan collision rate at 1, 2 and 3 s
    (:func:`threat_plan_collisions`: the share of plans made during the threat that collide
    with the others' real motion within that horizon) and its mean over the horizons, and
    the share of episodes with an ego collision after the onset; with two or more seeds
    also the mean's 95 % t-interval over the per-seed values; and the relative reduction
    of every ``fump*`` group against the ``ego_only*`` group of the same checkpoint file.
    Episodes without recorded events or plan steps (older runs) are left out."""
    from experiments.stages.open_metrics import t_interval
    from sim.metrics import COLLISION_HORIZONS

    rs = [r for r in records if r["family"] in ADVERSARIAL and r.get("events")
          and r.get("plan_dt")]
    group = seed_grouping(rs)
    fams = [f for f in ADVERSARIAL if any(r["family"] == f for r in rs)]
    per_ep = {id(r): threat_plan_collisions(r) for r in rs}
    table: dict = {}
    for g in dict.fromkeys(group(r) for r in rs):
        row = {}
        for fam in [*fams, "all"]:
            sel = [r for r in rs if group(r) == g and fam in (r["family"], "all")]
            if not sel:
                continue
            hits = np.concatenate([per_ep[id(r)] for r in sel]).astype(float)
            if not len(hits):
                continue
            cell = {f"{h:g}s": float(hits[:, k].mean())
                    for k, h in enumerate(COLLISION_HORIZONS)}
            cell["avg"] = float(hits.mean())
            cell["plans"] = len(hits)
            cell["n"] = len(sel)
            collided = {id(r): any(c["time"] >= event_onset(r["events"]) - 1e-9
                                   for c in r["collisions"]) for r in sel}
            cell["episodes_collided"] = float(np.mean(list(collided.values())))
            seeds = sorted({r["train_seed"] for r in sel if r.get("train_seed") is not None})
            if len(seeds) >= 2:
                per = [np.concatenate([per_ep[id(r)] for r in sel if r["train_seed"] == sd]
                                      ).mean() for sd in seeds]
                cell["avg_ci95"] = t_interval(per)[1]
                cell["seeds"] = len(seeds)
                cell["per_seed"] = [float(v) for v in per]
                cell["episodes_collided_per_seed"] = [
                    float(np.mean([collided[id(r)] for r in sel if r["train_seed"] == sd]))
                    for sd in seeds]
            row[fam] = cell
        table[g] = row
    reduction: dict = {}
    for g in table:
        if not g.startswith("fump"):
            continue
        ref = "ego_only" + g[len("fump"):]
        if ref in table:
            reduction[f"{g} vs {ref}"] = {
                fam: (None if table[ref][fam]["avg"] == 0 else
                      100.0 * (table[ref][fam]["avg"] - table[g][fam]["avg"])
                      / table[ref][fam]["avg"])
                for fam in table[g] if fam in table[ref]}
    return {"families": fams, "threat_window_s": THREAT_WINDOW, "table": table,
            "reduction": reduction}


def over_seeds(records: list[dict], cfg: RunConfig) -> dict[str, dict[str, SeedRow]]:
    """Per split, for every learned planner evaluated with >= 2 training seeds (its name up to
    ``@``, ``+pdm`` kept apart, the checkpoint file unless best.pt, and its training recipe:
    the training config without the seed): the per-seed means, their mean and 95 %
    t-interval half-width (docs/metrics.md, Statistics)."""
    from experiments.stages.open_metrics import t_interval

    out: dict = {}
    seeded = [r for r in records if r.get("train_seed") is not None]
    group = seed_grouping(records)
    groups = dict.fromkeys(group(r) for r in seeded)
    for split in cfg.splits:
        table = {}
        for g in groups:
            rs = [r for r in seeded if group(r) == g and in_split(r, split)]
            seeds = sorted({r["train_seed"] for r in rs})
            if len(seeds) < 2:
                continue
            stats = {}
            for key in SEED_KEYS:
                vals = np.array([np.mean([scores_of(r).value(key) for r in rs
                                          if r["train_seed"] == sd]) for sd in seeds])
                mean, half = t_interval(vals)
                stats[key] = SeedStat(mean, half, tuple(vals.tolist()))
            row = SeedRow(seeds=tuple(seeds), episodes_per_seed=len(rs) // len(seeds),
                          members=tuple(sorted({r["planner"] for r in rs})), endpoints=stats)
            table[g] = row
        if table:
            out[split] = table
    return out


def must_act_families(records: list[dict]) -> dict[str, dict[str, ClosedRow]]:
    """{family: {planner: row}} over the must-act families' episodes (split_tables' rows)."""
    return {fam: family_rows(records, (fam,)) for fam in MUST_ACT
            if any(r["family"] == fam for r in records)}
