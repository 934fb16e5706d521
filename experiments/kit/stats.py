"""Statistics for comparisons over training seeds and scenes.

A closed-loop comparison of two variants has two sources of variation: the training seed
(each variant's seeds are its own) and the scene (both variants drive the same scenes, so
the comparison is paired by scene). The helpers here:

- :func:`holm`: Holm's step-down correction of a family of p-values, and
  :func:`expected_by_chance`, the number of p < alpha a family of true nulls gives;
- :func:`paired_bootstrap`: the difference of the means (candidate − reference) with a
  two-level bootstrap (scenes resampled once for both sides, then each side's seeds), its
  95 % percentile interval and a two-sided p-value;
- :func:`compare`: Welch's test of two sets of per-seed (or per-scene) values, and
  :func:`correct_family` / :func:`chance_line`: Holm's correction over one table of such
  tests and the "expected by chance" line under it;
- :func:`components` and :func:`detectable`: variance components of the paired difference
  (seed, seed × scene, scene × variant) from the outcomes at hand, and the smallest
  difference a design of S seeds per variant and N scenes detects at a given power (normal
  or t quantiles, :func:`design_df`), or the seeds it needs for a given difference, and
  :func:`reach`, what it would take where seeds alone cannot;
- :func:`iqm`, :func:`probability_of_improvement` and :func:`stratified_bootstrap`: the
  interquartile mean, P(candidate > reference) and their intervals over seeds within
  scenes (rliable's practice), beside the mean.
"""

from __future__ import annotations

import math

import numpy as np


def holm(pvalues) -> list[float | None]:
    """Holm-adjusted p-values in the given order (None: no test, left out of the family and
    kept None). The adjusted p of the i-th smallest of m is max over j <= i of
    min(1, (m − j + 1) p_(j))."""
    idx = [i for i, p in enumerate(pvalues) if p is not None]
    m = len(idx)
    out: list[float | None] = [None] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(sorted(idx, key=lambda i: pvalues[i])):
        running = max(running, min(1.0, (m - rank) * float(pvalues[i])))
        out[i] = running
    return out


def expected_by_chance(tests: int, alpha: float = 0.05) -> float:
    """How many of ``tests`` true null hypotheses come out below ``alpha``, on average."""
    return tests * alpha


def _as_matrix(x, name: str) -> np.ndarray:
    a = np.asarray(x, float)
    if a.ndim != 2 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"{name} must be (seeds, scenes), got shape {a.shape}")
    return a


def paired_bootstrap(reference, candidate, n_boot: int = 10_000, seed: int = 0) -> dict:
    """reference (S_r, N), candidate (S_c, N): each seed's outcome on the same N scenes.
    Returns the observed difference of the grand means (candidate − reference), its 95 %
    percentile interval and a two-sided p-value (twice the smaller tail of the bootstrap
    differences at 0, at least 1 / n_boot; 1 when every bootstrap difference is 0)."""
    a, b = _as_matrix(reference, "reference"), _as_matrix(candidate, "candidate")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"paired_bootstrap: {a.shape[1]} vs {b.shape[1]} scenes")
    rng = np.random.default_rng(seed)
    n = a.shape[1]
    scenes = rng.integers(0, n, size=(n_boot, n))
    ra = rng.integers(0, a.shape[0], size=(n_boot, a.shape[0]))
    rb = rng.integers(0, b.shape[0], size=(n_boot, b.shape[0]))
    # Mean over the resampled seeds of the mean over the resampled scenes, per side.
    ma = a[:, scenes].mean(-1)  # (S_r, n_boot): each seed on each draw's scenes
    mb = b[:, scenes].mean(-1)
    da = np.take_along_axis(ma.T, ra, 1).mean(1)
    db = np.take_along_axis(mb.T, rb, 1).mean(1)
    d = db - da
    obs = float(b.mean() - a.mean())
    lo, hi = np.percentile(d, [2.5, 97.5])
    if np.all(d == 0):
        p = 1.0
    else:
        p = float(min(1.0, max(2 * min((d <= 0).mean(), (d >= 0).mean()), 1.0 / n_boot)))
    return {"diff": obs, "ci95": [float(lo), float(hi)], "p": p, "n_boot": n_boot,
            "seeds": [int(a.shape[0]), int(b.shape[0])], "scenes": int(n)}


def _two_way(x: np.ndarray) -> tuple[float, float, float]:
    """Seed, scene and residual variance of a (S, N) table without replication (two-way
    random effects, method of moments, negative estimates set to 0)."""
    S, N = x.shape
    resid = x - x.mean(1, keepdims=True) - x.mean(0, keepdims=True) + x.mean()
    ms_res = float((resid ** 2).sum() / max((S - 1) * (N - 1), 1)) if S > 1 and N > 1 else 0.0
    ms_seed = float(N * x.mean(1).var(ddof=1)) if S > 1 else 0.0
    ms_scene = float(S * x.mean(0).var(ddof=1)) if N > 1 else 0.0
    return (max((ms_seed - ms_res) / N, 0.0), max((ms_scene - ms_res) / S, 0.0), ms_res)


def components(reference, candidate) -> dict:
    """Variance components of the paired comparison: each side's seed variance and
    seed × scene residual (:func:`_two_way`), each side's scene variance (for the record;
    it cancels in the paired difference where the scenes act alike on both), and the
    scene × variant variance: the spread of the per-scene differences of the seed means
    beyond what the residuals explain."""
    a, b = _as_matrix(reference, "reference"), _as_matrix(candidate, "candidate")
    sa, ca, ra = _two_way(a)
    sb, cb, rb = _two_way(b)
    d = b.mean(0) - a.mean(0)
    sxv = 0.0
    if d.size > 1:
        sxv = max(float(d.var(ddof=1)) - ra / a.shape[0] - rb / b.shape[0], 0.0)
    return {"seed": [sa, sb], "scene": [ca, cb], "residual": [ra, rb], "scene_x_variant": sxv}


def diff_variance(comp: dict, seeds: int, scenes: int) -> float:
    """Variance of the difference of the two grand means at ``seeds`` per variant and
    ``scenes`` shared scenes."""
    return ((comp["seed"][0] + comp["seed"][1]) / seeds
            + (comp["residual"][0] + comp["residual"][1]) / (seeds * scenes)
            + comp["scene_x_variant"] / scenes)


def design_df(comp: dict, seeds: int, scenes: int) -> float:
    """Degrees of freedom of the paired difference of the grand means at ``seeds`` per
    variant and ``scenes`` scenes (Welch-Satterthwaite over its terms: each side's seed term
    with seeds − 1, each side's residual with (seeds − 1)(scenes − 1), the scene × variant
    term with scenes − 1); inf where the variance is 0."""
    terms = [(comp["seed"][0] / seeds, seeds - 1), (comp["seed"][1] / seeds, seeds - 1),
             (comp["residual"][0] / (seeds * scenes), (seeds - 1) * (scenes - 1)),
             (comp["residual"][1] / (seeds * scenes), (seeds - 1) * (scenes - 1)),
             (comp["scene_x_variant"] / scenes, scenes - 1)]
    den = sum(v * v / df for v, df in terms if v > 0 and df > 0)
    total = sum(v for v, _ in terms)
    return math.inf if den == 0 else total * total / den


def detectable(comp: dict, seeds: int, scenes: int, alpha: float = 0.05,
               power: float = 0.8, quantiles: str = "z") -> float:
    """The smallest true difference a two-sided test at ``alpha`` detects with probability
    ``power`` at this many seeds per variant and scenes: (q_(1 − alpha/2) + q_power) times
    the difference's standard deviation, with q the normal quantiles (``quantiles="z"``,
    the protocol final-v1's line) or Student's t at :func:`design_df` degrees of freedom
    (``"t"``: at 5 seeds per variant, where the seed term dominates, about 14 % larger)."""
    from scipy.stats import norm, t

    if quantiles == "z":
        q = norm.ppf(1 - alpha / 2) + norm.ppf(power)
    elif quantiles == "t":
        df = design_df(comp, seeds, scenes)
        q = (t.ppf(1 - alpha / 2, df) + t.ppf(power, df) if math.isfinite(df)
             else norm.ppf(1 - alpha / 2) + norm.ppf(power))
    else:
        raise ValueError(f"detectable: quantiles {quantiles!r}; known: 'z', 't'")
    return float(q * math.sqrt(diff_variance(comp, seeds, scenes)))


def seeds_needed(comp: dict, delta: float, scenes: int, alpha: float = 0.05,
                 power: float = 0.8, most: int = 1000, quantiles: str = "z") -> int | None:
    """The fewest seeds per variant at which :func:`detectable` is at most ``delta`` on
    ``scenes`` scenes; None if more than ``most`` (or never, when the scene terms alone
    exceed it)."""
    for s in range(2, most + 1):
        if detectable(comp, s, scenes, alpha, power, quantiles) <= delta:
            return s
    return None


def reach(comp: dict, delta: float, seeds: int, scenes: int, quantiles: str = "t",
          most_seeds: int = 100, scene_factors: tuple[int, ...] = (1, 2, 4, 8, 16)) -> dict:
    """What a design needs to detect ``delta``: the seeds at its ``scenes``
    (:func:`seeds_needed`, up to ``most_seeds``), what each term alone would detect at the
    design's seeds and scenes (the seed terms, the scene × variant term), and the first of
    ``scene_factors`` × scenes with the seeds it then needs; ``text`` says it in words
    ("not reachable by seeds at 100 scenes ..." where seeds alone cannot)."""
    need = seeds_needed(comp, delta, scenes, most=most_seeds, quantiles=quantiles)
    none = {"seed": [0.0, 0.0], "residual": [0.0, 0.0], "scene_x_variant": 0.0}
    seed_alone = detectable({**none, "seed": comp["seed"]}, seeds, scenes)
    scene_alone = detectable({**none, "scene_x_variant": comp["scene_x_variant"]}, seeds,
                             scenes)
    combo = None
    for f in scene_factors:
        s = seeds_needed(comp, delta, f * scenes, most=most_seeds, quantiles=quantiles)
        if s is not None:
            combo = [s, f * scenes]
            break
    if need is not None:
        text = f"{need} seeds per variant at {scenes} scenes"
    else:
        text = (f"not reachable by seeds at {scenes} scenes (the scene × variant term alone "
                f"detects {scene_alone:.3f})")
        text += (f"; {combo[0]} seeds on {combo[1]} scenes would reach it" if combo else
                 f"; not within {most_seeds} seeds and {scene_factors[-1]} × the scenes")
    if seed_alone > delta:
        text += f" (at {seeds} seeds the seed term alone detects {seed_alone:.3f})"
    return {"delta": delta, "seeds_needed": need, "seed_term_detects": seed_alone,
            "scene_term_detects": scene_alone, "combination": combo, "text": text}


def iqm(values) -> float:
    """The interquartile mean: the mean of the middle 50 % of the values (the 25 % trimmed
    mean, as rliable reports it beside the mean); nan for no values."""
    from scipy.stats import trim_mean

    a = np.asarray(values, float).ravel()
    return float(trim_mean(a, 0.25)) if a.size else math.nan


def probability_of_improvement(reference, candidate) -> float:
    """P(candidate > reference) on one scene, averaged over the scenes: per scene the
    Mann-Whitney statistic over every (candidate seed, reference seed) pair, ties counting
    half (rliable's probability of improvement, scenes as its tasks); reference (S_r, N),
    candidate (S_c, N)."""
    a, b = _as_matrix(reference, "reference"), _as_matrix(candidate, "candidate")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"probability_of_improvement: {a.shape[1]} vs {b.shape[1]} scenes")
    gt = (b[:, None, :] > a[None, :, :]).mean((0, 1))
    eq = (b[:, None, :] == a[None, :, :]).mean((0, 1))
    return float((gt + 0.5 * eq).mean())


def stratified_bootstrap(reference, candidate, n_boot: int = 2_000, seed: int = 0) -> dict:
    """95 % percentile intervals of each side's mean and IQM and of the probability of
    improvement, over seeds and scenes: per bootstrap draw the scenes are resampled with
    replacement (the same draw for both sides: the comparison stays paired), then within
    each drawn scene each side's seeds (rliable's stratified bootstrap, its tasks being the
    scenes, with the scenes themselves resampled as :func:`paired_bootstrap` does).
    reference (S_r, N), candidate (S_c, N). Returns ``mean`` and ``iqm`` per side
    (``reference``, ``candidate``: point and ci95) and ``probability_of_improvement``."""
    a, b = _as_matrix(reference, "reference"), _as_matrix(candidate, "candidate")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"stratified_bootstrap: {a.shape[1]} vs {b.shape[1]} scenes")
    rng = np.random.default_rng(seed)
    n = a.shape[1]
    scenes = rng.integers(0, n, size=(n_boot, 1, n))

    def draw(x: np.ndarray) -> np.ndarray:  # (n_boot, S, N): drawn scenes, seeds per scene
        idx = rng.integers(0, x.shape[0], size=(n_boot, x.shape[0], n))
        cols = np.broadcast_to(scenes, idx.shape)
        return x[idx, cols]

    da, db = draw(a), draw(b)
    out: dict = {"n_boot": n_boot, "seeds": [int(a.shape[0]), int(b.shape[0])], "scenes": n}

    def interval(v) -> list[float]:
        return [float(q) for q in np.percentile(v, [2.5, 97.5])]

    for name, fn in (("mean", lambda x: float(x.mean())), ("iqm", iqm)):
        out[name] = {side: {"point": fn(x), "ci95": interval([fn(d) for d in ds])}
                     for side, x, ds in (("reference", a, da), ("candidate", b, db))}
    poi = [probability_of_improvement(x, y) for x, y in zip(da, db, strict=True)]
    out["probability_of_improvement"] = {"point": probability_of_improvement(a, b),
                                         "ci95": interval(poi)}
    return out


def compare(base, treat, higher_is_better: bool) -> dict:
    """Welch comparison of per-seed values of a baseline and a treatment: means, the
    difference (treatment − baseline) with its 95 % Welch t-interval, the two-sided p-value,
    the relative change [%] (signed so that positive is better) and whether it is
    significant (p < 0.05). Fewer than two values on a side, or no spread on either side
    (a t-test has no variance to test against): no test (p None, ``reason`` says which)."""
    from scipy import stats

    a, b = np.asarray(base, float), np.asarray(treat, float)
    out = {"base_mean": float(a.mean()) if a.size else math.nan,
           "treat_mean": float(b.mean()) if b.size else math.nan,
           "n_base": int(a.size), "n_treat": int(b.size), "p": None, "ci95": None,
           "significant": False, "reason": None, "detectable": None}
    out["diff"] = out["treat_mean"] - out["base_mean"]
    sign = 1.0 if higher_is_better else -1.0
    out["rel_change"] = (sign * out["diff"] / abs(out["base_mean"]) * 100.0
                         if out["base_mean"] else math.nan)
    out["better"] = bool(sign * out["diff"] > 0)
    out["worse"] = bool(sign * out["diff"] < 0)
    if a.size >= 2 and b.size >= 2:
        va, vb = a.var(ddof=1) / a.size, b.var(ddof=1) / b.size
        se = math.sqrt(va + vb)
        # Values equal on both sides up to rounding (a mean of equal scores can differ in
        # its last bit): no spread. Welch's p from its own t and df, which is
        # scipy.stats.ttest_ind(equal_var=False) without its precision-loss warning on
        # nearly equal values.
        tiny = 1e-12 * max(1.0, abs(out["base_mean"]), abs(out["treat_mean"]))
        if se > tiny and (np.ptp(a) > tiny or np.ptp(b) > tiny):
            df = (va + vb) ** 2 / (va ** 2 / (a.size - 1) + vb ** 2 / (b.size - 1))
            half = float(stats.t.ppf(0.975, df) * se)
            out["ci95"] = [out["diff"] - half, out["diff"] + half]
            out["p"] = float(2.0 * stats.t.sf(abs(out["diff"]) / se, df))
            out["significant"] = out["p"] < 0.05
            # The smallest true difference this many values a side detect at 80 % power
            # (two-sided 0.05, normal approximation with these spreads).
            out["detectable"] = float((stats.norm.ppf(0.975) + stats.norm.ppf(0.8)) * se)
        else:  # no spread on either side: nothing to test the difference against
            out["ci95"] = [out["diff"], out["diff"]]
            out["reason"] = "no spread on either side"
    else:
        out["reason"] = "fewer than two values on a side"
    return out


ALPHA = 0.05


def correct_family(tests: list[dict]) -> dict:
    """Holm's correction over one family of comparisons (compare's dicts, in place): each
    tested one gets ``p_holm`` and ``significant`` = p_holm < ALPHA; returns the family's
    count, how many would be below ALPHA by chance alone, and how many are significant
    before and after the correction."""
    tested = [c for c in tests if c.get("p") is not None]
    for c, q in zip(tested, holm([c["p"] for c in tested]), strict=True):
        c["p_holm"] = q
        c["significant"] = q < ALPHA
    return {"tests": len(tested), "expected_by_chance": expected_by_chance(len(tested), ALPHA),
            "raw_below": sum(c["p"] < ALPHA for c in tested),
            "significant": sum(c["significant"] for c in tested)}


def chance_line(fam: dict) -> str:
    """The line under a table of tests."""
    return (f"{fam['tests']} test(s) in this family: {fam['expected_by_chance']:.2f} would "
            f"have p < {ALPHA:g} by chance alone if no difference existed; {fam['raw_below']} "
            f"have p < {ALPHA:g}, {fam['significant']} after Holm's correction.")
