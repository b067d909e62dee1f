"""Evaluation statistics on synthetic input with known answers."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

pytest.importorskip("scipy")

from dnmpc_gym.training.evaluate import (  # noqa: E402
    MEAN_METRICS,
    RATE_METRICS,
    summarise,
    write_tables,
)
from dnmpc_gym.training.stats import bootstrap_mean, mean_summary, rate_summary, wilson_interval  # noqa: E402


def test_wilson_known_values() -> None:
    # p = 0.3, n = 100, z = 1.959964: centre 0.30740, half-width 0.08845
    lo, hi = wilson_interval(30, 100)
    assert lo == pytest.approx(0.21895, abs=1e-4)
    assert hi == pytest.approx(0.39585, abs=1e-4)
    # 0/100: the "rule of three"-like upper bound z^2 / (n + z^2) = 0.03699
    assert wilson_interval(0, 100) == (0.0, pytest.approx(3.8415 / 103.8415, abs=1e-6))
    assert wilson_interval(100, 100) == (pytest.approx(1 - 3.8415 / 103.8415, abs=1e-6), 1.0)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))
    with pytest.raises(ValueError):
        wilson_interval(5, 4)


def test_rate_summary_of_a_bernoulli_vector() -> None:
    flags = np.array([1] * 30 + [0] * 70, dtype=float)
    np.random.default_rng(0).shuffle(flags)
    s = rate_summary(flags)
    assert s["value"] == pytest.approx(0.3) and s["n"] == 100
    assert (s["low"], s["high"]) == pytest.approx(wilson_interval(30, 100))
    # NaN entries (not applicable) are dropped, not counted as failures
    s2 = rate_summary([1.0, 0.0, math.nan, 1.0])
    assert s2["n"] == 3 and s2["value"] == pytest.approx(2 / 3)


def test_bootstrap_mean_matches_the_normal_interval() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(5.0, 2.0, size=400)
    m, lo, hi = bootstrap_mean(x, seed=0)
    se = x.std(ddof=1) / np.sqrt(len(x))
    assert m == pytest.approx(x.mean())
    # the bootstrap interval of a mean of 400 normal draws is the t interval to ~5 %
    assert lo == pytest.approx(m - 1.96 * se, abs=0.1 * se * 1.96 + 0.01)
    assert hi == pytest.approx(m + 1.96 * se, abs=0.1 * se * 1.96 + 0.01)
    assert lo < 5.0 < hi
    # seeded: identical on repeat
    assert bootstrap_mean(x, seed=0) == (m, lo, hi)


def test_bootstrap_edge_cases() -> None:
    assert bootstrap_mean([2.0] * 10) == (2.0, 2.0, 2.0)
    m, lo, hi = bootstrap_mean([3.0])
    assert m == 3.0 and math.isnan(lo) and math.isnan(hi)
    assert all(math.isnan(v) for v in bootstrap_mean([]))
    assert all(math.isnan(v) for v in bootstrap_mean([math.nan, math.nan]))
    s = mean_summary([1.0, math.nan, 3.0, 5.0])
    assert s["value"] == pytest.approx(3.0) and s["n"] == 3
    assert s["low"] <= 3.0 <= s["high"]


def _episode(success: float, violated_spec: str | None, ret: float, cost: float, t_goal: float) -> dict:
    ep = {k: 0.0 for k in RATE_METRICS}
    ep["success"] = success
    if violated_spec:
        ep["violated"] = 1.0
        ep[f"violated_{violated_spec}"] = 1.0
    ep.update({"return": ret, "mpc_cost": cost, "time_to_goal": t_goal, "interventions": math.nan,
               "correction": math.nan, "compute_ms": 1.0, "length": 10, "min_clearance": 0.2,
               "final_position_error": 0.05 if success else 2.0})
    return ep


def test_summarise_and_tables_known_answers(tmp_path) -> None:
    eps = ([_episode(1.0, None, -10.0, 10.0, 4.0)] * 6 + [_episode(0.0, "obstacles", -120.0, 20.0, math.nan)] * 4)
    s = summarise(eps)
    assert s["success"]["value"] == pytest.approx(0.6)
    assert (s["success"]["low"], s["success"]["high"]) == pytest.approx(wilson_interval(6, 10))
    assert s["violated"]["value"] == pytest.approx(0.4)
    assert s["violated_obstacles"]["value"] == pytest.approx(0.4)
    assert s["violated_agents"]["value"] == 0.0 and s["violated_agents"]["high"] > 0.0
    assert s["return"]["value"] == pytest.approx(-54.0)
    assert s["mpc_cost"]["value"] == pytest.approx(14.0)
    assert s["final_position_error"]["value"] == pytest.approx(0.6 * 0.05 + 0.4 * 2.0)
    assert s["time_to_goal"] == {"value": 4.0, "low": 4.0, "high": 4.0, "n": 6}
    assert math.isnan(s["interventions"]["value"])
    assert set(s) == set(RATE_METRICS) | set(MEAN_METRICS)

    rows = [{"scenario": "paper", "policy": "toy", "episodes": 10, "summary": s}]
    write_tables(rows, tmp_path, header_note="note")
    md = (tmp_path / "summary.md").read_text()
    assert "| paper | `toy` | 10 | 60 % [31, 83] | 40 % [17, 69] |" in md
    assert "BCa bootstrap" in md and "Wilson" in md
    with open(tmp_path / "summary.csv") as f:
        row = next(csv.DictReader(f))
    assert float(row["success"]) == pytest.approx(0.6)
    assert float(row["success_low"]) == pytest.approx(wilson_interval(6, 10)[0])
    assert float(row["mpc_cost"]) == pytest.approx(14.0)


def test_run_episode_cost_is_minus_return_without_penalties() -> None:
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.training.evaluate import run_episode
    from dnmpc_gym.training.policies import GreedyPolicy, RandomPolicy

    env = navigation_v0.parallel_env(scenario="paper", max_steps=5)
    ep = run_episode(env, GreedyPolicy(action_limit=0.5), seed=0, keep_trajectory=True)
    assert ep["violated"] == 0.0 and ep["length"] == 5
    assert ep["mpc_cost"] == pytest.approx(-ep["return"])
    assert np.asarray(ep["trajectory"]).shape == (6, 3, 2)
    assert math.isnan(ep["interventions"]) and math.isnan(ep["time_to_goal"])
    # a violating episode: return = -cost - penalty x (violating agent-steps)
    ep2 = run_episode(navigation_v0.parallel_env(scenario="paper"), RandomPolicy(action_limit=15.0), seed=1)
    assert ep2["violated"] == 1.0
    k = (-ep2["return"] - ep2["mpc_cost"]) / 100.0
    assert k == pytest.approx(round(k)) and round(k) >= 1
