"""The tracking MPC: QP against IPOPT, RTI against the NMPC, closed loop on MuJoCo, failures."""

import math

import numpy as np
import pytest

from experiments.bench.tracking import manoeuvres, run_suite, suite_world
from mpc.model import BicycleParams, discretise
from mpc.reference import Reference
from mpc.tracking import (
    FALLBACK_SHIFTED,
    FALLBACK_STOP,
    OK,
    MPCConfig,
    MPCTracker,
    NMPCTracker,
    PurePursuitTracker,
    StanleyTracker,
    TrackerState,
    full_p,
)


@pytest.fixture(scope="module")
def params():
    return BicycleParams.load()


def _random_reference(rng, t0=0.0):
    """A feasible reference: a gentle arc at a moderate speed, poses at 0.5 s."""
    v = rng.uniform(3.0, 15.0)
    kappa = rng.uniform(-0.05, 0.05)
    t = t0 + 0.5 * np.arange(8)
    s = v * (t - t0)
    yaw = kappa * s
    if abs(kappa) > 1e-6:
        x, y = np.sin(yaw) / kappa, (1 - np.cos(yaw)) / kappa
    else:
        x, y = s, 0 * s
    return Reference(t, np.c_[x, y, yaw]), v


def test_osqp_matches_ipopt_on_the_same_qp(params, rng):
    import casadi as ca

    mpc = MPCTracker(params, MPCConfig(eps=1e-7, max_iter=20000))
    for _ in range(3):
        ref, v = _random_reference(rng)
        state = TrackerState(x=rng.normal(0, 0.3), y=rng.normal(0, 0.3), yaw=rng.normal(0, 0.05),
                             v=v + rng.normal(0, 0.5), steer=rng.normal(0, 0.02))
        mpc.reset()
        qp = mpc.build(state, ref, 0.0)
        mpc.solver.update(q=qp["q"], l=qp["l"], u=qp["u"], Ax=qp["Ax"])
        z = mpc.solver.solve(raise_error=False).x
        A = mpc.qp.A.copy()
        A.data = qp["Ax"]
        P = full_p(mpc.qp.P)
        x = ca.SX.sym("x", mpc.qp.nz)
        nlp = {"x": x, "f": 0.5 * ca.mtimes([x.T, ca.DM(P), x]) + ca.dot(ca.DM(qp["q"]), x),
               "g": ca.mtimes(ca.DM(A), x)}
        solver = ca.nlpsol("qp", "ipopt", nlp, {"ipopt.print_level": 0, "print_time": 0,
                                                "ipopt.sb": "yes", "ipopt.tol": 1e-10})
        lbg, ubg = np.maximum(qp["l"], -1e20), np.minimum(qp["u"], 1e20)
        sol = solver(x0=z, lbg=lbg, ubg=ubg)
        f_ipopt, f_osqp = float(sol["f"]), mpc.qp.cost(z, qp["q"])
        # The objective carries a large constant-free offset; compare on |f| scale.
        assert abs(f_osqp - f_ipopt) / max(abs(f_ipopt), 1.0) < 1e-3


def test_rti_first_command_is_close_to_the_nmpc(params, rng):
    cfg = MPCConfig()
    for _ in range(4):
        ref, v = _random_reference(rng)
        state = TrackerState(x=rng.normal(0, 0.2), y=rng.normal(0, 0.2),
                             yaw=rng.normal(0, 0.03), v=v, steer=0.0)
        mpc, nmpc = MPCTracker(params, cfg), NMPCTracker(params, cfg)
        for k in range(3):  # a few RTI iterations at the same instant converge to the NLP
            mpc.prev_t = 0.0 if k else -np.inf  # relinearise along the last solution
            mpc.last_steer, mpc.u_applied = None, np.zeros(2)  # the same problem each time
            c_rti, s_rti = mpc.command(state, ref, 0.0)
        c_nl, s_nl = nmpc.command(state, ref, 0.0)
        assert s_rti.ok and s_nl.ok
        assert abs(c_rti.steer - c_nl.steer) < 0.01
        assert abs(c_rti.accel - c_nl.accel) < 0.1


def test_dynamic_model_tends_to_kinematic_with_stiff_tyres(params):
    # Neutral steer (l_f = l_r, equal stiffness) and stiff tyres: the slip angles vanish and
    # the dynamic bicycle follows the kinematic one.
    from dataclasses import replace

    stiff = replace(params, cornering_front=1e6, cornering_rear=1e6)
    kin, dyn = discretise(stiff, 0.05, 5, "kinematic"), discretise(stiff, 0.002, 5, "dynamic")
    us = np.tile([0.5, 0.02], (60, 1))
    xk = kin.simulate(np.array([0, 0, 0, 8.0, 0.0, 0.0]), us)
    xd = dyn.simulate(np.array([0, 0, 0, 8.0, 0.0, 0.0, 0.0, 0.0]), np.repeat(us, 25, 0))[::25]
    assert np.max(np.abs(xk[:, :2] - xd[:, :2])) < 0.1


def test_dynamic_model_is_stable_at_standstill(params):
    # At standstill the lateral modes decay at ~ -100/s: one RK4 step of 0.1 s would blow
    # them up (|lambda dt| ~ 11 > 2.8); the model is discretised with sub-steps instead.
    dyn = discretise(params, 0.1, 5, "dynamic")
    xs = dyn.simulate(np.array([0, 0, 0, 0.0, 0.5, 0.3, 0.0, 0.0]), np.zeros((20, 2)))
    lateral = np.abs(xs[:, 4:6])
    assert np.all(np.isfinite(xs)) and np.all(lateral[1:] <= lateral[:-1] + 1e-12)
    assert np.all(lateral[-1] < 1e-3)


def test_dynamic_mpc_tracks_stop_and_go(params):
    mpc = MPCTracker(params, MPCConfig(kind="dynamic"))
    (res,) = run_suite(mpc, names=["stop_and_go"])
    assert res.fallbacks == 0 and res.rms_speed <= 0.3 and res.rms_lateral <= 0.15


@pytest.fixture(scope="module")
def suite_results(params):
    world = suite_world()
    return {name: run_suite(tracker, world) for name, tracker in [
        ("mpc", MPCTracker(params)), ("pure_pursuit", PurePursuitTracker(params)),
        ("stanley", StanleyTracker(params))]}


def test_mpc_tracks_the_suite_on_mujoco(suite_results, params):
    assert [r.name for r in suite_results["mpc"]] == [m.name for m in manoeuvres()]
    for r in suite_results["mpc"]:
        assert r.rms_lateral <= 0.15, r
        assert r.rms_heading <= 0.05, r
        assert r.rms_speed <= 0.3, r
        assert r.fallbacks == 0
        assert r.max_steer <= params.max_steer + 1e-3
        assert r.max_steer_rate <= params.max_steer_rate * 1.15
        assert params.min_accel - 1e-6 <= r.min_accel and r.max_accel <= params.max_accel + 1e-6


def test_mpc_beats_both_baselines_on_lateral_error(suite_results):
    lateral = {k: np.mean([r.rms_lateral for r in v]) for k, v in suite_results.items()}
    assert lateral["mpc"] < lateral["pure_pursuit"]
    assert lateral["mpc"] < lateral["stanley"]


def _state(**kw):
    base = dict(x=0.0, y=0.0, yaw=0.0, v=8.0, steer=0.01, accel=0.0)
    base.update(kw)
    return TrackerState(**base)


def test_sudden_stop_keeps_the_jerk_near_its_soft_limit(params):
    # The reference stops from 10 m/s within 1.6 s (6.25 m/s^2): the plan brakes to the
    # deceleration limit, its command changing by at most ~ max_jerk (soft: 15 % over).
    t = 0.5 * np.arange(7)
    x = np.where(t < 1.6, 10 * t - 6.25 * t ** 2 / 2, 8.0)
    mpc = MPCTracker(params)
    _, status = mpc.command(TrackerState(0, 0, 0, 10.0, 0, 0), Reference(t, np.c_[x, 0 * t, 0 * t]),
                            0.0)
    a = mpc.last_solution["u"][:, 0]
    jerk = np.abs(np.diff(np.r_[0.0, a])) / mpc.cfg.dt
    assert status.ok and a.min() <= params.min_accel + 0.1
    assert jerk.max() <= 1.15 * params.max_jerk


def test_failures_fall_back_with_a_status_and_finite_commands(params, rng):
    mpc = MPCTracker(params)
    ref, _ = _random_reference(rng)
    cmd, st = mpc.command(_state(), ref, 0.0)
    assert st.kind == OK
    # Reference unusable (None stands for one that failed validation): shifted solution.
    cmd, st = mpc.command(_state(), None, 0.05)
    assert st.kind == FALLBACK_SHIFTED and math.isfinite(cmd.steer) and math.isfinite(cmd.accel)
    # Non-finite state: a comfortable stop, never NaN.
    cmd, st = mpc.command(_state(x=float("nan")), ref, 0.1)
    assert st.kind == FALLBACK_STOP and cmd.accel < 0 and math.isfinite(cmd.steer)
    cmd, st = mpc.command(_state(steer=float("inf")), ref, 0.15)
    assert st.kind == FALLBACK_STOP and math.isfinite(cmd.steer)
    # Long after the last solution, the shifted one is used up: stop.
    cmd, st = mpc.command(_state(), None, 10.0)
    assert st.kind == FALLBACK_STOP and cmd.accel < 0


def test_solver_failure_falls_back_and_cold_starts(params, rng):
    mpc = MPCTracker(params, MPCConfig(max_iter=1))  # OSQP cannot finish in one iteration
    ref, _ = _random_reference(rng)
    cmd, st = mpc.command(_state(), ref, 0.0)
    assert st.kind == FALLBACK_STOP and "OSQP" in st.reason and mpc._cold
    assert math.isfinite(cmd.steer) and math.isfinite(cmd.accel)
    good = MPCTracker(params)
    good.command(_state(), ref, 0.0)
    good.solver.update_settings(max_iter=1)
    cmd, st = good.command(_state(), ref, 0.05)
    assert st.kind == FALLBACK_SHIFTED and "max" in st.reason.lower()


@pytest.mark.parametrize("poses,times,match", [
    (np.zeros((1, 3)), np.zeros(1), "too short"),
    (np.array([[0, 0, 0], [np.nan, 0, 0]]), np.array([0.0, 0.5]), "NaN"),
    (np.zeros((3, 2)), np.arange(3.0), r"\(T, 3\)"),
    (np.zeros((3, 3)), np.array([0.0, 0.0, 1.0]), "increasing")])
def test_bad_references_are_rejected(poses, times, match):
    with pytest.raises(ValueError, match=match):
        Reference(times, poses)


def test_reference_from_plan_is_in_the_world_frame():
    plan = np.c_[5.0 * np.arange(1, 7), np.zeros(6), np.zeros(6)]  # 10 m/s straight ahead
    ref = Reference.from_plan(plan, 0.5, np.array([10.0, 5.0]), np.pi / 2, t0=2.0)
    s = ref.sample(np.array([2.0, 3.0, 6.0]))
    assert np.allclose(s[:, :2], [[10, 5], [10, 15], [10, 45]], atol=1e-6)
    assert np.allclose(s[:, 3], 10.0, atol=1e-6) and np.allclose(s[:, 2], np.pi / 2)


def test_tabulated_reference_matches_the_spline():
    """Reference.sample reads a 0.01 s table of the spline: within 1e-3 of the spline."""
    t = np.arange(7) * 0.5
    poses = np.c_[10 * t + 0.3 * t ** 3, 2 * np.sin(t), 0.2 * t]
    ref = Reference(t, poses)
    q = np.linspace(0.0, 3.0, 301)
    out = ref.sample(q)
    assert np.max(np.abs(out[:, :2] - ref._spline(q))) < 1e-3
    assert np.max(np.abs(out[:, 3] - np.hypot(*ref._spline(q, 1).T))) < 1e-2


def test_buffer_evaluation_matches_the_casadi_call():
    model = discretise(BicycleParams(), 0.1, 30)
    rng = np.random.default_rng(0)
    xs, us = rng.normal(size=(30, 6)), rng.normal(size=(30, 2))
    fast = model.evaluator()(xs, us)
    slow = model.linearised(xs.T, us.T).full().T
    assert np.allclose(fast, slow, atol=1e-12)
    A, B, c = model.split(fast)
    assert A.shape == (30, 6, 6) and B.shape == (30, 6, 2) and c.shape == (30, 6)


def test_reference_from_a_plan_starts_at_the_ego_state():
    """With the ego's speed the spline leaves the current pose along its heading at that
    speed, whatever the plan's first poses say; without it (natural spline) it does not."""
    from mpc.reference import Reference

    yaw0, v0 = 0.7, 8.0
    # A plan whose first step bends away from the heading (a plan with a heading error).
    plan = np.array([[4.0, 0.6, 0.15], [8.0, 1.4, 0.2], [12.0, 2.4, 0.25], [16.0, 3.4, 0.25]])
    ref = Reference.from_plan(plan, 0.5, np.array([3.0, -2.0]), yaw0, 10.0, speed=v0)
    x, y, yaw, v = ref.sample(np.array([10.0]))[0]
    assert np.allclose([x, y, yaw], [3.0, -2.0, yaw0], atol=1e-9)
    assert abs(v - v0) < 1e-6
    vel = ref._spline(10.0, 1)  # the spline's own start velocity
    assert np.allclose(vel, v0 * np.array([np.cos(yaw0), np.sin(yaw0)]), atol=1e-9)
    free = Reference.from_plan(plan, 0.5, np.array([3.0, -2.0]), yaw0, 10.0)
    fv = free._spline(10.0, 1)
    assert abs(np.arctan2(fv[1], fv[0]) - yaw0) > 0.02 or abs(np.hypot(*fv) - v0) > 0.5
    with pytest.raises(ValueError, match="start_speed"):
        Reference.from_plan(plan, 0.5, np.zeros(2), 0.0, 0.0, speed=float("nan"))


def test_the_compiled_linearisation_gives_the_virtual_machines_numbers(tmp_path, monkeypatch):
    """mpc.model.compiled: the C build of the mapped linearisation returns exactly what
    CasADi's virtual machine does (both models, random states and inputs); without a C
    compiler the function itself is used."""
    import mpc.model as mm

    monkeypatch.setenv(mm.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(mm, "_COMPILED", {})
    rng = np.random.default_rng(3)
    for kind in ("kinematic", "dynamic"):
        m = mm.discretise(BicycleParams.load(), 0.1, 8, kind)
        fast = mm.compiled(m.linearised)
        assert fast is not m.linearised and list(tmp_path.glob("*.so"))
        X, U = rng.normal(size=(m.nx, 8)), rng.normal(size=(2, 8))
        assert np.array_equal(np.asarray(m.linearised(X, U)), np.asarray(fast(X, U)))
        ev = m.evaluator()  # the MPC's buffer evaluation goes through the compiled one
        assert np.array_equal(ev(X.T.copy(), U.T.copy()),
                              np.asarray(m.linearised(X, U)).T)
    monkeypatch.setattr(mm.shutil, "which", lambda name: None)
    m = mm.discretise(BicycleParams.load(), 0.1, 8)
    assert mm.compiled(m.linearised) is m.linearised


# -- the RTI step's glue: faster, the same numbers -----------------------------------------------


def test_rounding_helper_is_numpys_round():
    from mpc.tracking import _round

    vals = [0.5, 1.5, 2.5, -0.5, -2.5, -0.3, 0.3, 0.0, -0.0, 7.5, 1e17, math.nan, math.inf,
            -math.inf, *np.random.default_rng(0).normal(0.0, 3.0, 2000)]
    for v in vals:
        assert np.array(_round(float(v))).tobytes() == np.round(np.float64(v)).tobytes(), v


def test_reference_sampling_in_order_equals_the_general_path():
    """``ascending=True`` checks only the last time against the end: for sorted times
    (before the start, inside, past the end) the same bytes as the unsorted path, which
    handles any order."""
    t = np.arange(7) * 0.5
    ref = Reference(t, np.c_[10 * t + 0.3 * t ** 3, 2 * np.sin(t), 0.2 * t])
    q = np.linspace(-0.7, 4.9, 57)
    assert ref.sample(q, ascending=True).tobytes() == ref.sample(q).tobytes()
    perm = np.random.default_rng(0).permutation(len(q))
    assert ref.sample(q[perm]).tobytes() == ref.sample(q)[perm].tobytes()


def test_stacked_matrix_data_equals_the_split_jacobians(params):
    for kind in ("kinematic", "dynamic"):
        mpc = MPCTracker(params, MPCConfig(horizon=12, kind=kind))
        rng = np.random.default_rng(1)
        stacked = mpc._linearise(rng.normal(size=(12, mpc.nx)), rng.normal(size=(12, 2))).copy()
        A, B, _ = mpc.model.split(stacked)
        qp = mpc.qp  # the entries placed one Jacobian at a time, as the QP's slots name them
        want = qp.A_template.copy()
        want[qp.slot_a] = -A.reshape(12, -1)[:, qp._a_flat].reshape(-1)
        want[qp.slot_b] = -B.reshape(12, -1)[:, qp._b_flat].reshape(-1)
        assert qp.matrix_data(stacked).tobytes() == want.tobytes()


def test_direct_osqp_calls_give_the_public_wrappers_commands(params):
    """The RTI step calls OSQP's extension object directly (mpc.tracking.MPCTracker): over
    two manoeuvres of the suite, both models, the commands and errors are the bytes the
    public update / solve give."""
    world = suite_world()
    for kind in ("kinematic", "dynamic"):
        fast = MPCTracker(params, MPCConfig(kind=kind))
        assert fast._ext is not None, "this OSQP has no extension object: the public calls run"
        slow = MPCTracker(params, MPCConfig(kind=kind))
        slow._ext = None
        names = ["lane_change_15mps", "stop_and_go"]
        for a, b in zip(run_suite(fast, world, names), run_suite(slow, world, names),
                        strict=True):
            for k in ("commands", "lateral", "heading", "speed"):
                assert a.log[k].tobytes() == b.log[k].tobytes(), (kind, a.name, k)
