"""The filter that knows where a policy is going (SafetyFilterWrapper(env, policy=...))."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.controllers.policy_forecast import PolicyForecast, as_forecast_policy
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
from dnmpc_gym.policies import DNMPCPolicy, GreedyPolicy
from dnmpc_gym.scenario import Obstacle


def go_to_goal(obs: dict[str, np.ndarray], k_v: float = 1.0, k_w: float = 3.0, limit: float = 3.0):
    """A scripted observation-based unicycle policy: drive at the goal, saturated at ``limit``.

    Reads only the observation: heading ``cos, sin`` at [2:4], goal error ``x - x_goal`` at [4:6].
    """
    out = {}
    for a, o in obs.items():
        e = np.asarray(o[4:6], float)
        d = float(np.hypot(*e))
        th = float(np.arctan2(o[3], o[2]))
        alpha = (np.arctan2(-e[1], -e[0]) - th + np.pi) % (2 * np.pi) - np.pi if d > 1e-9 else 0.0
        out[a] = np.clip([k_v * d * np.cos(alpha), k_w * alpha], -limit, limit)
    return out


def gap_scenario(gap: float):
    """The paper's team, one obstacle ``gap`` metres above agent_2's straight path, one far away."""
    p = scenarios.paper()
    top = Obstacle([0.0, 4.7 + 0.5 + 1.0 + gap], 1.0)
    return dataclasses.replace(p, obstacles=[Obstacle([0.0, -4.0], 0.5), top])


def run(env, policy_fn, seed=0):
    obs, _ = env.reset(seed=seed)
    steps = []
    while env.agents:
        obs, _, _, _, infos = env.step(policy_fn(obs))
        steps.append(infos)
    return steps


def test_forecast_is_the_policy_rolled_out_on_the_nominal_model():
    # Straight-line case computed by hand: every agent heads along +x at the
    # saturation 3 m/s, so the plan is [3, 0] throughout and the predicted
    # positions advance 0.3 m per period of h = 0.1 s from the start.
    sc = gap_scenario(2.0)
    env = navigation_v0.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    fc = PolicyForecast(go_to_goal)
    K = 6
    plans = fc.plans(env, env.state(), env.t, go_to_goal(obs), K)
    for i, a in enumerate(env.possible_agents):
        np.testing.assert_allclose(plans[a], np.tile([3.0, 0.0], (K, 1)), atol=1e-12)
        start = np.asarray(sc.agents[i].start[:2], float)
        expect = start + np.outer(np.arange(1, K), [0.3, 0.0])
        np.testing.assert_allclose(fc.last_positions[a], expect, atol=1e-9)


def test_forecast_observations_are_the_envs_own():
    # The nominal engine's observations after one predicted step equal the env's
    # after the same step without disturbance.
    sc = scenarios.paper(disturbance="zero")
    env = navigation_v0.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=3)
    seen = []

    def recording(o):
        seen.append({a: v.copy() for a, v in o.items()})
        return go_to_goal(o)

    fc = PolicyForecast(recording)
    first = go_to_goal(obs)
    fc.plans(env, env.state(), env.t, first, 2)
    obs2, *_ = env.step(first)
    for a in env.possible_agents:
        np.testing.assert_array_equal(seen[0][a], obs2[a])


def test_admissible_policy_passes_through_when_the_filter_is_given_it():
    # gap 0.2 m: the straight path is admissible; a filter that assumes the
    # policy stops after each input corrects it near the obstacle (the stop there
    # is inadmissible once the tube has grown), the filter given the policy does not.
    sc = gap_scenario(0.2)
    blind = run(SafetyFilterWrapper(navigation_v0.parallel_env(scenario=sc)), go_to_goal)
    told = run(SafetyFilterWrapper(navigation_v0.parallel_env(scenario=sc), policy=go_to_goal), go_to_goal)
    hits_blind = sum(i["safety_filter"]["intervened"] for s in blind for i in s.values())
    hits_told = sum(i["safety_filter"]["intervened"] for s in told for i in s.values())
    assert hits_blind >= 5
    assert hits_told <= 1 and hits_told < hits_blind
    assert told[-1]["agent_0"]["success"]
    passed = 0
    for s in told:
        for info in s.values():
            sf = info["safety_filter"]
            assert not np.any(info["violated"])
            if sf["solver_status"] == "pass_through":
                passed += 1
                assert not sf["intervened"]
                np.testing.assert_array_equal(sf["applied"], sf["proposed"])
    assert passed >= 0.95 * sum(len(s) for s in told)


def test_policy_driving_into_an_obstacle_is_still_corrected():
    # Paper scenario: agent_1 (y = 2.3) drives straight into the obstacle at (0, 2) r = 1.
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario="paper"), policy=go_to_goal)
    steps = run(env, go_to_goal)
    hits = [s["agent_1"]["safety_filter"]["intervened"] for s in steps]
    assert sum(hits) >= 10
    assert not any(np.any(i["violated"]) for s in steps for i in s.values())
    # the correction keeps agent_1 out of the obstacle: its clearance stays positive
    unfiltered = run(navigation_v0.parallel_env(scenario="paper"), go_to_goal)
    assert any(np.any(i["violated"]) for s in unfiltered for i in s.values())


def test_forecast_accepts_protocol_policies_sb3_models_and_refuses_planners():
    sc = gap_scenario(2.0)
    env = navigation_v0.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    # a protocol policy that reads env.unwrapped.agent_states(): it sees the predicted states
    greedy = GreedyPolicy(action_limit=3.0)
    plans = PolicyForecast(greedy).plans(env, env.state(), env.t, greedy(obs, env), 4)
    assert plans["agent_0"].shape == (4, 2) and np.all(np.isfinite(plans["agent_0"]))
    assert plans["agent_0"][1, 0] == pytest.approx(3.0)  # still 5.7 m from its goal: saturated
    with pytest.raises(TypeError, match="plans itself"):
        as_forecast_policy(DNMPCPolicy())
    with pytest.raises(TypeError, match="not a policy"):
        as_forecast_policy(42)

    class Model:  # the SB3 surface the forecast uses
        policy = None

        def predict(self, o, deterministic=False):
            assert deterministic
            return np.tile([0.5, -1.0], (len(o), 1)), None

    fn = as_forecast_policy(Model(), action_limit=4.0)
    out = fn(obs, env)
    np.testing.assert_allclose(out["agent_2"], [2.0, -4.0])


def test_forecast_names_the_agent_and_step_of_a_bad_action():
    env = navigation_v0.parallel_env(scenario="paper")
    obs, _ = env.reset(seed=0)

    def bad(o):
        return {a: np.array([np.nan, 0.0]) if a == "agent_2" else np.zeros(2) for a in o}

    with pytest.raises(ValueError, match=r"horizon step 1.*agent_2"):
        PolicyForecast(bad).plans(env, env.state(), env.t, {a: np.zeros(2) for a in env.agents}, 3)
