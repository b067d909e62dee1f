"""The filter that knows where a policy is going (SafetyFilterWrapper(env, policy=...))."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from conftest import tiny_scenario

from dnmpc_gym import scenarios
from dnmpc_gym.controllers.policy_forecast import PolicyForecast, as_forecast_policy
from dnmpc_gym.controllers.safety_filter import SafetyFilter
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


def test_admissible_policy_is_applied_exactly_when_the_filter_is_given_it():
    # gap 0.2 m: the straight path is admissible. Given the policy, the filter applies every proposal
    # bit for bit (applied == proposed, intervened False): its own plan passes as it is, or, where the
    # plan misses a tightened row late in the horizon (the pair tube grows with speed), the proposal
    # is held as u_0 and a checked continuation solved for (held_first_input).
    sc = gap_scenario(0.2)
    told = run(SafetyFilterWrapper(navigation_v0.parallel_env(scenario=sc), policy=go_to_goal), go_to_goal)
    assert told[-1]["agent_0"]["success"]
    statuses = []
    for s in told:
        for info in s.values():
            sf = info["safety_filter"]
            assert not np.any(info["violated"])
            assert not sf["intervened"] and sf["checked"] and sf["fallback_level"] == 0
            np.testing.assert_array_equal(sf["applied"], sf["proposed"])
            statuses.append(sf["solver_status"])
    assert set(statuses) <= {"pass_through", "held_first_input"}
    assert statuses.count("pass_through") >= 0.5 * len(statuses)


def test_proposal_with_a_continuation_is_held_even_when_its_plan_is_not_admissible():
    # The filter is told a wrong plan (the policy turning hard left: into the obstacle above agent_2,
    # and away from the formation); the proposals themselves go straight and admit a continuation, so
    # they are still applied exactly, each as the first input of a solved plan that meets every row.
    def veer(obs):
        return {a: np.array([v[0], 3.0]) for a, v in go_to_goal(obs).items()}

    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=gap_scenario(0.2)), policy=veer)
    steps = run(env, go_to_goal)
    held = 0
    for s in steps:
        for info in s.values():
            sf = info["safety_filter"]
            assert not np.any(info["violated"])
            if sf["solver_status"] == "held_first_input":
                held += 1
                assert not sf["intervened"] and sf["checked"] and sf["applied_plan"] == "held_first_input"
                np.testing.assert_array_equal(sf["applied"], sf["proposed"])
    assert held >= 20
    assert env.filter.stats()["held_first_inputs"] == held


def _leader_follower(input_bound: float = 15.0):
    """Single integrators, agent_0 1.5 m ahead of agent_1 on the x axis; agent_1 must stay within
    d = 2 m of agent_0 (agent_0's own keep-in is 10 m: never binding). No disturbance: no tube."""
    sc = tiny_scenario([(1.5, 0.0), (0.0, 0.0)], goals=[(9.0, 0.0), (7.5, 0.0)], input_bound=input_bound)
    sc = dataclasses.replace(sc, agents=[dataclasses.replace(sc.agents[0], sensing_range=10.0), sc.agents[1]])
    state = np.concatenate([np.concatenate([a.start for a in sc.agents]), [0.0]])
    return sc, state


def test_forecast_tail_reference_lets_through_what_the_stop_reference_corrects():
    """The projection ``min ||u_0 - u_prop||^2 + reg sum_k ||u_k - u_k^ref||^2`` without the held stage.

    Both drive +x at 3 m/s; agent_0's plan keeps going (it passes through as it is). agent_1's plan
    speeds up to 4.7 m/s for its last 3 periods: 0.51 m closer, 0.99 m from agent_0 at 0.6 s, inside
    r_0 + r_1 + eps = 1.01 m, so it needs a solve. With a stop as the reference the tail is pulled down
    to the slowest continuation that keeps agent_1 within d - eps = 1.99 m of agent_0, by hand
    (1.5 + 0.6 * 3 - 0.1 * 3 - 1.99) / 0.5 = 2.02 m/s, and u_0 is pushed up to shorten it: the cost
    ``(u - 3)^2 + reg 5 ((3.31 - 0.1 u) / 0.5)^2`` is least at u = 3 + 2.02 reg (a correction of
    2.02 reg m/s, 4.0e-3 at reg = 2e-3: beyond intervention_tol * u~ = 1.5e-3). With agent_1's own
    plan as the reference the tail stays near it and u_0 moves by less than the tolerance.
    """
    sc, state = _leader_follower()
    prop = {a: np.array([3.0, 0.0]) for a in sc.agent_names}
    reg = 2e-3
    out = {}
    for ref in ("proposal", "stop"):
        sf = SafetyFilter(sc, disturbance="zero", hold_first_input=False, tail_reference=ref,
                          filter_regularisation=reg)
        sf.reset()
        follower = np.tile([3.0, 0.0], (sf.K, 1))
        follower[-3:] = [4.7, 0.0]
        plans = {"agent_0": np.tile([3.0, 0.0], (sf.K, 1)), "agent_1": follower}
        applied = sf.filter(state, 0.0, prop, plans=plans)
        assert sf.last_info["agent_0"]["pass_through"]
        rep = sf.last_info["agent_1"]
        assert rep["solver_status"] != "pass_through" and rep["checked"] and rep["fallback_level"] == 0
        out[ref] = (applied["agent_1"], rep, sf.plans[1].inputs.copy())
    u_stop, rep_stop, plan_stop = out["stop"]
    u_fc, rep_fc, plan_fc = out["proposal"]
    assert rep_stop["intervened"] and not rep_fc["intervened"]
    assert u_stop[0] == pytest.approx(3.0 + 2.02 * reg, rel=0.05)
    np.testing.assert_allclose(plan_stop[1:, 0], 2.02, atol=0.02)  # the slowest connected tail
    assert rep_fc["correction"] < 0.25 * rep_stop["correction"]
    assert plan_fc[1:, 0].mean() > 3.0  # the published tail follows the plan, not a stop
    # the default (held first input): both references apply the proposal exactly
    for ref in ("proposal", "stop"):
        sf = SafetyFilter(sc, disturbance="zero", tail_reference=ref, filter_regularisation=reg)
        sf.reset()
        applied = sf.filter(state, 0.0, prop, plans=plans)
        np.testing.assert_array_equal(applied["agent_1"], prop["agent_1"])
        assert sf.last_info["agent_1"]["solver_status"] == "held_first_input"


def test_held_solve_holds_the_first_input_and_restores_its_bounds():
    sc, state = _leader_follower()
    sf = SafetyFilter(sc, disturbance="zero")
    sf.reset()
    ocp = sf.ocps[1]
    x = state[2:4]
    q, b_out, b_in, _, _ = sf._slot_data(1, np.array([state[:2], x]), 0.0, sf.plans)
    p = ocp.params(x, sf.reference(1, x, 0.0), q, b_out, b_in, sf.c[1], 1e3, np.array([3.0, 0.0]))
    p = ocp.with_tail_reference(p, np.tile([0.0, 0.5], (sf.K - 1, 1)))
    held = ocp.solve(p, np.zeros((sf.K, 2)), first_input=np.array([-2.0, 1.0]))
    assert held.success
    np.testing.assert_allclose(held.inputs[0], [-2.0, 1.0], atol=1e-12)
    np.testing.assert_allclose(held.inputs[1:], np.tile([0.0, 0.5], (sf.K - 1, 1)), atol=1e-6)  # the reference
    free = ocp.solve(p, np.zeros((sf.K, 2)))
    assert free.success
    np.testing.assert_allclose(free.inputs[0], [3.0, 0.0], atol=1e-6)  # the bounds are the input ball again
    with pytest.raises(ValueError, match=r"agent_1's FHOCP: the tail reference must be a finite \(5, 2\)"):
        ocp.with_tail_reference(p, np.zeros((sf.K, 2)))
    with pytest.raises(ValueError, match="tail_reference must be one of"):
        SafetyFilter(sc, disturbance="zero", tail_reference="zero")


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


def test_evaluate_gives_the_filter_the_policies_it_can_forecast(tmp_path, monkeypatch):
    import dnmpc_gym.envs.wrappers as wrappers
    from dnmpc_gym.training.evaluate import evaluate

    given = []

    class Recording(SafetyFilterWrapper):
        def __init__(self, env, policy=None, **kw):
            given.append(policy)
            super().__init__(env, policy=policy, **kw)

    monkeypatch.setattr(wrappers, "SafetyFilterWrapper", Recording)
    res = evaluate(["filter:greedy", "filter:random"], ["paper"], episodes=1, out=tmp_path / "a",
                   env_kwargs={"max_steps": 3}, plots=False, verbose=False)
    assert type(given[0]).__name__ == "GreedyPolicy" and given[1] is None  # a random draw is not forecast
    assert res["config"]["filter_forecast"] is True
    assert all(e["interventions"] == e["interventions"] for e in res["episodes"])  # filtered: a number
    given.clear()
    evaluate(["filter:greedy"], ["paper"], episodes=1, out=tmp_path / "b", env_kwargs={"max_steps": 3},
             plots=False, verbose=False, filter_forecast=False)
    assert given == [None]
