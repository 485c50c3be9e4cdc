"""The statistics of a comparison over seeds, from scipy.

Every function takes the per-seed values of one method (``x``) and, for the
tests, of another (``y``): final returns, one per seed. With one
environment the stratified bootstrap of rliable is the plain bootstrap over
seeds, which ``scipy.stats.bootstrap`` does (BCa intervals, a fixed seed so
a table is the same each time it is written).

At the seed counts of a typical comparison some of these estimators say
nothing new: ``iqm_reason`` says when, and a table prints the reason in
place of the number. A family of tests (every pair of methods) is
corrected with ``holm``.
"""

from __future__ import annotations

import math

import numpy as np

CONFIDENCE = 0.95
RESAMPLES = 10_000
BOOTSTRAP_SEED = 0


def iqm(x) -> float:
    """The interquartile mean: the mean of the middle 50 % (``scipy.stats.trim_mean`` at 25 %)."""
    from scipy import stats

    return float(stats.trim_mean(np.asarray(x, float), 0.25))


def std(x) -> float | None:
    """The sample standard deviation (``ddof=1``, the unbiased variance's root; ``None`` below two values)."""
    x = np.asarray(x, float)
    return float(x.std(ddof=1)) if x.size > 1 else None


def iqm_reason(n: int, confidence: float = CONFIDENCE) -> str | None:
    """Why the IQM and its bootstrap interval say nothing at ``n`` seeds (``None`` where they do).

    The 25 % trim removes ``n // 4`` seeds from each end: none below 4
    seeds, so the IQM is the mean, and at 4 it keeps the middle two, the
    median. A resample of ``n`` seeds is all one seed with chance
    ``n**-n``; where that is at least ``(1 - confidence) / 2`` (``n <= 3``
    at 95 %) a tail of the bootstrap holds little but the smallest or
    largest seed, so the interval reaches them (at 3 evenly spaced seeds
    BCa gives exactly the min and max).
    """
    tail = (1 - confidence) / 2
    if n // 4 == 0:
        edge = (f" and its bootstrap interval reaches the min and max (a resample of one seed {n} times has "
                f"chance 1/{n**n} >= {tail:.1%})" if n > 0 and n ** -n >= tail else "")
        return f"at {n} seeds the 25 % trim removes no seed: the IQM is the mean{edge}"
    if n - 2 * (n // 4) == 2:
        return f"at {n} seeds the IQM keeps the middle two: it is the median"
    return None


def holm(p_values) -> list[float | None]:
    """Holm's step-down adjustment of a family of p values (``None`` entries are not tests).

    With the m defined p sorted ascending, p_(1) <= ... <= p_(m), the
    adjusted p_(i) is max_{j <= i} min(1, (m - j + 1) p_(j)); rejecting
    where it is below alpha holds the family-wise error at alpha (Holm 1979).
    """
    order = sorted((p, i) for i, p in enumerate(p_values) if p is not None)
    out: list[float | None] = [None] * len(p_values)
    running = 0.0
    for rank, (p, i) in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * p))
        out[i] = running
    return out


def bootstrap_ci(x, statistic=np.mean, confidence: float = CONFIDENCE) -> tuple[float | None, float | None]:
    """``confidence`` bootstrap interval of ``statistic`` over the seeds in ``x``.

    ``statistic(sample, axis=-1)`` reduces along ``axis`` (as ``np.mean`` does), so that
    scipy evaluates every resample in one call; the interval is the one a call per resample gives.

    ``(None, None)`` for fewer than two values; a sample with no spread gives
    the value itself at both ends (scipy's BCa is undefined there).
    """
    from scipy import stats

    x = np.asarray(x, float)
    if x.size < 2:
        return None, None
    if np.all(x == x[0]):
        value = float(statistic(x))
        return value, value
    res = stats.bootstrap((x,), statistic, confidence_level=confidence, n_resamples=RESAMPLES, method="BCa",
                          rng=np.random.default_rng(BOOTSTRAP_SEED), vectorized=True)
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(low) and math.isfinite(high)):  # BCa degenerate (e.g. few distinct values)
        res = stats.bootstrap((x,), statistic, confidence_level=confidence, n_resamples=RESAMPLES,
                              method="percentile", rng=np.random.default_rng(BOOTSTRAP_SEED), vectorized=True)
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return low, high


def iqm_ci(x, confidence: float = CONFIDENCE) -> tuple[float | None, float | None]:
    from scipy import stats

    return bootstrap_ci(x, lambda s, axis=-1: stats.trim_mean(s, 0.25, axis=axis), confidence)


def probability_of_improvement(x, y) -> float:
    """P(X > Y) + ½ P(X = Y) for a seed of X against a seed of Y (the Mann–Whitney U over n·m)."""
    x, y = np.asarray(x, float)[:, None], np.asarray(y, float)[None, :]
    return float(np.mean((x > y) + 0.5 * (x == y)))


def welch(x, y) -> tuple[float | None, float | None]:
    """Welch's t statistic and two-sided p of mean(x) − mean(y) (``None`` where undefined)."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2 or y.size < 2 or (np.var(x) == 0 and np.var(y) == 0):
        return None, None
    res = stats.ttest_ind(x, y, equal_var=False)
    return float(res.statistic), float(res.pvalue)


def mann_whitney(x, y) -> float | None:
    """Two-sided Mann–Whitney U test's p (``None`` for an empty side)."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    if not x.size or not y.size:
        return None
    return float(stats.mannwhitneyu(x, y, alternative="two-sided").pvalue)


def pair(x, y) -> dict:
    """Every test of x against y, as a comparison table's row holds them."""
    t, p = welch(x, y)
    return {"probability_of_improvement": probability_of_improvement(x, y), "welch_t": t, "welch_p": p,
            "mann_whitney_p": mann_whitney(x, y)}


def seeds_needed(x, y, alpha: float = 0.05, power: float = 0.8) -> int | None:
    """Seeds per method for a two-sided Welch test at ``alpha`` to detect the measured
    difference of means with ``power``, at the measured spread (normal approximation)."""
    from scipy import stats

    x, y = np.asarray(x, float), np.asarray(y, float)
    diff = abs(x.mean() - y.mean())
    var = np.var(x, ddof=1) + np.var(y, ddof=1) if x.size > 1 and y.size > 1 else float("nan")
    if not diff or not math.isfinite(var):
        return None
    z = stats.norm.ppf(1 - alpha / 2) + stats.norm.ppf(power)
    return max(2, math.ceil(z**2 * var / diff**2))
