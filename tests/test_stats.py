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


def test_t_quantiles_at_the_designs_degrees_of_freedom():
    """Seed terms only, equal on both sides: Welch-Satterthwaite gives 2 (S − 1) degrees of
    freedom, and the t line is (t_0.975 + t_0.8 at those df) times the same deviation: at 5
    seeds 15 % above the normal line."""
    from scipy.stats import t

    from experiments.kit.stats import design_df

    comp = {"seed": [0.01, 0.01], "residual": [0.0, 0.0], "scene": [0.0, 0.0],
            "scene_x_variant": 0.0}
    assert design_df(comp, 5, 100) == pytest.approx(8.0)
    sd = math.sqrt(0.02 / 5)
    assert detectable(comp, 5, 100, quantiles="t") == pytest.approx(
        (t.ppf(0.975, 8) + t.ppf(0.8, 8)) * sd)
    assert detectable(comp, 5, 100, quantiles="t") / detectable(comp, 5, 100) == pytest.approx(
        1.15, abs=0.01)
    # The scene term dominating: the df approach scenes − 1 and t meets z.
    scene = {**comp, "seed": [0.0, 0.0], "scene_x_variant": 0.01}
    assert design_df(scene, 5, 100) == pytest.approx(99.0)
    with pytest.raises(ValueError, match="quantiles 'w'"):
        detectable(comp, 5, 100, quantiles="w")


def test_reach_says_when_seeds_alone_cannot_and_what_would():
    from experiments.kit.stats import reach

    # The scene x variant term alone: 2.8 x sqrt(0.01 / 100) = 0.028 > 0.02 at 100 scenes.
    comp = {"seed": [0.001, 0.001], "residual": [0.0, 0.0], "scene": [0.0, 0.0],
            "scene_x_variant": 0.01}
    r = reach(comp, 0.02, seeds=5, scenes=100, quantiles="z")
    assert r["seeds_needed"] is None
    assert r["scene_term_detects"] == pytest.approx(2.80158 * 0.01, rel=1e-4)
    assert r["text"].startswith("not reachable by seeds at 100 scenes (the scene × variant "
                                "term alone detects 0.028)")
    # 200 scenes: 100 seeds still detect 2.8 x sqrt(0.002 / 100 + 0.01 / 200) = 0.023; 400:
    # 0.002 / S + 0.01 / 400 <= (0.02 / 2.80158)^2 from S = 78 on.
    assert r["combination"] == [78, 400]
    assert "78 seeds on 400 scenes would reach it" in r["text"]
    assert "at 5 seeds the seed term alone detects 0.056" in r["text"]  # 2.8 x 0.02
    ok = reach({**comp, "scene_x_variant": 0.0}, 0.05, seeds=5, scenes=100, quantiles="z")
    assert ok["seeds_needed"] == seeds_needed({**comp, "scene_x_variant": 0.0}, 0.05, 100)
    assert ok["text"].startswith(f"{ok['seeds_needed']} seeds per variant at 100 scenes")


def test_iqm_and_probability_of_improvement_on_hand_made_tables():
    from experiments.kit.stats import iqm, probability_of_improvement

    assert iqm([1, 2, 3, 4, 5, 6, 7, 100]) == pytest.approx(4.5)  # the middle four
    assert math.isnan(iqm([]))
    ref = np.array([[0.0, 0.5], [1.0, 0.5]])
    assert probability_of_improvement(ref, ref + 2) == 1.0
    assert probability_of_improvement(ref, ref) == 0.5
    # Scene 0: candidate 1 against reference 0 and 1 -> (1 + 0.5) / 2; scene 1: 0 against
    # 0.5 twice -> 0.
    assert probability_of_improvement(ref, np.array([[1.0, 0.0]])) == pytest.approx(0.375)
    with pytest.raises(ValueError, match="2 vs 3 scenes"):
        probability_of_improvement(ref, np.zeros((2, 3)))


def test_the_stratified_bootstrap_is_seeded_and_degenerate_without_spread():
    from experiments.kit.stats import stratified_bootstrap

    a, b = np.full((3, 4), 0.5), np.full((2, 4), 0.75)
    r = stratified_bootstrap(a, b, n_boot=200)
    assert r["mean"]["reference"] == {"point": 0.5, "ci95": [0.5, 0.5]}
    assert r["iqm"]["candidate"] == {"point": 0.75, "ci95": [0.75, 0.75]}
    assert r["probability_of_improvement"] == {"point": 1.0, "ci95": [1.0, 1.0]}
    rng = np.random.default_rng(1)
    x, y = rng.random((5, 30)), rng.random((5, 30)) + 0.1
    one, two = stratified_bootstrap(x, y, n_boot=300), stratified_bootstrap(x, y, n_boot=300)
    assert one == two
    lo, hi = one["mean"]["candidate"]["ci95"]
    assert lo < y.mean() < hi
    lo, hi = one["probability_of_improvement"]["ci95"]
    assert lo < one["probability_of_improvement"]["point"] < hi
