"""The round's certificate: with every solver forced to fail, no input is applied that no check passed.

Every FHOCP solve and every recovery solve is made to fail (the status qpOASES gives,
``QP_failed_no_status``), with an iterate that drives the agent at full speed into its nearest
neighbour: the fallback chain is left with backups, the shifted plan and scored leftovers. The
applied inputs are then checked *independently*: single integrators without disturbance move on
segments, so each period's true motion is ``p + u s``, sampled densely here and measured with the
geometry's own clearances (not with the controller's rows). Every agent-step must be either
certified (and then keep every spec with the margin eps over the period) or reported with
``no_certified_input``.
"""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import AgentSpec, Scenario, Workspace, scenarios
from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.controllers.certify import Candidate, rank_key
from dnmpc_gym.controllers.ocp import AgentOCP, SolveResult
from dnmpc_gym.controllers.recovery import RecoveryOCP
from dnmpc_gym.envs import navigation_v0

DENSE = 100


def _toward_nearest(ocp: AgentOCP, p: np.ndarray) -> np.ndarray:
    """Full speed toward the nearest slot's current position (the worst iterate a failed solve can leave)."""
    x0 = p[: ocp.nx]
    n = ocp.n
    S = ocp.slots
    q = p[ocp.nx + ocp.nx * (ocp.K + 1):][: n * S * (ocp.n_points + 1)].reshape(n, -1, order="F")
    now = q[:, :: ocp.n_points + 1].T  # (S, n): each slot's position now
    d = now - x0[:n]
    k = int(np.argmin(np.linalg.norm(d, axis=1)))
    u = d[k] / max(np.linalg.norm(d[k]), 1e-9) * ocp.agent.input_bound * (1 - 1e-9)
    return np.tile(u, (ocp.K, 1))


@pytest.fixture
def failing_solvers(monkeypatch):
    """Every FHOCP and recovery solve fails, leaving an iterate that drives into the nearest neighbour."""
    def fail(self, p, warm, first_input=None):
        return SolveResult(_toward_nearest(self, p), False, "QP_failed_no_status", 0.1, -1)

    def fail_recovery(self, p, p_eps, warm):
        return SolveResult(_toward_nearest(self.ocp, p), False, "recovery: forced failure", 0.1, -1)

    monkeypatch.setattr(AgentOCP, "solve", fail)
    monkeypatch.setattr(RecoveryOCP, "solve", fail_recovery)


def _dense_clearance(cs, positions: np.ndarray, inputs: np.ndarray, h: float) -> np.ndarray:
    """``(N,)`` least clearance over the period of every spec, from the exact segments ``p + u s``."""
    s = np.linspace(0.0, h, DENSE + 1)[:, None, None]
    pos = positions[None] + inputs[None] * s
    cl = cs.clearances(pos)
    return np.min(np.stack([cl[spec][0].min(axis=0) for spec in SAFETY_SPECS]), axis=0)


def _crowded() -> Scenario:
    return scenarios.random(5, 2, 3131, dynamics="single_integrator")


def _squeezed() -> Scenario:
    """Three single integrators in a row, surfaces 5 mm apart (inside eps = 10 mm), neighbours in a chain:
    every problem starts outside the tightened set."""
    xs = (0.0, 1.005, 2.01)
    agents = [AgentSpec(f"agent_{k}", [x, 0.0], [x, 6.0], radius=0.5, sensing_range=3.0, input_bound=5.0,
                        disturbance_bound=0.05, dynamics="single_integrator") for k, x in enumerate(xs)]
    return Scenario(agents=agents, obstacles=[], workspace=Workspace([1.0, 0.0], 10.0), disturbance="zero",
                    neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0", "agent_2"], "agent_2": ["agent_1"]})


CASES = {"crowded": _crowded, "squeezed": _squeezed}


def _run(controller: str, case: str, steps: int) -> tuple[int, int, dict, list[float]]:
    sc = CASES[case]()
    env = navigation_v0.parallel_env(scenario=sc, disturbance="zero", terminate_on=None, max_steps=steps)
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    ctrl = DNMPC(sc, disturbance="zero") if controller == "dnmpc" else SafetyFilter(sc, disturbance="zero")
    cs = env.unwrapped.constraints
    names = sc.agent_names
    certified = flagged = 0
    certified_clearances: list[float] = []
    for _ in range(steps):
        state = env.state()
        if controller == "dnmpc":
            actions = ctrl.act(state, env.t)
        else:
            proposed = {a: rng.uniform(-1, 1, 2) * sc.agent(a).input_bound for a in names}
            actions = ctrl.filter(state, env.t, proposed)
        xs = ctrl.split_state(state)
        positions = np.array([x[:2] for x in xs])
        u = np.array([actions[a] for a in names])
        clear = _dense_clearance(cs, positions, u, sc.sampling_time)
        for k, a in enumerate(names):
            rep = ctrl.last_info[a]
            assert rep["certified"] != rep["no_certified_input"]  # exactly one of them, never neither
            if rep["certified"]:
                certified += 1
                certified_clearances.append(float(clear[k]))
            else:
                flagged += 1
        env.step(actions)
    return certified, flagged, ctrl.stats(), certified_clearances


@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("controller", ["filter", "dnmpc"])
def test_with_every_solve_failing_each_applied_input_is_certified_or_flagged(failing_solvers, controller, case):
    certified, flagged, stats, clear = _run(controller, case, 15)
    assert stats["uncertified_inputs"] == flagged  # every uncertified agent-step is counted in stats()
    assert certified > 0
    # no solve succeeded: every applied plan is a checked leftover (shifted plan, backup, proposal...)
    assert any("QP_failed_no_status" in status for status in stats["status_counts"])
    assert not {"solve", "resolve_from_backup", "resolve_from_recovery"} & set(stats["applied_plans"])
    # every certified input keeps the true specs over the whole period (no disturbance); from a start
    # outside the tightened set the margin eps is regained at the applied interval's constraint points
    assert min(clear) >= -1e-6


def _pair() -> Scenario:
    """Two single integrators 0.2 m apart (surfaces), neighbours; one period at u~ = 5 m/s moves 0.5 m."""
    agents = [AgentSpec(f"agent_{k}", [x, 0.0], [x, 5.0], radius=0.5, sensing_range=3.0, input_bound=5.0,
                        disturbance_bound=0.05, dynamics="single_integrator") for k, x in enumerate((0.0, 1.2))]
    return Scenario(agents=agents, obstacles=[], workspace=Workspace([0.0, 0.0], 10.0), disturbance="zero",
                    neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"]})


def test_the_certificate_replaces_an_unsafe_leftover_of_the_chain(monkeypatch):
    """The chain's last resort forced to the worst leftover (full speed into the neighbour, as a scored but
    unchecked plan) for agent_1, the last of the round, with the round's repass and re-solve off so that
    the certificate is the only net: it replaces the leftover with a checked candidate, and the pair keeps
    eps over the period (the exact segments); the replacement is named in ``applied_plan``."""
    from dnmpc_gym.controllers.fallback import FallbackChain

    sc = _pair()
    sf = SafetyFilter(sc, disturbance="zero", repass_on_stop=False, verify_round=False)
    env = navigation_v0.parallel_env(scenario=sc, disturbance="zero")
    env.reset(seed=0)
    zeros = {a: np.zeros(2) for a in sc.agent_names}
    env.step(sf.filter(env.state(), env.t, zeros))
    original = FallbackChain.solve_agent
    chain_choice: dict[str, np.ndarray] = {}

    def unsafe(self, i, x, positions, t, published, u_prop=None):
        u, plan, info = original(self, i, x, positions, t, published, u_prop)
        if i == 1:
            ocp = self.ocps[i]
            q, bo, bi, _, _ = self._slot_data(i, positions, t, published)
            p = ocp.params(x, self.reference(i, x, t), q, bo, bi, self.c[i], 1e9, u_prop)
            bad = _toward_nearest(ocp, p)
            pts, nodes = ocp.trajectory(x, bad)
            plan = type(plan)(times=plan.times, positions=np.vstack([x[:2], pts]), inputs=bad, nodes=nodes)
            self.sources[info["applied_plan"]] -= 1
            self.sources["recovery:previous_plan"] = self.sources.get("recovery:previous_plan", 0) + 1
            info.update(applied_plan="recovery:previous_plan", fallback_level=3, recovering=True)
            u = bad[0].copy()
            chain_choice["agent_1"] = u.copy()
        return u, plan, info

    monkeypatch.setattr(FallbackChain, "solve_agent", unsafe)
    for _ in range(5):
        state = env.state()
        applied = sf.filter(state, env.t, zeros)
        xs = sf.split_state(state)
        positions = np.array([x[:2] for x in xs])
        u = np.array([applied[a] for a in sc.agent_names])
        rep = sf.last_info["agent_1"]
        assert rep["applied_plan"].startswith("certify:") and rep["certified"]
        assert not np.allclose(applied["agent_1"], chain_choice["agent_1"])  # the leftover is not applied
        clear = _dense_clearance(env.unwrapped.constraints, positions, u, sc.sampling_time)
        assert clear.min() >= sc.margin - 1e-6
        env.step(applied)
    assert sf.stats()["certify_replacements"] >= 5 and sf.stats()["uncertified_inputs"] == 0


def test_ranking_when_nothing_passes_puts_collision_rows_first():
    """By hand: a candidate that violates a collision row ranks below one that violates only
    connectivity, however deep; among candidates whose collision rows hold, the larger worst row wins."""
    u = np.zeros((2, 2))
    coll = Candidate("a", u, violation=0.001, margin=-0.001, collision_margin=-0.001)
    conn = Candidate("b", u, violation=5.0, margin=-5.0, collision_margin=0.2)
    conn_less = Candidate("c", u, violation=1.0, margin=-1.0, collision_margin=0.1)
    assert rank_key(conn) > rank_key(coll)
    assert rank_key(conn_less) > rank_key(conn)
    assert max([coll, conn, conn_less], key=rank_key) is conn_less


def test_a_second_qp_solver_takes_over_when_qpoases_fails(monkeypatch):
    """``second_qpsol``: every qpOASES solve of agent_1's FHOCP forced to fail (both starts and the second
    convexification); the same FHOCP solved by sqpmethod with DAQP gives a plan whose status says so, applied
    at level 0 after its rows were verified (and the round's certificate passes it)."""
    sc = scenarios.paper()
    env = navigation_v0.parallel_env(scenario=sc, disturbance="zero")
    env.reset(seed=0)
    sf = SafetyFilter(sc, second_qpsol="daqp")
    zeros = {a: np.zeros(2) for a in sc.agent_names}
    env.step(sf.filter(env.state(), env.t, zeros))
    forced = SolveResult(np.zeros((sf.K, 2)), False, "QP_failed_no_status", 0.1, -1)
    monkeypatch.setattr(sf.ocps[1], "solve", lambda p, warm, first_input=None: forced)
    monkeypatch.setattr(sf._second_ocp(1), "solve", lambda p, warm, first_input=None: forced)
    infeasible = {**zeros, "agent_1": np.array([-15.0, 0.0])}  # full reverse: needs a solve
    applied = sf.filter(env.state(), env.t, infeasible)
    rep = sf.last_info["agent_1"]
    assert rep["fallback_level"] == 0 and rep["success"] and rep["solver_status"].endswith("daqp: Solve_Succeeded")
    assert rep["certified"] and np.linalg.norm(applied["agent_1"]) <= sc.agents[1].input_bound * (1 + 1e-9)
    with pytest.raises(ValueError, match="second_qpsol"):
        SafetyFilter(sc, second_qpsol="no_such_qp")


def _star() -> Scenario:
    """agent_0 with four neighbours (agent_1 .. agent_4) 90 degrees apart, each with a neighbour of its own
    further out on the same ray (agent_5 .. agent_8), every pair exactly at the connectivity bound less
    eps (2.49 m of d = 2.5 m). Pushed apart at w~ = 0.05 m/s each, every pair must close in at 2 w~
    against its pair tube: no input of agent_0 alone does it (its normals span the plane), nor of an inner
    agent (it sits between agent_0 and its outer neighbour), nor with one neighbour's cheap escape."""
    R, eps = 2.5, 0.01
    rays = np.radians([0.0, 90.0, 180.0, 270.0])
    pts = ([[0.0, 0.0]] + [[(R - eps) * np.cos(a), (R - eps) * np.sin(a)] for a in rays]
           + [[2 * (R - eps) * np.cos(a), 2 * (R - eps) * np.sin(a)] for a in rays])
    agents = [AgentSpec(f"agent_{k}", p, [p[0], p[1] + 5.0], radius=0.4, sensing_range=R, input_bound=5.0,
                        disturbance_bound=0.05, dynamics="single_integrator") for k, p in enumerate(pts)]
    neighbours = {"agent_0": ["agent_1", "agent_2", "agent_3", "agent_4"]}
    for k in range(1, 5):
        neighbours[f"agent_{k}"] = ["agent_0", f"agent_{k + 4}"]
        neighbours[f"agent_{k + 4}"] = [f"agent_{k}"]
    return Scenario(agents=agents, obstacles=[], workspace=Workspace([0.0, 0.0], 12.0), margin=eps,
                    disturbance="adversarial:away_from_neighbours", neighbours=neighbours)


@pytest.mark.parametrize("iterations", [8, 0])
def test_a_stretched_star_is_certified_by_the_joint_escape(monkeypatch, iterations):
    """Every agent of the star standing (published stops): no candidate of agent_0's own passes the round's
    check; the joint escape of all nine finds first inputs with which every one passes it, and those keep
    every pair within the connectivity bound less eps and eps clear of collision over the whole period
    for *any* disturbance of norm <= w~ (checked here by hand, not with the controller's rows: the
    pair's distance moves by at most 2 w~ s from the nominal segments p + u s). With no iteration of
    the linear programme (``iterations=0``) the contraction toward the centroid does it by construction."""
    from dnmpc_gym.controllers import certify

    monkeypatch.setattr(certify, "JOINT_ITERATIONS", iterations)

    sc = _star()
    env = navigation_v0.parallel_env(scenario=sc)
    env.reset(seed=0)
    sf = SafetyFilter(sc)
    state, t = env.state(), env.t
    sf.filter(state, t, {a: np.zeros(2) for a in sc.agent_names})  # the reports: who is in whose problem
    xs = sf.split_state(state)
    pos = np.array([x[:2] for x in xs])
    N = sc.n_agents
    for k in range(N):
        sf.plans[k] = certify._plan_of(sf, k, xs[k], t, np.zeros((sf.K, 2)))
    sf._certified_plans, sf._round_iterates = {}, {}
    p, slots = certify.round_params(sf, 0, xs[0], pos, t)
    own = [certify.evaluate(sf.ocps[0], name, u, p) for name, u in certify.candidates(sf, 0, xs[0], t, slots, None, None)]
    assert own and not any(c.passes for c in own)
    joint = certify.joint_escape(sf, list(range(N)), set(range(N)), xs, pos, t)
    assert joint is not None
    u = np.array([joint[k].inputs[0] for k in range(N)])
    for k in range(N):
        sf.plans[k] = certify._plan_of(sf, k, xs[k], t, joint[k].inputs)
    for k in range(N):
        p, _ = certify.round_params(sf, k, xs[k], pos, t)
        assert certify.evaluate(sf.ocps[k], "joint", joint[k].inputs, p).passes
    assert np.all(np.linalg.norm(u, axis=1) <= 5.0 * (1 + 1e-9))
    s = np.linspace(0.0, sc.sampling_time, 1001)[:, None]
    w, R, eps, r = 0.05, 2.5, 0.01, 0.4
    for i, j in [(0, 1), (0, 2), (0, 3), (0, 4), (1, 5), (2, 6), (3, 7), (4, 8)]:
        d = np.linalg.norm(pos[i] - pos[j] + (u[i] - u[j]) * s, axis=1)
        assert np.all(d + 2 * w * s[:, 0] <= R - eps + 1e-9)  # connectivity, the push apart included
        assert np.all(d - 2 * w * s[:, 0] >= 2 * r + eps - 1e-9)  # collision, the push together included
