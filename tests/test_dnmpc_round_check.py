"""The DNMPC's round checked as a whole (``verify_round``): a plan that went stale is caught.

The stale-plan case: agent_0 solves first and plans against agent_1 as it is measured
(agent_1 has no plan yet: standing); agent_1, squeezed between agent_0 and an obstacle
(5 mm from it, inside the margin eps = 10 mm), then follows a recovery plan that backs
away from the obstacle, toward agent_0. agent_0's applied plan was never checked
against that. The safety here is checked by the test's own RK4 integration of both
unicycles over the period, with a disturbance inside the scenario's ball bound pushing
the two agents toward each other.
"""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import AgentSpec, Obstacle, Scenario, Workspace
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.controllers.exchange import Plan
from dnmpc_gym.controllers.recovery import same_plan, unverified_agents
from dnmpc_gym.envs import navigation_v0

OBSTACLE = np.array([2.5, 0.0])
R_OBSTACLE = 1.0
RADIUS = 0.5
W_TILDE = 0.05  # the ball disturbance's bound (m/s)
GAP = 0.02  # m between the two agents at t = 0
DENSE = 200


def _scenario() -> Scenario:
    x1 = OBSTACLE[0] - R_OBSTACLE - RADIUS - 0.005  # 5 mm from the obstacle, facing it
    x0 = x1 - 2 * RADIUS - GAP
    agents = [
        AgentSpec(f"agent_{k}", [x, 0.0, 0.0], [x, 0.0, 0.0], radius=RADIUS, sensing_range=2.5, input_bound=5.0,
                  disturbance_bound=W_TILDE, dynamics="unicycle")
        for k, x in enumerate((x0, x1))
    ]
    return Scenario(agents=agents, obstacles=[Obstacle(OBSTACLE, R_OBSTACLE)], workspace=Workspace([0.0, 0.0], 10.0),
                    disturbance="ball")


def _least_gap(xs: list[np.ndarray], us: list[np.ndarray], h: float) -> float:
    """RK4 of both unicycles over one period, each pushed toward the other with ||w|| = w~;
    the least clearance ``||p_0 - p_1|| - 2 r`` at DENSE points."""
    def f(x):
        out = []
        for k in (0, 1):
            d = x[1 - k][:2] - x[k][:2]
            w = W_TILDE * d / np.linalg.norm(d)
            u = us[k]
            out.append(np.array([u[0] * np.cos(x[k][2]) + w[0], u[0] * np.sin(x[k][2]) + w[1], u[1]]))
        return out
    x = [np.array(v, float) for v in xs]
    dt = h / DENSE
    least = np.inf
    for _ in range(DENSE):
        k1 = f(x)
        k2 = f([x[k] + dt / 2 * k1[k] for k in (0, 1)])
        k3 = f([x[k] + dt / 2 * k2[k] for k in (0, 1)])
        k4 = f([x[k] + dt * k3[k] for k in (0, 1)])
        x = [x[k] + dt / 6 * (k1[k] + 2 * k2[k] + 2 * k3[k] + k4[k]) for k in (0, 1)]
        least = min(least, float(np.linalg.norm(x[0][:2] - x[1][:2]) - 2 * RADIUS))
    return least


@pytest.mark.parametrize("verify", [False, True])
def test_a_stale_plan_is_caught_and_solved_again(verify):
    sc = _scenario()
    ctrl = DNMPC(sc, verify_round=verify)
    state = np.concatenate([a.start for a in sc.agents] + [[0.0]])
    u = ctrl.act(state, 0.0)
    i0, i1 = ctrl.last_info["agent_0"], ctrl.last_info["agent_1"]
    assert i1["recovering"]  # agent_1 is squeezed: recovery
    assert i0["fallback_level"] == 0  # agent_0's own problem was feasible
    states = ctrl.split_state(state)
    positions = np.array([x[:2] for x in states])
    gap = _least_gap(states, [u["agent_0"], u["agent_1"]], sc.sampling_time)
    if not verify:
        # the stale case: agent_0 planned against agent_1 standing, agent_1 then moved toward it
        assert ctrl._seen[0][1] is None and not same_plan(None, ctrl.plans[1])
        assert i0["passes"] == 1
        # without the round's re-solve the stale plan (measured: the pair's margin eps lost) is caught by
        # the round's certificate: agent_0's plan is replaced by a checked candidate (a move away), and
        # agent_1, given that room, by a checked one too
        assert i0["applied_plan"].startswith("certify:") and i0["certified"]
        assert ctrl.applied_violation_of(0, states, positions, 0.0) == 0.0
        assert ctrl.stats()["uncertified_inputs"] == 0 and i1["certified"]
        assert gap >= sc.margin - 1e-6
    else:
        assert ctrl.stats()["verify_resolves"] == 1 and i0["passes"] == 2
        assert ctrl.applied_violation_of(0, states, positions, 0.0) == 0.0
        assert ctrl.stats()["unverified_rounds"] == 0
        # agent_0, re-solved against agent_1's recovery plan, kept eps; but agent_1 (5 mm from the obstacle,
        # inside eps, agent_0 2 cm behind it) had no input meeting its applied interval's obstacle rows: the
        # round's certificate lets agent_0 take a checked move-away so that agent_1 can back off on one
        assert i0["applied_plan"] == "certify:move_away" and i1["applied_plan"].startswith("certify:")
        assert i0["certified"] and i1["certified"] and ctrl.stats()["uncertified_inputs"] == 0
        assert gap >= sc.margin - 1e-6


def test_the_check_leaves_a_plain_round_robin_alone():
    """On the paper scenario's first periods every agent's solve converges: each pair is covered
    by the later agent's checked solve against the earlier one's final plan, so no agent is
    listed and nothing is solved again (the check costs nothing on an ordinary round)."""
    ctrl = DNMPC("paper")
    env = navigation_v0.parallel_env(scenario=ctrl.scenario)
    env.reset(seed=0)
    for _ in range(5):
        actions = ctrl.act(env.state(), env.t)
        if all(ctrl._checked.values()):
            assert unverified_agents(ctrl.plans, ctrl._seen, ctrl._checked) == []
        env.step(actions)
    assert ctrl.stats()["verify_resolves"] == 0 and ctrl.stats()["unverified_rounds"] == 0


def _plan(t0: float, inputs: np.ndarray) -> Plan:
    times = t0 + np.array([0.0, 0.1])
    return Plan(times=times, positions=np.zeros((2, 2)), inputs=inputs, nodes=np.zeros((len(inputs) + 1, 3)))


def test_which_pairs_the_check_takes_up():
    """The repass's frozen case, by provenance: agent_0 planned against agent_1's plan of the
    period before (``old``); agent_1 then followed a recovery plan (``new``, not the shift of
    ``old``). The pair is covered only by a checked solve that saw the other's final plan."""
    u = np.arange(6.0).reshape(3, 2)
    old = _plan(0.0, u)
    shifted = _plan(0.1, np.vstack([u[1:], np.zeros((1, 2))]))  # what the age-h tube assumed
    new = _plan(0.1, u + 1.0)  # a different plan: the recovery's
    f0 = _plan(0.1, u)
    assert same_plan(old, shifted) and not same_plan(old, new) and not same_plan(None, new)
    assert not same_plan(shifted, old)  # a plan is never the shift of a later one
    seen = {0: {1: old}, 1: {0: f0}}
    # agent_1 in recovery (unchecked): agent_0's interval is not known to hold against `new`
    assert unverified_agents([f0, new], seen, {0: True, 1: False}) == [0]
    # agent_1's solve checked against agent_0's final plan covers the pair from both sides
    assert unverified_agents([f0, new], seen, {0: True, 1: True}) == []
    # agent_1 kept the shift of its old plan: what agent_0 planned against
    assert unverified_agents([f0, shifted], seen, {0: True, 1: False}) == []
    # agent_1 planned against a plan of agent_0 that agent_0 then replaced: both listed
    seen = {0: {1: old}, 1: {0: _plan(0.1, u * 0)}}
    assert unverified_agents([f0, new], seen, {0: False, 1: True}) == [0, 1]
