"""Trajectory trackers behind one interface: the RTI tracking MPC (CasADi + OSQP), its IPOPT
reference, and the baselines the public benchmarks use (pure pursuit + PID, Stanley).

``Tracker.command(state, reference, t) -> (Command, status)``; the command is exactly what
``sim.vehicle.LowLevelController`` takes, a bicycle steering angle and an acceleration.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import osqp
import scipy.sparse as sp

from mpc.model import (
    INPUTS,
    KINEMATIC_STATES,
    BicycleParams,
    DiscreteModel,
    discretise,
    state_names,
)
from mpc.reference import Reference

# --- interface -------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrackerState:
    """What a tracker knows of the vehicle (world frame, footprint centre)."""

    x: float
    y: float
    yaw: float
    v: float
    """Forward speed [m/s]."""
    steer: float = 0.0
    """Bicycle-equivalent steering angle [rad]."""
    accel: float = 0.0
    """Realised longitudinal acceleration [m/s^2]."""

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw, self.v, self.steer, self.accel])


OK = "ok"
FALLBACK_SHIFTED = "fallback_shifted"
FALLBACK_STOP = "fallback_stop"


@dataclass(frozen=True)
class Command:
    """The one low-level command type: steering angle [rad] and longitudinal acceleration
    [m/s^2], the vehicle's low-level controller's inputs. The trackers return it, and a
    closed-loop driver (the Gymnasium environment, an agent) may answer a plan request with
    it, held until the next request."""

    steer: float
    accel: float


@dataclass(frozen=True)
class Status:
    """How a command was made: ``kind`` is ok, fallback_shifted or fallback_stop."""

    kind: str
    reason: str = ""
    solve_time: float = 0.0
    """Wall time of the whole control step: linearisation, update and solve [s]."""
    iterations: int = 0
    solver_time: float = 0.0
    """The solver's own time [s] (OSQP's run time, IPOPT's wall time)."""

    @property
    def ok(self) -> bool:
        return self.kind == OK


class Tracker:
    """Base class: validation and the fallback chain shared by every tracker."""

    def __init__(self, params: BicycleParams, stop_decel: float = 2.5) -> None:
        self.params = params
        self.stop_decel = stop_decel
        self.log: list[tuple[float, Status]] = []

    def reset(self) -> None:
        self.log = []

    def command(self, state: TrackerState, reference: Reference | None,
                t: float) -> tuple[Command, Status]:
        arr = state.as_array()
        if not np.all(np.isfinite(arr)):
            cmd, status = self._stop(state, "state is not finite")
        elif reference is None:
            cmd, status = self._fallback(state, t, "no reference")
        else:
            cmd, status = self._track(state, reference, t)
        if not (math.isfinite(cmd.steer) and math.isfinite(cmd.accel)):
            cmd, status = self._stop(state, f"non-finite command after {status.kind}")
        self.log.append((t, status))
        return cmd, status

    def stop(self, state: TrackerState, t: float, reason: str) -> tuple[Command, Status]:
        """A comfortable stop on request (e.g. the planner failed), logged like a command."""
        cmd, status = self._stop(state, reason)
        self.log.append((t, status))
        return cmd, status

    def _track(self, state: TrackerState, reference: Reference,
               t: float) -> tuple[Command, Status]:
        raise NotImplementedError

    def _fallback(self, state: TrackerState, t: float, reason: str) -> tuple[Command, Status]:
        return self._stop(state, reason)

    def _clipped(self, steer: float, accel: float) -> Command:
        p = self.params
        return Command(float(np.clip(steer, -p.max_steer, p.max_steer)),
                       float(np.clip(accel, p.min_accel, p.max_accel)))

    def _stop(self, state: TrackerState, reason: str) -> tuple[Command, Status]:
        """A comfortable stop: hold the steering (if finite), brake at ``stop_decel``."""
        steer = state.steer if math.isfinite(state.steer) else 0.0
        v = state.v if math.isfinite(state.v) else 1.0
        accel = -self.stop_decel if v > 0.05 else 0.0
        return Command(float(np.clip(steer, -self.params.max_steer, self.params.max_steer)),
                       accel), Status(FALLBACK_STOP, reason)


# --- the tracking MPC ------------------------------------------------------------------------


@dataclass(frozen=True)
class MPCConfig:
    """Horizon, costs and solver settings of the tracking MPC."""

    horizon: int = 30
    """Number of steps N."""
    dt: float = 0.1
    """Step [s]."""
    dt_ctrl: float = 0.05
    """Control period [s]: the steering command is the angle reached after it."""
    w_pos: float = 30.0
    """Weight on the position error [1/m^2]."""
    w_yaw: float = 20.0
    """Weight on the heading error [1/rad^2]."""
    w_speed: float = 2.0
    """Weight on the speed error [s^2/m^2]."""
    w_accel: float = 0.05
    """Weight on the acceleration command."""
    w_steer_rate: float = 1.0
    """Weight on the steering rate."""
    w_daccel: float = 2.0
    """Weight on the change of the acceleration command between steps."""
    w_dsteer_rate: float = 1.0
    """Weight on the change of the steering rate between steps."""
    w_slack: float = 1.0e4
    """Quadratic weight of the jerk slack (one free slack per step: one constraint row, not
    the three of an exact L1 penalty; at 1e4 a sudden stop from 10 m/s overshoots the 8 m/s^3
    limit by at most 14 %)."""
    eps: float = 1.0e-4
    """OSQP absolute and relative tolerance."""
    max_iter: int = 4000
    """OSQP iteration limit."""
    time_limit: float = 0.0
    """OSQP time limit per solve [s]; 0 means none."""
    scaling: int = 0
    """OSQP's Ruiz equilibration iterations. Off by default: with it, every matrix update
    re-equilibrates the new matrix (0.1 ms of a 0.5 ms step), and this QP's data are of
    similar magnitude anyway (same iteration counts over the tracking suite with 0 or 10)."""
    kind: str = "kinematic"
    """Model: kinematic or dynamic bicycle."""
    compiled: bool = True
    """Evaluate the linearisation through its C build (mpc.model.compiled: the same numbers,
    ~9x faster); False: CasADi's virtual machine (the benchmark's reference row)."""

    def __post_init__(self) -> None:
        if self.horizon < 2:
            raise ValueError(f"MPCConfig.horizon must be >= 2, got {self.horizon}")
        for name in ("dt", "dt_ctrl", "eps"):
            if getattr(self, name) <= 0:
                raise ValueError(f"MPCConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.scaling < 0:
            raise ValueError(f"MPCConfig.scaling must be >= 0, got {self.scaling}")


class TrackingQP:
    """The LTV-MPC quadratic programme with a fixed sparsity pattern.

    Decision vector z = [x_0 .. x_N, u_0 .. u_{N-1}, s_0 .. s_{N-1}] (s: jerk slacks).
    Rows: x_0 = x_meas; x_{k+1} - A_k x_k - B_k u_k = c_k; input bounds; steering-angle
    bounds on x_1..x_N; soft jerk bounds |a_k - a_{k-1} - s_k| <= j dt on a_cmd, the free
    slacks s_k penalised quadratically. Only q, l, u and the A_k, B_k entries of the
    constraint matrix change from one solve to the next.

    ``a_pattern`` (nx, nx) and ``b_pattern`` (nx, nu) are the structural sparsity of the
    model's Jacobians (:attr:`mpc.model.DiscreteModel.a_pattern`): entries outside them are
    zero for every state and input, so they are left out of the matrix; every entry inside
    them is kept, whatever its value at a given step, so the pattern never changes.
    Without patterns every entry is structural.
    """

    def __init__(self, params: BicycleParams, cfg: MPCConfig, nx: int,
                 a_pattern: np.ndarray | None = None,
                 b_pattern: np.ndarray | None = None) -> None:
        self.p, self.cfg, self.nx, self.nu = params, cfg, nx, len(INPUTS)
        N, nu = cfg.horizon, len(INPUTS)
        self.a_pattern = (np.ones((nx, nx), bool) if a_pattern is None
                          else np.asarray(a_pattern, bool))
        self.b_pattern = (np.ones((nx, nu), bool) if b_pattern is None
                          else np.asarray(b_pattern, bool))
        if self.a_pattern.shape != (nx, nx) or self.b_pattern.shape != (nx, nu):
            raise ValueError(f"Jacobian patterns must be ({nx}, {nx}) and ({nx}, {nu}), got "
                             f"{self.a_pattern.shape} and {self.b_pattern.shape}")
        self.N = N
        self.ix = lambda k: k * nx  # noqa: E731
        self.iu = lambda k: (N + 1) * nx + k * nu  # noqa: E731
        self.isl = lambda k: (N + 1) * nx + N * nu + k  # noqa: E731
        self.nz = (N + 1) * nx + N * nu + N
        names = state_names(nx)
        self.kin = names == KINEMATIC_STATES
        self.i_delta = names.index("delta")
        self._build_cost()
        self._build_constraints()
        self._build_bound_templates()

    # cost: 1/2 z'Pz + q'z with the state costs on px, py, yaw, speed
    def _state_weights(self) -> np.ndarray:
        c = self.cfg
        w = np.zeros(self.nx)
        w[0] = w[1] = c.w_pos
        w[2] = c.w_yaw
        w[3] = c.w_speed  # v (kinematic) or vx (dynamic)
        return w

    def _build_cost(self) -> None:
        c, N, nx, nu = self.cfg, self.N, self.nx, self.nu
        diag = np.zeros(self.nz)
        w = self._state_weights()
        for k in range(1, N + 1):
            diag[self.ix(k):self.ix(k) + nx] = w
        ru = np.array([c.w_accel, c.w_steer_rate])
        rd = np.array([c.w_daccel, c.w_dsteer_rate])
        P = sp.lil_matrix((self.nz, self.nz))
        for k in range(N):
            iu = self.iu(k)
            for j in range(nu):
                P[iu + j, iu + j] += ru[j] + rd[j] * (2 if k < N - 1 else 1)
                if k < N - 1:
                    P[iu + j, iu + nu + j] -= rd[j]
                    P[iu + nu + j, iu + j] -= rd[j]
            P[self.isl(k), self.isl(k)] += c.w_slack
        P.setdiag(P.diagonal() + diag)
        self.P = sp.triu(2.0 * P.tocsc(), format="csc")  # OSQP wants 1/2 z'Pz, upper part
        self.w_state = w
        self.rd = rd
        self._m2w, self._m2rd = -2.0 * w, -2.0 * rd  # q_vector's factors

    def q_vector(self, xref: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Linear cost for references (N+1, nx) (cost on x_1..x_N) and the last applied input."""
        q = np.zeros(self.nz)
        np.multiply(self._m2w, xref[1:], out=q[self.ix(1):self.ix(self.N + 1)].reshape(self.N,
                                                                                      self.nx))
        # Rate cost of u_0 against the previous input: rd (u_0 - u_prev)^2.
        i0 = self.iu(0)
        q[i0:i0 + self.nu] += self._m2rd * u_prev
        return q

    def _build_constraints(self) -> None:
        N, nx, nu = self.N, self.nx, self.nu
        rows, cols, vals = [], [], []
        dyn_a_pos, dyn_b_pos = [], []  # positions in the COO lists of the A_k, B_k entries
        r = 0
        for i in range(nx):  # x_0 = x_meas
            rows.append(r + i)
            cols.append(self.ix(0) + i)
            vals.append(1.0)
        r += nx
        self.r_dyn = r
        for k in range(N):
            for i in range(nx):
                rows.append(r + i)
                cols.append(self.ix(k + 1) + i)
                vals.append(1.0)
                for j in np.flatnonzero(self.a_pattern[i]):  # -A_k, structural entries
                    dyn_a_pos.append(len(vals))
                    rows.append(r + i)
                    cols.append(self.ix(k) + j)
                    vals.append(1.0)
                for j in np.flatnonzero(self.b_pattern[i]):
                    dyn_b_pos.append(len(vals))
                    rows.append(r + i)
                    cols.append(self.iu(k) + j)
                    vals.append(1.0)
            r += nx
        self.r_input = r
        for k in range(N):
            for j in range(nu):
                rows.append(r)
                cols.append(self.iu(k) + j)
                vals.append(1.0)
                r += 1
        self.r_steer = r
        for k in range(1, N + 1):
            rows.append(r)
            cols.append(self.ix(k) + self.i_delta)
            vals.append(1.0)
            r += 1
        self.r_jerk = r
        for k in range(N):  # -j dt <= a_k - a_{k-1} - s_k <= j dt, s_k free, cost w s_k^2
            rows.append(r)
            cols.append(self.iu(k))
            vals.append(1.0)
            if k > 0:
                rows.append(r)
                cols.append(self.iu(k - 1))
                vals.append(-1.0)
            rows.append(r)
            cols.append(self.isl(k))
            vals.append(-1.0)
            r += 1
        self.r_slack = r
        self.m = r
        # Tag every entry with its COO position to find it in CSC order after conversion.
        tags = np.arange(1, len(vals) + 1, dtype=float)
        tagged = sp.csc_matrix((tags, (rows, cols)), shape=(self.m, self.nz))
        tagged.sort_indices()
        order = tagged.data.astype(int) - 1  # CSC slot -> COO position
        pos_to_slot = np.empty(len(vals), dtype=int)
        pos_to_slot[order] = np.arange(len(order))
        self.A_template = np.array(vals)[order]
        self.A = sp.csc_matrix((self.A_template.copy(), tagged.indices, tagged.indptr),
                               shape=(self.m, self.nz))
        # CSC slots of the structural A_k, B_k entries, in (k, i, j) order.
        self.slot_a = pos_to_slot[np.array(dyn_a_pos, dtype=int)]
        self.slot_b = pos_to_slot[np.array(dyn_b_pos, dtype=int)]
        self._a_flat = np.flatnonzero(self.a_pattern.reshape(-1))
        self._b_flat = np.flatnonzero(self.b_pattern.reshape(-1))
        self._stacked_key: tuple[int, int] | None = None

    def matrix_data(self, stacked: np.ndarray) -> np.ndarray:
        """CSC data of the constraint matrix for the (N, nx nx + nx nu + nx) rows of the
        linearisation (mpc.model.DiscreteModel.evaluator: A_k, B_k, c_k per row), in one
        gather of the structural A_k, B_k entries."""
        N, width = stacked.shape
        if self._stacked_key != (N, width):
            k = np.arange(N)[:, None] * width
            take_a = (k + self._a_flat).reshape(-1)
            take_b = (k + self.nx * self.nx + self._b_flat).reshape(-1)
            self._take = np.concatenate([take_a, take_b])
            self._slots = np.concatenate([self.slot_a, self.slot_b])
            self._stacked_key = (N, width)
        data = self.A_template.copy()
        data[self._slots] = -stacked.reshape(-1).take(self._take)
        return data

    def _build_bound_templates(self) -> None:
        """The constant parts of l and u (inputs, steering, jerk, slack)."""
        p, N = self.p, self.N
        lo, hi = np.zeros(self.m), np.zeros(self.m)
        lo[self.r_input:self.r_steer] = np.tile([p.min_accel, -p.max_steer_rate], N)
        hi[self.r_input:self.r_steer] = np.tile([p.max_accel, p.max_steer_rate], N)
        lo[self.r_steer:self.r_jerk] = -p.max_steer
        hi[self.r_steer:self.r_jerk] = p.max_steer
        jd = p.max_jerk * self.cfg.dt
        lo[self.r_jerk:self.r_slack], hi[self.r_jerk:self.r_slack] = -jd, jd
        self._lo, self._hi = lo, hi

    def bounds(self, x_meas: np.ndarray, c: np.ndarray,
               u_prev: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """l, u for the measured state, affine terms c (N, nx) and the last input."""
        lo, hi = self._lo.copy(), self._hi.copy()
        nx = self.nx
        lo[:nx] = hi[:nx] = x_meas
        lo[self.r_dyn:self.r_input] = hi[self.r_dyn:self.r_input] = c.reshape(-1)
        lo[self.r_jerk] += u_prev[0]  # the first jerk row holds a_0 - a_prev
        hi[self.r_jerk] += u_prev[0]
        return lo, hi

    def cost(self, z: np.ndarray, q: np.ndarray) -> float:
        """The QP objective 1/2 z'Pz + q'z."""
        return float(0.5 * z @ (full_p(self.P) @ z) + q @ z)


def full_p(P_upper: sp.csc_matrix) -> sp.csc_matrix:
    return (P_upper + sp.triu(P_upper, 1).T).tocsc()


def _clip(x: float, lo: float, hi: float) -> float:
    """``np.clip`` of one number, exactly (NaN stays NaN), without numpy's call overhead
    (the RTI step calls it three times)."""
    return float(min(max(x, lo), hi))


def model_state(params: BicycleParams, nx: int, st: TrackerState) -> np.ndarray:
    """The model's state vector (kinematic: 6, dynamic: 8) of a tracker state."""
    steer = _clip(st.steer, -params.max_steer, params.max_steer)
    if state_names(nx) == KINEMATIC_STATES:
        return np.array([st.x, st.y, st.yaw, st.v, steer, st.accel])
    return np.array([st.x, st.y, st.yaw, st.v, 0.0, st.v * math.tan(steer) / params.wheelbase,
                     steer, st.accel])


def _round(v: float) -> float:
    """``np.round`` of one number, exactly (half to even, the sign of a zero result kept,
    NaN and inf unchanged), without numpy's scalar overhead."""
    if not math.isfinite(v):
        return v
    return math.copysign(float(round(v)), v)


_STEPS: dict[int, np.ndarray] = {}


def _steps(n: int) -> np.ndarray:
    """np.arange(n) as floats, made once per n."""
    if n not in _STEPS:
        _STEPS[n] = np.arange(n, dtype=float)
    return _STEPS[n]


def reference_states(reference: Reference, t: float, yaw0: float, N: int, dt: float,
                     nx: int) -> np.ndarray:
    """(N+1, nx) reference states from t on: x, y, yaw, speed set, the rest zero."""
    r = reference.sample(t + dt * _steps(N + 1), ascending=dt > 0)  # (N+1, 4)
    # The reference yaw on the branch nearest the vehicle's own yaw.
    r[:, 2] += 2 * math.pi * _round((float(yaw0) - float(r[0, 2])) / (2 * math.pi))
    xr = np.zeros((N + 1, nx))
    xr[:, :4] = r
    return xr


class MPCTracker(Tracker):
    """Real-time-iteration tracking MPC: one QP per control step, solved by OSQP.

    The QP is linearised along the previous solution shifted by one control period (or the
    reference, at the first call and after any failure), built once, and per step only
    its values change (``update(q, l, u, Ax)``); OSQP warm-starts from the last solution
    and cold-starts after any status other than solved.
    """

    def __init__(self, params: BicycleParams, cfg: MPCConfig = MPCConfig()) -> None:
        super().__init__(params)
        self.cfg = cfg
        self.model: DiscreteModel = discretise(params, cfg.dt, cfg.horizon, cfg.kind)
        self.nx, self.nu, self.N = self.model.nx, 2, cfg.horizon
        self.qp = TrackingQP(params, cfg, self.nx, self.model.a_pattern, self.model.b_pattern)
        self._linearise = self.model.evaluator(cfg.compiled)
        self._shifts: dict[int, tuple[np.ndarray, ...]] = {}
        self.solver = osqp.OSQP()
        settings = dict(eps_abs=cfg.eps, eps_rel=cfg.eps, max_iter=cfg.max_iter,
                        warm_starting=True, polishing=False, verbose=False,
                        check_termination=5, adaptive_rho=True, scaling=cfg.scaling)
        if cfg.time_limit > 0:
            settings["time_limit"] = cfg.time_limit
        n = self.qp.nz
        self.solver.setup(self.qp.P, np.zeros(n), self.qp.A, -np.ones(self.qp.m),
                          np.ones(self.qp.m), **settings)
        # OSQP's Python wrapper does per call what this loop needs once (it looks its
        # infinity up through importlib on every update, caches data for derivatives and
        # copies every info field into a new namespace on every solve): about a tenth of
        # the RTI step (0.06 of 0.57 ms, measured under load). Where its extension object
        # is there, the step calls it directly, with the wrapper's own clamping of l and u
        # (the same numbers); elsewhere the public calls.
        ext = getattr(self.solver, "_solver", None)
        calls = ("update_data_vec", "update_data_mat", "solve", "info", "solution")
        self._ext = ext if ext is not None and all(hasattr(ext, c) for c in calls) else None
        self._infty = float(self.solver.constant("OSQP_INFTY"))
        self.reset()

    def reset(self) -> None:
        super().reset()
        self.prev_x: np.ndarray | None = None  # (N+1, nx) last solution
        self.prev_u: np.ndarray | None = None  # (N, nu)
        self.prev_t = -np.inf
        self.u_applied = np.zeros(2)
        self.last_steer: float | None = None
        self._cold = True
        self.last_solution: dict | None = None

    def _guess(self, x0: np.ndarray, xref: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Linearisation trajectory: last solution shifted to now, else the reference."""
        N = self.N
        if self.prev_x is not None and 0 <= t - self.prev_t < self.cfg.dt * (N - 2):
            shift = (t - self.prev_t) / self.cfg.dt
            i0 = int(shift)
            w = shift - i0  # linear interpolation between neighbouring knots, end held
            if i0 not in self._shifts:  # the knots of a shift, made once per shift
                ix = np.minimum(np.arange(N + 1) + i0, N)
                iu = np.minimum(np.arange(N) + i0, N - 1)
                self._shifts[i0] = (ix, np.minimum(ix + 1, N), iu, np.minimum(iu + 1, N - 1))
            ix, ix1, iu, iu1 = self._shifts[i0]
            px, pu = self.prev_x, self.prev_u
            xs = (1 - w) * px.take(ix, axis=0) + w * px.take(ix1, axis=0)
            us = (1 - w) * pu.take(iu, axis=0) + w * pu.take(iu1, axis=0)
            xs[0] = x0
            return xs, us
        xs = xref.copy()
        xs[0] = x0
        xs[:, self.qp.i_delta] = x0[self.qp.i_delta]
        xs[:, -1] = 0.0
        return xs, np.zeros((N, self.nu))

    def build(self, state: TrackerState, reference: Reference, t: float) -> dict:
        """The QP of this step (P, q, A, l, u) and its pieces: also used by the tests."""
        x0 = model_state(self.params, self.nx, state)
        if self.last_steer is not None and abs(self.last_steer - x0[self.qp.i_delta]) < 0.1:
            # The steering servo tracks our last command within a few tens of ms: that
            # command, not the lagging wheel angle, is where the steering is heading.
            x0[self.qp.i_delta] = self.last_steer
        if self.prev_x is not None:  # keep the yaw on the branch of the last solution
            x0[2] += 2 * math.pi * _round((float(self.prev_x[0, 2]) - float(x0[2]))
                                          / (2 * math.pi))
        xref = reference_states(reference, t, x0[2], self.N, self.cfg.dt, self.nx)
        xs, us = self._guess(x0, xref, t)
        stacked = self._linearise(xs[:-1], us)
        c = self.model.split(stacked)[2]
        q = self.qp.q_vector(xref, self.u_applied)
        lo, hi = self.qp.bounds(x0, c, self.u_applied)
        return dict(x0=x0, xref=xref, guess=(xs, us), Ax=self.qp.matrix_data(stacked), q=q,
                    l=lo, u=hi)

    def _track(self, state: TrackerState, reference: Reference,
               t: float) -> tuple[Command, Status]:
        t_start = time.perf_counter()
        prob = self.build(state, reference, t)
        self._update(prob)
        if self._cold:
            self.solver.warm_start(x=np.zeros(self.qp.nz), y=np.zeros(self.qp.m))
        info, z = self._solve()  # failures are handled below
        elapsed = time.perf_counter() - t_start
        status_val = info.status_val
        solved = status_val == osqp.SolverStatus.OSQP_SOLVED
        if not solved or not np.all(np.isfinite(z)):
            self._cold = True  # a poisoned warm start would carry into the next solve
            cmd, status = self._fallback(state, t, f"OSQP: {info.status}")
            return cmd, Status(status.kind, status.reason, elapsed, info.iter)
        self._cold = False
        N, nx, nu = self.N, self.nx, self.nu
        xs = z[: (N + 1) * nx].reshape(N + 1, nx)
        us = z[(N + 1) * nx:(N + 1) * nx + N * nu].reshape(N, nu)
        self.prev_x, self.prev_u, self.prev_t = xs, us, t
        self.last_solution = dict(x=xs, u=us, z=z, xref=prob["xref"])
        self.u_applied = us[0].copy()
        return self._to_command(xs[0, self.qp.i_delta], us[0]), Status(
            OK, "", elapsed, info.iter, info.run_time)

    def _update(self, prob: dict) -> None:
        """The step's q, l, u and matrix data into OSQP (see ``_ext`` in __init__)."""
        if self._ext is None:
            self.solver.update(q=prob["q"], l=prob["l"], u=prob["u"], Ax=prob["Ax"])
            return
        self._ext.update_data_vec(q=prob["q"], l=np.maximum(prob["l"], -self._infty),
                                  u=np.minimum(prob["u"], self._infty))
        self._ext.update_data_mat(P_x=None, P_i=None, A_x=prob["Ax"], A_i=None)

    def _solve(self):
        """OSQP's solve: (its info, the solution z)."""
        if self._ext is None:
            res = self.solver.solve(raise_error=False)
            return res.info, res.x
        self._ext.solve()
        return self._ext.info, self._ext.solution.x

    def _to_command(self, steer0: float, u0: np.ndarray) -> Command:
        """The steering angle reached after one control period, and the accel command."""
        p = self.params
        steer = _clip(float(steer0 + u0[1] * self.cfg.dt_ctrl), -p.max_steer, p.max_steer)
        self.last_steer = steer
        return Command(steer, _clip(float(u0[0]), p.min_accel, p.max_accel))

    def _fallback(self, state: TrackerState, t: float, reason: str) -> tuple[Command, Status]:
        """The previous solution shifted to now while it lasts, then a comfortable stop."""
        if self.prev_u is not None and 0 <= t - self.prev_t < self.cfg.dt * (self.N - 1):
            k = int((t - self.prev_t) / self.cfg.dt)
            u = self.prev_u[min(k, self.N - 1)]
            if np.all(np.isfinite(u)) and math.isfinite(state.steer):
                self.u_applied = u.copy()
                steer0 = self.last_steer if self.last_steer is not None else state.steer
                cmd = self._to_command(steer0, u)
                return cmd, Status(FALLBACK_SHIFTED, reason)
        return self._stop(state, reason)


# --- the IPOPT reference ---------------------------------------------------------------------


class NMPCTracker(Tracker):
    """The same model, costs and constraints as :class:`MPCTracker`, solved as a full NLP by
    IPOPT (multiple shooting), warm-started from the previous solution. For tests and as the
    benchmark's reference."""

    def __init__(self, params: BicycleParams, cfg: MPCConfig = MPCConfig(),
                 ipopt_options: dict | None = None) -> None:
        super().__init__(params)
        self.cfg = cfg
        self.model = discretise(params, cfg.dt, cfg.horizon, cfg.kind)
        self.qp = TrackingQP(params, cfg, self.model.nx)  # for cost weights and bounds
        self._build(ipopt_options or {})
        self.reset()

    def _build(self, ipopt_options: dict) -> None:
        N, nx, nu, qp = self.cfg.horizon, self.model.nx, 2, self.qp
        z = ca.SX.sym("z", qp.nz)
        par = ca.SX.sym("par", nx + (N + 1) * nx + nu)  # x_meas, xref, u_prev
        X = ca.reshape(z[: (N + 1) * nx], nx, N + 1)
        U = ca.reshape(z[(N + 1) * nx:(N + 1) * nx + N * nu], nu, N)
        Xn = self.model.step.map(N)(X[:, :N], U)
        g = [X[:, 0] - par[:nx], ca.reshape(X[:, 1:] - Xn, -1, 1)]
        P_full = full_p(qp.P)
        Pc = ca.DM(P_full)
        qsym = ca.SX.zeros(qp.nz)
        xref = ca.reshape(par[nx:nx + (N + 1) * nx], nx, N + 1)
        u_prev = par[nx + (N + 1) * nx:]
        for k in range(1, N + 1):
            qsym[qp.ix(k):qp.ix(k) + nx] = -2.0 * qp.w_state * xref[:, k]
        qsym[qp.iu(0):qp.iu(0) + nu] += -2.0 * qp.rd * u_prev
        f = 0.5 * ca.mtimes([z.T, Pc, z]) + ca.dot(qsym, z)
        A_rest = ca.DM(qp.A[qp.r_input:, :].toarray())
        g.append(ca.mtimes(A_rest, z))
        nlp = {"x": z, "p": par, "f": f, "g": ca.vertcat(*g)}
        opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes",
                "ipopt.tol": 1e-8, "ipopt.warm_start_init_point": "yes",
                "ipopt.mu_init": 1e-3}
        opts.update(ipopt_options)
        self.solver = ca.nlpsol("nmpc", "ipopt", nlp, opts)
        self.n_eq = nx + N * nx

    def reset(self) -> None:
        super().reset()
        self.z0: np.ndarray | None = None
        self.lam_g0 = None
        self.u_applied = np.zeros(2)
        self.last_solution: dict | None = None

    def solve(self, state: TrackerState, reference: Reference, t: float,
              u_prev: np.ndarray | None = None) -> dict:
        qp, N, nx = self.qp, self.cfg.horizon, self.model.nx
        x0 = model_state(self.params, nx, state)
        xref = reference_states(reference, t, x0[2], N, self.cfg.dt, nx)
        u_prev = self.u_applied if u_prev is None else u_prev
        lo, hi = qp.bounds(x0, np.zeros((N, nx)), u_prev)
        lbg = np.concatenate([np.zeros(self.n_eq), lo[qp.r_input:]])
        ubg = np.concatenate([np.zeros(self.n_eq), hi[qp.r_input:]])
        if self.z0 is None:
            z0 = np.zeros(qp.nz)
            z0[: (N + 1) * nx] = np.tile(x0, N + 1)
            z0[: (N + 1) * nx].reshape(N + 1, nx)[:, :4] = xref[:, :4]
        else:
            z0 = self.z0
        par = np.concatenate([x0, xref.reshape(-1), u_prev])
        args = dict(x0=z0, p=par, lbg=lbg, ubg=ubg)
        if self.lam_g0 is not None:
            args["lam_g0"] = self.lam_g0
        t0 = time.perf_counter()
        sol = self.solver(**args)
        elapsed = time.perf_counter() - t0
        stats = self.solver.stats()
        z = np.asarray(sol["x"]).ravel()
        return dict(z=z, cost=float(sol["f"]), success=bool(stats["success"]),
                    status=stats["return_status"], iterations=int(stats["iter_count"]),
                    time=elapsed, lam_g=sol["lam_g"], x0=x0, xref=xref)

    def _track(self, state: TrackerState, reference: Reference,
               t: float) -> tuple[Command, Status]:
        res = self.solve(state, reference, t)
        if not res["success"]:
            self.z0 = None
            self.lam_g0 = None
            cmd, st = self._stop(state, f"IPOPT: {res['status']}")
            return cmd, Status(st.kind, st.reason, res["time"], res["iterations"])
        N, nx, nu = self.cfg.horizon, self.model.nx, 2
        z = res["z"]
        us = z[(N + 1) * nx:(N + 1) * nx + N * nu].reshape(N, nu)
        # Warm start: the solution itself (the next call is one control period later).
        self.z0, self.lam_g0 = z, res["lam_g"]
        self.u_applied = us[0].copy()
        self.last_solution = dict(z=z, u=us, x=z[: (N + 1) * nx].reshape(N + 1, nx))
        p = self.params
        steer = float(np.clip(np.clip(state.steer, -p.max_steer, p.max_steer)
                              + us[0, 1] * self.cfg.dt_ctrl, -p.max_steer, p.max_steer))
        return Command(steer, float(us[0, 0])), Status(OK, "", res["time"], res["iterations"],
                                                       res["time"])


# --- baselines -------------------------------------------------------------------------------


@dataclass(frozen=True)
class PIDConfig:
    kp: float = 1.0
    """Speed error gain [1/s]."""
    ki: float = 0.1
    """Integral gain [1/s^2]."""
    kd: float = 0.0
    """Derivative gain [-]."""
    preview: float = 0.3
    """The speed reference is read this far ahead [s] (the actuator lag)."""


class _SpeedPID:
    def __init__(self, cfg: PIDConfig) -> None:
        self.cfg, self.integral, self.prev_err, self.prev_t = cfg, 0.0, 0.0, None

    def track(self, reference: Reference, v: float, t: float) -> float:
        """Acceleration command for the reference speed ``preview`` seconds ahead, with the
        reference's own acceleration as feed-forward."""
        lead = t + self.cfg.preview
        ref = reference.sample(np.array([lead, lead + 0.1]))
        return self(ref[0, 3], (ref[1, 3] - ref[0, 3]) / 0.1, v, t)

    def __call__(self, v_ref: float, a_ref: float, v: float, t: float) -> float:
        err = v_ref - v
        dt = 0.05 if self.prev_t is None else max(t - self.prev_t, 1e-3)
        self.integral = float(np.clip(self.integral + err * dt, -5, 5))
        deriv = (err - self.prev_err) / dt if self.prev_t is not None else 0.0
        self.prev_err, self.prev_t = err, t
        return a_ref + self.cfg.kp * err + self.cfg.ki * self.integral + self.cfg.kd * deriv


@dataclass(frozen=True)
class PurePursuitConfig:
    lookahead_time: float = 0.6
    """Look-ahead distance per m/s [s]."""
    min_lookahead: float = 3.0
    """Smallest look-ahead [m]."""
    pid: PIDConfig = field(default_factory=PIDConfig)


class PurePursuitTracker(Tracker):
    """Pure pursuit on the reference path (from the rear axle) + PID on the reference speed,
    the kind of tracker Bench2Drive's agents use."""

    def __init__(self, params: BicycleParams, cfg: PurePursuitConfig = PurePursuitConfig()):
        super().__init__(params)
        self.cfg = cfg
        self.pid = _SpeedPID(cfg.pid)

    def reset(self) -> None:
        super().reset()
        self.pid = _SpeedPID(self.cfg.pid)

    def _track(self, state, reference, t):
        p, c = self.params, self.cfg
        rear = np.array([state.x, state.y]) - p.rear_to_ref * np.array(
            [math.cos(state.yaw), math.sin(state.yaw)])
        ts = t + np.arange(0.0, 6.0, 0.05)
        path = reference.sample(ts)
        # Rear-axle path of the reference: the centre path shifted back along its yaw.
        path_rear = path[:, :2] - p.rear_to_ref * np.c_[np.cos(path[:, 2]), np.sin(path[:, 2])]
        d = np.linalg.norm(path_rear - rear, axis=1)
        i0 = int(np.argmin(d))
        look = max(c.min_lookahead, c.lookahead_time * max(state.v, 0.0))
        ahead = np.flatnonzero((np.arange(len(d)) >= i0) & (d >= look))
        j = ahead[0] if len(ahead) else len(d) - 1
        dx, dy = path_rear[j] - rear
        alpha = math.atan2(dy, dx) - state.yaw
        dist = max(math.hypot(dx, dy), 1e-3)
        steer = math.atan(2 * p.wheelbase * math.sin(alpha) / dist)
        return self._clipped(steer, self.pid.track(reference, state.v, t)), Status(OK)


@dataclass(frozen=True)
class StanleyConfig:
    k: float = 1.5
    """Cross-track gain [1/s]."""
    k_soft: float = 1.0
    """Softening speed [m/s]."""
    pid: PIDConfig = field(default_factory=PIDConfig)


class StanleyTracker(Tracker):
    """Stanley (front-axle heading + cross-track law) + PID speed control."""

    def __init__(self, params: BicycleParams, cfg: StanleyConfig = StanleyConfig()) -> None:
        super().__init__(params)
        self.cfg = cfg
        self.pid = _SpeedPID(cfg.pid)

    def reset(self) -> None:
        super().reset()
        self.pid = _SpeedPID(self.cfg.pid)

    def _track(self, state, reference, t):
        p, c = self.params, self.cfg
        lf = p.wheelbase - p.rear_to_ref
        front = np.array([state.x, state.y]) + lf * np.array([math.cos(state.yaw),
                                                              math.sin(state.yaw)])
        path = reference.sample(t + np.arange(-1.0, 6.0, 0.02))
        path_front = path[:, :2] + lf * np.c_[np.cos(path[:, 2]), np.sin(path[:, 2])]
        i = int(np.argmin(np.linalg.norm(path_front - front, axis=1)))
        yaw_path = path[i, 2]
        e = front - path_front[i]
        cross = -math.sin(yaw_path) * e[0] + math.cos(yaw_path) * e[1]  # left positive
        heading_err = math.atan2(math.sin(yaw_path - state.yaw), math.cos(yaw_path - state.yaw))
        steer = heading_err + math.atan2(-c.k * cross, c.k_soft + max(state.v, 0.0))
        return self._clipped(steer, self.pid.track(reference, state.v, t)), Status(OK)
