"""The filter's skipped held solves take the decisions of the solves they skip, bit for bit.

Before the held solve (the proposal held as ``u_0``, the later inputs solved for), the filter checks
the rows that depend on ``u_0`` alone at the proposal
(:func:`~dnmpc_gym.controllers.filter_projection.held_solve_fails`); when one misses by more than the
solver's tolerances, the solve cannot succeed, so it is skipped and the solver left as a failed solve
leaves it (:func:`~dnmpc_gym.controllers.filter_projection.as_failed_solve`). Checked here: every
skipped solve does fail when it is run (on a solver of its own), and a filtered episode with the skips
takes the decisions of the same episode with every held solve run (per step: proposed and applied
actions, interventions, states, every filter info; the episode's counts); a deliberately broken skip
(the solver's multipliers and memory kept) is caught by the same comparison.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import greedy_unicycle_policy, records_equal

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import filter_projection
from dnmpc_gym.controllers import ocp as ocp_module
from dnmpc_gym.controllers.ocp import AgentOCP
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
from dnmpc_gym.rollout import rollout


def _episode(steps: int = 45):
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=scenarios.paper(), disturbance="paper"),
                              policy=greedy_unicycle_policy)
    record = []
    ep = rollout(env, lambda obs, e: greedy_unicycle_policy(obs), seed=7, max_steps=steps,
                 on_step=lambda e, rec, infos: record.append({a: infos[a]["safety_filter"] for a in sorted(infos)}))
    return ep, record, env.episode_stats(), env.filter


def _same(a, b) -> bool:
    (ea, ra, sa, _), (eb, rb, sb, _) = a, b
    counts = [k for k in sa if "ms" not in k and not k.endswith("_s")]
    return (ea.length == eb.length and np.array_equal(ea.actions, eb.actions)
            and np.array_equal(ea.applied, eb.applied) and np.array_equal(ea.interventions, eb.interventions)
            and np.array_equal(ea.states, eb.states) and records_equal(ra, rb)
            and records_equal({k: sa[k] for k in counts}, {k: sb[k] for k in counts}))


def test_first_input_rows_are_the_rows_of_the_applied_interval_without_the_later_inputs() -> None:
    sc = scenarios.paper()
    ocp = AgentOCP(sc, 0, 10, slots=2, cost="filter")
    rows = filter_projection.first_input_rows(ocp)
    assert len(rows) > 0 and np.all(ocp._keep[rows])
    # numerically: moving u_1 .. u_{K-1} leaves these rows, and moving u_0 moves some of them
    rng = np.random.default_rng(0)
    p = np.zeros(ocp.n_p)
    p[: ocp.nx] = [0.3, -0.2, 0.4]
    u = rng.uniform(-0.5, 0.5, (ocp.K, ocp.nu))
    g = ocp.constraint_values(u, p)
    later = u.copy()
    later[1:] = rng.uniform(-0.5, 0.5, (ocp.K - 1, ocp.nu))
    assert np.array_equal(ocp.constraint_values(later, p)[rows], g[rows])
    first = u.copy()
    first[0] += 0.3
    assert not np.array_equal(ocp.constraint_values(first, p)[rows], g[rows])
    # the rows of the applied interval's points that look at u_1 (the chord to the next point) are not in
    kinds = [ocp.kinds[r] for r in rows]
    assert all(pt < ocp.n_first for _, pt, _ in kinds if _ != "input")
    assert len(rows) < sum(1 for r, (k, pt, _) in enumerate(ocp.kinds) if ocp._keep[r] and pt < ocp.n_first)


def test_every_skipped_held_solve_fails_when_it_is_run(monkeypatch) -> None:
    checked = []
    fresh: dict = {}
    real = filter_projection.held_solve_fails

    def checking(ocp, p, start):
        out = real(ocp, p, start)
        if out:  # run it on a solver of its own (a fresh memory): it must fail there too
            key = (ocp.index, ocp.slots)
            if key not in fresh:
                fresh[key] = AgentOCP(ocp.scenario, ocp.index, ocp.K, ocp.n_first, 2, ocp.slots, "filter")
            res = fresh[key].solve(p, start, first_input=start[0])
            checked.append((res.success, res.status))
        return out

    monkeypatch.setattr(filter_projection, "held_solve_fails", checking)
    _episode(30)
    assert len(checked) >= 10
    assert not any(ok for ok, _ in checked), [s for ok, s in checked if ok]


def test_filtered_episode_with_skipped_held_solves_takes_the_decisions_of_every_solve_run(monkeypatch) -> None:
    fast = _episode()
    assert fast[3].held_skipped >= 20  # skips happened in the compared episode
    with monkeypatch.context() as m:
        m.setattr(filter_projection, "held_solve_fails", lambda ocp, p, start: False)
        ref = _episode()
    assert "held_skipped" not in ref[3].__dict__
    assert _same(fast, ref)
    assert np.ptp(fast[0].actions) > 0.1 and np.any(fast[0].interventions)


@pytest.mark.parametrize("broken", ["multipliers_kept", "no_margin_for_the_tolerance"])
def test_a_broken_skip_is_caught_by_the_comparison(monkeypatch, broken) -> None:
    ref = _episode()
    with monkeypatch.context() as m:
        if broken == "multipliers_kept":  # skipped without leaving the solver as a failed solve does
            m.setattr(filter_projection, "as_failed_solve", lambda ocp: None)
        else:  # every held solve skipped whatever the rows say
            m.setattr(filter_projection, "held_solve_fails", lambda ocp, p, start: True)
        bad = _episode()
    assert not _same(bad, ref)


# -- the shared solver rebuilt from its own derivative functions ---------------------------------------------
def _recorded_problems(n: int = 40):
    """``(ocp, p, warm, first_input)`` of the filter's solves in a corrected episode (failures among them)."""
    calls = []
    real = AgentOCP.solve

    def recording(self, p, warm, first_input=None):
        if self.index == 0 and self.solver_name == "sqp" and len(calls) < n:
            calls.append((self, np.array(p), np.array(warm), None if first_input is None else np.array(first_input)))
        return real(self, p, warm, first_input)

    with pytest.MonkeyPatch.context() as m:
        m.setattr(AgentOCP, "solve", recording)
        _episode(30)
    return calls


def _solve_all(solver, calls):
    out = []
    for ocp, p, warm, u0 in calls:
        lbx, ubx = ocp.lbx.copy(), ocp.ubx.copy()
        x0 = np.concatenate([warm.reshape(-1), np.zeros(ocp.n_slack)])
        if u0 is not None:
            lbx[: ocp.nu] = ubx[: ocp.nu] = x0[: ocp.nu] = u0
        with ocp_module.quiet_stdout():
            sol = solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=ocp.lbg, ubg=ocp.ubg)
        try:
            st = solver.stats()
        except RuntimeError:  # sqpmethod can leave return_status unset after a failed QP (as AgentOCP.solve)
            st = {"return_status": "no_status", "iter_count": -1}
        out.append((np.asarray(sol["x"]).copy(), np.asarray(sol["lam_g"]).copy(), st["return_status"],
                    st["iter_count"]))
    return out


def test_solver_rebuilt_from_its_derivative_functions_solves_as_one_built_from_the_nlp() -> None:
    import casadi as ca

    calls = _recorded_problems()
    st = calls[0][0].structure
    assert st.plugin == "sqpmethod"
    with ocp_module.quiet_stdout():
        ref = ca.nlpsol(st.solver.name(), st.plugin, st.solver.oracle(), st.opts)  # the derivatives generated again
        fast = ocp_module.rebuilt_solver(st.solver, st.plugin, st.opts)
        again = ocp_module.rebuilt_solver(fast, st.plugin, st.opts)  # a rebuild of a rebuild
        other = ca.nlpsol("other", st.plugin, st.solver.oracle(), {**st.opts, "convexify_strategy": "eigen-reflect"})
    assert fast.get_function("nlp_hess_l") is not None and ref.get_function("nlp_hess_l") is not None
    a, b, c, d = (_solve_all(s, calls) for s in (ref, fast, again, other))
    statuses = {r[2] for r in a}
    assert "Solve_Succeeded" in statuses and len(statuses) > 1  # successes and failures compared
    for x, y, z in zip(a, b, c, strict=True):
        assert np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) and x[2:] == y[2:]
        assert np.array_equal(x[0], z[0]) and np.array_equal(x[1], z[1]) and x[2:] == z[2:]
    # the comparison sees a solver that differs (another convexification)
    assert not all(np.array_equal(x[0], w[0]) for x, w in zip(a, d, strict=True))


# -- the recovery problem built once per FHOCP structure ------------------------------------------------------
def _recovering_episode():
    from dnmpc_gym.training.presets import random_team

    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=random_team(555049), disturbance="worst_case"),
                              policy=greedy_unicycle_policy)
    record = []
    ep = rollout(env, lambda obs, e: greedy_unicycle_policy(obs), seed=7, max_steps=40,
                 on_step=lambda e, rec, infos: record.append({a: infos[a]["safety_filter"] for a in sorted(infos)}))
    return ep, record, env.episode_stats(), env.filter


def test_recovery_problem_shared_per_structure_takes_the_decisions_of_one_per_agent(monkeypatch) -> None:
    from dnmpc_gym.controllers import recovery

    solves = []
    real = recovery.RecoveryOCP.solve

    def counting(self, *args):
        solves.append(self)
        return real(self, *args)

    with monkeypatch.context() as m:
        m.setattr(recovery.RecoveryOCP, "solve", counting)
        fast = _recovering_episode()
    recs = {id(r): r for r in solves}.values()
    assert len(solves) >= 5 and len(recs) >= 2
    assert len({id(r.solver) for r in recs}) < len(recs)  # agents solved on one shared build
    build = recovery._build_recovery
    with monkeypatch.context() as m:  # the reference: a build of its own for every agent's problem
        m.setattr(recovery, "_build_recovery", lambda ocp, *a: (ocp.structure.__dict__.pop("_recovery_problems", None),
                                                                build(ocp, *a))[1])
        ref = _recovering_episode()
    assert _same(fast, ref)
