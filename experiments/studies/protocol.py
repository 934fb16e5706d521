"""``fump protocol``: the study's fixed protocol on the sealed test scenes.

The protocol is a committed file (``experiments/configs/protocol.toml``) read before
anything runs. One resumable command runs all of it:

1. the demonstrations (``data_scenes`` scenes, the recipe's generator);
2. every variant × its seeds with the committed recipe (``seeds``: ≥ 5 for the two compared
   variants);
3. the closed loop (MPC, reactive traffic) of every variant and every rule reference on the
   **test** scenes (root ``test_seed``, ``episodes`` per family of all 14) at the training
   traffic density and with denser traffic, and on the **dev** scenes (the first of
   ``dev_seeds``) at the training density, so the optimism of the dev set is measured;
4. the statistics: for each primary endpoint, the treatment against the baseline paired by
   scene, a two-level bootstrap over seeds and scenes, Holm's correction over the endpoints
   (one family), the expected-by-chance line, the smallest detectable difference and the
   seeds the target differences need;
5. the small result files (findings, per-planner summaries, per-seed values, each unit's
   episode scores; no checkpoints or logs) in ``results/<name>/``, to be committed, and
   ``findings.md``.

It runs in units (the rule references; each variant × seed), and a unit's scores are kept
in ``results/<name>/units/`` as soon as it is done, so a protocol longer than one session
on this machine is run over several (``--unit`` chooses what runs now); the statistics
come from the committed unit files once all of them are there.

A protocol may add **cells** (:class:`Cell`, final-v2's ``protocol-v2.toml``): points of
a data curve, the recipe with the ego's demonstrations kept in a share of one family's
training scenes or of all of them; a cell's units drive the test condition on that
family's (or the held-out) scenes alone, and its endpoints (``...@cell``) join the primary
or the exploratory family of tests; the findings add each curve (success against the
share, share 1 from the main units on the same scenes) and ``curves.png``.

A test root that is a dev seed is refused, and every result records its split.
"""
from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from experiments.closedloop.loop import ClosedLoopConfig
from experiments.closedloop.splits import DEV_SEEDS, SPLITS
from experiments.kit.code import code_hash
from experiments.kit.config import CONFIG_DIR, load_config, save_toml, write_json
from experiments.kit.stats import ALPHA, expected_by_chance, holm
from experiments.stages.eval_closed import REFERENCE
from sim.files import write_atomic
from sim.routes import check_mode
from sim.scores import ENDPOINT_KEYS, keys, scores_of

RESULTS_DIR = Path(__file__).resolve().parents[2] / "results"
STATISTICS = ("v1", "v2")
"""The versions of the findings' statistics (ProtocolConfig.statistics)."""
KEYS = keys("pdms", "success", "drivable_area", "driving_score")
"""The scores the per-planner summaries keep (by JSON key)."""


CELL_NAME = re.compile(r"^[a-z][a-z0-9_]*$")
ALL = "all"
"""A cell's curve over every family: the ego's demonstrations of all training scenes."""


@dataclass(frozen=True)
class Cell:
    """A point of a data curve beside the protocol's main units: the recipe with the ego's
    demonstrations kept in ``share`` of its training scenes (experiments.stages.train
    .mask_ego; the other vehicles' always kept), trained for ``seeds`` per variant and
    driven on the test scenes of the curve alone. The main units are every curve's point at
    share 1."""

    name: str
    """Its units are ``<variant>-<name>-s<seed>``; an endpoint names it as ``...@<name>``."""
    curve: str
    """A scenario family (the ego's demonstrations of that family masked:
    TrainConfig.ego_keep_family; the family's test scenes driven) or ``all`` (of every
    family: TrainConfig.ego_keep; the held-out test scenes driven)."""
    share: float
    """Share of the curve's training scenes whose ego demonstrations are kept."""
    seeds: dict[str, int] = field(default_factory=dict)
    """Training seeds per variant."""
    episodes: int = 0
    """Test scenes per family of the curve (0: the protocol's count for the family)."""

    @property
    def train(self) -> tuple[str, ...]:
        """The recipe's overrides that make this cell."""
        if self.curve == ALL:
            return (f"ego_keep={self.share!r}",)
        return (f"ego_keep_family.{self.curve}={self.share!r}",)

    @property
    def group(self) -> str:
        """The endpoint group of its scenes: the family, or held_out."""
        return "held_out" if self.curve == ALL else self.curve

    @property
    def families(self) -> tuple[str, ...]:
        """The families whose test scenes its units drive."""
        return tuple(SPLITS[self.group]) if self.curve == ALL else (self.curve,)


@dataclass(frozen=True)
class ProtocolConfig:
    """The protocol (module docstring); its file is ``experiments/configs/protocol.toml``."""

    name: str = "final-v1"
    test_seed: int = 91_000
    """Root seed of the sealed test scenes."""
    dev_seeds: tuple[int, ...] = DEV_SEEDS
    episodes: int = 10
    """Test scenes per scenario family (14 families)."""
    recipe: str = "train-v5"
    """The training recipe, experiments/configs/<recipe>.toml."""
    data_scenes: int = 400
    baseline: str = "ego_only"
    treatment: str = "fump"
    route: str = "road"
    """The route the planners are trained and driven with (sim.routes.ROUTE_MODES): road
    (the roadblocks; the planners choose their lanes) or expert_lane (MOBIL's live lane
    choice on the true state, an oracle). It sets the data's and the closed loop's route."""
    references: tuple[str, ...] = ("expert", "pdm_closed", "idm", "constant_velocity")
    dense_vehicles: tuple[int, int] = (18, 22)
    """Vehicles per scene of the dense-traffic condition (training: ScenarioConfig's)."""
    endpoints: tuple[str, ...] = ("held_out/success", "held_out/pdms", "long_tail/success",
                                  "long_tail/pdms")
    """The primary endpoints, split/metric, one family of tests."""
    targets: tuple[float, ...] = (0.05, 0.027, 0.05, 0.027)
    """The differences the power line asks about, one per endpoint."""
    seeds: dict[str, int] = field(default_factory=lambda: {
        "ego_only": 5, "fump": 5, "ad_mlp": 3, "ump": 3, "ump_ecsa": 3})
    """Training seeds per variant."""
    splits: tuple[str, ...] = ("held_out", "long_tail", "adversarial")
    family_episodes: dict[str, int] = field(default_factory=dict)
    """Test scenes of a family where it is not ``episodes`` (``{uturn = 20}``)."""
    conditions: tuple[str, ...] = ("test", "test-dense", "dev")
    """The closed loops of the main units and the references (:data:`CONDITIONS`; test
    first). A cell's units drive the test condition alone."""
    exploratory: tuple[str, ...] = ()
    """Endpoints of a second family of tests (Holm within it), as ``endpoints``; the
    endpoints' names: ``group/metric[@cell]``, group a split or families joined by ``+``
    (``uturn+roundabout``), ``@cell`` the units of a cell instead of the main ones."""
    exploratory_targets: tuple[float, ...] = ()
    cells: tuple[Cell, ...] = ()
    """The data curves' points (:class:`Cell`)."""
    estimated_core_hours: float = 0.0
    """What the whole protocol costs on the machine of its record, stated before it starts
    (:func:`estimate`; 0: not stated, as final-v1 did not)."""
    workers: int = 2
    selection: bool = True
    """Whether the recipe's closed-loop selection rounds run (TrainConfig.select_every).
    They write best.pt, which the protocol never reads, and leave last.pt unchanged
    (tests/test_guard.py); False skips them (an exact saving), True keeps the recipe as
    written (final-v1)."""
    batch_scenes: int = 1
    """Scenes a worker drives in lock-step, their learned plans in one forward
    (EvalClosedConfig.batch_scenes; 1: one at a time, as final-v1). Episodes at B > 1 are
    equivalent to one-at-a-time ones, not identical (docs/results/2026-12-24-night.md): every
    unit records its B."""
    statistics: str = "v1"
    """How the findings state power and effect: ``v1`` (final-v1's, frozen: the normal
    line, "seeds needed" or None) or ``v2`` (the t line at the design's degrees of freedom,
    what would reach each target where seeds alone cannot, and beside the mean the IQM and
    the probability of improvement with stratified-bootstrap intervals over seeds and
    scenes: experiments.kit.stats)."""
    closed_loop: ClosedLoopConfig = field(default_factory=ClosedLoopConfig)
    """The closed loop of every condition (the dense one raises its vehicle count)."""

    def __post_init__(self) -> None:
        from models.fump import VARIANTS

        if self.test_seed in self.dev_seeds or self.test_seed in DEV_SEEDS:
            raise ValueError(f"ProtocolConfig.test_seed {self.test_seed} is a dev seed: the "
                             f"test scenes must be ones no choice was made on")
        if self.episodes < 1 or self.workers < 1 or self.data_scenes < 1:
            raise ValueError("ProtocolConfig: episodes, workers and data_scenes must be >= 1")
        if not 1 <= self.batch_scenes <= 256:
            raise ValueError(f"ProtocolConfig.batch_scenes must be in [1, 256], got "
                             f"{self.batch_scenes}")
        for v, n in self.seeds.items():
            if v not in VARIANTS or n < 1:
                raise ValueError(f"ProtocolConfig.seeds: {v} = {n} (a variant of {VARIANTS}, "
                                 f">= 1 seed)")
        for v in (self.baseline, self.treatment):
            if self.seeds.get(v, 0) < 2:
                raise ValueError(f"ProtocolConfig.seeds: the compared variant {v} needs >= 2 "
                                 f"seeds")
        if len(self.targets) != len(self.endpoints):
            raise ValueError("ProtocolConfig.targets: one per endpoint")
        if len(self.exploratory_targets) != len(self.exploratory):
            raise ValueError("ProtocolConfig.exploratory_targets: one per exploratory endpoint")
        if not self.conditions or self.conditions[0] != "test" or any(
                c not in CONDITIONS for c in self.conditions):
            raise ValueError(f"ProtocolConfig.conditions: {list(self.conditions)}; test first, "
                             f"then any of {CONDITIONS}")
        from sim.scenarios import FAMILY_NAMES

        driven = {f for sp in self.splits for f in SPLITS[sp]}
        for f, n in self.family_episodes.items():
            if f not in driven or isinstance(n, bool) or not isinstance(n, int) or n < 1:
                raise ValueError(f"ProtocolConfig.family_episodes.{f}: {n!r} (a family of the "
                                 f"splits {list(self.splits)}, >= 1 scene)")
        names = set()
        for c in self.cells:
            where = f"ProtocolConfig.cells[{c.name!r}]"
            if not CELL_NAME.match(c.name) or c.name in VARIANTS or c.name in names:
                raise ValueError(f"{where}: a name of lowercase letters, digits and _, no "
                                 f"variant's and no other cell's")
            names.add(c.name)
            if c.curve != ALL and c.curve not in FAMILY_NAMES:
                raise ValueError(f"{where}.curve: {c.curve!r} is neither {ALL!r} nor a family")
            if not set(c.families) <= driven:
                raise ValueError(f"{where}.curve: {c.curve} is no family of the splits "
                                 f"{list(self.splits)} (the main units drive its share 1; "
                                 f"{ALL!r} needs held_out)")
            if not 0.0 <= c.share < 1.0:
                raise ValueError(f"{where}.share: {c.share} (in [0, 1): share 1 is the main "
                                 f"units')")
            if not c.seeds or any(v not in VARIANTS or n < 1 for v, n in c.seeds.items()):
                raise ValueError(f"{where}.seeds: {c.seeds} (variants of {VARIANTS}, >= 1 "
                                 f"seed each)")
            over = [f for f in c.families if c.episodes > self.episodes_of(f)]
            if c.episodes < 0 or over:
                raise ValueError(f"{where}.episodes: {c.episodes} (0 or at most the main "
                                 f"units' scenes of each family, so share 1 is on the same "
                                 f"scenes: {over})")
        for e in (*self.endpoints, *self.exploratory):
            group, key, cell = parse_endpoint(e)
            fams = group_families(group)
            scope = (driven if cell is None else
                     set(self.cell(cell).families) if cell in names else None)
            if (scope is None or key not in ENDPOINT_KEYS or not fams or not set(fams) <= scope
                    or (group in SPLITS and cell is None and group not in self.splits)):
                raise ValueError(f"ProtocolConfig.endpoints: {e!r} is not group/metric[@cell] "
                                 f"with a metric of {ENDPOINT_KEYS}, a cell of {sorted(names)} "
                                 f"and a group (a split of {self.splits} or families joined "
                                 f"by +) of the scenes its units drive")
        check_mode(self.route, "ProtocolConfig.route")
        if self.statistics not in STATISTICS:
            raise ValueError(f"ProtocolConfig.statistics: {self.statistics!r}; known: "
                             f"{STATISTICS}")


    def episodes_of(self, family: str) -> int:
        """The main units' test scenes of ``family``."""
        return int(self.family_episodes.get(family, self.episodes))

    def cell(self, name: str) -> Cell:
        for c in self.cells:
            if c.name == name:
                return c
        raise ValueError(f"protocol {self.name}: no cell {name!r}; its cells: "
                         f"{[c.name for c in self.cells]}")



CONDITIONS = ("test", "test-dense", "dev")


def parse_endpoint(e: str) -> tuple[str, str, str | None]:
    """(group, metric, cell or None) of ``group/metric[@cell]``."""
    head, _, cell = e.partition("@")
    group, _, key = head.partition("/")
    return group, key, cell or None


def group_families(group: str) -> tuple[str, ...]:
    """The families of an endpoint group: a split's, or the ``+``-joined names (() where
    one is no family)."""
    from sim.scenarios import FAMILY_NAMES

    if group in SPLITS:
        return tuple(SPLITS[group])
    names = tuple(group.split("+"))
    return names if all(n in FAMILY_NAMES for n in names) else ()


def in_group(r: dict, group: str) -> bool:
    """Whether an episode record is of an endpoint group (a split: in_split)."""
    from experiments.closedloop.splits import in_split

    return in_split(r, group) if group in SPLITS else r["family"] in group.split("+")


def load_protocol(path: str | Path | None = None, overrides: list[str] | None = None
                  ) -> ProtocolConfig:
    return load_config(ProtocolConfig, path or CONFIG_DIR / "protocol.toml", overrides)


# --- statistics ----------------------------------------------------------------------------------


def endpoint_table(records: list[dict], group: str, key: str,
                   variant: str) -> tuple[list[int], list[tuple], np.ndarray]:
    """(seeds, scenes, outcomes (seeds, scenes)) of a variant on one endpoint group's scenes
    (:func:`in_group`; a split's long tail by the records' OPTICS flags where they have
    them)."""
    from experiments.studies.guard import per_seed_scene

    rows = [r for r in records if in_group(r, group)]
    table = per_seed_scene(rows).get(variant, {})
    if not table:
        raise ValueError(f"protocol: no episodes of {variant} on the {group} scenes")
    seeds = sorted(table)
    scenes = sorted(next(iter(table.values())))
    for s in seeds:
        if sorted(table[s]) != scenes:
            raise ValueError(f"protocol: {variant} seed {s} drove other scenes")
    return seeds, scenes, np.array([[table[s][sc][key] for sc in scenes] for s in seeds])


def primary_endpoints(records: list[dict], cfg: ProtocolConfig, n_boot: int = 10_000,
                      by_cell: dict[str | None, list[dict]] | None = None) -> dict:
    """The treatment against the baseline on every primary endpoint: the two-level
    bootstrap, Holm over the endpoints, the detectable difference and the seeds each
    target needs. ``records``: the main units' episodes; ``by_cell``: each cell's (an
    endpoint of a cell without them, as in the dense and dev conditions, is left out)."""
    return endpoint_family({None: records, **(by_cell or {})}, cfg.endpoints, cfg.targets,
                           cfg, n_boot)


def endpoint_family(by_cell: dict[str | None, list[dict]], endpoints: tuple[str, ...],
                    targets: tuple[float, ...], cfg: ProtocolConfig, n_boot: int = 10_000
                    ) -> dict:
    """One family of tests (module docstring, step 4) over ``endpoints``
    (``group/metric[@cell]``), each on its units' episodes (``by_cell``, the main units
    under None)."""
    from experiments.kit.stats import (
        components,
        design_df,
        detectable,
        paired_bootstrap,
        reach,
        seeds_needed,
        stratified_bootstrap,
    )

    rows = []
    for e, target in zip(endpoints, targets, strict=True):
        group, key, cell = parse_endpoint(e)
        if cell not in by_cell:
            continue
        records = by_cell[cell]
        _, scenes, ref = endpoint_table(records, group, key, cfg.baseline)
        _, scenes_t, cand = endpoint_table(records, group, key, cfg.treatment)
        if scenes != scenes_t:
            raise ValueError(f"protocol: {cfg.treatment} and {cfg.baseline} drove other "
                             f"scenes of {group}")
        boot = paired_bootstrap(ref, cand, n_boot=n_boot)
        comp = components(ref, cand)
        seeds = min(len(ref), len(cand))
        q = "t" if cfg.statistics == "v2" else "z"
        row = {"endpoint": e, "baseline_mean": float(ref.mean()),
               "treatment_mean": float(cand.mean()), **boot,
               "baseline_per_seed": ref.mean(1).tolist(),
               "treatment_per_seed": cand.mean(1).tolist(),
               "detectable": detectable(comp, seeds, len(scenes), quantiles=q),
               "target": target,
               "seeds_needed": seeds_needed(comp, target, len(scenes), quantiles=q)}
        if cfg.statistics == "v2":
            row.update(quantiles=q, df=design_df(comp, seeds, len(scenes)),
                       reach=reach(comp, target, seeds, len(scenes)),
                       stratified=stratified_bootstrap(ref, cand), scenes=len(scenes))
        rows.append(row)
    for r, q in zip(rows, holm([r["p"] for r in rows]), strict=True):
        r["p_holm"] = q
        r["significant"] = bool(q < ALPHA)
    return {"baseline": cfg.baseline, "treatment": cfg.treatment, "endpoints": rows,
            "tests": len(rows), "expected_by_chance": expected_by_chance(len(rows), ALPHA),
            "significant": sum(r["significant"] for r in rows)}


CURVE_KEY = "success"
"""The endpoint a data curve plots."""


def curves(by_cell: dict[str | None, list[dict]], cfg: ProtocolConfig) -> dict[str, dict]:
    """{curve: {group, points: {share: {variant: per-seed means, mean, 95 % t half-width over
    the seeds}}, matched}} of the cells' success on their scenes, share 1 from the main
    units on the same scenes; ``matched``: the smallest share at which the treatment's
    mean reaches the baseline's at share 1 (None: at no share)."""
    from experiments.stages.open_metrics import t_interval

    out: dict[str, dict] = {}
    for c in cfg.cells:
        curve = out.setdefault(c.curve, {"group": c.group, "points": {}})
        if not by_cell.get(c.name):
            continue
        scenes = None
        for share, records in ((c.share, by_cell[c.name]), (1.0, by_cell[None])):
            point = curve["points"].setdefault(f"{share:g}", {})
            for v in (cfg.baseline, cfg.treatment):
                if v not in (c.seeds if share < 1 else cfg.seeds) or v in point:
                    continue
                rows = [r for r in records  # share 1 on the cell's scenes
                        if scenes is None or (r["family"], r["k"]) in scenes]
                _, sc, table = endpoint_table(rows, c.group, CURVE_KEY, v)
                scenes = scenes if scenes is not None else set(sc)
                per_seed = table.mean(1)
                mean, half = t_interval(per_seed.tolist())
                point[v] = {"per_seed": per_seed.tolist(), "mean": mean, "ci": half,
                            "scenes": len(sc)}
    for curve in out.values():
        full = curve["points"].get("1", {}).get(cfg.baseline)
        reached = [float(sh) for sh, p in curve["points"].items() if full and cfg.treatment in p
                   and p[cfg.treatment]["mean"] >= full["mean"]]
        curve["matched"] = min(reached) if reached else None
    return out


def v2_tables(test: dict, cfg: ProtocolConfig) -> list[str]:
    """The endpoints of both families (primary, exploratory) with their Holm p and the
    expected-by-chance line, and the data curves, as markdown lines."""
    from experiments.kit.tables import header

    out: list[str] = []
    fams = [("Primary endpoints (one family of tests)", test["primary"])]
    if "exploratory_endpoints" in test:
        fams.append(("Exploratory endpoints (a second family)", test["exploratory_endpoints"]))
    for title, fam in fams:
        out += [f"## {title}", "", *header(
            "endpoint", cfg.treatment, cfg.baseline, "Δ [95 % CI]", "Holm p", "detectable",
            "scenes")]
        for r in fam["endpoints"]:
            out.append(f"| {r['endpoint']} | {r['treatment_mean']:.3f} | "
                       f"{r['baseline_mean']:.3f} | {r['diff']:+.3f} [{r['ci95'][0]:+.3f}, "
                       f"{r['ci95'][1]:+.3f}] | {r['p_holm']:.3f} | {r['detectable']:.3f} | "
                       f"{r.get('scenes', '—')} |")
        out += ["", f"{fam['significant']} of {fam['tests']} significant after Holm; "
                f"{fam['expected_by_chance']:.2f} expected by chance at α = {ALPHA}.", ""]
    for name, curve in test.get("curves", {}).items():
        out += [f"## Data curve: {name} ({curve['group']} test scenes, {CURVE_KEY})", "",
                *header("ego's share kept", *(f"{v} (mean ± 95 % t over seeds)"
                                               for v in (cfg.treatment, cfg.baseline)))]
        for share in sorted(curve["points"], key=float):
            p = curve["points"][share]
            out.append(f"| {share} | " + " | ".join(
                f"{p[v]['mean']:.3f} ± {p[v]['ci']:.3f} ({len(p[v]['per_seed'])} seeds)"
                if v in p else "—" for v in (cfg.treatment, cfg.baseline)) + " |")
        m = curve["matched"]
        out += ["", f"{cfg.treatment} reaches {cfg.baseline}'s success at share 1 "
                + (f"from share {m:g}." if m is not None else "at none of the shares."), ""]
    return out


def plot_curves(found: dict[str, dict], cfg: ProtocolConfig, path: Path) -> None:
    """The data curves (success against the ego's share kept, treatment and baseline,
    95 % t intervals over seeds), one panel per curve."""
    if not found:
        return
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(found), figsize=(4.2 * len(found), 3.4), squeeze=False)
    for ax, (name, curve) in zip(axes[0], found.items(), strict=True):
        for v, colour, dodge in ((cfg.treatment, "tab:blue", -0.01),
                                 (cfg.baseline, "tab:orange", 0.01)):
            pts = sorted((float(sh), p[v]) for sh, p in curve["points"].items() if v in p)
            if not pts:
                continue
            x = [sh + dodge for sh, _ in pts]  # the two intervals side by side
            y = [p["mean"] for _, p in pts]
            e = [0.0 if np.isnan(p["ci"]) else p["ci"] for _, p in pts]
            ax.errorbar(x, y, yerr=e, marker="o", capsize=3, color=colour, label=v)
        title = (f"{name}: shot curve" if name == curve["group"]
                 else f"{name} families ({curve['group']} scenes)")
        ax.set(title=title, xlabel="ego's demonstrations kept (share)",
               ylabel=CURVE_KEY, ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def findings_paragraph(prim: dict, split: str = "test") -> str:
    """The answer in one paragraph, with the corrected p values and the power line."""
    parts = []
    for r in prim["endpoints"]:
        verdict = ("significant" if r["significant"] else "no difference detected")
        head = (f"{r['endpoint']}: {prim['treatment']} {r['treatment_mean']:.3f} vs "
                f"{prim['baseline']} {r['baseline_mean']:.3f}, Δ {r['diff']:+.3f} "
                f"[{r['ci95'][0]:+.3f}, {r['ci95'][1]:+.3f}], Holm p = {r['p_holm']:.3f} "
                f"({verdict}; detectable {r['detectable']:.3f}")
        if "reach" not in r:  # the statistics of final-v1, as it printed them
            parts.append(head + f", seeds needed for {r['target']:+.3f}: {r['seeds_needed']})")
            continue
        st = r["stratified"]
        iq = {s: st["iqm"][s] for s in ("candidate", "reference")}
        poi = st["probability_of_improvement"]
        parts.append(head + f" (t); for {r['target']:+.3f}: {r['reach']['text']}; IQM "
                     + " vs ".join(f"{iq[s]['point']:.3f} [{iq[s]['ci95'][0]:.3f}, "
                                   f"{iq[s]['ci95'][1]:.3f}]" for s in iq)
                     + f", P(improvement) {poi['point']:.2f} [{poi['ci95'][0]:.2f}, "
                       f"{poi['ci95'][1]:.2f}])")
    n_sig = prim["significant"]
    head = (f"On the {split} scenes, {n_sig} of {prim['tests']} primary endpoints differ after "
            f"Holm's correction ({prim['expected_by_chance']:.2f} would be below 0.05 by "
            f"chance alone): ")
    return head + "; ".join(parts) + "."


def planner_rows(condition: dict, split: str) -> dict[str, dict]:
    """{planner: row} of one condition's split in a findings file: a rule reference's row as
    driven (``seeds`` None); a learned variant's mean over its training seeds (the summary's
    ``variant@unit`` rows, one per seed) with the 95 % t half-width over the seeds (``ci``)."""
    from experiments.stages.closed_scores import ClosedRow
    from experiments.stages.open_metrics import t_interval

    table = {n: ClosedRow.from_json(r) for n, r in condition["summary"][split].items()}
    rows: dict[str, dict] = {}
    seeded: dict[str, list[ClosedRow]] = {}
    for name, row in table.items():
        if "@" in name:
            seeded.setdefault(name.split("@", 1)[0], []).append(row)
        else:
            rows[name] = {"seeds": None, **{k: row.value(k) for k in KEYS}, "ci": {}}
    for variant, per_seed in seeded.items():
        row: dict = {"seeds": len(per_seed), "ci": {}}
        for k in KEYS:
            row[k], row["ci"][k] = t_interval([r.value(k) for r in per_seed])
        rows[variant] = row
    return rows


def results_tables(found: dict) -> str:
    """The findings' tables in markdown, as the README shows them: every planner on the test
    scenes (its first split, held-out, in full; success and PDMS of the others; a learned
    variant as mean ± 95 % t half-width over its seeds), then the first split's PDMS and
    success under denser traffic and on the dev scenes beside the test scenes' (dev − test:
    the dev set's optimism)."""
    from experiments.kit.tables import header

    conds = found["conditions"]
    main, *more = conds["test"]["summary"]
    test = planner_rows(conds["test"], main)
    extra = {s: planner_rows(conds["test"], s) for s in more}

    def cell(row: dict, k: str, ci: bool = True) -> str:
        half = row["ci"].get(k)  # none for a reference, nan for a single seed
        shown = ci and half is not None and not np.isnan(half)
        return f"{row[k]:.3f}" + (f" ± {half:.3f}" if shown else "")

    label = {s: s.replace("_", "-") for s in conds["test"]["summary"]}
    head = ["planner", "seeds", f"{label[main]} success", "PDMS", "DAC", "DS",
            *(f"{label[s]} {k}" for s in more for k in ("success", "PDMS"))]
    out = header(*head)
    for p, r in test.items():
        cells = [p, str(r["seeds"] or "—"), cell(r, "success"), cell(r, "pdms"),
                 *(cell(r, k, False) for k in keys("drivable_area", "driving_score")),
                 *(cell(extra[s][p], k) for s in more for k in ("success", "pdms"))]
        out.append("| " + " | ".join(cells) + " |")
    others = {c: planner_rows(conds[c], main) for c in ("test-dense", "dev") if c in conds}
    if others:
        names = " / ".join(["test", *others])
        out += ["", *header("planner", f"{label[main]} PDMS: {names}", "dev − test",
                            f"{label[main]} success: {names}")]
        for p, r in test.items():
            rows = [r, *(o[p] for o in others.values())]
            gap = f"{others['dev'][p]['pdms'] - r['pdms']:+.3f}" if "dev" in others else "—"
            pdms = " / ".join(f"{x['pdms']:.3f}" for x in rows)
            success = " / ".join(f"{x['success']:.3f}" for x in rows)
            out.append(f"| {p} | {pdms} | {gap} | {success} |")
    return "\n".join(out) + "\n"


# --- the run -------------------------------------------------------------------------------------


def conditions(cfg: ProtocolConfig) -> list[tuple[str, str, int, dict]]:
    """(name, split label, root seed, closed-loop scenario overrides) of every closed loop
    of the main units (``cfg.conditions``)."""
    every = {"test": ("test", "test", cfg.test_seed, {}),
             "test-dense": ("test-dense", "test", cfg.test_seed,
                            {"vehicles": list(cfg.dense_vehicles)}),
             "dev": ("dev", "dev", cfg.dev_seeds[0], {})}
    return [every[c] for c in cfg.conditions]


REFERENCES_UNIT = "references"
"""The unit of the rule references (the other units are ``<variant>-s<seed>``)."""
UNIT_KEYS = ("family", "k", "seed", "planner", "spec", "scores", "collisions",
             "planner_failures", "tracker_fallbacks", "train_seed", "recipe", "recipe_fields",
             "reference_progress", "lane_changes", "reference_lane_changes")
"""What a unit file keeps of an episode record: what the statistics and the summary tables
read (no logs, plans or predictions)."""


@dataclass(frozen=True)
class Unit:
    """One unit of the protocol: a variant's training seed, of the main units (``cell``
    None) or of a cell."""

    variant: str
    seed: int
    cell: str | None = None

    @property
    def name(self) -> str:
        return "-".join((self.variant, *((self.cell,) if self.cell else ()), f"s{self.seed}"))


def learned_units(cfg: ProtocolConfig) -> dict[str, Unit]:
    """{name: unit} of every trained unit, in order: the main units, then each cell's."""
    units = [Unit(v, s) for v, n in cfg.seeds.items() for s in range(n)]
    units += [Unit(v, s, c.name) for c in cfg.cells for v, n in c.seeds.items()
              for s in range(n)]
    return {u.name: u for u in units}


def protocol_units(cfg: ProtocolConfig) -> list[str]:
    """Every unit of the protocol, in order: the references, then each variant's seeds
    (the main units, then each cell's)."""
    return [REFERENCES_UNIT, *learned_units(cfg)]


def unit_train_config(cfg: ProtocolConfig, unit: Unit, data: str | Path,
                      overrides: tuple[str, ...] = ()):
    """The TrainConfig of a unit: the recipe on the protocol's data, the unit's variant and
    seed, its cell's mask, no selection rounds where ``cfg.selection`` is off, then
    ``overrides`` (tests)."""
    from experiments.stages.train import TrainConfig

    cell = cfg.cell(unit.cell).train if unit.cell else ()
    lean = () if cfg.selection else ("select_every=0",)
    return load_config(TrainConfig, CONFIG_DIR / f"{cfg.recipe}.toml",
                       [f"data={json.dumps(str(data))}", f'model.variant="{unit.variant}"',
                        f"seed={unit.seed}", *cell, *lean, *overrides])


def scene_set(cfg: ProtocolConfig, cell: Cell | None = None) -> dict:
    """The EvalClosedConfig fields that choose the test scenes of the main units (None) or
    of a cell's: the cell's families, each at the cell's count or the main units'."""
    if cell is None:
        return {"splits": cfg.splits, "episodes": cfg.episodes,
                "family_episodes": dict(cfg.family_episodes)}
    fams = cell.families
    counts = {f: cell.episodes or cfg.episodes_of(f) for f in fams}
    return {"splits": cfg.splits, "episodes": cfg.episodes, "only_families": fams,
            "family_episodes": {f: n for f, n in counts.items() if n != cfg.episodes}}


TRAIN_CORE_MINUTES = {"fump": 23.0, "ego_only": 14.0, "ump": 20.0, "ump_ecsa": 22.0,
                      "ad_mlp": 8.0}
"""One training run of recipe v5 on one core [min], as measured here (final-v1's sittings and
docs/results/2026-12-24-evening.md: fump 18.5-28, ego_only 11.9-16)."""
SELECTION_CORE_MINUTES = 2.0
"""v5's six closed-loop selection rounds on 10 training scenes with their set-up, part of
TRAIN_CORE_MINUTES: about 18 s a round and 10 s of set-up here (2026-12-24, ego_only and
fump checkpoints of v5)."""
EPISODE_CORE_SECONDS = {"learned": 3.0, "rule": 1.5}
"""One closed-loop episode on one core [s], the reference runs from the store (measured:
docs/results.md, the protocol's cost)."""


def estimate(cfg: ProtocolConfig) -> dict:
    """Core-hours of the whole protocol by part (the main units, each cell, the references),
    from TRAIN_CORE_MINUTES and EPISODE_CORE_SECONDS: what ``estimated_core_hours`` states."""
    from experiments.stages.eval_closed import EvalClosedConfig

    def scenes(cell: Cell | None) -> int:
        return len(EvalClosedConfig(**scene_set(cfg, cell)).scenes)

    def train(v: str) -> float:  # core-hours of one training run
        return (TRAIN_CORE_MINUTES[v] - (0.0 if cfg.selection else SELECTION_CORE_MINUTES)) / 60

    parts = {}
    main = scenes(None) * len(cfg.conditions)
    parts["references"] = main * len(cfg.references) * EPISODE_CORE_SECONDS["rule"] / 3600
    parts["main"] = sum(n * (train(v) + main * EPISODE_CORE_SECONDS["learned"] / 3600)
                        for v, n in cfg.seeds.items())
    for c in cfg.cells:
        parts[c.name] = sum(n * (train(v) + scenes(c) * EPISODE_CORE_SECONDS["learned"] / 3600)
                            for v, n in c.seeds.items())
    return {"parts": parts, "core_hours": sum(parts.values())}


def protocol_hash(cfg: ProtocolConfig) -> str:
    """sha256 of the resolved protocol: every unit of one protocol run carries it."""
    from experiments.kit.config import to_dict

    return hashlib.sha256(json.dumps(to_dict(cfg), sort_keys=True, default=str)
                          .encode()).hexdigest()




def _unit_of(record: dict, checkpoints: dict[str, str]) -> str:
    return checkpoints.get(record.get("spec"), REFERENCES_UNIT)


def load_units(folder: Path, cfg: ProtocolConfig) -> dict[str, dict]:
    """The finished units under ``folder`` (results/<name>/units), each checked to belong to
    this protocol and to the same demonstrations as the others."""
    found = {}
    for path in sorted(Path(folder).glob("*.json")):
        unit = json.loads(path.read_text())
        if unit.get("protocol_sha256") != protocol_hash(cfg):
            raise ValueError(f"{path}: a unit of another protocol (its protocol.toml "
                             f"differs from {cfg.name}'s): move it away or restore the file")
        if unit.get("code_sha256") != code_hash():
            raise ValueError(f"{path}: a unit run by other code (sim/, models/, planners/, "
                             f"mpc/ or experiments/ changed since, commit "
                             f"{unit['provenance'].get('commit')}): the units of one protocol "
                             f"run come from one code; rerun it (delete the file) or check "
                             f"that commit out")
        found[unit["unit"]] = unit
    data = {u["data_sha256"] for u in found.values() if u.get("data_sha256")}
    if len(data) > 1:
        raise ValueError(f"{folder}: its units were trained on different demonstrations "
                         f"(manifest sha256 {sorted(data)})")
    return found


def run_protocol(cfg: ProtocolConfig, out: Path, progress: bool = True,
                 results: Path | None = None, train_overrides: tuple[str, ...] = (),
                 data_overrides: tuple[str, ...] = (), only: tuple[str, ...] = (),
                 units: tuple[str, ...] = ()) -> dict:
    """Every stage (module docstring), resumable; returns the findings. ``results``: where
    the small result files go (default ``results/<name>``); the overrides shrink the
    training and the data, and ``only`` the conditions (``test`` at least), for tests.

    The protocol runs in units (:func:`protocol_units`): the rule references, and each
    variant × seed (its training and its episodes). A finished unit's episodes, without
    logs, are written to ``results/<name>/units/<unit>.json`` (commit them): a unit found
    there is not run again, so the protocol can be run over several sessions, ``units``
    naming the ones to run now (default: all that are missing). Units of another protocol
    file or other code (:func:`code_hash`) are refused. The statistics are computed from
    the unit files once every unit is there; until then the result says which units are
    missing."""
    from experiments.stages.closed_scores import over_seeds, split_tables
    from experiments.stages.eval_closed import EvalClosedConfig, run_eval_closed
    from experiments.stages.generate import GenerateConfig, check_splits, generate
    from experiments.stages.train import train_job
    from sim.files import sha256_file

    every = protocol_units(cfg)
    unknown = [u for u in units if u not in every]
    if unknown:
        raise ValueError(f"protocol: no unit {unknown[0]!r}; the units of {cfg.name}: "
                         f"{', '.join(every)}")
    dest = Path(results) if results is not None else RESULTS_DIR / cfg.name
    unit_dir = dest / "units"
    done = load_units(unit_dir, cfg)
    todo = [u for u in (units or every) if u not in done]
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    save_toml(out / "protocol.toml", cfg)
    learned = [u for u in todo if u != REFERENCES_UNIT]
    data, data_sha = out / "data", None
    if learned:
        gen = load_config(GenerateConfig, None, [f"scenes={cfg.data_scenes}",
                                                 f'route="{cfg.route}"', *data_overrides])
        check_splits(gen)
        generate(gen, data, workers=cfg.workers, progress=progress)
        data_sha = sha256_file(data / "manifest.json")
    spec = learned_units(cfg)
    jobs = [(u, unit_train_config(cfg, spec[u], data, train_overrides), str(out / "train" / u))
            for u in learned]
    if cfg.workers > 1 and len(jobs) > 1:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(min(cfg.workers, len(jobs))) as pool:
            list(pool.imap_unordered(train_job, jobs))
    else:
        for job in jobs:
            train_job(job)
    checkpoints = {str(Path(run) / "last.pt"): u for u, _, run in jobs}
    base_cl = replace(cfg.closed_loop, route=cfg.route)
    new: dict[str, dict] = {u: {} for u in todo}
    # The main units (with the references) drive every condition on the protocol's scenes;
    # each cell's units drive the test condition on the cell's scenes.
    groups: dict[str | None, tuple[str, ...]] = {None: (
        *(cfg.references if REFERENCES_UNIT in todo else ()),
        *(ck for ck, u in checkpoints.items() if spec[u].cell is None))}
    for c in cfg.cells:
        groups[c.name] = tuple(ck for ck, u in checkpoints.items() if spec[u].cell == c.name)
    for group, planners in groups.items():
        if not planners:
            continue
        cell = cfg.cell(group) if group else None
        members = [u for u in todo if (u == REFERENCES_UNIT and group is None)
                   or (u in spec and spec[u].cell == group)]
        # One folder per planner set: a sitting's checkpoints are named by their variant, so
        # a later sitting's would find the earlier one's episodes under the same names.
        sitting = hashlib.sha256("\n".join(planners).encode()).hexdigest()[:12]
        for name, _, seed, scenario in (conditions(cfg) if cell is None
                                        else conditions(cfg)[:1]):
            if only and name not in only:
                continue
            cl = replace(base_cl, scenario=replace(base_cl.scenario, **{
                k: tuple(v) if isinstance(v, list) else v for k, v in scenario.items()}))
            ec = EvalClosedConfig(planners=planners, seed=seed, closed_loop=cl,
                                  batch_scenes=cfg.batch_scenes, **scene_set(cfg, cell))
            refs = done.get(REFERENCES_UNIT, {}).get("conditions", {}).get(name, [])
            known = {(r["family"], r["k"]): scores_of(r).progress for r in refs
                     if r["planner"] == REFERENCE}  # PDM-Closed's EP reference, kept
            drive = out / name / sitting
            run_eval_closed(ec, drive, workers=cfg.workers, progress=progress, sealed=True,
                            reference_progress=known)
            for path in sorted((drive / "episodes").glob("*.json")):
                r = json.loads(path.read_text())
                unit = _unit_of(r, checkpoints)
                if unit in members and (r.get("spec") in planners or (
                        unit == REFERENCES_UNIT and r["planner"] == REFERENCE)):
                    kept = {k: r[k] for k in UNIT_KEYS if k in r}
                    if unit != REFERENCES_UNIT:  # one recipe and one name in every session
                        # (the run folder, its data path and the planners beside it are its
                        # own)
                        made = f"{cfg.recipe}+{group}" if group else cfg.recipe
                        kept.update(recipe=f"{made}@{data_sha[:12]}", spec=f"{unit}/last.pt",
                                    planner=f"{spec[unit].variant}@{unit}",
                                    recipe_fields={"recipe": made, "data_sha256": data_sha})
                    new[unit].setdefault(name, []).append(kept)
            for u in members:  # never a unit without its episodes
                if len(new[u].get(name, [])) < len(ec.scenes):
                    raise RuntimeError(f"protocol: unit {u} has {len(new[u].get(name, []))} "
                                       f"episodes in {drive}, expected {len(ec.scenes)} or "
                                       f"more")
    from experiments.kit.config import provenance

    unit_dir.mkdir(parents=True, exist_ok=True)
    for u, conds in new.items():
        rec = {"unit": u, "protocol": cfg.name, "protocol_sha256": protocol_hash(cfg),
               "code_sha256": code_hash(),
               "data_sha256": data_sha if u != REFERENCES_UNIT else None,
               "batch_scenes": cfg.batch_scenes,
               "provenance": provenance(), "conditions": conds}
        write_json(unit_dir / f"{u}.json", rec)
        done[u] = rec
    save_toml(dest / "protocol.toml", cfg)
    missing = [u for u in every if u not in done]
    if missing:
        return {"protocol": cfg.name, "units_done": [u for u in every if u in done],
                "units_missing": missing,
                "findings": f"{len(every) - len(missing)} of {len(every)} units of "
                            f"{cfg.name} are done; missing: {', '.join(missing)} (run "
                            f"fump protocol again, --unit to choose; the statistics come "
                            f"when every unit is there)"}
    found: dict = {"protocol": cfg.name, "route": cfg.route, "conditions": {},
                   "units": {u: {"provenance": done[u]["provenance"]} for u in every}}
    main = [u for u in every if u not in spec or spec[u].cell is None]
    for name, split, seed, scenario in conditions(cfg):
        records = [r for u in main for r in done[u]["conditions"].get(name, [])]
        if not records:
            continue
        by_cell: dict[str | None, list[dict]] = {None: records}
        if name == "test":
            for c in cfg.cells:
                by_cell[c.name] = [r for u in every if u in spec and spec[u].cell == c.name
                                   for r in done[u]["conditions"].get(name, [])]
        prim = primary_endpoints(records, cfg, by_cell=by_cell)
        # The references unit keeps PDM-Closed (every planner's EP reference) even where it
        # is not one of cfg.references; the tables show the protocol's planners.
        shown = [r for r in records
                 if r.get("train_seed") is not None or r.get("spec") in cfg.references]
        found["conditions"][name] = {
            "split": split, "root_seed": seed, "scenario": scenario,
            "scenes": len({(r["family"], r["k"]) for r in records}), "primary": prim,
            "exploratory": name != "test",
            **({"exploratory_endpoints": endpoint_family(by_cell, cfg.exploratory,
                                                         cfg.exploratory_targets, cfg)}
               if cfg.exploratory else {}),
            **({"curves": curves(by_cell, cfg)} if cfg.cells and name == "test" else {}),
            "summary": {s: {p: {k: row.value(k) for k in KEYS} for p, row in t.items()}
                        for s, t in split_tables(shown, cfg.splits).items()},
            "over_seeds": {s: {g: row.to_json() for g, row in t.items()} for s, t in
                           over_seeds(shown, EvalClosedConfig(splits=cfg.splits)).items()}}
    found["findings"] = findings_paragraph(found["conditions"]["test"]["primary"])
    write_json(dest / "findings.json", found)
    extra = ""
    if cfg.cells or cfg.exploratory:
        extra = "\n" + "\n".join(v2_tables(found["conditions"]["test"], cfg)) + "\n"
        plot_curves(found["conditions"]["test"].get("curves", {}), cfg, dest / "curves.png")
    write_atomic(dest / "findings.md", "# Findings\n\n" + found["findings"] + "\n\n"
                 + results_tables(found) + extra)
    return found


def summary_text(res: dict, cfg: ProtocolConfig, out: Path) -> str:
    """What ``fump protocol`` prints: the findings (or the units still missing), and where
    the result files are."""
    where = f"results/{cfg.name}/"
    folders = ", ".join(("data", "train", *cfg.conditions))
    if "units_missing" in res:
        return (f"{res['findings']}\nwrote {out}/ ({folders}) and "
                f"{where}units/ (one file per finished unit: commit them)")
    return (f"{res['findings']}\nwrote {out}/ ({folders}) and "
            f"{where} (units/, findings.json, findings.md, protocol.toml: commit these)")
