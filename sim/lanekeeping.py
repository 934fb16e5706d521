"""Route paths and a simple vectorised lane keeper (pure pursuit + IDM-style gap keeping).

Each vehicle follows a route (a lane sequence) flattened into one polyline; all routes are
padded into one (N, P, 2) array so that progress, look-ahead and steering are computed for
every vehicle at once. This is the demo's driver and the base the experts build on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.geometry import polyline_arclength, to_frame, wrap_angle
from sim.roads import LaneGraph
from sim.world import VehicleStates


def random_route(graph: LaneGraph, start: int, rng: np.random.Generator,
                 min_length: float = 400.0) -> list[int]:
    """A lane sequence from ``start`` choosing random successors until ``min_length``."""
    route, length = [start], graph.lanes[start].length
    while length < min_length:
        succ = graph.lanes[route[-1]].successors
        if not succ:
            break
        nxt = int(succ[rng.integers(len(succ))])
        route.append(nxt)
        length += graph.lanes[nxt].length
    return route


class RoutePaths:
    """Every vehicle's route as one padded polyline.

    Attributes:
        points (N, P, 2), s (N, P) arclength, speed_limit (N, P), end (N,) arclength of the
        route's end, lanes[i] the lane ids of route i, lane_of (N, P) lane id of each point.
    """

    def __init__(self, graph: LaneGraph, routes: list[list[int]],
                 start_s: np.ndarray | None = None) -> None:
        pts, lim, lane_of = [], [], []
        for route in routes:
            p, v, ln = [], [], []
            for k, lid in enumerate(route):
                lane = graph.lanes[lid]
                c = lane.centerline if k == 0 else lane.centerline[1:]  # joins coincide
                p.append(c)
                v.append(np.full(len(c), lane.speed_limit))
                ln.append(np.full(len(c), lid))
            pts.append(np.concatenate(p))
            lim.append(np.concatenate(v))
            lane_of.append(np.concatenate(ln))
        n, pmax = len(routes), max(len(p) for p in pts)
        self.points = np.zeros((n, pmax, 2))
        self.s = np.zeros((n, pmax))
        self.speed_limit = np.zeros((n, pmax))
        self.lane_of = np.zeros((n, pmax), dtype=int)
        self.end = np.zeros(n)
        self.count = np.array([len(p) for p in pts])
        for i, (p, v, ln) in enumerate(zip(pts, lim, lane_of, strict=False)):
            s = polyline_arclength(p)
            k = len(p)
            # Padding continues the last segment straight on, so look-ahead past the end is
            # well defined.
            direction = (p[-1] - p[-2]) / np.linalg.norm(p[-1] - p[-2])
            extra = np.arange(1, pmax - k + 1) * 0.5
            self.points[i, :k], self.points[i, k:] = p, p[-1] + extra[:, None] * direction
            self.s[i, :k], self.s[i, k:] = s, s[-1] + extra
            self.speed_limit[i, :k], self.speed_limit[i, k:] = v, v[-1]
            self.lane_of[i, :k], self.lane_of[i, k:] = ln, ln[-1]
            self.end[i] = s[-1]
        self.lanes = [list(r) for r in routes]
        self.index = np.zeros(n, dtype=int)
        self._rows = np.arange(n)

    def locate(self, xy: np.ndarray, window: int = 40) -> np.ndarray:
        """Advance each vehicle's progress index to its nearest point near the last one."""
        offs = np.arange(-4, window)
        idx = np.clip(self.index[:, None] + offs[None], 0, self.points.shape[1] - 1)  # (N, W)
        d2 = np.sum((self.points[self._rows[:, None], idx] - xy[:, None]) ** 2, axis=2)
        self.index = idx[self._rows, np.argmin(d2, axis=1)]
        return self.index

    def progress(self) -> np.ndarray:
        """(N,) arclength along the route at the current index [m]."""
        return self.s[self._rows, self.index]

    def point_at(self, s_query: np.ndarray) -> np.ndarray:
        """(N, 2) route points at arclengths (N,), linear interpolation."""
        # Search a window ahead of the progress index (look-ahead stays well inside it).
        win = np.clip(self.index[:, None] + np.arange(0, 120)[None], 0, self.s.shape[1] - 1)
        j = self.index + np.sum(self.s[self._rows[:, None], win] < s_query[:, None], axis=1)
        j = np.clip(j, 1, self.points.shape[1] - 1)
        s0, s1 = self.s[self._rows, j - 1], self.s[self._rows, j]
        t = np.clip((s_query - s0) / np.maximum(s1 - s0, 1e-9), 0.0, 1.0)[:, None]
        return self.points[self._rows, j - 1] * (1 - t) + self.points[self._rows, j] * t


@dataclass(frozen=True)
class LaneKeeperParams:
    """Parameters of :class:`LaneKeeper`."""

    lookahead_time: float = 0.9
    """Pure-pursuit look-ahead distance per m/s of speed [s]."""
    min_lookahead: float = 4.0
    """Smallest look-ahead [m]."""
    speed_gain: float = 0.8
    """Acceleration per m/s of speed error [1/s]."""
    time_headway: float = 1.5
    """IDM desired time headway [s]."""
    min_gap: float = 2.5
    """IDM jam distance [m]."""
    max_accel: float = 1.5
    """IDM maximum acceleration [m/s^2]."""
    comfort_decel: float = 2.5
    """IDM comfortable deceleration [m/s^2]."""
    lat_accel: float = 2.0
    """Speed is limited so that v^2 * curvature ahead stays below this [m/s^2]."""


class LaneKeeper:
    """Pure pursuit on each vehicle's route, IDM on the nearest vehicle ahead in its lane."""

    def __init__(self, paths: RoutePaths, wheelbase: np.ndarray, lengths: np.ndarray,
                 params: LaneKeeperParams = LaneKeeperParams()) -> None:
        self.paths, self.p = paths, params
        self.wheelbase, self.lengths = np.asarray(wheelbase), np.asarray(lengths)

    def commands(self, st: VehicleStates) -> np.ndarray:
        """(N, 2) steer and accel commands for the current states."""
        p, paths = self.p, self.paths
        rear = st.xy - (self.wheelbase / 2)[:, None] * np.stack([np.cos(st.yaw),
                                                                 np.sin(st.yaw)], 1)
        paths.locate(st.xy)
        speed = np.maximum(st.speed, 0.0)
        look = np.maximum(p.min_lookahead, p.lookahead_time * speed)
        target = paths.point_at(paths.progress() + look)
        rel = to_frame(target, rear, st.yaw)  # (N, 2) target in each rear-axle frame
        alpha = np.arctan2(rel[:, 1], rel[:, 0])
        dist = np.maximum(np.hypot(rel[:, 0], rel[:, 1]), 1e-3)
        steer = np.arctan(2 * self.wheelbase * np.sin(alpha) / dist)

        # Speed: the lane limits ahead and the curvature ahead, then IDM on the leader.
        i = paths.index
        ahead = np.clip(i[:, None] + np.arange(0, 40, 4)[None], 0, paths.points.shape[1] - 1)
        limit = paths.speed_limit[paths._rows[:, None], ahead].min(axis=1)
        v_des = np.minimum(limit, self._curve_speed())
        gap, dv = self._leader(st)
        # The end of the route acts as a stopped vehicle: IDM brings the car to rest there.
        end_gap = paths.end - paths.progress() - self.lengths / 2
        at_end = end_gap < gap
        gap = np.where(at_end, end_gap, gap)
        dv = np.where(at_end, speed, dv)
        s_star = p.min_gap + speed * p.time_headway + speed * dv / (
            2 * math.sqrt(p.max_accel * p.comfort_decel))
        free = 1 - (speed / np.maximum(v_des, 0.1)) ** 4
        accel = p.max_accel * (free - (np.maximum(s_star, 0) / np.maximum(gap, 0.1)) ** 2)
        return np.stack([steer, np.clip(accel, -6.0, p.max_accel)], 1)

    def _curve_speed(self) -> np.ndarray:
        paths = self.paths
        idx = np.clip(paths.index[:, None] + np.arange(0, 60, 4)[None], 0,
                      paths.points.shape[1] - 1)
        pts = paths.points[paths._rows[:, None], idx]  # (N, 15, 2)
        seg = np.diff(pts, axis=1)
        heading = np.arctan2(seg[..., 1], seg[..., 0])
        dh = np.abs(wrap_angle(np.diff(heading, axis=1)))
        ds = np.maximum(np.linalg.norm(seg[:, 1:], axis=2), 1e-3)
        kappa = (dh / ds).max(axis=1)
        return np.sqrt(self.p.lat_accel / np.maximum(kappa, 1e-4))

    def _leader(self, st: VehicleStates) -> tuple[np.ndarray, np.ndarray]:
        """Bumper gap to and closing speed on the nearest vehicle ahead within the lane."""
        n = len(st.yaw)
        rel = st.xy[None, :, :] - st.xy[:, None, :]  # (N, N, 2): j relative to i
        c, s = np.cos(st.yaw)[:, None], np.sin(st.yaw)[:, None]
        ahead = c * rel[..., 0] + s * rel[..., 1]
        side = -s * rel[..., 0] + c * rel[..., 1]
        same_dir = np.cos(st.yaw[None, :] - st.yaw[:, None]) > 0.0
        in_lane = (ahead > 0) & (np.abs(side) < 2.0) & same_dir & ~np.eye(n, dtype=bool)
        gap = ahead - (self.lengths[:, None] + self.lengths[None, :]) / 2
        gap = np.where(in_lane, gap, np.inf)
        j = np.argmin(gap, axis=1)
        g = gap[np.arange(n), j]
        dv = st.speed - st.speed[j]
        return np.where(np.isfinite(g), g, 1e3), np.where(np.isfinite(g), dv, 0.0)
