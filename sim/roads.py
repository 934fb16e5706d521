"""Procedural road maps and their lane graph (right-hand traffic).

A map is a :class:`LaneGraph`: lanes with centerline polylines at a fixed spacing, boundaries
with their marking types, width, speed limit, successors, predecessors and left/right
neighbours, plus the drivable area (the union of the lane surfaces and junction areas,
rasterised for fast look-ups). Families are registered in :data:`MAP_FAMILIES`; each is one
function from a :class:`MapConfig` to a graph.

Frenet coordinates of a lane: ``s`` along the centerline from its start, ``d`` to the left.
Between two vertices the centerline is linear and the normal is interpolated linearly
between the vertex normals, so :meth:`Lane.to_xy` and :meth:`Lane.project` are exact inverses.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass, field, fields
from enum import IntEnum
from typing import Callable

import numpy as np
from matplotlib.path import Path as MplPath

from sim.geometry import point_curvature, polyline_arclength, resample_polyline


class MapType(IntEnum):
    """Type of a map polyline (the sample's ``map_type``) and of a lane boundary."""

    CENTERLINE = 0
    DASHED = 1
    SOLID = 2
    EDGE = 3
    NONE = 4
    """A boundary with no marking (inside junctions and merge tapers)."""


PROJECT_WINDOW = 4
"""Segments either side of the nearest vertex that :meth:`Lane.project` solves for."""


@dataclass(eq=False)
class Lane:
    """One lane. Arrays are read-only after construction.

    Attributes:
        id: index of the lane in its graph.
        centerline: (P, 2) points [m], uniformly spaced along the arclength.
        width: lane width [m]; speed_limit: [m/s].
        left_type, right_type: marking of the left and right boundary.
        successors, predecessors: lane ids.
        left, right: id of the same-direction neighbour lane, or -1.
        kind: "road", "connector" (inside a junction or merge), "ring" or "ramp".
        turn: the movement of a connector: "straight", "left", "right", "uturn"; else "".
        arm: for roads of intersections and roundabouts, the arm index; else -1.
    """

    id: int
    centerline: np.ndarray
    width: float
    speed_limit: float
    left_type: MapType
    right_type: MapType
    kind: str = "road"
    turn: str = ""
    arm: int = -1
    successors: tuple[int, ...] = ()
    predecessors: tuple[int, ...] = ()
    left: int = -1
    right: int = -1
    s: np.ndarray = field(init=False, repr=False)
    normals: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        c = np.asarray(self.centerline, dtype=float)
        if c.ndim != 2 or c.shape[1] != 2 or len(c) < 2:
            raise ValueError(f"Lane {self.id}: centerline must be (P >= 2, 2), got {c.shape}")
        self.centerline = c
        self.s = polyline_arclength(c)
        seg = np.diff(c, axis=0)
        seg /= np.linalg.norm(seg, axis=1, keepdims=True)
        tang = np.concatenate([seg[:1], seg[:-1] + seg[1:], seg[-1:]], axis=0)
        tang /= np.linalg.norm(tang, axis=1, keepdims=True)
        self.normals = np.stack([-tang[:, 1], tang[:, 0]], axis=1)  # vertex left normals
        for a in (self.centerline, self.s, self.normals):
            a.flags.writeable = False

    @property
    def length(self) -> float:
        return float(self.s[-1])

    @property
    def box(self) -> np.ndarray:
        """(2, 2) min and max corner of the lane strip's bounding box."""
        if not hasattr(self, "_box"):
            c = self.centerline
            self._box = np.array([c.min(0) - self.width, c.max(0) + self.width])
        return self._box

    @property
    def headings(self) -> np.ndarray:
        """(P,) heading of the vertex tangents [rad]."""
        return np.arctan2(self.normals[:, 0] * -1.0, self.normals[:, 1])

    def boundary(self, side: int) -> np.ndarray:
        """(P, 2) left (side=+1) or right (side=-1) boundary polyline."""
        return self.to_xy(self.s, np.full(len(self.s), side * self.width / 2))

    def heading_at(self, s: np.ndarray) -> np.ndarray:
        """Heading [rad] of the centerline at arclength s (segment direction)."""
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        d = self.centerline[i + 1] - self.centerline[i]
        return np.arctan2(d[..., 1], d[..., 0])

    def to_xy(self, s: np.ndarray, d: np.ndarray | float = 0.0) -> np.ndarray:
        """World points (..., 2) of Frenet coordinates; s beyond the ends extrapolates."""
        s = np.asarray(s, dtype=float)
        d = np.broadcast_to(np.asarray(d, dtype=float), s.shape)
        i = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.s) - 2)
        seg_len = self.s[i + 1] - self.s[i]
        t = (s - self.s[i]) / seg_len
        # Normals are interpolated only inside the polyline; outside it the end normal holds.
        tn = np.clip(t, 0.0, 1.0)[..., None]
        c = self.centerline[i] + t[..., None] * (self.centerline[i + 1] - self.centerline[i])
        n = self.normals[i] + tn * (self.normals[i + 1] - self.normals[i])
        return c + d[..., None] * n

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Frenet (s, d) of world points (..., 2): the inverse of :meth:`to_xy`.

        Among the segments whose span contains the point, the one with the smallest |d| wins;
        a point before the start or after the end is extrapolated along the end tangent.
        """
        pts = np.asarray(points, dtype=float)
        flat = pts.reshape(-1, 2)
        c0, a = self.centerline[:-1], np.diff(self.centerline, axis=0)  # (S, 2)
        n0, b = self.normals[:-1], np.diff(self.normals, axis=0)
        S = len(a)
        if S > 4 * PROJECT_WINDOW:
            # Only the segments around each point's nearest vertex can hold its foot point
            # (the lanes bend far less than their spacing); the rest are not solved for.
            k = self._tree().query(flat)[1]
            seg = np.clip(k[:, None] + np.arange(-PROJECT_WINDOW, PROJECT_WINDOW)[None], 0, S - 1)
        else:
            seg = np.broadcast_to(np.arange(S)[None], (len(flat), S))
        best_s, best_d = self._solve_spans(flat, seg, c0[seg], a[seg], n0[seg], b[seg])
        # Points outside every segment's span: extrapolate from the nearer end.
        miss = ~np.isfinite(best_d)
        if np.any(miss):
            for end, seg_i, s_end in ((0, 0, 0.0), (-1, -1, self.length)):
                direction = a[seg_i] / np.linalg.norm(a[seg_i])
                rel = flat[miss] - self.centerline[end]
                along = rel @ direction
                side = rel @ self.normals[end]
                use = (along <= 0) if end == 0 else (along > 0)
                idx = np.flatnonzero(miss)[use]
                best_s[idx] = s_end + along[use]
                best_d[idx] = side[use]
            rest = ~np.isfinite(best_d)
            if np.any(rest):  # inside the wedge of a sharp vertex: nearest vertex
                dist = np.linalg.norm(flat[rest][:, None] - self.centerline[None], axis=2)
                k = np.argmin(dist, axis=1)
                best_s[rest] = self.s[k]
                best_d[rest] = np.einsum("nk,nk->n", flat[rest] - self.centerline[k],
                                         self.normals[k])
        return best_s.reshape(pts.shape[:-1]), best_d.reshape(pts.shape[:-1])

    def _tree(self):
        """A k-d tree of the centerline vertices (built on first use)."""
        tree = self.__dict__.get("_kdtree")
        if tree is None:
            from scipy.spatial import cKDTree

            tree = self.__dict__["_kdtree"] = cKDTree(self.centerline)
        return tree

    def _solve_spans(self, flat: np.ndarray, seg: np.ndarray, c0: np.ndarray, a: np.ndarray,
                     n0: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, d) of points (N, 2) on the candidate segments seg (N, W) whose span holds
        them, the smallest |d| winning; d is inf where none does."""
        q = flat[:, None, :] - c0  # (N, W, 2)
        cross = lambda u, v: u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]  # noqa: E731
        # q = t a + d (n0 + t b)  =>  (a x b) t^2 + (a x n0 - q x b) t - q x n0 = 0
        A = cross(a, b)
        B = cross(a, n0) - cross(q, b)
        C = -cross(q, n0)
        lin = np.abs(A) < 1e-12
        disc = np.maximum(B * B - 4 * A * C, 0.0)
        sq = np.sqrt(disc)
        # Numerically stable roots of the quadratic; the linear case where A ~ 0.
        qq = -0.5 * (B + np.copysign(sq, B))
        with np.errstate(divide="ignore", invalid="ignore"):
            r1 = np.where(lin, -C / B, qq / np.where(lin, 1.0, A))
            r2 = np.where(lin, np.inf, C / qq)
        best_d = np.full(flat.shape[0], np.inf)
        best_s = np.zeros(flat.shape[0])
        rows = np.arange(len(flat))
        ds = np.diff(self.s)
        tol = 1e-9
        for t in (r1, r2):
            valid = np.isfinite(t) & (t >= -tol) & (t <= 1 + tol)
            tt = np.where(valid, np.clip(t, 0.0, 1.0), 0.0)
            m = n0 + tt[..., None] * b
            dd = np.einsum("nsk,nsk->ns", q - tt[..., None] * a, m) / np.einsum(
                "nsk,nsk->ns", m, m)
            dd = np.where(valid, dd, np.inf)
            j = np.argmin(np.abs(dd), axis=1)
            dj = dd[rows, j]
            better = np.abs(dj) < np.abs(best_d)
            best_d = np.where(better, dj, best_d)
            sj = seg[rows, j]
            best_s = np.where(better, self.s[sj] + tt[rows, j] * ds[sj], best_s)
        return best_s, best_d


@dataclass(frozen=True)
class MapConfig:
    """Parameters of a procedural map; each family reads the fields it needs."""

    family: str = "straight"
    """One of :data:`MAP_FAMILIES`."""
    lanes_per_direction: int = 2
    """Lanes in each direction of a road (roundabout arms and ramps always have one)."""
    lane_width: float = 3.5
    """Lane width [m]."""
    length: float = 200.0
    """Road length [m] (arm length for intersections and roundabouts)."""
    radius: float = 60.0
    """Curve radius of the road centre [m] (curve)."""
    angle: float = math.pi / 2
    """Curve angle [rad] (curve): positive turns left."""
    speed_limit: float = 15.0
    """Speed limit of the roads [m/s]; connectors get a lower one from their curvature."""
    ring_radius: float = 20.0
    """Radius of the roundabout ring lane's centre [m]."""
    uturn_radius: float = 8.0
    """Radius of the U-turn bulb's arcs [m]."""
    spacing: float = 0.5
    """Centerline point spacing [m]."""
    raster_resolution: float = 0.1
    """Cell size of the drivable-area raster [m]."""

    def __post_init__(self) -> None:
        if self.family not in MAP_FAMILIES:
            raise ValueError(f"MapConfig.family: unknown map family {self.family!r}; "
                             f"known: {sorted(MAP_FAMILIES)}")
        checks = {
            "lanes_per_direction": 1 <= self.lanes_per_direction <= 4,
            "lane_width": 2.5 <= self.lane_width <= 5.0,
            "length": 40.0 <= self.length <= 2000.0,
            "radius": 10.0 <= self.radius <= 1000.0,
            "angle": 0.0 < abs(self.angle) <= math.pi,
            "speed_limit": 1.0 <= self.speed_limit <= 40.0,
            "ring_radius": 10.0 <= self.ring_radius <= 200.0,
            "uturn_radius": 4.0 <= self.uturn_radius <= 30.0,
            "spacing": 0.05 <= self.spacing <= 2.0,
            "raster_resolution": 0.02 <= self.raster_resolution <= 1.0,
        }
        for f in fields(self):
            if f.name in checks and not checks[f.name]:
                raise ValueError(f"MapConfig.{f.name} out of range: {getattr(self, f.name)!r}")
        if self.family == "curve" and self.radius <= self.lanes_per_direction * self.lane_width:
            raise ValueError("MapConfig.radius must exceed the road's half width for a curve")


class LaneGraph:
    """Lanes of one map with their connectivity, drivable area, routes and projections."""

    def __init__(self, lanes: list[Lane], config: MapConfig,
                 areas: list[np.ndarray] | None = None) -> None:
        self.lanes = lanes
        self.config = config
        self.family = config.family
        self.areas = [np.asarray(a, dtype=float) for a in (areas or [])]
        preds: dict[int, list[int]] = {lane.id: [] for lane in lanes}
        for lane in lanes:
            for s in lane.successors:
                preds[s].append(lane.id)
        for lane in lanes:
            lane.predecessors = tuple(sorted(preds[lane.id]))
        pts = np.concatenate([np.concatenate([ln.boundary(1), ln.boundary(-1)]) for ln in lanes]
                             + self.areas)
        margin = 5.0
        self.bounds = np.array([pts.min(0) - margin, pts.max(0) + margin])  # (2, 2) min, max
        self._raster = self._rasterise(config.raster_resolution)
        self.derived: dict[tuple, object] = {}
        """Tables computed once from this graph by other modules, keyed by (name, params):
        the right-of-way conflict table (sim.experts.conflict_table). The graph never
        changes after construction, so they never go stale."""

    def __len__(self) -> int:
        return len(self.lanes)

    # --- drivable area -------------------------------------------------------------------
    def _rasterise(self, res: float) -> np.ndarray:
        lo, hi = self.bounds
        shape = np.ceil((hi - lo) / res).astype(int)
        grid = np.zeros((shape[0], shape[1]), dtype=bool)
        polys = []
        # Lane strips in short pieces, so each bounding box stays small. Each strip is 1 mm
        # larger on every side: neighbouring and successive strips then overlap instead of
        # sharing an edge, on which contains_points may count a cell centre for neither (a
        # seam of "off-road" cells along lane boundaries and joins).
        eps = 1e-3
        for ln in self.lanes:
            s = ln.s.copy()
            s[0], s[-1] = -eps, ln.length + eps
            left, right = ln.to_xy(s, ln.width / 2 + eps), ln.to_xy(s, -ln.width / 2 - eps)
            for i in range(0, len(left) - 1, 16):
                j = min(i + 16, len(left) - 1) + 1
                polys.append(np.concatenate([left[i:j], right[i:j][::-1]]))
        for poly in polys + self.areas:
            i0 = np.clip(np.floor((poly.min(0) - lo) / res).astype(int), 0, shape - 1)
            i1 = np.clip(np.ceil((poly.max(0) - lo) / res).astype(int) + 1, 0, shape)
            ix, iy = np.arange(i0[0], i1[0]), np.arange(i0[1], i1[1])
            cx, cy = np.meshgrid(lo[0] + (ix + 0.5) * res, lo[1] + (iy + 0.5) * res,
                                 indexing="ij")
            inside = MplPath(poly).contains_points(np.stack([cx.ravel(), cy.ravel()], 1))
            grid[i0[0]:i1[0], i0[1]:i1[1]] |= inside.reshape(cx.shape)
        return grid

    def is_drivable(self, points: np.ndarray) -> np.ndarray:
        """(...) bool: the points (..., 2) lie on the drivable area (raster look-up)."""
        p = np.asarray(points, dtype=float)
        res = self.config.raster_resolution
        idx = np.floor((p - self.bounds[0]) / res).astype(int)
        shape = np.array(self._raster.shape)
        inside = np.all((idx >= 0) & (idx < shape), axis=-1)
        idx = np.clip(idx, 0, shape - 1)
        return inside & self._raster[idx[..., 0], idx[..., 1]]

    # --- queries -------------------------------------------------------------------------
    def project(self, points: np.ndarray, headings: np.ndarray | None = None,
                max_heading_error: float = math.pi / 2,
                lanes: list[int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Nearest lane, s and d of world points (N, 2).

        With ``headings`` (N,), lanes whose direction differs by more than
        ``max_heading_error`` are skipped. Points on no lane strip go to the lane with the
        smallest |d| among those whose span contains them.
        """
        pts = np.atleast_2d(np.asarray(points, dtype=float))
        hs = None if headings is None else np.broadcast_to(np.asarray(headings, float),
                                                           (len(pts),))
        cand = range(len(self.lanes)) if lanes is None else lanes
        best = np.full(len(pts), -1)
        best_s, best_d = np.zeros(len(pts)), np.zeros(len(pts))
        best_score = np.full(len(pts), np.inf)
        # Lanes are first tried on the points near their bounding box only; points that no
        # lane's box holds are then tried on every lane.
        for margin in (20.0, np.inf):
            todo = ~np.isfinite(best_score)
            if not np.any(todo):
                break
            for lid in cand:
                lane = self.lanes[lid]
                lo, hi = lane.box
                near = todo & np.all((pts >= lo - margin) & (pts <= hi + margin), axis=1)
                if not np.any(near):
                    continue
                k = np.flatnonzero(near)
                s, d = lane.project(pts[k])
                beyond = np.maximum(np.maximum(-s, s - lane.length), 0.0)
                score = np.hypot(d, beyond)
                if hs is not None:
                    lane_h = lane.heading_at(np.clip(s, 0, lane.length))
                    err = np.abs(np.angle(np.exp(1j * (lane_h - hs[k]))))
                    score = np.where(err <= max_heading_error, score, np.inf)
                better = score < best_score[k]
                best[k] = np.where(better, lid, best[k])
                best_s[k] = np.where(better, s, best_s[k])
                best_d[k] = np.where(better, d, best_d[k])
                best_score[k] = np.minimum(score, best_score[k])
        return best, best_s, best_d

    def to_xy(self, lane: int, s: np.ndarray, d: np.ndarray | float = 0.0) -> np.ndarray:
        return self.lanes[lane].to_xy(s, d)

    def route(self, start: int, goal: int, lane_change_cost: float = 30.0) -> list[int] | None:
        """Shortest lane sequence from ``start`` to ``goal`` (Dijkstra), or None.

        Edges: a successor (cost: its length) and a change to a left or right neighbour
        (cost: the neighbour's remaining length plus ``lane_change_cost`` metres).
        """
        n = len(self.lanes)
        if not (0 <= start < n and 0 <= goal < n):
            raise ValueError(f"route: lane ids must be in [0, {n}), got {start}, {goal}")
        dist = {start: 0.0}
        prev: dict[int, int] = {}
        heap = [(0.0, start)]
        while heap:
            cost, u = heapq.heappop(heap)
            if u == goal:
                path = [u]
                while path[-1] in prev:
                    path.append(prev[path[-1]])
                return path[::-1]
            if cost > dist.get(u, math.inf):
                continue
            lane = self.lanes[u]
            edges = [(v, self.lanes[v].length) for v in lane.successors]
            edges += [(v, lane_change_cost) for v in (lane.left, lane.right) if v >= 0]
            for v, c in edges:
                if cost + c < dist.get(v, math.inf):
                    dist[v] = cost + c
                    prev[v] = u
                    heapq.heappush(heap, (cost + c, v))
        return None

    def polylines(self) -> list[tuple[np.ndarray, MapType]]:
        """Every centerline and marked boundary as (points (P, 2), type).

        A boundary shared by two same-direction neighbours appears once (from the lane on
        its right); the two directions of a road each draw their own centre line.
        """
        return [(line, kind) for line, kind, _ in self.lane_polylines()]

    def lane_polylines(self) -> list[tuple[np.ndarray, MapType, int]]:
        """:meth:`polylines` with the id of the lane each line belongs to."""
        out = [(lane.centerline, MapType.CENTERLINE, lane.id) for lane in self.lanes]
        for lane in self.lanes:
            if lane.right_type != MapType.NONE:
                out.append((lane.boundary(-1), lane.right_type, lane.id))
            if lane.left_type != MapType.NONE and lane.left < 0:
                out.append((lane.boundary(1), lane.left_type, lane.id))
        return out


# --- path primitives -------------------------------------------------------------------------
def chain(start: tuple[float, float], heading: float, pieces: list[tuple],
          step: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Dense points (P, 2) and headings (P,) of lines ("line", L) and arcs ("arc", R, angle).

    A positive arc angle turns left (counter-clockwise). Exact at every sample.
    """
    xs, hs = [np.array(start, dtype=float)], [heading]
    x, h = np.array(start, dtype=float), heading
    for piece in pieces:
        if piece[0] == "line":
            length = piece[1]
            n = max(int(math.ceil(length / step)), 1)
            u = np.linspace(0, length, n + 1)[1:]
            pts = x + u[:, None] * np.array([math.cos(h), math.sin(h)])
            xs.extend(pts)
            hs.extend([h] * n)
            x = pts[-1]
        elif piece[0] == "arc":
            r, ang = piece[1], piece[2]
            n = max(int(math.ceil(abs(ang) * r / step)), 1)
            side = math.copysign(1.0, ang)
            centre = x + side * r * np.array([-math.sin(h), math.cos(h)])
            a = np.linspace(0, ang, n + 1)[1:]
            hh = h + a
            pts = centre + side * r * np.stack([np.sin(hh), -np.cos(hh)], 1)
            xs.extend(pts)
            hs.extend(hh)
            x, h = pts[-1], h + ang
        else:
            raise ValueError(f"chain: unknown piece {piece[0]!r}")
    return np.array(xs), np.array(hs)


def hermite(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, scale: float = 1.0,
            n: int = 400) -> np.ndarray:
    """Dense cubic Hermite curve between two poses; tangent length = scale * distance."""
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    k = scale * np.linalg.norm(p1 - p0)
    t0, t1 = k * np.array([math.cos(h0), math.sin(h0)]), k * np.array([math.cos(h1), math.sin(h1)])
    u = np.linspace(0, 1, n)[:, None]
    return ((2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * t0
            + (-2 * u**3 + 3 * u**2) * p1 + (u**3 - u**2) * t1)


def offset(points: np.ndarray, headings: np.ndarray, d: float) -> np.ndarray:
    """Points shifted by d to the left of their headings."""
    return points + d * np.stack([-np.sin(headings), np.cos(headings)], 1)


def curve_speed(points: np.ndarray, limit: float, lat_accel: float = 2.0) -> float:
    """Speed limit of a curved lane from its tightest radius: sqrt(a_lat * R), capped."""
    k = float(np.max(point_curvature(points)[1:-1])) if len(points) >= 3 else 0.0
    return float(min(limit, math.sqrt(lat_accel / k))) if k > 1e-6 else limit


def candidate_lanes(graph: "LaneGraph", route: list[int]) -> list[int]:
    """A route's lanes with their neighbours and the neighbours' successors (where a vehicle
    could be after lane changes)."""
    out = set(route)
    for lid in route:
        for nb in (graph.lanes[lid].left, graph.lanes[lid].right):
            if nb >= 0:
                out.add(nb)
                out.update(graph.lanes[nb].successors)
    return sorted(out)


def is_lane_drop(graph: "LaneGraph", lane: int) -> bool:
    """``lane`` ends (no successor) beside a lane that goes on: a lane drop, left only by
    a lane change (map family ``lane_drop``). The last lanes at a map's edge end beside
    lanes that end too, and the merge map's acceleration lane goes on into its taper."""
    ln = graph.lanes[lane]
    return (ln.kind == "road" and not ln.successors
            and any(nb >= 0 and graph.lanes[nb].successors for nb in (ln.left, ln.right)))


class _Builder:
    """Collects lanes while a map family is being built."""

    def __init__(self, cfg: MapConfig) -> None:
        self.cfg = cfg
        self.lanes: list[dict] = []

    def add(self, dense: np.ndarray, left: MapType, right: MapType, kind: str = "road",
            speed: float | None = None, turn: str = "", arm: int = -1) -> int:
        pts = resample_polyline(dense, self.cfg.spacing)
        limit = self.cfg.speed_limit if speed is None else speed
        if kind == "connector" or kind == "ring" or kind == "ramp":
            limit = curve_speed(pts, limit)
        self.lanes.append(dict(id=len(self.lanes), centerline=pts, width=self.cfg.lane_width,
                               speed_limit=limit, left_type=left, right_type=right, kind=kind,
                               turn=turn, arm=arm, successors=[], left=-1, right=-1))
        return len(self.lanes) - 1

    def link(self, a: int, b: int) -> None:
        self.lanes[a]["successors"].append(b)

    def neighbours(self, left: int, right: int) -> None:
        self.lanes[left]["right"] = right
        self.lanes[right]["left"] = left

    def two_way(self, pts: np.ndarray, hs: np.ndarray, n: int, arm: int = -1,
                kind: str = "road") -> tuple[list[int], list[int]]:
        """Lanes of a two-way road on a reference line: forward (right of it, along it) and
        backward (left of it, reversed), each listed from the centre line outwards."""
        w = self.cfg.lane_width
        fwd, bwd = [], []
        for i in range(n):
            left = MapType.SOLID if i == 0 else MapType.DASHED
            right = MapType.EDGE if i == n - 1 else MapType.DASHED
            fwd.append(self.add(offset(pts, hs, -(i + 0.5) * w), left, right, kind, arm=arm))
            bwd.append(self.add(offset(pts, hs, (i + 0.5) * w)[::-1], left, right, kind, arm=arm))
        for ids in (fwd, bwd):
            for i in range(n - 1):
                self.neighbours(ids[i], ids[i + 1])
        return fwd, bwd

    def build(self, areas: list[np.ndarray] | None = None) -> LaneGraph:
        lanes = []
        for d in self.lanes:
            d = dict(d, successors=tuple(d["successors"]))
            left, right = d.pop("left"), d.pop("right")
            lane = Lane(**d)
            lane.left, lane.right = left, right
            lanes.append(lane)
        return LaneGraph(lanes, self.cfg, areas)


# --- map families ----------------------------------------------------------------------------
def straight_road(cfg: MapConfig) -> LaneGraph:
    """A straight two-way road along +x from the origin."""
    b = _Builder(cfg)
    pts, hs = chain((0.0, 0.0), 0.0, [("line", cfg.length)])
    b.two_way(pts, hs, cfg.lanes_per_direction)
    return b.build()


def curved_road(cfg: MapConfig) -> LaneGraph:
    """A two-way road: straight, an arc of ``radius`` and ``angle``, straight."""
    b = _Builder(cfg)
    straight = cfg.length / 4
    pts, hs = chain((0.0, 0.0), 0.0, [("line", straight), ("arc", cfg.radius, cfg.angle),
                                      ("line", straight)])
    b.two_way(pts, hs, cfg.lanes_per_direction)
    return b.build()


def intersection(cfg: MapConfig) -> LaneGraph:
    """A four-way intersection at the origin with arms of ``length`` and turn connectors.

    Straight connectors from every lane; right turns from the rightmost lane to the
    rightmost lane; left turns from the leftmost lane to the leftmost lane (quarter circles).
    """
    b = _Builder(cfg)
    n, w = cfg.lanes_per_direction, cfg.lane_width
    h = n * w + 5.0  # junction half size: leaves a right-turn radius of >= 6.75 m
    incoming, outgoing = [], []
    for k in range(4):
        th = k * math.pi / 2
        u = np.array([math.cos(th), math.sin(th)])
        pts, hs = chain(tuple(h * u), th, [("line", cfg.length)])
        out_ids, in_ids = b.two_way(pts, hs, n, arm=k)
        outgoing.append(out_ids)
        incoming.append(in_ids)
    for k in range(4):
        th_in = k * math.pi / 2 + math.pi
        for i in range(n):
            y = (i + 0.5) * w
            lane_in = incoming[k][i]
            start = b.lanes[lane_in]["centerline"][-1]
            moves = [("straight", (k + 2) % 4, i, [("line", 2 * h)])]
            if i == n - 1:
                moves.append(("right", (k + 1) % 4, i, [("arc", h - y, -math.pi / 2)]))
            if i == 0:
                moves.append(("left", (k + 3) % 4, i, [("arc", h + y, math.pi / 2)]))
            for turn, arm, j, pieces in moves:
                dense, _ = chain(tuple(start), th_in, pieces)
                c = b.add(dense, MapType.NONE, MapType.NONE, "connector", turn=turn, arm=arm)
                b.link(lane_in, c)
                b.link(c, outgoing[arm][j])
    box = np.array([[-h, -h], [h, -h], [h, h], [-h, h]])
    return b.build(areas=[box])


def roundabout(cfg: MapConfig) -> LaneGraph:
    """A single-lane counter-clockwise roundabout of ring radius ``radius`` with four arms."""
    b = _Builder(cfg)
    w, R = cfg.lane_width, cfg.ring_radius
    ra = R + w / 2 + 8.0  # where the arms start
    phi = math.radians(30.0)  # angular offset of entry and exit points from the arm axis
    incoming, outgoing = [], []
    for k in range(4):
        th = k * math.pi / 2
        pts, hs = chain(tuple(ra * np.array([math.cos(th), math.sin(th)])), th,
                        [("line", cfg.length)])
        o, i = b.two_way(pts, hs, 1, arm=k)
        outgoing.append(o[0])
        incoming.append(i[0])
    # Ring joins in counter-clockwise order: exit of arm k at th-phi, entry at th+phi.
    joins = []
    for k in range(4):
        th = k * math.pi / 2
        joins += [(th - phi, "exit", k), (th + phi, "entry", k)]
    joins.sort(key=lambda j: j[0] % (2 * math.pi))
    ring = []
    for idx, (a0, _, _) in enumerate(joins):
        a1 = joins[(idx + 1) % len(joins)][0]
        span = (a1 - a0) % (2 * math.pi)
        start = R * np.array([math.cos(a0), math.sin(a0)])
        dense, _ = chain(tuple(start), a0 + math.pi / 2, [("arc", R, span)])
        ring.append(b.add(dense, MapType.NONE, MapType.EDGE, "ring"))
    for idx in range(len(ring)):
        b.link(ring[idx], ring[(idx + 1) % len(ring)])
    for idx, (a, what, k) in enumerate(joins):
        p_ring = R * np.array([math.cos(a), math.sin(a)])
        h_ring = a + math.pi / 2
        if what == "entry":
            lane = b.lanes[incoming[k]]
            dense = hermite(lane["centerline"][-1], k * math.pi / 2 + math.pi, p_ring, h_ring,
                            scale=0.9)
            c = b.add(dense, MapType.NONE, MapType.NONE, "connector", turn="entry", arm=k)
            b.link(incoming[k], c)
            b.link(c, ring[idx])  # the ring segment that starts at this join
        else:
            lane = b.lanes[outgoing[k]]
            dense = hermite(p_ring, h_ring, lane["centerline"][0], k * math.pi / 2, scale=0.9)
            c = b.add(dense, MapType.NONE, MapType.NONE, "connector", turn="exit", arm=k)
            b.link(ring[idx - 1], c)  # the ring segment that ends at this join
            b.link(c, outgoing[k])
    return b.build()


def merge(cfg: MapConfig) -> LaneGraph:
    """A two-way road with an on-ramp joining the forward direction from the right.

    The ramp becomes an acceleration lane beside the rightmost lane (a lane-change
    neighbour), which then tapers into it. Forward lanes are split at the same stations so
    that neighbours span the same stretch.
    """
    b = _Builder(cfg)
    n, w, L = cfg.lanes_per_direction, cfg.lane_width, cfg.length
    xa, xb = 0.3 * L, 0.3 * L + 0.25 * L  # acceleration lane from xa to xb
    xc = xb + 0.1 * L  # end of the taper
    stations = [0.0, xa, xb, xc, L]
    pts, hs = chain((0.0, 0.0), 0.0, [("line", L)])
    b_ids = []
    for i in range(n):  # backward lanes: one piece each
        left = MapType.SOLID if i == 0 else MapType.DASHED
        right = MapType.EDGE if i == n - 1 else MapType.DASHED
        b_ids.append(b.add(offset(pts, hs, (i + 0.5) * w)[::-1], left, right))
    for i in range(n - 1):
        b.neighbours(b_ids[i], b_ids[i + 1])
    fwd = []  # fwd[k][i]: piece k of forward lane i
    for k in range(4):
        seg, sh = chain((stations[k], 0.0), 0.0, [("line", stations[k + 1] - stations[k])])
        row = []
        for i in range(n):
            left = MapType.SOLID if i == 0 else MapType.DASHED
            right = MapType.EDGE if i == n - 1 else MapType.DASHED
            if i == n - 1 and k == 1:
                right = MapType.DASHED  # beside the acceleration lane
            if i == n - 1 and k == 2:
                right = MapType.NONE  # the taper joins here
            row.append(b.add(offset(seg, sh, -(i + 0.5) * w), left, right))
        for i in range(n - 1):
            b.neighbours(row[i], row[i + 1])
        if fwd:
            for i in range(n):
                b.link(fwd[-1][i], row[i])
        fwd.append(row)
    y_acc = -(n + 0.5) * w
    ramp_len = 0.25 * L
    ramp_start = np.array([xa - ramp_len, y_acc - 0.25 * ramp_len])
    ramp = b.add(hermite(ramp_start, math.radians(14.0), np.array([xa, y_acc]), 0.0, 0.8),
                 MapType.EDGE, MapType.EDGE, "ramp")
    acc_pts, _ = chain((xa, y_acc), 0.0, [("line", xb - xa)])
    acc = b.add(acc_pts, MapType.DASHED, MapType.EDGE)
    taper = b.add(hermite(np.array([xb, y_acc]), 0.0, np.array([xc, y_acc + w]), 0.0, 1.0),
                  MapType.NONE, MapType.EDGE, "connector", turn="merge")
    b.link(ramp, acc)
    b.link(acc, taper)
    b.link(taper, fwd[3][n - 1])
    b.neighbours(fwd[1][n - 1], acc)
    return b.build()


def uturn(cfg: MapConfig) -> LaneGraph:
    """A two-way road ending in a U-turn bulb from the inner forward to the inner backward lane.

    The bulb is three arcs of ``uturn_radius``: right by alpha, left by pi + 2 alpha, right by
    alpha, with cos(alpha) = (w/2 + R) / (2R) so that it shifts exactly one lane width.
    """
    b = _Builder(cfg)
    w, R = cfg.lane_width, cfg.uturn_radius
    pts, hs = chain((0.0, 0.0), 0.0, [("line", cfg.length)])
    fwd, bwd = b.two_way(pts, hs, cfg.lanes_per_direction)
    alpha = math.acos((w / 2 + R) / (2 * R))
    start = b.lanes[fwd[0]]["centerline"][-1]
    dense, _ = chain(tuple(start), 0.0, [("arc", R, -alpha), ("arc", R, math.pi + 2 * alpha),
                                         ("arc", R, -alpha)])
    c = b.add(dense, MapType.NONE, MapType.EDGE, "connector", turn="uturn")
    b.link(fwd[0], c)
    b.link(c, bwd[0])
    # The turning circle is paved: a disc one lane width beyond the big arc's centre path.
    centre = start + np.array([2 * R * math.sin(alpha), -R + 2 * R * math.cos(alpha)])
    ang = np.linspace(0, 2 * math.pi, 73)[:-1]
    disc = centre + (R + w) * np.stack([np.cos(ang), np.sin(ang)], 1)
    return b.build(areas=[disc])


def lane_drop(cfg: MapConfig) -> LaneGraph:
    """A straight two-way road on which each direction's outer lane ends halfway (a lane
    drop): from ``length / 2`` on, a direction has one lane fewer. The outer lane has no
    successor; a 30 m taper after its end is paved (drivable) but no lane. Each direction
    is split where its outer lane ends, so neighbours span the same stretch."""
    if cfg.lanes_per_direction < 2:
        raise ValueError("MapConfig.lanes_per_direction must be >= 2 for a lane drop (the "
                         "outer lane ends beside another)")
    b = _Builder(cfg)
    n, w, L = cfg.lanes_per_direction, cfg.lane_width, cfg.length
    xd, taper = L / 2, 30.0
    areas = []
    for sign in (1, -1):  # forward along +x (right of the axis), backward along -x
        pieces = []
        for x0, x1, m in ((0.0, xd, n), (xd, L, n - 1)):
            start = x0 if sign > 0 else L - x0
            seg, sh = chain((start, 0.0), 0.0 if sign > 0 else math.pi, [("line", x1 - x0)])
            row = []
            for i in range(m):
                left = MapType.SOLID if i == 0 else MapType.DASHED
                right = MapType.EDGE if i == m - 1 else MapType.DASHED
                row.append(b.add(offset(seg, sh, -(i + 0.5) * w), left, right))
            for i in range(m - 1):
                b.neighbours(row[i], row[i + 1])
            pieces.append(row)
        for i in range(n - 1):
            b.link(pieces[0][i], pieces[1][i])
        x_end = xd if sign > 0 else L - xd
        inner, outer = -sign * (n - 1) * w, -sign * n * w
        areas.append(np.array([[x_end, inner], [x_end, outer],
                               [x_end + sign * taper, inner]]))
    return b.build(areas=areas)


MAP_FAMILIES: dict[str, Callable[[MapConfig], LaneGraph]] = {
    "straight": straight_road,
    "curve": curved_road,
    "intersection": intersection,
    "roundabout": roundabout,
    "merge": merge,
    "uturn": uturn,
    "lane_drop": lane_drop,
}
"""Registered map families: name -> builder."""


def build_map(cfg: MapConfig) -> LaneGraph:
    """Build the lane graph of ``cfg.family``."""
    return MAP_FAMILIES[cfg.family](cfg)
