"""experiments.kit.stats on hand-made data with known answers."""

import math

import numpy as np
import pytest

from experiments.kit.stats import (
    components,
    detectable,
    diff_variance,
    expected_by_chance,
    holm,
    paired_bootstrap,
    seeds_needed,
)


def test_holm_by_hand():
    # sorted 0.01, 0.03, 0.04, 0.5 -> 4 x 0.01, 3 x 0.03, max(2 x 0.04, 0.09), max(0.5, ...)
    assert holm([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert holm([0.2, None, 0.9]) == [pytest.approx(0.4), None, pytest.approx(0.9)]
    assert holm([0.6, 0.7]) == [1.0, 1.0]  # capped at 1
    assert holm([]) == []
    assert expected_by_chance(10) == pytest.approx(0.5)


def test_paired_bootstrap_known_shift_and_no_difference():
    rng = np.random.default_rng(0)
    ref = rng.uniform(0.5, 1.0, size=(3, 30))
    shifted = paired_bootstrap(ref, ref + 0.1)
    # Each side's seeds are resampled on their own, so the seeds' spread (about 0.03 per
    # seed mean here) widens the interval around the shift of 0.1; it stays above 0.
    assert shifted["diff"] == pytest.approx(0.1)
    assert 0 < shifted["ci95"][0] < 0.1 < shifted["ci95"][1] and shifted["p"] < 0.01
    # Seeds alike (one row repeated): every draw's difference is exactly the shift, so the
    # p-value is at its floor, 1 / n_boot.
    alike = np.repeat(ref[:1], 3, 0)
    exact = paired_bootstrap(alike, alike + 0.1)
    assert exact["ci95"] == pytest.approx([0.1, 0.1]) and exact["p"] == pytest.approx(1e-4)
    same = paired_bootstrap(ref, ref)
    assert same["diff"] == 0.0 and same["ci95"][0] < 0 < same["ci95"][1]
    assert same["p"] > 0.5
    constant = paired_bootstrap(np.ones((2, 5)), np.ones((3, 5)))
    assert constant["p"] == 1.0 and constant["ci95"] == [0.0, 0.0]
    with pytest.raises(ValueError, match="scenes"):
        paired_bootstrap(ref, ref[:, :10])
    with pytest.raises(ValueError, match="seeds, scenes"):
        paired_bootstrap(ref[0], ref[0])


def test_variance_components_of_an_additive_table():
    seed_eff = np.array([-0.1, 0.0, 0.1])  # variance (ddof 1) 0.01
    scene_eff = np.linspace(-0.2, 0.2, 5)
    x = 0.8 + seed_eff[:, None] + scene_eff[None, :]
    comp = components(x, x + 0.05)
    assert comp["seed"] == pytest.approx([0.01, 0.01])
    assert comp["residual"] == pytest.approx([0.0, 0.0], abs=1e-15)
    assert comp["scene"][0] == pytest.approx(scene_eff.var(ddof=1))
    assert comp["scene_x_variant"] == pytest.approx(0.0, abs=1e-15)  # the same shift
    # The paired difference's variance at 3 seeds: 2 x 0.01 / 3; the detectable difference
    # (alpha 0.05, power 0.8): (1.95996 + 0.84162) x sqrt(0.02 / 3).
    assert diff_variance(comp, 3, 5) == pytest.approx(0.02 / 3)
    assert detectable(comp, 3, 5) == pytest.approx(2.80158 * math.sqrt(0.02 / 3), rel=1e-4)
    # 0.05 needs 2.80158^2 x 0.02 / 0.05^2 = 62.8 -> 63 seeds.
    assert seeds_needed(comp, 0.05, 5) == 63
    assert seeds_needed(comp, 1e-4, 5, most=50) is None


def test_welch_comparison_reports_what_it_could_detect():
    """compare's detectable difference: (z_0.975 + z_0.8) times the standard error of the
    difference of the means; a non-significant claim prints it."""
    import math

    from experiments.kit.stats import compare
    from experiments.studies.report import _sig

    c = compare([0.0, 1.0, 2.0], [0.1, 1.1, 2.1], higher_is_better=True)
    se = math.sqrt(1.0 / 3 + 1.0 / 3)  # each side's variance is 1
    assert c["detectable"] == pytest.approx((1.959964 + 0.841621) * se, rel=1e-5)
    assert not c["significant"] and "detects a difference of 2.287" in _sig(c)
    assert compare([1.0], [2.0, 3.0], True)["detectable"] is None  # no test, no power


def test_welch_p_is_scipys_and_nearly_equal_values_raise_no_warning():
    """compare's p is Welch's (scipy.stats.ttest_ind with equal_var=False); values equal up to
    their last bit (the means of equal scores) count as no spread, without scipy's
    'catastrophic cancellation' warning, which `make run` printed before."""
    import warnings

    from scipy import stats

    from experiments.kit.stats import compare

    a, b = [0.61, 0.72, 0.55, 0.8], [0.7, 0.91, 0.66]
    assert compare(a, b, True)["p"] == pytest.approx(
        stats.ttest_ind(b, a, equal_var=False).pvalue, rel=1e-9)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        c = compare([0.75, 0.75 + 1e-16, 0.75], [0.75, 0.75, 0.75 - 1e-16], True)
    assert c["p"] is None and c["reason"] == "no spread on either side"
