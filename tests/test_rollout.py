"""rollout() and the policy protocol: one loop for every policy, records checked against the env."""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
from dnmpc_gym.policies import (
    CallablePolicy,
    ControllerPolicy,
    DNMPCPolicy,
    FilteredPolicy,
    GreedyPolicy,
    Policy,
    RandomPolicy,
    as_policy,
)
from dnmpc_gym.reproduce import run_closed_loop
from dnmpc_gym.rollout import SPECS, arrival_times, rollout
from tests.conftest import make_env, tiny_scenario


def _manual(env, policy, seed, steps):
    """The loop rollout replaces, written out: observations, rewards and infos per step."""
    obs, _ = env.reset(seed=seed)
    policy.reset(env, seed=seed)
    out = []
    while env.agents and len(out) < steps:
        act = policy(obs, env)
        obs, rew, term, trunc, infos = env.step(act)
        out.append((act, rew, infos, env.positions().copy(), dict(env.last_violations)))
    return out


@pytest.mark.parametrize("scenario", ["paper", "random"])
def test_rollout_records_what_the_env_reports(scenario: str) -> None:
    env = navigation_v0.parallel_env(scenario=scenario, disturbance="ball", max_steps=30)
    ref = _manual(navigation_v0.parallel_env(scenario=scenario, disturbance="ball", max_steps=30),
                  RandomPolicy(action_limit=2.0), seed=5, steps=30)
    ep = rollout(env, RandomPolicy(action_limit=2.0), seed=5)
    assert ep.length == len(ref) and ep.agents == env.possible_agents
    N = len(ep.agents)
    assert ep.positions.shape == (ep.length + 1, N, 2) and ep.rewards.shape == (ep.length, N)
    assert ep.actions.shape == ep.applied.shape == (ep.length, N, 2)
    for t, (act, rew, infos, pos, _) in enumerate(ref):
        for k, a in enumerate(ep.agents):
            np.testing.assert_array_equal(ep.actions[t, k], act[a])
            np.testing.assert_array_equal(ep.applied[t, k], infos[a]["applied_action"])
            assert ep.rewards[t, k] == rew[a]
            assert [ep.clearance[s][t, k] for s in SPECS] == list(infos[a]["clearance"])
            assert ep.mpc_cost[t, k] == infos[a]["mpc_cost"]
        np.testing.assert_array_equal(ep.positions[t + 1], pos)
    assert ep.times[-1] == pytest.approx(ep.length * env.scenario.sampling_time)
    viol = sum(len(v) for *_, last in ref for v in last.values())
    flags = sum(int(np.sum(infos[a]["violated"])) for _, _, infos, _, _ in ref for a in infos)
    assert sum(ep.violations.values()) == viol == flags == len(ep.violation_log)
    assert ep.min_clearance == pytest.approx(min(float(np.min(v)) for v in ep.clearance.values()))


def test_mpc_cost_is_the_running_cost_computed_by_hand() -> None:
    """Two single integrators, no disturbance: F h = (e'Qe + u'Ru) h at the start of the period."""
    sc = tiny_scenario([[0.0, 0.0], [3.0, 0.0]], goals=[[2.0, 1.0], [3.0, -2.0]], sensing_range=5.0)
    env = make_env(sc, max_steps=3)
    u = {"agent_0": np.array([0.5, 0.0]), "agent_1": np.array([0.0, -1.0])}
    ep = rollout(env, lambda obs, env: u, seed=0)
    h = sc.sampling_time
    e0 = {"agent_0": np.array([-2.0, -1.0]), "agent_1": np.array([0.0, 2.0])}
    for k, a in enumerate(ep.agents):
        F = 1.0 * e0[a] @ e0[a] + 0.1 * u[a] @ u[a]  # Q = 1, R = 0.1 (tiny_scenario)
        assert ep.mpc_cost[0, k] == pytest.approx(F * h, rel=1e-12)
        e1 = e0[a] + u[a] * h
        assert ep.mpc_cost[1, k] == pytest.approx((e1 @ e1 + 0.1 * u[a] @ u[a]) * h, rel=1e-9)
    # nothing violated: the env's reward is exactly minus that cost
    np.testing.assert_allclose(ep.rewards, -ep.mpc_cost, rtol=1e-12)
    assert ep.total_mpc_cost == pytest.approx(float(ep.mpc_cost.sum()))


def test_arrival_times_and_success() -> None:
    sc = tiny_scenario([[0.0, 0.0], [3.0, 0.0]], goals=[[0.2, 0.0], [3.0, 0.0]], sensing_range=5.0)
    env = make_env(sc)
    ep = rollout(env, lambda obs, env: {"agent_0": np.array([2.0, 0.0]), "agent_1": np.zeros(2)}, seed=0)
    # agent_0 moves 0.2 m per 0.1 s period: at its goal after one step; agent_1 is there from the start
    assert ep.success and ep.terminated and not ep.truncated and ep.length == 1
    assert ep.success_time == pytest.approx(sc.sampling_time)
    assert ep.arrival_time == {"agent_0": pytest.approx(0.1), "agent_1": pytest.approx(0.1)}
    times = np.array([0.0, 0.1, 0.2, 0.3])
    err = np.array([[1.0, 0.0], [0.05, 0.0], [0.2, 0.0], [0.01, 0.0]])
    assert arrival_times(times, err, ["a", "b"], 0.1) == {"a": pytest.approx(0.3), "b": pytest.approx(0.1)}


def test_max_steps_on_step_and_frames() -> None:
    env = navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    seen = []

    def on_step(env, record, infos):
        seen.append(len(record["rewards"]))
        return len(seen) == 3

    ep = rollout(env, GreedyPolicy(), on_step=on_step, seed=0)
    assert ep.length == 3 and seen == [1, 2, 3] and env.agents  # stopped early, episode not over
    assert len(ep.frames) == 4 and ep.frames[0].ndim == 3 and ep.frames[0].dtype == np.uint8
    ep = rollout(navigation_v0.parallel_env(scenario="paper"), GreedyPolicy(), seed=0, max_steps=2)
    assert ep.length == 2 and ep.frames == []


def test_adapters_answer_the_protocol() -> None:
    sc = scenarios.paper()
    ctrl = DNMPC(sc)
    assert isinstance(as_policy(ctrl), ControllerPolicy)
    fn = as_policy(lambda obs, env: {a: np.zeros(2) for a in env.agents})
    assert isinstance(fn, CallablePolicy)
    for p in (GreedyPolicy(), RandomPolicy(), DNMPCPolicy(), fn, as_policy(ctrl)):
        assert isinstance(p, Policy)
        assert as_policy(p) is p
    with pytest.raises(TypeError, match="not a policy"):
        as_policy(3.0)
    # the DNMPC through the adapter is the DNMPC called by hand
    env = navigation_v0.parallel_env(scenario="paper", max_steps=4)
    ep = rollout(env, DNMPC(sc), seed=0)
    ref_env = navigation_v0.parallel_env(scenario="paper", max_steps=4)
    ref_env.reset(seed=0)
    ref = DNMPC(sc)
    ref.reset()
    for t in range(4):
        act = ref.act(ref_env.state(), ref_env.t)
        np.testing.assert_array_equal(ep.actions[t], np.array([act[a] for a in ref_env.possible_agents]))
        ref_env.step(act)


def test_dnmpc_policy_rebuilds_for_a_new_random_scenario() -> None:
    env = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 3, "n_obstacles": 1},
                                     max_steps=2)
    pol = DNMPCPolicy()
    rollout(env, pol, seed=1)
    first = pol.controller
    rollout(env, pol, seed=2)
    assert pol.controller is not first and pol.controller.scenario == env.unwrapped.scenario
    assert len(pol.previous_stats) == 1


def test_filtered_policy_applies_the_same_projection_as_the_wrapper() -> None:
    """FilteredPolicy (filter on the policy side) and SafetyFilterWrapper (env side) agree step by step."""
    kw = dict(scenario="paper", max_steps=6)
    wrapped = SafetyFilterWrapper(navigation_v0.parallel_env(**kw))
    ep_w = rollout(wrapped, RandomPolicy(action_limit=6.0), seed=3)
    env = navigation_v0.parallel_env(**kw)
    sf = SafetyFilter(env.scenario, points_first=env.substeps, disturbance=env.disturbance_arg)
    ep_p = rollout(env, FilteredPolicy(RandomPolicy(action_limit=6.0), sf), seed=3)
    assert ep_w.interventions is not None and ep_w.interventions.any()  # the filter did change actions
    np.testing.assert_allclose(ep_p.actions, ep_w.applied, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ep_p.positions, ep_w.positions, rtol=0, atol=1e-12)


def test_reproduce_run_is_the_rollout() -> None:
    sc = scenarios.paper()
    run = run_closed_loop(sc, DNMPC(sc), seed=0)
    ep = run["episode"]
    assert ep.length == 100  # full duration: the paper's 10 s even after arrival
    np.testing.assert_array_equal(run["inputs"], ep.applied)
    assert run["violations"] == dict.fromkeys(SPECS, 0)
    # arrival under the paper's tolerance, from the recorded distances to the goals
    goal = np.array([a.goal_position for a in sc.agents])
    err = np.linalg.norm(ep.positions - goal[None], axis=2)
    for k, a in enumerate(ep.agents):
        t = run["arrival_time"][a]
        assert t is not None
        step = int(round(t / sc.sampling_time))
        assert np.all(err[step:, k] <= sc.goal_tolerance) and err[step - 1, k] > sc.goal_tolerance
