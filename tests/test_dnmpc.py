"""DNMPC: certificate checks, fallbacks, information exchange, and the paper closed loop."""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import AgentSpec, Scenario, Workspace, scenarios
from dnmpc_gym.constraints import SAFETY_SPECS, Spec, row
from dnmpc_gym.controllers import DNMPC, EmptyTightenedSetError, LipschitzTube, certificate
from dnmpc_gym.controllers.ocp import SolveResult
from dnmpc_gym.reproduce import run_closed_loop, summarise
from dnmpc_gym.scenarios import PAPER_CONSTANTS


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper()


def test_lipschitz_tube_matches_formula():
    tube = LipschitzTube(L=2.0, w=0.3)
    s = np.array([0.0, 0.1, 0.6])
    np.testing.assert_allclose(tube(s), 0.3 / 2.0 * (np.exp(2.0 * s) - 1.0))


def test_certificate_reproduces_paper_numbers(paper):
    pc = PAPER_CONSTANTS
    cert = certificate(paper, f"lipschitz:L={pc['L_f']},w=0.1", 0.6, L_V=pc["L_V"],
                       eps_Psi=pc["eps_Psi"], eps_Omega=pc["eps_Omega"])
    c = [s["c"] for s in cert["agents"][0]["steps"]]
    # SPEC 4.2: 0.018, 0.070, 0.224, 0.673, 1.99, 5.83 m
    np.testing.assert_allclose(c, [0.018, 0.070, 0.224, 0.673, 1.988, 5.833], atol=1e-3)
    assert not cert["feasible"]
    assert cert["empty_steps"][0]["step"] == 4
    # band at step 4 for agent_0 / agent_1: [1.01 + c + c_1, 1.99 - c - c_1], with agent_1's tube for its
    # plan of the previous period (agent_1 solves after agent_0): c_1 = c(h + h) = 0.070 m
    band = cert["agents"][0]["steps"][3]["neighbour_band"][0]
    assert band["c_other"] == pytest.approx(c[1])
    assert band["lower"] == pytest.approx(1.01 + c[3] + c[1]) and band["upper"] == pytest.approx(1.99 - c[3] - c[1])
    # Theorem 2 condition (3): w <= 0.034 with the paper's constants (SPEC 4.3)
    assert cert["theorem2_condition3"]["w_max"] == pytest.approx(0.0342, abs=5e-4)
    assert not any(a["holds"] for a in cert["theorem2_condition3"]["per_agent"])
    assert cert["agents"][0]["largest_feasible_pair_c"] == pytest.approx((1.99 - 1.01) / 2)


def test_dnmpc_refuses_paper_exact_tightening_with_numbers(paper):
    with pytest.raises(EmptyTightenedSetError, match=r"agent_0 at horizon step 4 .*c = 0\.673 m.*\[1\.754, 1\.246\]"):
        DNMPC(paper, tightening="lipschitz:L=10.7354,w=0.1")
    # explicit opt-out builds
    DNMPC(paper, tightening="lipschitz:L=10.7354,w=0.1", allow_empty_tightened_set=True, guidance=False)


def test_unknown_option_is_a_type_error(paper):
    with pytest.raises(TypeError, match="unknown option 'horizn'"):
        DNMPC(paper, horizn=0.6)


def test_rows_have_the_sign_of_the_clearance(paper):
    """The controller's squared rows and the env's clearances come from one table."""
    rng = np.random.default_rng(0)
    cs = paper.constraint_set()
    b = cs.bounds(0.0)
    for _ in range(200):
        p, q = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
        d = np.linalg.norm(p - q)
        for spec, bound in ((Spec.AGENTS, b[Spec.AGENTS][0, 1]), (Spec.NEIGHBOURS, b[Spec.NEIGHBOURS][0])):
            clearance = (d - bound) if spec is Spec.AGENTS else (bound - d)
            assert np.sign(row(spec, p - q, bound)) == np.sign(clearance)


def test_paper_closed_loop_meets_the_specs(paper):
    ctrl = DNMPC(paper)
    run = run_closed_loop(paper, ctrl, seed=0)
    res = summarise(paper, run, ctrl)
    assert res["violations"] == {s.value: 0 for s in SAFETY_SPECS}
    assert all(v > 0 for v in res["min_clearance"].values())
    assert res["max_neighbour_distance"] < 2.0
    assert max(res["final_position_error"].values()) <= 0.1
    assert res["sim_time_s"] == pytest.approx(10.0)
    assert ctrl.stats()["fallbacks"]["level_2"] == 0


def test_solver_failure_falls_back_to_previous_plan_then_checked_stop_then_recovery(paper, monkeypatch):
    from dnmpc_gym.envs import navigation_v0

    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    ctrl = DNMPC(paper)
    env.step(ctrl.act(env.state(), env.t))  # one good step gives every agent a plan
    state = env.state()
    ocp = ctrl.ocps[1]

    def failing(p, warm):
        return SolveResult(np.full_like(warm, np.nan), False, "forced failure", 0.1, 3)

    monkeypatch.setattr(ocp, "solve", failing)
    before = ctrl.stats()
    ctrl.act(state, env.t)
    info = ctrl.last_info["agent_1"]
    assert info["solver_status"] == "forced failure"
    assert info["fallback_level"] == 1
    failed = [i for i in ctrl.last_info.values() if not i["success"]]
    assert ctrl.stats()["failures"] == before["failures"] + len(failed)
    level1 = sum(i["fallback_level"] == 1 for i in ctrl.last_info.values())
    assert ctrl.stats()["fallbacks"]["level_1"] == before["fallbacks"]["level_1"] + level1
    # make the previous plan infeasible too, only the stop passes its check: the checked stop
    monkeypatch.setattr(ocp, "is_feasible", lambda inputs, p, tol=1e-7: not np.any(inputs))
    actions = ctrl.act(state, env.t)
    info = ctrl.last_info["agent_1"]
    assert info["fallback_level"] == 2 and info["applied_plan"] == "stop" and info["checked"]
    assert not info["recovering"]
    np.testing.assert_array_equal(actions["agent_1"], np.zeros(2))
    assert ctrl.stats()["fallbacks"]["level_2"] >= before["fallbacks"]["level_2"] + 1
    # nothing passes: the recovery problem, reported and counted
    monkeypatch.setattr(ocp, "is_feasible", lambda inputs, p, tol=1e-7: False)
    rec_before = ctrl.stats()["recoveries"]
    actions = ctrl.act(state, env.t)
    info = ctrl.last_info["agent_1"]
    assert info["fallback_level"] == 3 and info["recovering"]
    assert info["checked"] == (info["row_violation"] == 0)  # the rows really hold here: is_feasible lied
    assert info["applied_plan"].startswith("recovery")
    assert ctrl.stats()["recoveries"] == rec_before + 1 and ctrl.stats()["fallbacks"]["level_3"] >= 1
    assert np.linalg.norm(actions["agent_1"]) <= paper.agents[1].input_bound + 1e-6


def _line_scenario(gap: float) -> Scenario:
    """Four single integrators on a line, ``gap`` apart, each the neighbour of the next."""
    agents = [AgentSpec(f"agent_{k}", [k * gap, 0.0], [k * gap, 2.0], radius=0.3, sensing_range=2.0,
                        input_bound=2.0, dynamics="single_integrator") for k in range(4)]
    return Scenario(agents=agents, workspace=Workspace([1.5 * gap, 1.0], 10.0))


def test_information_is_limited_to_sensing_range():
    sc = _line_scenario(1.5)  # agent_0 sees agent_1 (1.5 m) but not agent_2 (3 m) or agent_3
    ctrl = DNMPC(sc, guidance=False)
    state = np.concatenate([np.concatenate([a.start for a in sc.agents]), [0.0]])
    ctrl.act(state, 0.0)
    assert ctrl.last_info["agent_0"]["in_problem"] == ["agent_1"]
    assert ctrl.last_info["agent_0"]["unseen_guard"] is True
    assert sorted(ctrl.last_info["agent_1"]["in_problem"]) == ["agent_0", "agent_2"]


def test_round_robin_uses_fresh_plans_of_earlier_agents(paper):
    ctrl = DNMPC(paper)
    state = np.concatenate([np.concatenate([a.start for a in paper.agents]), [0.0]])
    ctrl.act(state, 0.0)
    old = ctrl.plans[0]
    seen = {}
    original = ctrl._slot_data

    def spy(i, positions, t, published, **kw):
        if not kw:  # the solve's slots (not the round's check against the final plans)
            seen[i] = published[0]
        return original(i, positions, t, published, **kw)

    ctrl._slot_data = spy
    ctrl.act(state, 0.1)
    assert seen[1] is ctrl.plans[0] and seen[1] is not old  # round robin: agent_0's new plan
    ctrl.config.scheme = "concurrent"
    prev = ctrl.plans[0]
    ctrl.act(state, 0.2)
    assert seen[1] is prev  # concurrent: the plan of the previous period


@pytest.mark.parametrize("solver", ["ipopt", "sqp"])
def test_solvers_agree_on_first_step(paper, solver):
    ctrl = DNMPC(paper, solver=solver)
    state = np.concatenate([np.concatenate([a.start for a in paper.agents]), [0.0]])
    acts = ctrl.act(state, 0.0)
    assert all(np.linalg.norm(u) <= 15.0 + 1e-6 for u in acts.values())
    assert acts["agent_1"][0] > 0  # agent_1 leads through the gap: it moves forward at once


def test_hard_terminal_set_is_unreachable_from_far_away(paper):
    """SPEC 4.4: V(e) <= 0.0035 cannot be reached in 0.6 s from 12 m: every solve fails
    and the fallback chain takes over. The soft version always returns admissible inputs."""
    state = np.concatenate([np.concatenate([a.start for a in paper.agents]), [0.0]])
    hard = DNMPC(paper, terminal_set="hard", guidance=False)
    hard.act(state, 0.0)
    assert all(not i["success"] and i["fallback_level"] >= 1 for i in hard.last_info.values())
    soft = DNMPC(paper, terminal_set="soft")
    # (with the model's speed-dependent tube the soft problem's SQP from rest no longer converges in
    # the first periods; what must hold is that every applied input is checked)
    for t in (0.0, 0.1):
        actions = soft.act(np.concatenate([state[:-1], [t]]), t)
        assert all(np.all(np.isfinite(u)) and np.linalg.norm(u) <= 15.0 + 1e-9 for u in actions.values())
        assert all(i["checked"] for i in soft.last_info.values())
