"""World state -> the observation a model sees (docs/design.md, "The sample"), with noise models.

:func:`build_sample` reads a state history at the log rate (10 Hz) and writes one sample in
the ego frame at ``frame``. The dataset builder calls it on logged episodes and the
closed-loop runner on its running history, so training and closed-loop inputs are made by
the same code. Noise (Gaussian, uniform, scale, shear, motion blur, dropped detections,
latency) acts on what the ego perceives of the *other* agents, never on the targets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from sim.geometry import (
    from_frame,
    point_curvature,
    polyline_arclength,
    polyline_project,
    project_gated,
    to_frame,
    wrap_angle,
)
from sim.roads import LaneGraph, MapType, candidate_lanes
from sim.routes import HEADING_GATE, RoadRoute, current_lane, reference_lanes
from sim.schema import COL, COMMANDS, EGO_STATE, LEAD_RANGE, ROUTE_FLAGS  # noqa: F401 (re-exported)
from sim.vehicle import CLASS_IDS, VEHICLE_CLASSES

CURVE_LAT_ACCEL = 2.0
"""Lateral acceleration of the curvature-limited speeds on map points [m/s^2] (the
experts' and the rule planners' comfortable value)."""
LANE_HEADING_GATE = HEADING_GATE
"""A vehicle belongs to a lane (or a route segment) only if their headings differ by less
(the one gate, sim.routes.HEADING_GATE)."""


@dataclass(frozen=True)
class SampleConfig:
    """Padding limits and ranges of a sample."""

    max_agents: int = 16
    """A: agents per sample, the ego included."""
    max_polylines: int = 64
    """M: map polylines per sample."""
    points_per_polyline: int = 11
    """P: points per map polyline."""
    polyline_spacing: float = 1.5
    """Spacing of the map polyline points [m] (a polyline spans (P - 1) * spacing)."""
    agent_radius: float = 60.0
    """Agents farther than this from the ego at the sample time are left out [m]."""
    map_radius: float = 60.0
    """Map polylines with no point this close to the ego are left out [m]."""
    history: int = 4
    """Past steps; H = history + 1 with the current one."""
    future: int = 6
    """T: future steps."""
    step: float = 0.5
    """Trajectory step [s]."""
    route_points: int = 64
    """R: points of the route reference line (``route_ref``), at the polyline spacing."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SampleConfig.{f.name} must be positive, got {v!r}")
        if self.max_agents < 2 or self.points_per_polyline < 2:
            raise ValueError("SampleConfig: max_agents and points_per_polyline must be >= 2")

    @property
    def H(self) -> int:
        return self.history + 1


@dataclass(frozen=True)
class NoiseConfig:
    """Perception noise on the other agents (all zero: clean). Severities in SI units."""

    gaussian: float = 0.0
    """Standard deviation of position noise [m], per axis."""
    heading: float = 0.0
    """Standard deviation of heading noise [rad]."""
    box: float = 0.0
    """Box-size scaling: lengths and widths are reported (1 + box) times their size."""
    ghost: float = 0.0
    """False positives: mean number (Poisson) of ghost detections added to a sample where
    slots are free, parked car-sized boxes at uniform positions within GHOST_RADIUS [m] of
    the ego (at least GHOST_CLEARANCE away), uniform headings, no future."""
    uniform: float = 0.0
    """Half width of uniform position noise [m]."""
    scale: float = 0.0
    """Relative scale error of positions and velocities in the ego frame."""
    shear: float = 0.0
    """Shear x += shear * y of positions in the ego frame."""
    blur: float = 0.0
    """Motion blur: weight of the previous observation mixed into each history step [0, 1)."""
    drop: float = 0.0
    """Probability that a detection (one agent at one history step) is missing."""
    latency: int = 0
    """Observations of the other agents are this many log frames old."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseConfig.{f.name} must be >= 0, got {v!r}")
        if self.blur >= 1.0 or self.drop > 1.0:
            raise ValueError("NoiseConfig: blur must be < 1 and drop <= 1")

    @property
    def clean(self) -> bool:
        return all(getattr(self, f.name) == 0 for f in fields(self))


# --- the map ---------------------------------------------------------------------------------


GHOST_RADIUS = 30.0
"""Ghost detections (NoiseConfig.ghost) lie within this distance of the ego [m] ..."""
GHOST_CLEARANCE = 4.0
"""... and at least this far from it [m]."""


def _ghosts(k: int, H: int, rng: np.random.Generator):
    """k ghost detections in the ego frame: positions (k, H, 2), yaws (k, H), velocities
    (k, H, 2), uniform in area over the annulus, still for the whole history."""
    r = np.sqrt(rng.uniform(GHOST_CLEARANCE**2, GHOST_RADIUS**2, k))
    bearing = rng.uniform(-math.pi, math.pi, k)
    yaw = rng.uniform(-math.pi, math.pi, k)
    pos = np.stack([r * np.cos(bearing), r * np.sin(bearing)], -1)
    return (np.repeat(pos[:, None], H, 1), np.repeat(yaw[:, None], H, 1),
            np.zeros((k, H, 2)))


@dataclass
class MapPieces:
    """A map's polylines cut into pieces of P points (world frame)."""

    points: np.ndarray  # (Q, P, 2)
    mask: np.ndarray  # (Q, P)
    types: np.ndarray  # (Q,)
    lanes: np.ndarray  # (Q,) the lane each piece belongs to
    speed: np.ndarray  # (Q, P, 2) the lane's speed limit, curvature-limited speed [m/s]


def curvature_speed(points: np.ndarray, limit: np.ndarray | float) -> np.ndarray:
    """(n,) speed at which each point of a polyline (n, 2) is driven at CURVE_LAT_ACCEL of
    lateral acceleration (three-point curvature; end points take their neighbour's), capped
    at ``limit``."""
    kappa = point_curvature(points)
    v = np.sqrt(CURVE_LAT_ACCEL / np.maximum(kappa, 1e-9))
    return np.minimum(v, limit)


def map_pieces(graph: LaneGraph, cfg: SampleConfig) -> MapPieces:
    """Centerlines and marked boundaries of ``graph`` resampled at the polyline spacing and cut
    into pieces of P points (cached on the graph per spacing and P)."""
    key = (cfg.points_per_polyline, cfg.polyline_spacing)
    cache = getattr(graph, "_pieces", None)
    if cache is None:
        cache = graph._pieces = {}  # type: ignore[attr-defined]
    if key in cache:
        return cache[key]
    P, sp = cfg.points_per_polyline, cfg.polyline_spacing
    pts, masks, types, lanes, speeds = [], [], [], [], []
    for line, kind, lane in graph.lane_polylines():
        s = polyline_arclength(line)
        n = max(int(math.ceil(s[-1] / sp)), 1)
        t = np.linspace(0.0, s[-1], n + 1)
        res = np.stack([np.interp(t, s, line[:, 0]), np.interp(t, s, line[:, 1])], 1)
        limit = graph.lanes[lane].speed_limit
        spd = np.stack([np.full(len(res), limit), curvature_speed(res, limit)], 1)
        for k in range(0, len(res) - 1, P - 1):
            piece = res[k:k + P]
            m = np.zeros(P, dtype=bool)
            m[:len(piece)] = True
            full = np.zeros((P, 2))
            full[:len(piece)] = piece
            full[len(piece):] = piece[-1]
            v = np.zeros((P, 2))
            v[:len(piece)] = spd[k:k + P]
            pts.append(full)
            masks.append(m)
            types.append(int(kind))
            lanes.append(lane)
            speeds.append(v)
    out = MapPieces(np.array(pts), np.array(masks), np.array(types, dtype=np.int8),
                    np.array(lanes), np.array(speeds))
    cache[key] = out
    return out


@dataclass
class RouteLine:
    """A route's centreline (world frame) with its arclength, segment headings and the
    speed limit of the lane each vertex belongs to."""

    xy: np.ndarray  # (V, 2)
    s: np.ndarray  # (V,)
    heading: np.ndarray  # (V - 1,) segment headings
    limit: np.ndarray  # (V,)
    lanes: frozenset[int]
    neighbours: frozenset[int]
    """Same-direction neighbours of route lanes (and their successors) not on the route."""


def route_line(graph: LaneGraph, route: list[int] | tuple[int, ...]) -> RouteLine:
    """The :class:`RouteLine` of a lane sequence (cached on the graph per route)."""
    key = tuple(int(k) for k in route)
    if not key:
        raise ValueError("route_line: a route needs at least one lane")
    cache = getattr(graph, "_routes", None)
    if cache is None:
        cache = graph._routes = {}  # type: ignore[attr-defined]
    if key in cache:
        return cache[key]
    xy = route_polyline(graph, list(key))
    limit = np.concatenate([np.full(len(graph.lanes[k].centerline) - (i > 0),
                                    graph.lanes[k].speed_limit) for i, k in enumerate(key)])
    # Coincident vertices where lanes join would give zero-length segments: drop them.
    keep = np.r_[True, np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6]
    xy, limit = xy[keep], limit[keep]
    seg = np.diff(xy, axis=0)
    nb = set(candidate_lanes(graph, list(key))) - set(key)
    out = RouteLine(xy, polyline_arclength(xy), np.arctan2(seg[:, 1], seg[:, 0]), limit,
                    frozenset(key), frozenset(nb))
    cache[key] = out
    return out


# --- navigation command ------------------------------------------------------------------------


def navigation_command(route_xy: np.ndarray, xy: np.ndarray, yaw: float,
                       ahead: float = 40.0) -> int:
    """left / straight / right (index into :data:`COMMANDS`) from the route ahead: the
    heading of the route ``ahead`` metres on, relative to the vehicle's heading."""
    d2 = np.sum((route_xy - xy) ** 2, axis=1)
    k = int(np.argmin(d2))
    s = polyline_arclength(route_xy[k:])
    j = k + int(np.searchsorted(s, ahead))
    j = min(j, len(route_xy) - 1)
    if j - k < 2:
        return COMMANDS.index("straight")
    seg = route_xy[j] - route_xy[j - 1]
    dh = float(wrap_angle(math.atan2(seg[1], seg[0]) - yaw))
    if dh > math.radians(30):
        return COMMANDS.index("left")
    if dh < -math.radians(30):
        return COMMANDS.index("right")
    return COMMANDS.index("straight")


def route_polyline(graph: LaneGraph, route: list[int]) -> np.ndarray:
    """(P, 2) the centerlines of a lane sequence joined."""
    return np.concatenate([graph.lanes[k].centerline if i == 0 else graph.lanes[k].centerline[1:]
                           for i, k in enumerate(route)])


# --- the sample ----------------------------------------------------------------------------


@dataclass
class History:
    """States of N vehicles at the log rate; a logged episode or a closed loop's running
    buffer. states: (F, N, C) with the columns of sim.schema.LOG_FIELDS; valid: (F, N)."""

    states: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    cls: np.ndarray
    dt: float

    def upto(self, frame: int) -> History:
        """The frames up to ``frame`` (views, no copy): a running buffer's later rows are not
        yet driven, so a sample built from this has no future (agent_fut_valid all False)."""
        return History(self.states[:frame + 1], self.valid[:frame + 1], self.size, self.cls,
                       self.dt)



def build_sample(hist: History, frame: int, ego: int, graph: LaneGraph, cfg: SampleConfig,
                 route: list[int] | RoadRoute | None = None,
                 noise: NoiseConfig | None = None, rng: np.random.Generator | None = None
                 ) -> dict[str, np.ndarray]:
    """One sample (sim.schema) in the ego frame at ``frame``; futures are filled where the
    history has them (a logged episode) and marked invalid where not (closed loop).

    ``route``: the ego's route at this instant; it gives the navigation command, the route
    flags, the reference line and the ego's route-relative offsets and lead. A
    :class:`~sim.routes.RoadRoute` (road level) flags every lane of its roadblocks "on
    route" and takes the reference line along the lane the ego is in now, continued along
    the roadblocks (sim.routes.reference_lanes): nothing in the sample tells which lane an
    expert would pick. A lane sequence (lane level) flags its lanes "on route", their
    neighbours "lane_change_target", and is the reference line itself. Without a route the
    command is "straight" and the route arrays are empty. Lane-relative quantities of the
    other agents are read from their *perceived* poses (noise included).
    """
    F, N = hist.valid.shape
    every = int(round(cfg.step / hist.dt))
    if abs(every * hist.dt - cfg.step) > 1e-9:
        raise ValueError(f"SampleConfig.step ({cfg.step}) must be a multiple of the log step "
                         f"({hist.dt})")
    if not (0 <= frame < F) or not hist.valid[frame, ego]:
        raise ValueError(f"build_sample: frame {frame} / ego {ego} not valid in the history")
    A, H, T = cfg.max_agents, cfg.H, cfg.future
    st = hist.states
    origin, yaw0 = st[frame, ego, :2], float(st[frame, ego, COL["yaw"]])

    # Agents: the ego, then the others by distance at the sample time.
    dist = np.linalg.norm(st[frame, :, :2] - origin, axis=1)
    others = np.flatnonzero(hist.valid[frame] & (dist <= cfg.agent_radius)
                            & (np.arange(N) != ego))
    others = others[np.argsort(dist[others], kind="stable")][:A - 1]
    ids = np.concatenate([[ego], others]).astype(int)
    n = len(ids)

    lag = np.zeros(n, dtype=int)
    if noise is not None and noise.latency:
        lag[1:] = noise.latency
    hf = frame - every * np.arange(H - 1, -1, -1)  # (H,) past ... current
    frames_h = hf[None, :] - lag[:, None]  # (n, H)
    ok_h = frames_h >= 0
    fh = np.clip(frames_h, 0, F - 1)
    sh = st[fh, ids[:, None]]  # (n, H, C)
    ok_h &= hist.valid[fh, ids[:, None]]
    ff = frame + every * np.arange(1, T + 1)
    ok_f = (ff < F)[None, :] & hist.valid[np.clip(ff, 0, F - 1)][:, ids].T
    sf = st[np.clip(ff, 0, F - 1)][:, ids].transpose(1, 0, 2)  # (n, T, C)

    pos_h = to_frame(sh[..., :2], origin, yaw0)
    yaw_h = wrap_angle(sh[..., COL["yaw"]] - yaw0)
    c, s = math.cos(yaw0), math.sin(yaw0)
    vx, vy = sh[..., COL["vx"]], sh[..., COL["vy"]]
    vel_h = np.stack([c * vx + s * vy, -s * vx + c * vy], -1)
    size, cls = hist.size[ids], hist.cls[ids]
    if noise is not None and not noise.clean:
        rng = rng if rng is not None else np.random.default_rng(0)
        pos_h, yaw_h, vel_h, ok_h = _perturb(pos_h, yaw_h, vel_h, ok_h, noise, rng)
        k = min(int(rng.poisson(noise.ghost)), A - n) if noise.ghost else 0
        if k:  # ghosts: rows without an id, a state or a future
            gp, gy, gv = _ghosts(k, H, rng)
            pos_h, yaw_h, vel_h = (np.concatenate(x) for x in ((pos_h, gp), (yaw_h, gy),
                                                                (vel_h, gv)))
            ok_h = np.concatenate([ok_h, np.ones((k, H), bool)])
            ok_f = np.concatenate([ok_f, np.zeros((k, T), bool)])
            sf = np.concatenate([sf, np.zeros((k, T, sf.shape[-1]))])
            car = VEHICLE_CLASSES["car"]
            size = np.concatenate([size, np.tile([car.length, car.width], (k, 1))])
            cls = np.concatenate([cls, np.full(k, CLASS_IDS["car"])])
            ids = np.concatenate([ids, np.full(k, -1)])
            n += k

    out = {
        "agent_hist": np.zeros((A, H, 7), np.float32),
        "agent_size": np.zeros((A, 2), np.float32),
        "agent_class": np.zeros(A, np.int8),
        "agent_fut": np.zeros((A, T, 3), np.float32),
        "agent_fut_valid": np.zeros((A, T), bool),
        "agent_mask": np.zeros(A, bool),
        "agent_state": np.zeros((A, len(EGO_STATE)), np.float32),
        "agent_id": np.full(A, -1, np.int16),
    }
    ah = np.concatenate([pos_h, np.cos(yaw_h)[..., None], np.sin(yaw_h)[..., None], vel_h,
                         ok_h[..., None].astype(float)], -1)
    out["agent_hist"][:n] = np.where(ok_h[..., None], ah, 0.0)
    out["agent_size"][:n] = size
    if noise is not None and noise.box:
        out["agent_size"][1:n] *= 1.0 + noise.box  # the others' boxes, as perceived
    out["agent_class"][:n] = cls
    fut = np.concatenate([to_frame(sf[..., :2], origin, yaw0),
                          wrap_angle(sf[..., COL["yaw"]] - yaw0)[..., None]], -1)
    out["agent_fut"][:n] = np.where(ok_f[..., None], fut, 0.0)
    out["agent_fut_valid"][:n] = ok_f
    out["agent_mask"][:n] = True
    now = st[frame, ids[ids >= 0]]  # ghosts (id -1, the last rows) have no state
    out["agent_state"][:len(now)] = now[:, [COL[k] for k in EGO_STATE]]
    out["agent_id"][:n] = ids
    out["ego_state"] = out["agent_state"][0].copy()

    # Map polylines near the ego.
    pieces = map_pieces(graph, cfg)
    d = np.linalg.norm(pieces.points - origin, axis=2)
    dmin = np.where(pieces.mask, d, np.inf).min(axis=1)
    sel = np.flatnonzero(dmin <= cfg.map_radius)
    sel = sel[np.argsort(dmin[sel], kind="stable")][:cfg.max_polylines]
    M, P = cfg.max_polylines, cfg.points_per_polyline
    mp = np.zeros((M, P, 4), np.float32)
    local = to_frame(pieces.points[sel], origin, yaw0)  # (m, P, 2)
    seg = np.diff(local, axis=1)
    seg = np.concatenate([seg, seg[:, -1:]], axis=1)
    # Padded points repeat the last one (zero segments): they get the last real direction.
    norm = np.linalg.norm(seg, axis=2, keepdims=True)
    direction = seg / np.maximum(norm, 1e-9)
    mask = pieces.mask[sel]
    for k in range(1, P):  # carry the last real direction forward
        bad = norm[:, k, 0] < 1e-9
        direction[bad, k] = direction[bad, k - 1]
    mp[:len(sel), :, :2] = local
    mp[:len(sel), :, 2:] = direction
    out["map_polylines"] = np.where(np.concatenate([mask, np.zeros((M - len(sel), P), bool)]
                                                   )[..., None], mp, 0.0).astype(np.float32)
    out["map_type"] = np.full(M, int(MapType.NONE), np.int8)
    out["map_type"][:len(sel)] = pieces.types[sel]
    out["map_mask"] = np.zeros((M, P), bool)
    out["map_mask"][:len(sel)] = mask
    out["map_speed"] = np.zeros((M, P, 2), np.float32)
    out["map_speed"][:len(sel)] = np.where(mask[..., None], pieces.speed[sel], 0.0)
    out["map_route"] = np.zeros(M, np.int8)
    rl, on_route, targets = None, frozenset(), frozenset()
    if isinstance(route, RoadRoute):
        lane = current_lane(graph, route.lanes, origin, yaw0)
        rl, on_route = route_line(graph, reference_lanes(graph, route, lane)), route.lanes
    elif route is not None:
        rl = route_line(graph, route)
        on_route, targets = rl.lanes, rl.neighbours
    if rl is not None:
        lanes_sel = pieces.lanes[sel]
        flag = np.where(np.isin(lanes_sel, list(on_route)), ROUTE_FLAGS.index("on_route"),
                        np.where(np.isin(lanes_sel, list(targets)),
                                 ROUTE_FLAGS.index("lane_change_target"), 0))
        out["map_route"][:len(sel)] = flag

    # Lane-relative quantities from what the ego perceives now (the current history step).
    seen = ok_h[:, -1]
    cur_xy = from_frame(pos_h[:, -1], origin, yaw0)
    cur_yaw = wrap_angle(yaw_h[:, -1] + yaw0)
    cur_v = np.linalg.norm(vel_h[:, -1], axis=1)
    frenet, lead = _lane_relative(graph, cur_xy, cur_yaw, cur_v, seen, size)
    if rl is not None:
        _route_relative(rl, cur_xy, cur_yaw, cur_v, seen, size, frenet, lead, out,
                        origin, yaw0, cfg)
    else:
        out["route_ref"] = np.zeros((cfg.route_points, 4), np.float32)
        out["route_speed"] = np.zeros((cfg.route_points, 2), np.float32)
        out["route_mask"] = np.zeros(cfg.route_points, bool)
    out["agent_frenet"] = np.zeros((A, 3), np.float32)
    out["agent_frenet"][:n] = frenet
    out["agent_lead"] = np.zeros((A, 3), np.float32)
    out["agent_lead"][:n] = lead
    cmd = COMMANDS.index("straight") if rl is None else navigation_command(rl.xy, origin, yaw0)
    out["command"] = np.array(cmd, np.int8)
    return out


def _successors(graph: LaneGraph) -> np.ndarray:
    """(L, L) bool: lane j is a successor of lane i (cached on the graph)."""
    adj = getattr(graph, "_successor_matrix", None)
    if adj is None:
        adj = np.zeros((len(graph.lanes), len(graph.lanes)), bool)
        for lane in graph.lanes:
            adj[lane.id, list(lane.successors)] = True
        graph._successor_matrix = adj  # type: ignore[attr-defined]
    return adj


def _lane_relative(graph: LaneGraph, xy: np.ndarray, yaw: np.ndarray, speed: np.ndarray,
                   seen: np.ndarray, size: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frenet offset / heading error to each agent's lane and the lead in its lane (or on a
    successor lane): (n, 3) each, rows of unseen agents invalid."""
    lane, s, d = graph.project(xy, yaw, max_heading_error=LANE_HEADING_GATE)
    lid = np.maximum(lane, 0)
    width = np.array([graph.lanes[k].width for k in lid])
    length = np.array([graph.lanes[k].length for k in lid])
    head = np.array([graph.lanes[k].heading_at(np.clip(sk, 0.0, graph.lanes[k].length))
                     for k, sk in zip(lid, s, strict=True)]).reshape(-1)
    on = seen & (lane >= 0) & (np.abs(d) <= width) & (s >= -1.0) & (s <= length + 1.0)
    herr = wrap_angle(yaw - head)
    frenet = np.stack([np.where(on, d, 0.0), np.where(on, herr, 0.0), on.astype(float)], 1)
    same = lid[:, None] == lid[None]
    succ = _successors(graph)[lid[:, None], lid[None]]
    ahead = np.where(same & (s[None] > s[:, None]), s[None] - s[:, None],
                     np.where(succ, length[:, None] - s[:, None] + s[None], np.inf))
    both = on[:, None] & on[None] & ~np.eye(len(xy), dtype=bool)
    gap = np.where(both, ahead - (size[:, None, 0] + size[None, :, 0]) / 2, np.inf)
    j = np.argmin(gap, axis=1)
    g = gap[np.arange(len(gap)), j]
    ok = g < LEAD_RANGE
    lead = np.stack([np.where(ok, np.maximum(g, 0.0), 0.0), np.where(ok, speed[j] - speed, 0.0),
                     ok.astype(float)], 1)
    return frenet, lead


def _route_relative(rl: RouteLine, xy, yaw, speed, seen, size, frenet, lead, out, origin,
                    yaw0, cfg: SampleConfig) -> None:
    """The ego's rows of ``frenet`` / ``lead`` from its route (in place), and the route
    reference line (``route_ref``, ``route_speed``, ``route_mask``) into ``out``."""
    s, d, herr, ok = project_gated(rl.xy, rl.s, rl.heading, xy, yaw)
    if ok[0]:
        frenet[0] = (d[0], herr[0], 1.0)
        s0 = float(s[0])
    else:  # the ego faces against its whole route: no route-relative offsets
        frenet[0] = 0.0
        s0 = float(polyline_project(rl.xy, xy[:1], rl.s)[0][0])
    cand = seen & ok & (np.abs(d) < 2.0) & (s > s0)
    cand[0] = False
    gap = np.where(cand, s - s0 - (size[0, 0] + size[:, 0]) / 2, np.inf)
    j = int(np.argmin(gap))
    lead[0] = ((max(gap[j], 0.0), speed[j] - speed[0], 1.0) if ok[0] and gap[j] < LEAD_RANGE
               else 0.0)
    # Reference line: every spacing from the ego's foot point; straight on past the end.
    R, sp = cfg.route_points, cfg.polyline_spacing
    st = s0 + sp * np.arange(R)
    end = rl.s[-1]
    inside = st <= end + 1e-9
    k = np.clip(np.searchsorted(rl.s, st, side="right") - 1, 0, len(rl.heading) - 1)
    hd = rl.heading[k]
    pts = np.stack([np.interp(st, rl.s, rl.xy[:, 0]), np.interp(st, rl.s, rl.xy[:, 1])], 1)
    extra = np.maximum(st - end, 0.0)
    pts = pts + extra[:, None] * np.stack([np.cos(hd), np.sin(hd)], 1)
    limit = rl.limit[np.clip(np.searchsorted(rl.s, st, side="right") - 1, 0, len(rl.s) - 1)]
    local = to_frame(pts, origin, yaw0)
    rel = hd - yaw0
    out["route_ref"] = np.concatenate([local, np.cos(rel)[:, None], np.sin(rel)[:, None]],
                                      1).astype(np.float32)
    out["route_speed"] = np.stack([limit, curvature_speed(pts, limit)], 1).astype(np.float32)
    out["route_mask"] = inside


def _perturb(pos, yaw, vel, ok, noise: NoiseConfig, rng: np.random.Generator):
    """Apply perception noise to the other agents (row 0, the ego, is left alone)."""
    pos, yaw, vel, ok = pos.copy(), yaw.copy(), vel.copy(), ok.copy()
    o = slice(1, None)
    shape = pos[o].shape
    if noise.gaussian:
        pos[o] += rng.normal(0.0, noise.gaussian, shape)
    if noise.heading:
        yaw[o] += rng.normal(0.0, noise.heading, yaw[o].shape)
    if noise.uniform:
        pos[o] += rng.uniform(-noise.uniform, noise.uniform, shape)
    if noise.scale:
        pos[o] *= 1.0 + noise.scale
        vel[o] *= 1.0 + noise.scale
    if noise.shear:
        pos[o, :, 0] += noise.shear * pos[o, :, 1]
    if noise.blur:
        for k in range(1, pos.shape[1]):
            pos[o, k] = (1 - noise.blur) * pos[o, k] + noise.blur * pos[o, k - 1]
            vel[o, k] = (1 - noise.blur) * vel[o, k] + noise.blur * vel[o, k - 1]
    if noise.drop:
        ok[o] &= rng.uniform(size=ok[o].shape) >= noise.drop
    return pos, wrap_angle(yaw), vel, ok
