"""The sample schema, format v3: what a model sees at one planning instant (docs/design.md).

This module is the one home of the sample format. The sample builder (sim.perception), the
dataset writer and reader (sim.dataset, sim.shards) and the models (models.data) all import
it; it imports nothing but numpy, so reading a sample never pulls in the simulator.

Every array is expressed in the *ego frame* of the sample (ego at the origin facing +x, y
left, SI units). Shapes use the dimension names of :data:`DIMS`; a batch adds leading axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

FORMAT_VERSION = 3
"""Version of the sample layout in shards. v2 (the issue "Learned planners that drive") adds
map speeds, route flags, the route reference line, Frenet offsets and the lead vehicle; v3
(the issue "Planners decide their own lane changes") builds the route arrays from a
road-level route by default (the dataset's ``route``, sim.routes) and records the lane the
expert chose (meta ``expert_lane``)."""

COMMANDS = ("left", "straight", "right")
"""Navigation commands (the sample's ``command`` is an index into this)."""
EGO_STATE = ("speed", "accel_long", "yaw_rate", "steer")
"""The ``ego_state`` / ``agent_state`` entries, in order."""
ROUTE_FLAGS = ("off_route", "on_route", "lane_change_target")
"""``map_route`` values: a polyline of a lane off the route, of a route lane, or of a
same-direction neighbour of a route lane (where a lane change could go)."""
LEAD_RANGE = 60.0
"""Leads farther than this are not reported (``agent_lead`` invalid) [m]."""

LOG_FIELDS = ("x", "y", "yaw", "vx", "vy", "speed", "accel_long", "accel_lat", "yaw_rate",
              "steer")
"""Columns of an episode log's ``states`` (sim.episode.EpisodeLog; world frame: position
[m], yaw [rad], world velocity vx, vy [m/s], speed [m/s], body-frame accelerations
[m/s^2], yaw rate [rad/s], steering angle [rad]). The samples are built from these rows."""
COL = {name: i for i, name in enumerate(LOG_FIELDS)}
"""Index of each :data:`LOG_FIELDS` column: ``states[..., COL["yaw"]]``."""

DIMS = {
    "A": "agents, the ego first (SampleConfig.max_agents)",
    "H": "history steps, the current one last (SampleConfig.history + 1)",
    "T": "future steps (SampleConfig.future)",
    "M": "map polylines (SampleConfig.max_polylines)",
    "P": "points per map polyline (SampleConfig.points_per_polyline)",
    "R": "points of the route reference line (SampleConfig.route_points)",
    "S": f"ego state entries {EGO_STATE}",
}


@dataclass(frozen=True)
class Field:
    """One array of the sample."""

    shape: tuple[str | int, ...]
    """Dimension names of :data:`DIMS` or fixed sizes."""
    dtype: str
    """numpy dtype name the builder writes."""
    unit: str
    doc: str


SAMPLE = {
    "agent_hist": Field(("A", "H", 7), "float32", "m, -, -, m/s, -",
                        "x, y, cos yaw, sin yaw, vx, vy, valid; zeros where not valid"),
    "agent_size": Field(("A", 2), "float32", "m", "length, width"),
    "agent_class": Field(("A",), "int8", "-", "vehicle class id (sim.vehicle.CLASS_IDS)"),
    "agent_fut": Field(("A", "T", 3), "float32", "m, m, rad", "future x, y, yaw (targets)"),
    "agent_fut_valid": Field(("A", "T"), "bool", "-", "future step is known"),
    "agent_mask": Field(("A",), "bool", "-", "real agent (True) or padding"),
    "agent_frenet": Field(("A", 3), "float32", "m, rad, -",
                          "lateral offset (left +) and heading error (agent - lane) to the "
                          "agent's lane centreline (the ego's: to its route), valid"),
    "agent_lead": Field(("A", 3), "float32", "m, m/s, -",
                        "gap bumper to bumper to the vehicle ahead in the agent's lane (the "
                        "ego's: along its route), its speed minus the agent's, valid"),
    "map_polylines": Field(("M", "P", 4), "float32", "m, m, -, -",
                           "x, y, direction cos, sin, resampled at fixed spacing"),
    "map_type": Field(("M",), "int8", "-", "sim.roads.MapType"),
    "map_mask": Field(("M", "P"), "bool", "-", "real point"),
    "map_speed": Field(("M", "P", 2), "float32", "m/s",
                       "the lane's speed limit, and the curvature-limited speed at the point "
                       "(2 m/s^2 lateral), for centrelines and boundaries alike"),
    "map_route": Field(("M",), "int8", "-", f"index into {ROUTE_FLAGS}"),
    "route_ref": Field(("R", 4), "float32", "m, m, -, -",
                       "the route centreline from the ego's foot point on it, every polyline "
                       "spacing: x, y, direction cos, sin (extended straight past the end)"),
    "route_speed": Field(("R", 2), "float32", "m/s",
                         "speed limit and curvature-limited speed along route_ref"),
    "route_mask": Field(("R",), "bool", "-", "route_ref point lies on the route (not extended)"),
    "ego_state": Field(("S",), "float32", "m/s, m/s^2, rad/s, rad",
                       "speed, longitudinal accel, yaw rate, steering angle of the ego"),
    "command": Field((), "int8", "-", f"navigation command, index into {COMMANDS}"),
    "agent_state": Field(("A", "S"), "float32", "as ego_state",
                         "true states of all agents: privileged, never a model input for "
                         "non-ego agents"),
}
"""The sample arrays (docs/design.md "The sample")."""

META = {
    "scene": Field((), "int32", "-", "scene index in its dataset"),
    "family": Field((), "int8", "-", "scenario family index (sim.scenarios.FAMILY_NAMES)"),
    "agent_label": Field(("A",), "int8", "-", "manoeuvre per agent over the window (-1 pad)"),
    "agent_id": Field(("A",), "int16", "-", "vehicle index in the scene (-1 pad)"),
    "time": Field((), "float32", "s", "sample time in the episode"),
    "seed": Field((), "uint64", "-", "scene seed"),
    "frame": Field((), "int16", "-", "log frame of the sample"),
    "expert_lane": Field((), "int16", "-",
                         "the lane the ego's expert is bound for at the sample time (the lane "
                         "of its lane-level route at the ego's position): the lane choice a "
                         "road-level sample leaves out, kept for the expert_lane ablation"),
    "agent_recovering": Field(("A",), "bool", "-",
                              "the agent's executed commands were disturbed during its history "
                              "(sim.episode.Disturbances) and its future is clean: a recovery "
                              "demonstration"),
}

SAMPLE_KEYS = tuple(SAMPLE)
META_KEYS = tuple(META)


class SchemaError(ValueError):
    """A sample does not follow the schema; the message names the key."""


def validate(sample: dict[str, np.ndarray], keys: tuple[str, ...] = SAMPLE_KEYS,
             batch_dims: int = 0) -> dict[str, int]:
    """Check keys, dtypes, shapes (consistent dimension sizes) and finiteness of a sample
    (``batch_dims`` = 0) or a batch of them; returns the dimension sizes found.

    Raises :class:`SchemaError` naming the first bad key.
    """
    specs = {**SAMPLE, **META}
    missing = [k for k in keys if k not in sample]
    if missing:
        raise SchemaError(f"sample lacks {missing} (format v{FORMAT_VERSION}: {SAMPLE_KEYS})")
    sizes: dict[str, int] = {}
    lead = None
    for k in keys:
        spec = specs[k]
        a = np.asarray(sample[k])
        if a.ndim != batch_dims + len(spec.shape):
            raise SchemaError(f"sample[{k!r}] must have shape {spec.shape} (+{batch_dims} batch "
                              f"axes), got {a.shape}")
        if lead is None:
            lead = a.shape[:batch_dims]
        elif a.shape[:batch_dims] != lead:
            raise SchemaError(f"sample[{k!r}] batch shape {a.shape[:batch_dims]} differs from "
                              f"{lead}")
        for name, n in zip(spec.shape, a.shape[batch_dims:], strict=True):
            if isinstance(name, int):
                if n != name:
                    raise SchemaError(f"sample[{k!r}] must have shape {spec.shape}, got "
                                      f"{a.shape[batch_dims:]}")
            elif sizes.setdefault(name, n) != n:
                raise SchemaError(f"sample[{k!r}] has {name} = {n}, other arrays {sizes[name]}")
        want = np.dtype(spec.dtype)
        if want.kind != a.dtype.kind and not (want.kind in "iu" and a.dtype.kind in "iu"):
            raise SchemaError(f"sample[{k!r}] must be {spec.dtype}, got {a.dtype}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            raise SchemaError(f"sample[{k!r}] has non-finite values")
    if "agent_mask" in keys and not np.asarray(sample["agent_mask"])[..., 0].all():
        raise SchemaError("sample['agent_mask'][..., 0] must be True (agent 0 is the ego)")
    return sizes
