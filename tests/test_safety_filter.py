"""Safety filter: PettingZoo API of the wrapper, pass-through, random actions kept safe, fallback chain."""

from __future__ import annotations

import functools

import numpy as np
import pytest
from conftest import tiny_scenario
from pettingzoo.test import parallel_api_test, parallel_seed_test

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.controllers.ocp import SolveResult
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

REPORT_KEYS = {"proposed", "applied", "intervened", "correction", "solver_status", "fallback_level"}


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper()


def _wrapped(scenario="paper", **kw):
    return SafetyFilterWrapper(navigation_v0.parallel_env(scenario=scenario, **kw))


def _far_scenario():
    """Two single integrators 5 m apart in a 50 m workspace, u~ = 1 m/s: nothing is within reach of a period."""
    return tiny_scenario([(0.0, 0.0), (5.0, 0.0)], [(0.0, 20.0), (5.0, 20.0)], radius=0.2, sensing_range=10.0,
                         input_bound=1.0, workspace=((2.5, 0.0), 50.0))


# -- PettingZoo API ------------------------------------------------------------------
def test_wrapper_passes_parallel_api_test():
    env = _wrapped(max_steps=40)
    parallel_api_test(env, num_cycles=40)
    assert env.observation_space("agent_0") is env.unwrapped.observation_space("agent_0")
    assert env.action_space("agent_1") is env.unwrapped.action_space("agent_1")


def test_wrapper_passes_parallel_seed_test():
    parallel_seed_test(functools.partial(_wrapped, max_steps=30), num_cycles=30)
    env = _wrapped(max_steps=2)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert REPORT_KEYS <= set(infos["agent_0"]["safety_filter"])
    assert "solve_ms" not in infos["agent_0"]["safety_filter"]  # wall-clock: off by default


def test_wrapper_reports_and_renders():
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array"),
                              timing_in_infos=True)
    env.reset(seed=1)
    for _ in range(3):
        acts = {a: env.action_space(a).sample() for a in env.agents}
        _, _, _, _, infos = env.step(acts)
    for a in env.possible_agents:
        rep = infos[a]["safety_filter"]
        assert REPORT_KEYS | {"solve_ms", "filter_ms"} <= set(rep)
        np.testing.assert_array_equal(rep["applied"], infos[a]["applied_action"])
        assert rep["intervened"] == (rep["correction"] > 1e-4 * 15.0)
    ov = env.unwrapped.render_overlays
    assert set(ov["plans"]) == set(env.possible_agents) and len(ov["arrows"]) == 2 * len(env.possible_agents)
    frame = env.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8
    stats = env.episode_stats()
    assert stats["agent_steps"] == 9 and 0.0 <= stats["intervention_rate"] <= 1.0
    env.reset(seed=1)
    assert env.episode_stats()["agent_steps"] == 0  # reset with the env
    env.close()


def test_wrapper_rebuilds_filter_for_a_new_scenario():
    env = _wrapped(scenario=_far_scenario())
    env.reset(seed=0)
    old = env.filter
    env.reset(seed=0, options={"scenario": _far_scenario()})
    assert env.filter is not old and env.filter.scenario is env.unwrapped.scenario


def test_bad_proposals_name_the_agent(paper):
    sf = SafetyFilter(paper)
    state = np.concatenate([np.concatenate([a.start for a in paper.agents]), [0.0]])
    ok = {a: np.zeros(2) for a in paper.agent_names}
    with pytest.raises(ValueError, match="agent_1 is not finite"):
        sf.filter(state, 0.0, {**ok, "agent_1": np.array([np.nan, 0.0])})
    with pytest.raises(ValueError, match="no proposed action for agent_2"):
        sf.filter(state, 0.0, {k: v for k, v in ok.items() if k != "agent_2"})
    with pytest.raises(ValueError, match="agent_0 has shape"):
        sf.filter(state, 0.0, {**ok, "agent_0": np.zeros(3)})


# -- pass-through ----------------------------------------------------------------------
def test_any_action_far_from_every_constraint_passes_through():
    sc = _far_scenario()
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=sc, disturbance="zero", max_steps=30))
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    while env.agents:
        acts = {a: rng.uniform(-1, 1, 2) / np.sqrt(2) for a in env.agents}  # inside the ball ||u|| <= 1
        _, _, _, _, infos = env.step(acts)
        for a in env.possible_agents:
            rep = infos[a]["safety_filter"]
            assert rep["solver_status"] == "pass_through"
            assert not rep["intervened"] and rep["fallback_level"] == 0
            np.testing.assert_allclose(rep["applied"], acts[a], atol=1e-6, rtol=0)
    s = env.episode_stats()
    assert s["interventions"] == 0 and s["pass_throughs"] == s["agent_steps"] == 60


def test_dnmpc_first_input_passes_through(paper):
    """DNMPC -> filter -> env: the DNMPC's own first input (with its plan) is applied unchanged."""
    ctrl, sf = DNMPC(paper), SafetyFilter(paper)
    env = navigation_v0.parallel_env(scenario=paper, terminate_on=None, max_steps=25)
    env.reset(seed=0)
    checked = 0
    while env.agents:
        proposed = ctrl.act(env.state(), env.t)
        plans = {a: p.inputs for a, p in zip(paper.agent_names, ctrl.plans, strict=True)}
        applied = sf.filter(env.state(), env.t, proposed, plans=plans)
        for a in paper.agent_names:
            if ctrl.last_info[a]["fallback_level"] == 0:  # a solved, verified DNMPC plan
                np.testing.assert_allclose(applied[a], proposed[a], atol=1e-6, rtol=0)
                assert not sf.last_info[a]["intervened"] and sf.last_info[a]["solver_status"] == "pass_through"
                checked += 1
        env.step(applied)
    assert checked >= 60


def test_infeasible_proposal_is_corrected(paper):
    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    sf = SafetyFilter(paper)
    # agent_1 backs away from its neighbour agent_0 at full speed: 1.5 m in one period breaks d = 2 m
    proposed = {"agent_0": np.zeros(2), "agent_1": np.array([-15.0, 0.0]), "agent_2": np.zeros(2)}
    applied = sf.filter(env.state(), env.t, proposed)
    rep = sf.last_info["agent_1"]
    assert rep["intervened"] and rep["correction"] > 1.0 and rep["fallback_level"] == 0
    assert np.linalg.norm(applied["agent_1"]) <= 15.0 + 1e-6
    _, _, _, _, infos = env.step(applied)
    assert all(not infos[a]["violated"].any() for a in infos)
    assert infos["agent_1"]["clearance"][1] > 0


# -- random actions are kept safe ------------------------------------------------------------
def test_random_actions_filtered_have_no_violation(paper):
    env = _wrapped(scenario=paper, terminate_on=None, max_steps=60)
    total = {"violations": 0, "interventions": 0, "agent_steps": 0}
    for ep in range(3):
        env.reset(seed=ep)
        while env.agents:
            acts = {a: env.action_space(a).sample() for a in env.agents}
            _, _, _, _, infos = env.step(acts)
            total["violations"] += sum(int(infos[a]["violated"].sum()) for a in infos)
        s = env.episode_stats()
        total["interventions"] += s["interventions"]
        total["agent_steps"] += s["agent_steps"]
    assert total["violations"] == 0
    assert total["interventions"] > 0.3 * total["agent_steps"]  # the filter is doing the work


def test_random_actions_unfiltered_violate(paper):
    env = navigation_v0.parallel_env(scenario=paper, terminate_on=None, max_steps=60)
    env.reset(seed=0)
    violated = False
    while env.agents:
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        violated = violated or any(infos[a]["violated"].any() for a in infos)
    assert violated


# -- fallback chain --------------------------------------------------------------------------
def test_failed_projection_falls_back_to_previous_plan_then_checked_stop(paper, monkeypatch):
    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    sf = SafetyFilter(paper, second_convexification=None)  # forced failures: no second solver
    zeros = {a: np.zeros(2) for a in paper.agent_names}
    forward = {**zeros, "agent_1": np.array([3.0, 0.0])}
    env.step(sf.filter(env.state(), env.t, forward))  # a first plan for everyone
    plan_1 = sf.plans[1].inputs.copy()
    state, t = env.state(), env.t
    infeasible = {**zeros, "agent_1": np.array([-15.0, 0.0])}  # needs a solve (see above)

    ocp = sf.ocps[1]

    def failing(p, warm, first_input=None):
        return SolveResult(np.full_like(warm, np.nan), False, "forced failure", 0.1, 3)

    monkeypatch.setattr(ocp, "solve", failing)
    before = sf.stats()
    applied = sf.filter(state, t, infeasible)
    rep = sf.last_info["agent_1"]
    assert rep["fallback_level"] == 1 and "forced failure" in rep["solver_status"] and rep["intervened"]
    np.testing.assert_array_equal(applied["agent_1"], plan_1[1])  # the previous plan, shifted
    np.testing.assert_array_equal(rep["applied"], plan_1[1])
    after = sf.stats()
    assert after["fallbacks"]["level_1"] == before["fallbacks"]["level_1"] + 1
    assert after["failures"] == before["failures"] + 1

    # the previous plan fails its check too, only the stop passes: the checked stop
    prev = sf._prev_inputs[1]
    monkeypatch.setattr(ocp, "is_feasible", lambda inputs, p, tol=1e-7: inputs is not prev and not np.any(inputs))
    applied = sf.filter(state, t, infeasible)
    rep = sf.last_info["agent_1"]
    assert rep["fallback_level"] == 2 and rep["applied_plan"] == "stop" and rep["checked"]
    np.testing.assert_array_equal(applied["agent_1"], np.zeros(2))
    assert sf.stats()["fallbacks"]["level_2"] == after["fallbacks"]["level_2"] + 1
    assert not sf.plans[1].inputs.any()  # the published plan is the stop


def test_failed_iterate_is_never_applied(paper, monkeypatch):
    """A solve that fails is not used even when its iterate happens to be feasible (the DNMPC would use it)."""
    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    sf = SafetyFilter(paper, second_convexification=None)  # forced failures: no second solver
    zeros = {a: np.zeros(2) for a in paper.agent_names}
    ocp = sf.ocps[1]
    feasible_but_failed = SolveResult(np.zeros((sf.K, 2)), False, "forced failure", 0.1, 3)
    monkeypatch.setattr(ocp, "solve", lambda p, warm, first_input=None: feasible_but_failed)
    # first period: no previous plan, so the chain goes straight to the checked backups
    sf.filter(env.state(), env.t, {**zeros, "agent_1": np.array([-15.0, 0.0])})
    assert sf.last_info["agent_1"]["fallback_level"] == 2
    assert sf.last_info["agent_1"]["applied_plan"] == "stop"


# -- solver state -------------------------------------------------------------------------
def _episode_actions(env, seed):
    env.reset(seed=seed)
    out = []
    while env.agents:
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        out.append(np.concatenate([infos[a]["safety_filter"]["applied"] for a in env.possible_agents]))
    return np.array(out)


def test_an_episode_does_not_depend_on_the_ones_before():
    env = _wrapped(terminate_on=None, max_steps=30)
    first = _episode_actions(env, 7)
    for seed in range(3):
        _episode_actions(env, seed)
    np.testing.assert_array_equal(_episode_actions(env, 7), first)


def test_failed_solve_gets_a_fresh_solver_memory(paper, monkeypatch):
    sf = SafetyFilter(paper)
    ocp = sf.ocps[0]
    monkeypatch.setattr(ocp, "MAX_RETIRED", 3)
    state = np.concatenate([np.concatenate([a.start for a in paper.agents]), [0.0]])
    x0 = state[:3]
    q, b_out, b_in, _, _ = sf._slot_data(0, np.array([a.start[:2] for a in paper.agents]), 0.0, sf.plans)
    good = ocp.params(x0, sf.reference(0, x0, 0.0), q, b_out, b_in, sf.c[0], 1e3, np.array([2.0, 0.0]))
    bad = good.copy()
    bad[-2 * sf.K:-2 * (sf.K - 1)] = np.nan  # a NaN proposal (u_prop, before the tail reference): the solve fails
    assert ocp.solve(good, sf.warm[0]).success
    solver, buf = ocp.solver, ocp._buf
    assert not ocp.solve(bad, sf.warm[0]).success
    assert "_buf" not in ocp.__dict__ and len(ocp._retired) == 1  # retired, kept alive
    assert ocp.solve(good, sf.warm[0]).success and ocp._buf is not buf
    for _ in range(2):
        ocp.solve(bad, sf.warm[0])
    assert ocp.solver is not solver and ocp._retired == []  # rebuilt from its own NLP
    res = ocp.solve(good, sf.warm[0])
    assert res.success
    np.testing.assert_allclose(res.inputs[0], [2.0, 0.0], atol=1e-6)


def test_stop_of_a_later_agent_makes_the_round_start_again(paper, monkeypatch):
    """agent_2 (last in the round) stops after agent_0 planned against its previous plan:
    agent_0 solves again, against the stop."""
    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    sf = SafetyFilter(paper, second_convexification=None)  # forced failures: no second solver
    forward = {"agent_0": np.zeros(2), "agent_1": np.zeros(2), "agent_2": np.array([1.0, 0.0])}
    moving = {"agent_2": np.tile([1.0, 0.0], (sf.K, 1))}  # agent_2 publishes a plan that keeps moving
    env.step(sf.filter(env.state(), env.t, forward, plans=moving))
    assert sf.last_info["agent_2"]["pass_through"] and sf.plans[2].inputs[1:].any()
    seen = []
    original = sf._slot_data

    def spy(i, positions, t, published, **kw):
        if i == 0 and kw.get("tube", True):
            seen.append(published[2])
        return original(i, positions, t, published, **kw)

    monkeypatch.setattr(sf, "_slot_data", spy)
    ocp = sf.ocps[2]
    monkeypatch.setattr(ocp, "solve", lambda p, warm, first_input=None: SolveResult(warm.copy(), False, "forced failure", 0.1, 1))
    monkeypatch.setattr(ocp, "is_feasible", lambda inputs, p, tol=1e-7: not np.any(inputs))  # only the stop
    old_plan_2 = sf.plans[2]
    sf.filter(env.state(), env.t, forward)
    assert sf.last_info["agent_2"]["fallback_level"] == 2
    assert sf.last_info["agent_0"]["passes"] == 2 and "agent_2" in sf.last_info["agent_0"]["in_problem"]
    assert seen[0] is old_plan_2 and not seen[1].inputs.any()  # first pass: the old plan; second: the stop
    assert sf.stats()["repasses"] == 3 and sf.stats()["fallbacks"]["level_2"] == 1  # counted once, as applied

    # agent_2's published plan is now the stop: stopping again changes nothing for the others
    sf.filter(env.state(), env.t, forward)
    assert sf.last_info["agent_2"]["fallback_level"] >= 1 and not sf.plans[2].inputs.any()  # the stop again
    assert sf.last_info["agent_0"]["passes"] == 1


def test_wrapper_passes_a_planning_policy_through_with_its_plans():
    """A DNMPC behind the wrapper, handing over its plans: nothing is corrected."""
    from dnmpc_gym import scenarios
    from dnmpc_gym.controllers import DNMPC
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

    sc = scenarios.paper()
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=sc))
    env.reset(seed=0)
    ctrl = DNMPC(sc)
    for _ in range(25):
        actions = ctrl.act(env.unwrapped.state(), env.unwrapped.t)
        env.proposed_plans = {a: p.inputs for a, p in zip(sc.agent_names, ctrl.plans, strict=True)}
        _, _, _, _, infos = env.step(actions)
        assert env.proposed_plans is None  # consumed by the step
        for a in sc.agent_names:
            rep = infos[a]["safety_filter"]
            assert not rep["intervened"], (a, rep)
            np.testing.assert_allclose(rep["applied"], actions[a], atol=1e-6)


def _plan_of(sf, i, x, t, inputs):
    """agent i's plan for ``inputs`` from state ``x`` at time ``t`` (as the coordinator publishes it)."""
    from dnmpc_gym.controllers.dnmpc import Plan

    ocp = sf.ocps[i]
    pts, nodes = ocp.trajectory(x, inputs)
    return Plan(np.concatenate([[t], t + ocp.point_times]), np.vstack([x[:2], pts]), inputs, nodes)


@pytest.mark.parametrize("verify", [True, False])
def test_applied_intervals_are_checked_against_the_final_plans(monkeypatch, verify):
    """A round that ends with agent_0 on a plan made against agent_1's *old* plan (what a repass leaves
    when agent_1 is frozen on a recovery plan after agent_0 solved): the verification solves agent_0
    again against agent_1's final plan. Checked independently: the exact motions of the applied inputs
    over the period (single integrators, no disturbance) keep the pair r_0 + r_1 apart only with it."""
    from dnmpc_gym.controllers.dnmpc import _Coordinator

    sc = tiny_scenario([(0.0, 0.0), (1.5, 0.0)], [(0.0, 0.0), (1.5, 0.0)], radius=0.5, sensing_range=3.0,
                       input_bound=5.0, workspace=((0.0, 0.0), 20.0))
    sf = SafetyFilter(sc, disturbance="zero", verify_round=verify)
    state = np.array([0.0, 0.0, 1.5, 0.0, 0.0])
    sf.filter(state, 0.0, {"agent_0": np.zeros(2), "agent_1": np.zeros(2)})  # both stand: plans published
    original = _Coordinator._round
    toward = np.zeros((sf.K, 2))

    def stale_round(self, state, t, proposed=None):
        actions = original(self, state, t, proposed)
        xs = self.split_state(state)
        for i, u0 in ((0, 4.0), (1, -4.0)):  # agent_0's plan was fine against agent_1 standing still
            u = toward.copy()
            u[0] = (u0, 0.0)
            self.plans[i] = _plan_of(self, i, xs[i], t, u)
            actions[sc.agent_names[i]] = u[0].copy()
        info = self.last_info["agent_1"]
        info.update(fallback_level=3, recovering=True, applied_plan="recovery")
        self.fallbacks[3] += 1
        self.recoveries += 1
        self.sources["recovery"] = self.sources.get("recovery", 0) + 1
        return actions

    monkeypatch.setattr(_Coordinator, "_round", stale_round)
    prop = {"agent_0": np.array([4.0, 0.0]), "agent_1": np.array([-4.0, 0.0])}
    applied = sf.filter(state, 0.1, prop)
    tau = np.linspace(0.0, sc.sampling_time, 1001)[:, None]
    p0 = np.array([0.0, 0.0]) + applied["agent_0"] * tau
    p1 = np.array([1.5, 0.0]) + applied["agent_1"] * tau
    gap = np.linalg.norm(p1 - p0, axis=1).min() - 1.0  # r_0 + r_1
    if verify:
        assert gap >= sc.margin - 1e-6
        np.testing.assert_allclose(applied["agent_1"], [-4.0, 0.0])  # agent_1's recovery plan is kept
        assert sf.last_info["agent_0"]["passes"] >= 2 and sf.stats()["verify_resolves"] >= 1
        assert all(sf.last_info[a]["applied_violation"] == 0.0 for a in sc.agent_names)
    else:
        # without the round's re-solve, 0.4 m + 0.4 m toward each other from 0.5 m of room would put the pair
        # 0.3 m into each other; the round's certificate still replaces the failing input by a checked candidate
        assert gap >= sc.margin - 1e-6
        assert sf.stats()["certify_replacements"] >= 1 and sf.stats()["uncertified_inputs"] == 0
        assert all(sf.last_info[a]["certified"] and sf.last_info[a]["applied_violation"] == 0.0
                   for a in sc.agent_names)
        # the recovering agent (the chain's leftover) is taken up first: agent_1's plan is replaced
        assert sf.last_info["agent_1"]["applied_plan"].startswith("certify:")


def test_a_failed_sqp_projection_is_solved_again_with_ipopt(paper, monkeypatch):
    """robust_retry: the SQP fails (forced); the same FHOCP solved with IPOPT gives a verified plan, applied at
    level 0."""
    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    sf = SafetyFilter(paper, robust_retry=True, second_convexification=None)
    zeros = {a: np.zeros(2) for a in paper.agent_names}
    env.step(sf.filter(env.state(), env.t, zeros))
    ocp = sf.ocps[1]
    monkeypatch.setattr(ocp, "solve", lambda p, warm, first_input=None: SolveResult(np.full_like(warm, np.nan), False, "forced", 0.1, 3))
    infeasible = {**zeros, "agent_1": np.array([-15.0, 0.0])}  # full reverse: needs a solve
    applied = sf.filter(env.state(), env.t, infeasible)
    rep = sf.last_info["agent_1"]
    assert rep["fallback_level"] == 0 and rep["success"] and "ipopt" in rep["solver_status"]
    assert sf.stats()["robust_retries"] == 1 and sf.stats()["robust_successes"] == 1
    # the applied input is the first of a plan that meets every tightened row (checked by the FHOCP's rows)
    p_rows = sf.plans[1].inputs
    assert np.linalg.norm(applied["agent_1"]) <= paper.agents[1].input_bound + 1e-9
    np.testing.assert_allclose(applied["agent_1"], p_rows[0])


def test_the_filters_recovery_ranks_the_applied_interval_first():
    """Two plans out of the tightened set (single integrators, no disturbance; agent_1 stands 1.9 m away,
    keep-in 2.0 - eps; an obstacle 50 mm above agent_0's edge). Creeping up at 0.1 m/s misses the
    obstacle's eps rows only later in the horizon (by hand: 40 mm clear at the period's end, -10 mm at
    0.6 s); running away along x at 2 m/s breaks connectivity within the period (2.1 m > 1.99 m at 0.1 s).
    Both rankings score plans by the recovery problem's own weighted L1 penalty (collision rows
    weighted, magnitudes counted), so both prefer the creep; the filter's applied weight multiplies
    only violations within the applied interval: the run's connectivity break weighs more, the creep's
    score is unchanged (it misses nothing within the period)."""
    from dnmpc_gym.controllers.recovery import APPLIED_WEIGHT, RecoveryOCP

    ro = 0.3
    sc = tiny_scenario([(0.0, 0.0), (-1.9, 0.0)], radius=0.5, sensing_range=2.0, input_bound=5.0,
                       obstacles=[((0.0, 0.5 + ro + 0.05), ro)], neighbours={"agent_0": ["agent_1"],
                                                                            "agent_1": ["agent_0"]})
    sf = SafetyFilter(sc, disturbance="zero", allow_empty_tightened_set=True)
    ocp = sf.ocps[0]
    h = sc.sampling_time
    x = np.array([0.0, 0.0])
    positions = np.array([[0.0, 0.0], [-1.9, 0.0]])
    ref = sf.reference(0, x, 0.0)
    q, bo, bi = sf._slot_data(0, positions, 0.0, [None, None])[:3]
    q0, bo0, bi0 = sf._slot_data(0, positions, 0.0, [None, None], tube_until=h)[:3]
    c0 = np.where(ocp.point_times <= h + 1e-9, sf.c[0], 0.0)
    p = ocp.params(x, ref, q, bo, bi, sf.c[0], 1e3, np.zeros(2))
    p_eps = ocp.params(x, ref, q0, bo0, bi0, c0, 1e3, np.zeros(2))
    creep = np.tile([0.0, 0.1], (sf.K, 1))
    run = np.tile([2.0, 0.0], (sf.K, 1))
    dnmpc_rank = RecoveryOCP(ocp)
    filter_rank = RecoveryOCP(ocp, applied_weight=APPLIED_WEIGHT)
    d_run, d_creep = dnmpc_rank.violations(run, p, p_eps), dnmpc_rank.violations(creep, p, p_eps)
    f_run, f_creep = filter_rank.violations(run, p, p_eps), filter_rank.violations(creep, p, p_eps)
    assert d_creep[0] < d_run[0] and f_creep[0] < f_run[0]
    assert f_creep == d_creep  # nothing missed within the period: the applied weight changes nothing
    assert f_run[2] > d_run[2] > 0.0  # the run's connectivity break within the period weighs more
    assert f_run[1] == d_run[1] == 0.0  # the run keeps every collision row
