"""The vehicle model of the MPC, written once in CasADi.

Kinematic bicycle about the footprint centre (the point planners and samples use), with the
steering angle and the realised acceleration as states:

    state  x = [px, py, yaw, v, delta, a]      (m, m, rad, m/s, rad, m/s^2)
    input  u = [a_cmd, delta_rate]             (m/s^2, rad/s)

    beta = atan(l_r / L * tan(delta))          slip angle at the reference point
    px' = v cos(yaw + beta),  py' = v sin(yaw + beta),  yaw' = v cos(beta) tan(delta) / L
    v' = a,  delta' = delta_rate,  a' = (a_cmd - a) / tau_a

``dynamic`` swaps in a dynamic bicycle with linear tyres (states px, py, yaw, vx, vy, r,
delta, a); it matches the kinematic one at low lateral acceleration and is an option for
studies at the handling limit. Both are discretised with RK4 and exported with their
Jacobians as CasADi Functions mapped over the horizon. The mapped linearisation, which the
RTI MPC evaluates at every control step, is compiled to C once per machine
(:func:`compiled`; the same numbers as CasADi's virtual machine, ~9x faster).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import subprocess
import tempfile
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import casadi as ca
import numpy as np

PARAMS_DIR = Path(__file__).parent / "params"


@dataclass(frozen=True)
class BicycleParams:
    """Parameters of the MPC's vehicle model (identified from MuJoCo: see ``fump sysid``)."""

    wheelbase: float = 2.8
    """Effective wheelbase L [m]."""
    rear_to_ref: float = 1.4
    """Distance from the rear axle to the reference point (footprint centre) [m]."""
    accel_lag: float = 0.1
    """First-order time constant from commanded to realised acceleration [s]."""
    max_steer: float = 0.6
    """Steering angle limit [rad]."""
    max_steer_rate: float = 0.7
    """Steering rate limit [rad/s]."""
    max_accel: float = 3.0
    """Acceleration command limit [m/s^2]."""
    min_accel: float = -8.0
    """Deceleration command limit [m/s^2] (negative)."""
    max_jerk: float = 8.0
    """Soft limit on the change of the acceleration command [m/s^3]."""
    mass: float = 1500.0
    """Mass [kg] (dynamic model)."""
    yaw_inertia: float = 2900.0
    """Yaw inertia [kg m^2] (dynamic model)."""
    cornering_front: float = 8.0e4
    """Front axle cornering stiffness [N/rad] (dynamic model)."""
    cornering_rear: float = 8.0e4
    """Rear axle cornering stiffness [N/rad] (dynamic model)."""

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f"BicycleParams.{f.name} must be a finite number, got {v!r}")
            if f.name != "min_accel" and v <= 0:
                raise ValueError(f"BicycleParams.{f.name} must be > 0, got {v}")
        if self.min_accel >= 0:
            raise ValueError(f"BicycleParams.min_accel must be < 0, got {self.min_accel}")
        if self.rear_to_ref >= self.wheelbase:
            raise ValueError("BicycleParams.rear_to_ref must be shorter than the wheelbase")

    @classmethod
    def load(cls, name: str = "car") -> "BicycleParams":
        """The identified parameters stored in ``mpc/params/{name}.json``."""
        path = PARAMS_DIR / f"{name}.json"
        if not path.is_file():
            raise ValueError(f"no identified parameters at {path}; run `fump sysid`")
        data = json.loads(path.read_text())
        known = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in data["params"].items() if k in known})

    def to_dict(self) -> dict:
        return asdict(self)


KINEMATIC_STATES = ("px", "py", "yaw", "v", "delta", "a")
"""The kinematic bicycle's state vector, in order (about the footprint centre)."""
DYNAMIC_STATES = ("px", "py", "yaw", "vx", "vy", "r", "delta", "a")
"""The dynamic bicycle's state vector, in order."""
INPUTS = ("a_cmd", "delta_rate")
"""Both models' input vector, in order."""


def state_names(nx: int) -> tuple[str, ...]:
    """The state names of the model with ``nx`` states."""
    for names in (KINEMATIC_STATES, DYNAMIC_STATES):
        if len(names) == nx:
            return names
    raise ValueError(f"no bicycle model has {nx} states")


def kinematic_ode(p: BicycleParams) -> ca.Function:
    x, u = ca.SX.sym("x", len(KINEMATIC_STATES)), ca.SX.sym("u", len(INPUTS))
    yaw, v, delta, a = x[2], x[3], x[4], x[5]
    beta = ca.atan(p.rear_to_ref / p.wheelbase * ca.tan(delta))
    xdot = ca.vertcat(v * ca.cos(yaw + beta), v * ca.sin(yaw + beta),
                      v * ca.cos(beta) * ca.tan(delta) / p.wheelbase, a, u[1],
                      (u[0] - a) / p.accel_lag)
    return ca.Function("kinematic_ode", [x, u], [xdot], ["x", "u"], ["xdot"])


def dynamic_ode(p: BicycleParams) -> ca.Function:
    """Dynamic bicycle, linear tyres; states px, py, yaw, vx, vy, r, delta, a."""
    x, u = ca.SX.sym("x", len(DYNAMIC_STATES)), ca.SX.sym("u", len(INPUTS))
    yaw, vx, vy, r, delta, a = x[2], x[3], x[4], x[5], x[6], x[7]
    lr = p.rear_to_ref
    lf = p.wheelbase - lr
    vx_s = ca.sqrt(vx * vx + 1.0)  # keeps the slip angles finite at standstill
    alpha_f = delta - ca.atan2(vy + lf * r, vx_s)
    alpha_r = -ca.atan2(vy - lr * r, vx_s)
    fyf, fyr = p.cornering_front * alpha_f, p.cornering_rear * alpha_r
    xdot = ca.vertcat(vx * ca.cos(yaw) - vy * ca.sin(yaw), vx * ca.sin(yaw) + vy * ca.cos(yaw),
                      r, a + r * vy,
                      (fyf * ca.cos(delta) + fyr) / p.mass - r * vx,
                      (lf * fyf * ca.cos(delta) - lr * fyr) / p.yaw_inertia,
                      u[1], (u[0] - a) / p.accel_lag)
    return ca.Function("dynamic_ode", [x, u], [xdot], ["x", "u"], ["xdot"])


RK4_STABLE = 2.5
"""Largest |lambda h| accepted for an RK4 sub-step (its stability limit on the negative real
axis is 2.785)."""


def stable_substeps(ode: ca.Function, nx: int, nu: int, dt: float) -> int:
    """RK4 sub-steps per step of length dt that keep the integration stable at standstill,
    where a model is stiffest: the dynamic bicycle's lateral modes there decay at ~ -100/s
    (cornering stiffness over mass times the 1 m/s speed floor), which one 0.1 s RK4 step
    turns into a blow-up. The kinematic model needs one."""
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    jac = ca.Function("ode_jacobian", [x, u], [ca.jacobian(ode(x, u), x)])
    lam = np.abs(np.linalg.eigvals(np.asarray(jac(np.zeros(nx), np.zeros(nu))))).max()
    return max(1, math.ceil(dt * lam / RK4_STABLE))


def rk4(ode: ca.Function, nx: int, nu: int, dt: float, substeps: int = 1) -> ca.Function:
    """RK4 over a step of length dt in ``substeps`` equal sub-steps: F(x, u) -> x_next."""
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    h, xk = dt / substeps, x
    for _ in range(substeps):
        k1 = ode(xk, u)
        k2 = ode(xk + h / 2 * k1, u)
        k3 = ode(xk + h / 2 * k2, u)
        k4 = ode(xk + h * k3, u)
        xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])


@dataclass
class DiscreteModel:
    """A discretised model: its step F, and F with its Jacobians mapped over N steps."""

    nx: int
    nu: int
    dt: float
    step: ca.Function
    """F(x, u) -> x_next."""
    linearised: ca.Function
    """Mapped over the horizon: (X (nx, N), U (nu, N)) -> one (nx*nx + nx*nu + nx, N) matrix,
    each column one step: A row-major, then B row-major, then c = F - A x - B u (one output,
    so one conversion to numpy per control step; see :meth:`split`)."""
    a_pattern: np.ndarray
    """(nx, nx) bool: the structural non-zeros of A = dF/dx (every other entry is zero for
    every state and input)."""
    b_pattern: np.ndarray
    """(nx, nu) bool: the structural non-zeros of B = dF/du."""

    def evaluator(self, compile: bool = True):
        """A low-overhead evaluation of :attr:`linearised` through CasADi's FunctionBuffer:
        ``f(xs (N, nx), us (N, nu)) -> (N, nx*nx + nx*nu + nx)`` row per step (the
        column-major (nx, N) inputs are the row-major (N, nx) arrays). The returned array
        is reused by the next call. ``compile``: through the C build of :func:`compiled`
        (the same numbers), else CasADi's virtual machine."""
        fn = compiled(self.linearised) if compile else self.linearised
        N = fn.size2_in(0)
        xb, ub = np.zeros(N * self.nx), np.zeros(N * self.nu)
        out = np.zeros((N, fn.size1_out(0)))
        buf, run = fn.buffer()
        buf.set_arg(0, memoryview(xb))
        buf.set_arg(1, memoryview(ub))
        buf.set_res(0, memoryview(out.reshape(-1)))

        def f(xs: np.ndarray, us: np.ndarray) -> np.ndarray:
            xb[:] = xs.reshape(-1)
            ub[:] = us.reshape(-1)
            run()
            if buf.ret() != 0:
                raise RuntimeError(f"CasADi evaluation of the linearisation failed "
                                   f"({buf.ret()})")
            return out

        f.keep = buf  # the buffer must live as long as the closure
        return f

    def split(self, stacked: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """A (N, nx, nx), B (N, nx, nu), c (N, nx) from the (N, ...) rows of
        :meth:`evaluator` (or the transposed output of :attr:`linearised`)."""
        nx, nu = self.nx, self.nu
        cols = stacked
        N = cols.shape[0]
        return (cols[:, :nx * nx].reshape(N, nx, nx),
                cols[:, nx * nx:nx * (nx + nu)].reshape(N, nx, nu), cols[:, nx * (nx + nu):])

    def simulate(self, x0: np.ndarray, us: np.ndarray) -> np.ndarray:
        """(N+1, nx) states from x0 under inputs (N, nu)."""
        xs = [np.asarray(x0, float)]
        for u in us:
            xs.append(np.asarray(self.step(xs[-1], u)).ravel())
        return np.array(xs)


def discretise(params: BicycleParams, dt: float, horizon: int,
               kind: str = "kinematic") -> DiscreteModel:
    if kind == "kinematic":
        ode, nx = kinematic_ode(params), len(KINEMATIC_STATES)
    elif kind == "dynamic":
        ode, nx = dynamic_ode(params), len(DYNAMIC_STATES)
    else:
        raise ValueError(f"model kind must be 'kinematic' or 'dynamic', got {kind!r}")
    nu = len(INPUTS)
    F = rk4(ode, nx, nu, dt, stable_substeps(ode, nx, nu, dt))
    x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
    fx = F(x, u)
    A, B = ca.jacobian(fx, x), ca.jacobian(fx, u)
    c = fx - ca.mtimes(A, x) - ca.mtimes(B, u)  # affine term of the linearisation
    # Row-major flattening so that a (N, nx, nx) reshape on the numpy side is a view.
    # Dense output (structural zeros stored), so that a raw buffer evaluation writes every
    # entry at its place (see DiscreteModel.evaluator).
    # Common subexpressions (RK4 stages shared by F, A and B) computed once: ~15 % fewer
    # instructions for the CasADi virtual machine.
    lin = ca.Function("lin", [x, u], [ca.cse(ca.densify(ca.vertcat(
        ca.reshape(A.T, -1, 1), ca.reshape(B.T, -1, 1), c)))])
    return DiscreteModel(nx=nx, nu=2, dt=dt, step=F, linearised=lin.map(horizon),
                         a_pattern=pattern(A), b_pattern=pattern(B))


CACHE_ENV = "FUMP_CACHE"
"""Environment variable of the cache folder of compiled CasADi functions (default
``~/.cache/fump-physics``)."""
_COMPILED: dict[str, ca.Function] = {}


def cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "fump-physics")


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` generated as C, compiled with the system's C compiler (``cc``, ``-O2``, no
    fast-math: the same double arithmetic as CasADi's virtual machine, checked in the tests)
    and loaded as a CasADi external; cached per process and on disk by the hash of the C
    source, so a machine compiles each function once (~0.3 s). Without a C compiler, or if
    compiling fails, ``fn`` itself (the virtual machine: same numbers, slower)."""
    cc = shutil.which(os.environ.get("CC", "cc")) or shutil.which("gcc")
    if cc is None:
        return fn
    with tempfile.TemporaryDirectory() as tmp:
        gen = ca.CodeGenerator("f.c", {"with_header": False})
        gen.add(fn)
        gen.generate(tmp + os.sep)
        source = (Path(tmp) / "f.c").read_bytes()
    key = hashlib.sha1(source + ca.__version__.encode()).hexdigest()[:16]
    if key in _COMPILED:
        return _COMPILED[key]
    lib = cache_dir() / f"{fn.name()}-{key}.so"
    try:
        if not lib.exists():
            lib.parent.mkdir(parents=True, exist_ok=True)
            src = lib.with_suffix(f".{os.getpid()}.c")
            part = lib.with_suffix(f".{os.getpid()}.part")
            src.write_bytes(source)
            try:
                subprocess.run([cc, "-O2", "-fPIC", "-shared", str(src), "-o", str(part)],
                               check=True, capture_output=True, timeout=120)
                os.replace(part, lib)  # atomic: another process sees all of it or nothing
            finally:
                src.unlink(missing_ok=True)
                part.unlink(missing_ok=True)
        ext = ca.external(fn.name(), str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return fn
    _COMPILED[key] = ext
    return ext


def pattern(m: ca.SX) -> np.ndarray:
    """The structural sparsity of a CasADi matrix as a bool array."""
    out = np.zeros(m.shape, bool)
    rows, cols = m.sparsity().get_triplet()
    out[rows, cols] = True
    return out
