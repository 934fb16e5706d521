"""The Intelligent Driver Model, the one longitudinal driver of the project, in the two
forms it drives with.

- :func:`idm` is the standard, additive IDM (Treiber, Hennecke & Helbing 2000),
  ``a [1 - (v / v0)^4 - (s* / s)^2]``, as nuPlan's PDM-Closed simulates its proposals
  (planners.rules).
- :func:`idm_plus` is IDM+ (Schakel, Knoop & van Arem 2010), the minimum of the free-road
  and the interaction acceleration, which the expert drivers use (sim.experts): a
  vehicle far behind its leader accelerates as on a free road. Above the desired speed it
  slows gently, by ``max(-b, v0 - v)``, instead of the free-road term's steep ``(v/v0)^4``.

Speeds v, v0 [m/s], the gap s [m] (bumper to bumper; floored at 0.1 m), the closing speed
dv = v - v_leader [m/s], the maximum acceleration a and comfortable deceleration b
[m/s^2], the time headway T [s] and the minimum gap s0 [m]. Every argument may be a scalar
or an array (broadcast), so that one call serves a fleet of vehicles or of proposals.
"""

from __future__ import annotations

import numpy as np


def gap_term(v, gap, dv, a, b, headway, s0, *, floor: str = "dynamic"):
    """IDM's interaction term (s* / s)^2 with the desired gap
    s* = s0 + v T + v dv / (2 sqrt(a b)).

    ``floor`` says where s* is kept from going below what a stopped queue keeps:
    ``"dynamic"`` floors the dynamic part ``v T + v dv / (2 sqrt(a b))`` at 0, so s* >= s0
    (Treiber's form); ``"total"`` floors only s* itself at 0 (nuPlan's IDM, whose s* may
    drop below s0 while the leader pulls away). An infinite gap (no leader) gives 0.
    """
    if floor == "dynamic":
        s_star = s0 + np.maximum(v * headway + v * dv / (2 * np.sqrt(a * b)), 0.0)
    elif floor == "total":
        s_star = np.maximum(s0 + v * headway + v * dv / (2 * np.sqrt(a * b)), 0.0)
    else:
        raise ValueError(f"gap_term: floor must be 'dynamic' or 'total', got {floor!r}")
    return (s_star / np.maximum(gap, 0.1)) ** 2


def speed_term(v, v0):
    """IDM's free-road term (v / v0)^4 (v0 floored at 0.1 m/s)."""
    return (v / np.maximum(v0, 0.1)) ** 4


def interaction(v, gap, dv, a, b, headway, s0):
    """The interaction acceleration a [1 - (s* / s)^2] alone (Treiber's s*), what MOBIL
    compares before and after a lane change."""
    return a * (1 - gap_term(v, gap, dv, a, b, headway, s0))


def idm(v, v0, gap, dv, a, b, headway, s0):
    """The standard IDM acceleration a [1 - (v / v0)^4 - (s* / s)^2] (nuPlan's s*)."""
    return a * (1 - speed_term(v, v0) - gap_term(v, gap, dv, a, b, headway, s0, floor="total"))


def idm_plus(v, v0, gap, dv, a, b, headway, s0):
    """IDM+: min(free-road, interaction) acceleration, gentle slowing above v0."""
    free = np.where(v <= v0, a * (1 - speed_term(v, v0)), np.maximum(-b, 1.0 * (v0 - v)))
    return np.minimum(free, interaction(v, gap, dv, a, b, headway, s0))
