"""The fallback chain: checked backups instead of the stop, and recovery once outside the tightened set.

The safety checks here do not use the env: the closed loop is integrated by
the test itself with RK4 at 200 points per period, the disturbance evaluated
at every stage, and the clearance checked at every point.
"""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import AgentSpec, Obstacle, Scenario, Workspace
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.controllers.backup import away_directions, backup_candidates, constraint_normals
from dnmpc_gym.dynamics import Unicycle
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

OBSTACLE = np.array([2.5, 0.0])
R_OBSTACLE = 1.0
RADIUS = 0.5
W_TILDE = 0.5  # m/s, the bound of the push
DENSE = 200  # integration points per period


def _scenario(x0: float, heading: float, x1: float) -> Scenario:
    """agent_0 at (x0, 0) with the obstacle B((2.5, 0), 1) to its right, its neighbour agent_1 at (x1, 0)."""
    agents = [
        AgentSpec("agent_0", [x0, 0.0, heading], [x0, 0.0, heading], radius=RADIUS, sensing_range=2.5,
                  input_bound=5.0, disturbance_bound=W_TILDE, dynamics="unicycle"),
        AgentSpec("agent_1", [x1, 0.0, 0.0], [x1, 0.0, 0.0], radius=RADIUS, sensing_range=2.5,
                  input_bound=5.0, disturbance_bound=W_TILDE, dynamics="unicycle"),
    ]
    return Scenario(agents=agents, obstacles=[Obstacle(OBSTACLE, R_OBSTACLE)], workspace=Workspace([0.0, 0.0], 10.0))


def push_toward_obstacle(x: np.ndarray, t: float, agent: str) -> np.ndarray:
    """||w|| = w~ for agent_0, towards the obstacle centre; nothing for agent_1."""
    if agent != "agent_0":
        return np.zeros(3)
    d = OBSTACLE - x[:2]
    return np.r_[W_TILDE * d / np.linalg.norm(d), 0.0]


def _clearance(x: np.ndarray) -> float:
    return float(np.linalg.norm(x[:2] - OBSTACLE) - RADIUS - R_OBSTACLE)


def _f(x, u, agent, t):
    return np.array([u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]]) + push_toward_obstacle(x, t, agent)


def _integrate(x: np.ndarray, u: np.ndarray, agent: str, t: float, h: float) -> tuple[np.ndarray, float]:
    """RK4 over one period at DENSE points; returns the end state and agent_0's least obstacle clearance."""
    dt = h / DENSE
    least = np.inf
    for s in range(DENSE):
        ts = t + s * dt
        k1 = _f(x, u, agent, ts)
        k2 = _f(x + dt / 2 * k1, u, agent, ts + dt / 2)
        k3 = _f(x + dt / 2 * k2, u, agent, ts + dt / 2)
        k4 = _f(x + dt * k3, u, agent, ts + dt)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        least = min(least, _clearance(x))
    return x, least


def _closed_loop(sc: Scenario, controller, policy, steps: int):
    """Run ``controller`` ("filter", a SafetyFilter, a DNMPC or None) with the test's own integrator.
    Returns per-step least clearance of agent_0 over the period, end clearances and agent_0's reports."""
    xs = [a.start.copy() for a in sc.agents]
    h = sc.sampling_time
    least, ends, reports = [], [], []
    for k in range(steps):
        t = k * h
        state = np.concatenate([*xs, [t]])
        if isinstance(controller, SafetyFilter):
            u = controller.filter(state, t, policy(k, xs))
        elif isinstance(controller, DNMPC):
            u = controller.act(state, t)
        else:
            u = policy(k, xs)
        if controller is not None:
            reports.append(dict(controller.last_info["agent_0"]))
        lo = np.inf
        for i, a in enumerate(sc.agents):
            xs[i], c = _integrate(xs[i], np.asarray(u[a.name], float), a.name, t, h)
            if i == 0:
                lo = c
        least.append(lo)
        ends.append(_clearance(xs[0]))
    return np.array(least), np.array(ends), reports


def _stand_then_reverse(switch: int):
    """Propose standing still, then from step ``switch`` full speed backwards, away from the obstacle."""
    def policy(k, xs):
        if k < switch:
            return {"agent_0": np.zeros(2), "agent_1": np.zeros(2)}
        x = xs[0]
        heading = np.array([np.cos(x[2]), np.sin(x[2])])
        v = -5.0 if heading @ (OBSTACLE - x[:2]) > 0 else 5.0
        return {"agent_0": np.array([v, 0.0]), "agent_1": np.zeros(2)}
    return policy


@pytest.mark.parametrize("heading", [np.pi / 2, 0.0])
def test_drift_toward_an_obstacle_is_stopped_by_the_filter_and_the_escape_is_not_blocked(heading):
    """agent_0 starts 1 m clear of an obstacle, pushed towards it with ||w|| = w~, facing sideways to the
    push (pi/2: a stop cannot resist it) or towards it; the policy stands still for 25 steps, then reverses."""
    sc = _scenario(0.0, heading, -1.5)
    policy = _stand_then_reverse(25)
    least, _, _ = _closed_loop(sc, None, policy, 25)
    assert least.min() < 0  # unfiltered, the push alone drives it into the obstacle
    sf = SafetyFilter(sc, disturbance=push_toward_obstacle)
    least, ends, reports = _closed_loop(sc, sf, policy, 45)
    assert least.min() > 0, f"violation at step {int(np.argmin(least))}: {least.min():.4f} m"
    assert all(r["checked"] or r["recovering"] for r in reports)
    assert {"recovering", "checked", "applied_plan"} <= set(reports[0])
    # the escape: after the switch the clearance grows well beyond the push's reach
    assert ends[-1] > ends[24] + 0.3 and ends[-1] > 0.5
    stats = sf.stats()
    assert stats["recoveries"] == sum(r["recovering"] for r in reports)


@pytest.mark.parametrize("heading", [0.0, np.pi / 2])
def test_a_start_at_the_edge_of_the_tightened_set_recovers(heading):
    """Clearance 5 mm < eps = 10 mm at t = 0: outside the tightened set.
    The filter drives the clearance up instead of standing still while pushed in.

    Facing the obstacle (heading 0) it can back away at once: no violation, and the FHOCP is
    feasible (eps is regained by the first constraint point). Facing sideways
    (pi/2) no input avoids touching: the push gains 0.5 t while turning-and-driving gains at most
    about v omega t^2 / 2 with v = omega = 5 / sqrt(2), so the clearance first drops by about
    1 cm whatever is applied; it must then come back up.
    The proposal (stand still) is applied again once it is safe, so the clearance need not grow further.
    """
    start_clearance = 0.005
    sc = _scenario(OBSTACLE[0] - RADIUS - R_OBSTACLE - start_clearance, heading, -0.5)
    sf = SafetyFilter(sc, disturbance=push_toward_obstacle)
    stand = _stand_then_reverse(10**6)
    least, ends, reports = _closed_loop(sc, sf, stand, 6)
    if heading == 0.0:
        # facing the obstacle, reversing at once keeps the true spec over the first interval (the
        # FHOCP's rows from "now" are the untightened spec) and regains eps + tube by its first point:
        # a plan meets every row, no recovery needed
        assert reports[0]["checked"] and not reports[0]["recovering"]
    else:
        assert reports[0]["recovering"] and reports[0]["fallback_level"] == 3
    assert reports[0]["checked"] == (reports[0]["row_violation"] == 0)
    if heading == 0.0:
        assert least.min() > 0
        assert ends[0] > start_clearance + 0.02  # the first recovery step already gains clearance
    else:
        assert least.min() > -0.011  # the physical limit, see above
    # back inside the margin within two periods, and kept there while the policy keeps proposing to stand
    assert ends[2:].min() >= sc.margin, ends
    if heading != 0.0:
        assert sf.stats()["recoveries"] >= 1 and sf.stats()["fallbacks"]["level_3"] >= 1


def test_the_dnmpc_recovers_from_the_edge_too():
    """Facing sideways at 5 mm (see above: the FHOCP is infeasible, the touch unavoidable)."""
    sc = _scenario(OBSTACLE[0] - RADIUS - R_OBSTACLE - 0.005, np.pi / 2, -0.5)
    ctrl = DNMPC(sc, disturbance=push_toward_obstacle)
    least, ends, reports = _closed_loop(sc, ctrl, None, 6)
    assert reports[0]["recovering"] and ctrl.stats()["recoveries"] >= 1
    assert least.min() > -0.011 and ends[2:].min() >= sc.margin, ends


def test_backup_candidates_turn_away_and_respect_the_input_ball():
    dyn = Unicycle()
    x = np.array([0.0, 0.0, np.pi / 2])  # facing +y, the obstacle at +x
    normals, clear = constraint_normals(x[:2], OBSTACLE[None], np.array([1.51]), np.zeros(2), 9.49,
                                        np.zeros((0, 2)), np.zeros(0), np.zeros(0))
    np.testing.assert_allclose(normals[0], [-1.0, 0.0])  # away from the obstacle
    np.testing.assert_allclose(clear[0], 2.5 - 1.51)
    dirs = away_directions(x[:2], normals, clear)
    np.testing.assert_allclose(dirs[0], [-1.0, 0.0], atol=1e-12)
    cands = backup_candidates(dyn, x, 5.0, 6, 0.1, dirs)
    assert cands[0].name == "stop" and not cands[0].inputs.any()
    for c in cands:
        assert np.all(np.linalg.norm(c.inputs, axis=1) <= 5.0 + 1e-9)
    # the full-speed candidate along -x ends farther from the obstacle, having turned first
    fast = [c for c in cands if c.name == "move_away"][-len(dirs)]
    xk = x.copy()
    for u in fast.inputs:
        xk = dyn.rk4_numpy(xk, u, 0.1)
    assert xk[0] < -0.5
    assert abs(fast.inputs[0, 1]) > 0  # it turns in the first period


def test_wrapper_infos_have_the_same_filter_keys_at_reset_and_step():
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario="paper", max_steps=3))
    _, infos0 = env.reset(seed=0)
    _, _, _, _, infos1 = env.step({a: env.action_space(a).sample() for a in env.agents})
    for a in env.possible_agents:
        assert set(infos0[a]["safety_filter"]) == set(infos1[a]["safety_filter"])
        assert infos0[a]["safety_filter"]["recovering"] is False
        assert isinstance(infos1[a]["safety_filter"]["recovering"], bool)
