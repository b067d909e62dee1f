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

__all__ = ["wilson_interval", "bootstrap_mean", "rate_summary", "mean_summary", "across_seeds", "CONFIDENCE"]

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


def across_seeds(per_seed: Any, confidence: float = CONFIDENCE, n_resamples: int = 2000, seed: int = 0,
                 statistic: str = "mean") -> dict[str, Any]:
    """Across-seed estimate with a stratified (two-level) bootstrap interval: seeds are the unit of evidence.

    ``per_seed`` is one sequence of per-episode values per training seed
    (NaN entries dropped). The point estimate is the ``statistic`` of the
    per-seed means (``"mean"``, or ``"iqm"``: the interquartile mean of
    rliable, Agarwal et al. 2021). Each bootstrap resample draws the seeds
    with replacement and, within every drawn seed, its episodes with
    replacement (stratified by seed), so the interval covers both the
    seed-to-seed spread and the episode noise. Deterministic under ``seed``.

    Returns ``{"value", "low", "high", "n_seeds", "n_episodes", "per_seed"}``.
    """
    groups = [np.asarray(g, dtype=float).ravel() for g in per_seed]
    groups = [g[np.isfinite(g)] for g in groups]
    groups = [g for g in groups if len(g)]
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"statistic must be 'mean' or 'iqm', got {statistic!r}")
    if not groups:
        return {"value": math.nan, "low": math.nan, "high": math.nan, "n_seeds": 0, "n_episodes": 0,
                "per_seed": []}

    def stat(means: np.ndarray) -> float:
        if statistic == "mean" or len(means) < 4:
            return float(np.mean(means))
        q = np.sort(means)
        k = len(q) // 4
        return float(np.mean(q[k : len(q) - k]))

    means = np.array([g.mean() for g in groups])
    value = stat(means)
    S = len(groups)
    rng = np.random.default_rng(seed)
    boots = np.empty(n_resamples)
    for r in range(n_resamples):
        pick = rng.integers(0, S, S)
        boots[r] = stat(np.array([groups[s][rng.integers(0, len(groups[s]), len(groups[s]))].mean() for s in pick]))
    alpha = (1.0 - confidence) / 2
    lo, hi = np.quantile(boots, [alpha, 1 - alpha])
    return {"value": value, "low": float(lo), "high": float(hi), "n_seeds": S,
            "n_episodes": int(sum(len(g) for g in groups)), "per_seed": means.tolist()}
