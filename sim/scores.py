"""One episode's closed-loop scores as a typed record (docs/metrics.md, "Closed loop").

:func:`sim.metrics.score_rollout` builds an :class:`EpisodeScores`; the closed loop adds the
planner's failures; an episode's JSON holds :meth:`EpisodeScores.to_json` under ``"scores"``
(its collision events beside it, under ``"collisions"``), and every reader goes back through
:meth:`EpisodeScores.from_json`. The JSON keys are NAVSIM's and Bench2Drive's short names
(``pdms``, ``nc``, ``dac``, ...), listed once in :data:`SUB_SCORES` with the field each one
fills, so that result files written before this record read the same.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class EpisodeScores:
    """The scores of one closed-loop episode (the ego from the hand-over on)."""

    pdms: float
    """PDM score, NAVSIM v1: NC * DAC * (5 TTC + 5 EP + 2 C) / 12, in [0, 1]."""
    no_collision: float
    """NC: 0 on an at-fault collision with a vehicle, 0.5 with a static object, else 1."""
    drivable_area: float
    """DAC: 0 if a corner of the ego's box leaves the drivable area at any step, else 1."""
    time_to_collision: float
    """TTC: 0 if the ego, projected 0.3, 0.6 or 0.9 s ahead at constant velocity, would
    overlap an object ahead of it at some step, else 1."""
    ego_progress: float
    """EP: progress along the route over the larger of PDM-Closed's and the ego's, in
    [0, 1]."""
    comfort: float
    """C: the mean of each plan's comfort (the whole run's for a planner without plans)."""
    comfort_run: float | None
    """C run: the whole run's comfort, beside C (None in episodes from before per-plan C)."""
    lane_keeping: float
    """LK (EPDMS): 0 if the ego centre is > 0.5 m from its centreline for >= 2 s outside
    intersections, else 1."""
    driving_direction: float
    """DDC (EPDMS): 1, 0.5 or 0 as the progress against traffic within any 1 s stays below
    2 m, below 6 m, or not."""
    progress: float
    """Distance driven along the route polyline [m]."""
    route_completion: float
    """RC (Bench2Drive): share of the route driven [%], in [0, 100]."""
    driving_score: float
    """DS (Bench2Drive): RC times the infraction penalties and the on-route share, 0-100."""
    infractions: tuple[str, ...]
    """Bench2Drive infractions: vehicle_collision, static_collision, timeout."""
    manoeuvre: float | None
    """The family's required-manoeuvre check (pass, lane), 0 or 1; None without a check."""
    success: bool
    """Bench2Drive success: RC >= 99 %, no infraction, and the manoeuvre where required."""
    collisions: tuple[dict, ...] = ()
    """The collision events (time, other vehicle, kind, static, at_fault)."""
    planner_failures: int | None = None
    """How many plans failed (None before the closed loop counted them)."""

    def value(self, key: str) -> float:
        """A sub-score by its JSON key (``pdms``, ``dac``, ``success``, ...), as a float."""
        if key not in FIELD:
            raise KeyError(f"EpisodeScores: no sub-score {key!r}; known: {sorted(FIELD)}")
        v = getattr(self, FIELD[key])
        if v is None:
            raise KeyError(f"EpisodeScores: the sub-score {key!r} is not in this record")
        return float(v)

    def to_json(self) -> dict:
        """The ``"scores"`` of an episode record: the JSON keys of :data:`SUB_SCORES`, in
        that order (``manoeuvre`` only where checked, ``planner_failures`` where counted);
        the collisions go beside it."""
        out = {}
        for key, name, _ in SUB_SCORES:
            v = getattr(self, name)
            if v is None and key in ("manoeuvre", "planner_failures"):
                continue
            out[key] = list(v) if isinstance(v, tuple) else v
        return out

    @classmethod
    def from_json(cls, scores: dict, collisions: list[dict] | tuple = ()) -> EpisodeScores:
        """An episode record's ``"scores"`` (and its ``"collisions"``) read back. A key the
        record lacks is None (``c_run`` before per-plan comfort, ``manoeuvre`` without a
        check; a summary or hand-made record that keeps a few sub-scores): :meth:`value`
        names it if it is read. An unknown key is an error that names it."""
        unknown = sorted(set(scores) - set(FIELD))
        if unknown:
            raise ValueError(f"episode scores: unknown keys {unknown}; known: {sorted(FIELD)}")
        kw = {FIELD[k]: scores.get(k) for k in FIELD}
        if kw["infractions"] is not None:
            kw["infractions"] = tuple(kw["infractions"])
        if kw["success"] is not None:
            kw["success"] = bool(kw["success"])
        return cls(**kw, collisions=tuple(collisions))


def scores_of(record: dict) -> EpisodeScores:
    """The scores of an episode record (an episode JSON, or a record of a protocol unit)."""
    return EpisodeScores.from_json(record["scores"], record.get("collisions", ()))


SUB_SCORES: tuple[tuple[str, str, str], ...] = (
    ("pdms", "pdms", "PDMS"),
    ("nc", "no_collision", "NC"),
    ("dac", "drivable_area", "DAC"),
    ("ttc", "time_to_collision", "TTC"),
    ("ep", "ego_progress", "EP"),
    ("c", "comfort", "C"),
    ("c_run", "comfort_run", "C run"),
    ("lk", "lane_keeping", "LK"),
    ("ddc", "driving_direction", "DDC"),
    ("progress", "progress", "progress [m]"),
    ("rc", "route_completion", "RC [%]"),
    ("ds", "driving_score", "DS"),
    ("infractions", "infractions", "infractions"),
    ("manoeuvre", "manoeuvre", "man."),
    ("success", "success", "success"),
    ("planner_failures", "planner_failures", "planner failures"),
)
"""(JSON key, :class:`EpisodeScores` field, table label) of every sub-score, in the order an
episode's JSON holds them."""
FIELD = {key: name for key, name, _ in SUB_SCORES}
"""JSON key -> field."""
KEY = {name: key for key, name, _ in SUB_SCORES}
"""Field -> JSON key: code outside this module names a sub-score by its field
(``KEY["drivable_area"]``, or :func:`keys`), never by the short key."""
LABEL = {key: label for key, _, label in SUB_SCORES}
"""JSON key -> the label tables print."""


def keys(*fields: str) -> tuple[str, ...]:
    """The JSON keys of :class:`EpisodeScores` fields, in the given order
    (``keys("pdms", "drivable_area")`` is ``("pdms", "dac")``); an unknown field is an error
    that names it."""
    unknown = [f for f in fields if f not in KEY]
    if unknown:
        raise KeyError(f"EpisodeScores has no fields {unknown}; known: {sorted(KEY)}")
    return tuple(KEY[f] for f in fields)
MEAN_KEYS = ("pdms", "nc", "dac", "ttc", "ep", "c", "lk", "ddc", "rc", "ds")
"""The sub-scores a table row averages over its episodes (C run where every episode has
it; the manoeuvre over the checked ones; success beside them)."""
ENDPOINT_KEYS = ("pdms", "success", "dac")
"""What per-scene and per-seed comparisons read: PDMS, success, DAC."""
TABLE_KEYS = ("pdms", "nc", "dac", "ttc", "ep", "c", "c_run", "lk", "ddc", "rc", "ds",
              "manoeuvre", "success")
"""The columns of a closed-loop table, in order (labels: :data:`LABEL`)."""
DECIMALS = {"pdms": 3, "rc": 1, "ds": 1}
"""Decimals a table prints (2 where not listed)."""


def mean_row(scores: list[EpisodeScores]) -> dict:
    """The mean sub-scores of a table row over its episodes, by JSON key: :data:`MEAN_KEYS`,
    ``c_run`` where every episode has it, ``values`` (per episode, in the given order, of
    :data:`ENDPOINT_KEYS`: what single-seed comparisons test over), the manoeuvre over the
    checked episodes (``manoeuvre_episodes`` of them; None without any) and success."""
    row = {k: float(np.mean([s.value(k) for s in scores])) for k in MEAN_KEYS}
    runs = [s.comfort_run for s in scores]
    if None not in runs:  # episodes since per-plan comfort
        row["c_run"] = float(np.mean(runs))
    row["values"] = {k: [s.value(k) for s in scores] for k in ENDPOINT_KEYS}
    checked = [s.manoeuvre for s in scores if s.manoeuvre is not None]
    row.update(manoeuvre=float(np.mean(checked)) if checked else None,
               manoeuvre_episodes=len(checked))
    return row

