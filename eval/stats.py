"""Confidence intervals for evaluation summaries: Wilson score for rates, bootstrap percentile for means.

Host-side numpy (summaries run once per evaluation, after the jitted metrics). Both return
``(value, low, high)`` as Python floats; an empty sample gives NaN for all three. The bootstrap
draws from ``numpy.random.default_rng(seed)``, so the same inputs and seed give the same interval.
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist

import numpy as np

_BOOTSTRAP_CHUNK = 4_000_000  # resampled indices held at once (32 MB of int64)


_COUNTS_MAX = 8_000_000  # resamples x n up to which the count matrix is cached (64 MB of float64)


@functools.lru_cache(maxsize=32)
def _resample_counts(n: int, num_resamples: int, seed) -> np.ndarray:
    """``(num_resamples, n)``: how often each of ``n`` indices occurs in each resample, from the same draws
    (``default_rng(seed)``, the same chunks) as the gather path. Every metric of a summary with ``n``
    finite values shares one; its mean is then a matrix-vector product (read-only: cached)."""
    rng = np.random.default_rng(seed)
    rows = max(1, _BOOTSTRAP_CHUNK // n)
    counts = np.empty((num_resamples, n), np.float64)
    for start in range(0, num_resamples, rows):
        size = min(rows, num_resamples - start)
        draws = rng.integers(0, n, size=(size, n)) + (np.arange(size) * n)[:, None]
        counts[start:start + size] = np.bincount(draws.reshape(-1), minlength=size * n).reshape(size, n)
    counts.setflags(write=False)
    return counts


def _check_confidence(confidence: float) -> float:
    confidence = float(confidence)
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    return confidence


def normal_quantile(confidence: float) -> float:
    """Two-sided standard-normal critical value ``z`` (1.959964 for 0.95)."""
    return NormalDist().inv_cdf(0.5 + _check_confidence(confidence) / 2.0)


def wilson_interval(successes, n, confidence: float = 0.95) -> tuple[float, float, float]:
    """Wilson score interval of a binomial rate ``successes / n`` (Wilson 1927).

    Unlike the normal (Wald) interval it stays inside [0, 1] and is not degenerate at 0/n or n/n,
    which matters for collision rates of good policies. Returns ``(successes / n, low, high)``.
    """
    k, n = float(successes), float(n)
    if n < 0 or k < 0 or k > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={k}, n={n}")
    if n == 0:
        return math.nan, math.nan, math.nan
    z = normal_quantile(confidence)
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z / denom * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    low = 0.0 if k == 0 else max(0.0, centre - half)  # exact ends at 0/n and n/n (no rounding residue)
    high = 1.0 if k == n else min(1.0, centre + half)
    return p, low, high


def bootstrap_mean_interval(values, confidence: float = 0.95, num_resamples: int = 2000,
                            seed: int = 0) -> tuple[float, float, float]:
    """Percentile-bootstrap interval of the mean of ``values`` (1-D, finite; the caller drops NaNs).

    ``num_resamples`` resamples of size ``n`` with replacement; the interval is the
    ``(1 - confidence) / 2`` and ``(1 + confidence) / 2`` percentiles of their means (numpy's
    linear interpolation). Returns ``(mean, low, high)``.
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
    counts = _resample_counts(n, int(num_resamples), seed) if n * int(num_resamples) <= _COUNTS_MAX else None
    if counts is not None:  # resample means as one product with the (cached) counts of each index
        means = counts @ x / n
    else:
        rng = np.random.default_rng(seed)
        rows = max(1, _BOOTSTRAP_CHUNK // n)
        means = []
        for start in range(0, int(num_resamples), rows):  # chunks bound the memory (sizes fixed by n)
            size = min(rows, int(num_resamples) - start)
            means.append(x[rng.integers(0, n, size=(size, n))].mean(axis=1))
        means = np.concatenate(means)
    alpha = (1.0 - confidence) / 2.0
    low, high = np.percentile(means, [100.0 * alpha, 100.0 * (1.0 - alpha)])
    return float(x.mean()), float(low), float(high)
