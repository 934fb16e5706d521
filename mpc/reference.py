"""Reference trajectories for the trackers: planner poses at 0.5 s, resampled finely.

A planner returns T x 3 poses (x, y, yaw) at a coarse step; the MPC needs states every
0.1 s with a speed. Positions are interpolated with a cubic spline in time (C2, so the
curvature the tracker sees is continuous); the speed is the spline's derivative and the
yaw its direction, falling back to the interpolated pose yaw where the reference is
nearly stopped. Past the last pose the reference continues at constant velocity.
"""

from __future__ import annotations

import numpy as np
from scipy.interpolate import CubicSpline

TABLE_DT = 0.01
"""Step of the tabulated spline [s]."""


class Reference:
    """A time-stamped pose sequence in the world frame.

    Args:
        times: (T,) strictly increasing [s]; poses: (T, 3) x, y, yaw [m, m, rad].
    """

    def __init__(self, times: np.ndarray, poses: np.ndarray, stop_speed: float = 0.3,
                 start_speed: float | None = None) -> None:
        times, poses = np.asarray(times, float), np.asarray(poses, float)
        if poses.ndim != 2 or poses.shape[1] != 3:
            raise ValueError(f"reference poses must be (T, 3), got {poses.shape}")
        if times.shape != (len(poses),):
            raise ValueError(f"reference times must be ({len(poses)},), got {times.shape}")
        if len(poses) < 2:
            raise ValueError(f"reference too short: {len(poses)} pose(s), need at least 2")
        if not (np.all(np.isfinite(poses)) and np.all(np.isfinite(times))):
            raise ValueError("reference contains NaN or Inf")
        if np.any(np.diff(times) <= 0):
            raise ValueError("reference times must be strictly increasing")
        self.times, self.poses, self.stop_speed = times, poses, stop_speed
        self.yaw = np.unwrap(poses[:, 2])
        if start_speed is not None:
            # Clamped start: the spline leaves the first pose along its heading at the given
            # speed (the ego's current state), natural at the end.
            if not (np.isfinite(start_speed) and start_speed >= 0):
                raise ValueError(f"reference start_speed must be finite and >= 0, got "
                                 f"{start_speed}")
            v0 = start_speed * np.array([np.cos(poses[0, 2]), np.sin(poses[0, 2])])
            bc = ((1, v0), (2, np.zeros(2)))
        else:
            bc = "natural" if len(poses) > 2 else "not-a-knot"
        self._spline = CubicSpline(times, poses[:, :2], bc_type=bc)
        self._vel_end = self._spline(times[-1], 1)
        self._yaw_rate_end = (self.yaw[-1] - self.yaw[-2]) / (times[-1] - times[-2])
        # Everything sample() returns, tabulated every TABLE_DT s: a control step then
        # reads it by linear interpolation (error ~ TABLE_DT^2 / 8 * |x''|, < 1e-4 m).
        n = max(int(np.ceil((times[-1] - times[0]) / TABLE_DT)), 1)
        tt = np.linspace(times[0], times[-1], n + 1)
        yaw = np.interp(tt, times, self.yaw)
        table = np.c_[self._spline(tt), yaw, self._speed(self._spline(tt, 1), yaw)]
        self._table, self._dtable = table, np.diff(table, axis=0)
        self._t0, self._n, self._inv_step = times[0], n, n / (times[-1] - times[0])
        self._t0f, self._inv_stepf, self._nf = float(self._t0), float(self._inv_step), float(n)
        self._t_end, self._last_i = float(times[-1]), np.intp(n - 1)
        # Past the last pose: constant velocity and yaw rate.
        self._rate_end = np.array([*self._vel_end, self._yaw_rate_end])
        self._speed_end = float(self._speed(self._vel_end[None], self.yaw[-1:])[0])

    def _speed(self, vel: np.ndarray, yaw: np.ndarray) -> np.ndarray:
        """Speed along the spline; motion against the heading means the reference is
        reversing: not supported, the speed is taken as zero there."""
        speed = np.hypot(vel[:, 0], vel[:, 1])
        backwards = (speed > self.stop_speed) & (vel[:, 0] * np.cos(yaw)
                                                 + vel[:, 1] * np.sin(yaw) < 0)
        return np.where(backwards, 0.0, speed)

    @classmethod
    def from_plan(cls, plan: np.ndarray, dt_plan: float, origin: np.ndarray, origin_yaw: float,
                  t0: float, speed: float | None = None) -> "Reference":
        """A planner's (T, 3) ego-frame poses at ``dt_plan`` steps after ``t0``, in the world
        frame of the ego pose (origin, origin_yaw), with the current pose prepended; with
        ``speed`` (the ego's current speed) the spline starts along the ego's heading at that
        speed, so the reference starts at the ego's state."""
        plan = np.asarray(plan, float)
        if plan.ndim != 2 or plan.shape[1] != 3:
            raise ValueError(f"plan must be (T, 3), got {plan.shape}")
        c, s = np.cos(origin_yaw), np.sin(origin_yaw)
        xy = np.stack([c * plan[:, 0] - s * plan[:, 1], s * plan[:, 0] + c * plan[:, 1]], 1)
        poses = np.concatenate([[[origin[0], origin[1], origin_yaw]],
                                np.c_[xy + origin, plan[:, 2] + origin_yaw]])
        times = t0 + dt_plan * np.arange(len(poses))
        return cls(times, poses, start_speed=speed)

    def sample(self, t: np.ndarray, ascending: bool = False) -> np.ndarray:
        """(len(t), 4) x, y, yaw, v at times t (yaw unwrapped along the reference; the poses'
        own yaw, i.e. the body heading, linear in time between poses). ``ascending``: t is
        sorted, so only its last time is checked against the reference's end."""
        # In place, with Python floats and ndarray.take: the MPC calls this every control
        # step, and numpy's call overheads on 31 points cost more than the arithmetic (the
        # same numbers as np.clip and table[i] + dtable[i] * frac).
        t = np.asarray(t, float)
        f = (t - self._t0f) * self._inv_stepf
        np.maximum(f, 0.0, out=f)
        np.minimum(f, self._nf, out=f)
        i = f.astype(np.intp)
        np.minimum(i, self._last_i, out=i)
        f -= i
        out = self._dtable.take(i, axis=0)
        out *= f[:, None]
        out += self._table.take(i, axis=0)
        if t.size and (t[-1] if ascending else t.max()) > self._t_end:
            extra = t - self._t_end
            beyond = extra > 0
            out[beyond, :3] += extra[beyond, None] * self._rate_end
            out[beyond, 3] = self._speed_end
        return out
