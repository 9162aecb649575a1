"""Confidence intervals for evaluation summaries: Wilson score for rates, bootstrap percentile for means.

Host-side (summaries run once per evaluation, after the jitted metrics), on :mod:`scipy.stats`. Both
return ``(value, low, high)`` as Python floats; an empty sample gives NaN for all three. The bootstrap
draws from ``numpy.random.default_rng(seed)``, so the same inputs and seed give the same interval.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import scipy.stats

_BOOTSTRAP_CHUNK = 4_000_000  # resampled indices held at once (32 MB of int64)


_COUNTS_MAX = 8_000_000  # resamples x n up to which the count matrix is cached (64 MB of float64)


def _chunk_rows(n: int) -> int:
    """Resamples drawn per chunk for a sample of ``n``: chunks bound the memory (sizes fixed by ``n``)."""
    return max(1, _BOOTSTRAP_CHUNK // n)


@functools.lru_cache(maxsize=32)
def _resample_counts(n: int, num_resamples: int, seed) -> np.ndarray:
    """``(num_resamples, n)``: how often each of ``n`` indices occurs in each resample, from the same draws
    (``default_rng(seed)``, the same chunks) as :func:`scipy.stats.bootstrap` makes. A summary bootstraps
    every metric with ``n`` finite values from the same resamples, so they share one count matrix and each
    mean is a matrix-vector product instead of a gather per metric (read-only: cached)."""
    rng = np.random.default_rng(seed)
    rows = _chunk_rows(n)
    counts = np.empty((num_resamples, n), np.float64)
    for start in range(0, num_resamples, rows):
        size = min(rows, num_resamples - start)
        draws = rng.integers(0, n, size=(size, n)) + (np.arange(size) * n)[:, None]
        counts[start : start + size] = np.bincount(draws.reshape(-1), minlength=size * n).reshape(size, n)
    counts.setflags(write=False)
    return counts


def _check_confidence(confidence: float) -> float:
    confidence = float(confidence)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return confidence


def normal_quantile(confidence: float) -> float:
    """Two-sided standard-normal critical value ``z`` (1.959964 for 0.95)."""
    return float(scipy.stats.norm.ppf(0.5 + _check_confidence(confidence) / 2.0))


def wilson_interval(successes, n, confidence: float = 0.95) -> tuple[float, float, float]:
    """Wilson score interval of a binomial rate ``successes / n`` (Wilson 1927).

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not degenerate at 0/n or n/n,
    which matters for collision rates of good policies. Returns ``(successes / n, low, high)``.
    """
    k, n = int(successes), int(n)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={k}, n={n}")
    if n == 0:
        return math.nan, math.nan, math.nan
    ci = scipy.stats.binomtest(k, n).proportion_ci(confidence_level=_check_confidence(confidence), method="wilson")
    return k / n, float(ci.low), float(ci.high)


def bootstrap_mean_interval(
    values, confidence: float = 0.95, num_resamples: int = 2000, seed: int = 0
) -> tuple[float, float, float]:
    """Percentile-bootstrap interval of the mean of ``values`` (1-D, finite; the caller drops NaNs).

    ``num_resamples`` resamples of size ``n`` with replacement; the interval is the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` percentiles of their means (linear
    interpolation): :func:`scipy.stats.bootstrap` with ``method="percentile"``, or, for samples small
    enough to cache, the same draws as resample counts (:func:`_resample_counts`). Returns ``(mean, low, high)``.
    """
    confidence = _check_confidence(confidence)
    x = np.asarray(values, np.float64).reshape(-1)
    if not np.all(np.isfinite(x)):
        raise ValueError("bootstrap_mean_interval needs finite values (drop NaN / inf first)")
    if int(num_resamples) < 1:
        raise ValueError(f"num_resamples must be >= 1, got {num_resamples}")
    n = x.size
    if n == 0:
        return math.nan, math.nan, math.nan
    if n == 1:  # every resample is the one value (scipy refuses a sample of one)
        return float(x[0]), float(x[0]), float(x[0])
    if n * int(num_resamples) <= _COUNTS_MAX:  # resample means as one product with the (cached) counts
        means = _resample_counts(n, int(num_resamples), seed) @ x / n
        alpha = (1.0 - confidence) / 2.0
        low, high = np.percentile(means, [100.0 * alpha, 100.0 * (1.0 - alpha)])
    else:
        result = scipy.stats.bootstrap(
            (x,),
            np.mean,
            n_resamples=int(num_resamples),
            batch=_chunk_rows(n),
            vectorized=True,
            confidence_level=confidence,
            method="percentile",
            random_state=np.random.default_rng(seed),
        )
        low, high = result.confidence_interval
    return float(x.mean()), float(low), float(high)
