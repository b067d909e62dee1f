"""Confidence intervals for the evaluation table.

* **Rates** (success, violation per spec; one Bernoulli outcome per episode):
  the Wilson score interval, closed form. A bootstrap of a 0/1 vector
  collapses to ``[0, 0]`` when no episode fails (the case that matters for
  "the filtered policy has zero violations"), while Wilson gives the honest
  ``[0, 3.7 %]`` for 0/100.
* **Means** (return, MPC cost, time to goal, intervention rate, correction,
  compute per step; one value per episode): the BCa bootstrap of
  ``scipy.stats.bootstrap`` (9999 resamples, seeded, 95 %), falling back to
  the percentile bootstrap when BCa is undefined, and to ``[x, x]`` when every
  value is equal. NaN entries (e.g. time to goal of a failed episode) are
  dropped first; fewer than 2 values give a NaN interval.
"""

from __future__ import annotations

import inspect
import math
import warnings
from typing import Any

import numpy as np
from scipy import stats as sps

__all__ = ["wilson_interval", "bootstrap_mean", "rate_summary", "mean_summary", "CONFIDENCE"]

CONFIDENCE = 0.95


def wilson_interval(successes: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval ``(low, high)`` for ``successes`` out of ``n`` trials."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= successes <= n:
        raise ValueError(f"successes must be in [0, {n}], got {successes}")
    z = float(sps.norm.ppf(0.5 + confidence / 2))
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == n else min(1.0, centre + half)
    return (low, high)


def bootstrap_mean(values: Any, confidence: float = CONFIDENCE, n_resamples: int = 9999,
                   seed: int = 0) -> tuple[float, float, float]:
    """``(mean, low, high)``: BCa bootstrap CI of the mean of the finite entries of ``values``."""
    x = np.asarray(values, dtype=float).ravel()
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return (math.nan, math.nan, math.nan)
    m = float(x.mean())
    if len(x) < 2:
        return (m, math.nan, math.nan)
    if np.all(x == x[0]):
        return (m, m, m)
    rng = np.random.default_rng(seed)
    rng_kw = "rng" if "rng" in inspect.signature(sps.bootstrap).parameters else "random_state"
    for method in ("BCa", "percentile"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = sps.bootstrap((x,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
                                method=method, vectorized=True, **{rng_kw: rng})
        lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
        if np.isfinite(lo) and np.isfinite(hi):
            return (m, lo, hi)
    return (m, math.nan, math.nan)  # pragma: no cover


def rate_summary(flags: Any, confidence: float = CONFIDENCE) -> dict[str, float]:
    """``{"value", "low", "high", "n"}`` for a vector of 0/1 outcomes (NaN entries dropped)."""
    x = np.asarray(flags, dtype=float).ravel()
    x = x[np.isfinite(x)]
    n = len(x)
    k = int(round(float(x.sum())))
    lo, hi = wilson_interval(k, n, confidence)
    return {"value": k / n if n else math.nan, "low": lo, "high": hi, "n": n}


def mean_summary(values: Any, confidence: float = CONFIDENCE, seed: int = 0) -> dict[str, float]:
    """``{"value", "low", "high", "n"}`` for per-episode values (NaN entries dropped)."""
    x = np.asarray(values, dtype=float).ravel()
    m, lo, hi = bootstrap_mean(x, confidence, seed=seed)
    return {"value": m, "low": lo, "high": hi, "n": int(np.isfinite(x).sum())}
