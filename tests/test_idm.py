"""The one IDM (sim.idm): closed-form values of both forms, the desired-gap floors, and the
two drivers that use it (experts: IDM+, rule planners: standard IDM)."""

import numpy as np
import pytest

from sim.idm import gap_term, idm, idm_plus, interaction, speed_term

A, B, T, S0 = 1.5, 2.0, 1.5, 2.0


def test_interaction_is_zero_at_the_equilibrium_gap_and_minus_three_a_at_half_of_it():
    v = np.array(10.0)
    gap = S0 + v * T  # closing speed 0: s* = s0 + v T
    assert abs(float(interaction(v, gap, 0.0, A, B, T, S0))) < 1e-12
    # Half the gap: (s*/s)^2 = 4 -> a (1 - 4)
    assert float(interaction(v, gap / 2, 0.0, A, B, T, S0)) == pytest.approx(-3 * A)


def test_standard_idm_on_a_free_road_reaches_zero_at_the_desired_speed():
    v0 = 12.0
    assert float(idm(v0, v0, np.inf, 0.0, A, B, T, S0)) == pytest.approx(0.0, abs=1e-12)
    assert float(idm(0.0, v0, np.inf, 0.0, A, B, T, S0)) == pytest.approx(A)
    # Half the desired speed: a (1 - 1/16).
    assert float(idm(v0 / 2, v0, np.inf, 0.0, A, B, T, S0)) == pytest.approx(A * 15 / 16)


def test_idm_plus_is_the_minimum_of_free_road_and_interaction():
    rng = np.random.default_rng(0)
    v, v0 = rng.uniform(0, 15, 200), rng.uniform(1, 15, 200)
    gap, dv = rng.uniform(1, 80, 200), rng.uniform(-5, 5, 200)
    out = idm_plus(v, v0, gap, dv, A, B, T, S0)
    free = np.where(v <= v0, A * (1 - (v / v0) ** 4), np.maximum(-B, v0 - v))
    assert np.allclose(out, np.minimum(free, interaction(v, gap, dv, A, B, T, S0)))
    # Above the desired speed on a free road it slows by at most b, not by (v/v0)^4.
    assert float(idm_plus(20.0, 10.0, np.inf, 0.0, A, B, T, S0)) == pytest.approx(-B)
    assert float(idm(20.0, 10.0, np.inf, 0.0, A, B, T, S0)) == pytest.approx(A * (1 - 16))


def test_desired_gap_floors_differ_only_while_the_leader_pulls_away():
    v, gap = 10.0, 30.0
    closing = 2.0  # approaching: both floors inactive, the same s*
    assert gap_term(v, gap, closing, A, B, T, S0) == pytest.approx(
        gap_term(v, gap, closing, A, B, T, S0, floor="total"))
    # The leader 20 m/s faster: the dynamic part is negative. Treiber keeps s* = s0; the
    # total floor lets s* fall to max(s0 + v T + v dv / (2 sqrt(ab)), 0) = 0 here.
    away = -20.0
    assert gap_term(v, gap, away, A, B, T, S0) == pytest.approx((S0 / gap) ** 2)
    dyn = S0 + v * T + v * away / (2 * np.sqrt(A * B))
    assert dyn < 0
    assert gap_term(v, gap, away, A, B, T, S0, floor="total") == 0.0
    with pytest.raises(ValueError, match="floor"):
        gap_term(v, gap, 0.0, A, B, T, S0, floor="none")


def test_speed_term_floors_the_desired_speed():
    assert speed_term(0.05, 0.0) == pytest.approx((0.05 / 0.1) ** 4)
