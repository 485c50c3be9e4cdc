"""The statistics of a comparison over seeds, from scipy.

Every function takes the per-seed values of one method (``x``) and, for the
tests, of another (``y``): final returns, one per seed. With one
environment the stratified bootstrap of rliable is the plain bootstrap over
seeds, which ``scipy.stats.bootstrap`` does (BCa intervals, a fixed seed so
a table is the same each time it is written).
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


def bootstrap_ci(x, statistic=np.mean, confidence: float = CONFIDENCE) -> tuple[float | None, float | None]:
    """``confidence`` bootstrap interval of ``statistic`` over the seeds in ``x``.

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
                          rng=np.random.default_rng(BOOTSTRAP_SEED), vectorized=False)
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    if not (math.isfinite(low) and math.isfinite(high)):  # BCa degenerate (e.g. few distinct values)
        res = stats.bootstrap((x,), statistic, confidence_level=confidence, n_resamples=RESAMPLES,
                              method="percentile", rng=np.random.default_rng(BOOTSTRAP_SEED), vectorized=False)
        low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return low, high


def iqm_ci(x, confidence: float = CONFIDENCE) -> tuple[float | None, float | None]:
    from scipy import stats

    return bootstrap_ci(x, lambda s: stats.trim_mean(s, 0.25), confidence)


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
