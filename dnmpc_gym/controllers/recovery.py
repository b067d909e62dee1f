"""The recovery problem: soft state constraints with an exact (L1) penalty.

Once the true state has left the tightened set (a disturbance beyond what
the tube covers, or a start at its edge), every FHOCP is infeasible and no
checked backup (:mod:`dnmpc_gym.controllers.backup`) passes. Refusing every
input then blocks the escape: the agent stands still while it is pushed
further in. The recovery problem keeps the FHOCP's model, horizon, input ball,
unseen-agent guard and tightened rows, but makes every state row soft::

    min  rho * sum_r (s_r + W s0_r) + mu * J(u)
    s.t. g_r(u) + s_r >= 0,  s_r >= 0      (state rows with the tube: obstacles, boundary, agents, neighbours)
         g0_r(u) + s0_r >= 0, s0_r >= 0    (the same rows with the tube in the applied interval and
                                            at margin eps only after it, W = EPS_WEIGHT = 100)
         hard rows (input ball, unseen-agent displacement)

``g_r`` are the FHOCP's squared-distance rows (m^2) at every constraint point
of the horizon, so the optimum drives the clearance back up as fast as the
model allows. A plain sum would trade a deep violation of one row for
relief of others (measured: an agent pressed into an obstacle to keep its
neighbours' tube rows; random seed 20050, -4.7 mm into an obstacle to keep
connectivity): collision rows (obstacles, boundary, agents) weigh
``COLLISION_WEIGHT`` times a connectivity row of the same tier, and candidate
plans are ranked by the same weighted sum (:meth:`RecoveryOCP.violations`; a
lexicographic order, collision first, let a 0.07 mm collision row gain break
connectivity by 0.65 m under the push toward the nearest agent); the first tier makes the problem give up tube before
it gives up the rows that keep the true specs until the next sampling time
(the applied interval's rows with the tube, which covers the push over it)
and the margin eps later. Measured under the push toward the nearest agent
(paper scenario, w = 0.173): with every first-tier row at eps without the
tube (a push of w h per agent and period, 34.6 mm for a pair, beats
eps = 10 mm) the agents collided 167 mm deep; variants with the applied
interval alone, or with a third tier for it, did worse over 20 pushed runs. With ``rho`` above the largest
multiplier of the hard problem the L1 penalty is exact: whenever some plan
satisfies every row, the recovery optimum does, so the problem never refuses
an escape that the tightened problem would accept. ``J`` is the FHOCP's own
cost (tracking for the DNMPC, ``||u_0 - u_prop||^2`` for the filter), scaled
down by ``mu`` to a tie-breaker among equally violating plans.

The problem is built lazily (at the first recovery) from the FHOCP's own
CasADi functions, so both always have the same rows.
"""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.ocp import FAR, AgentOCP, SolveResult

__all__ = [
    "RecoveryOCP", "SOFT_KINDS", "COLLISION_KINDS", "EPS_WEIGHT", "COLLISION_WEIGHT", "APPLIED_WEIGHT",
    "APPLIED_TOL", "applied_rows", "applied_violation", "same_plan", "unverified_agents", "verify_round",
]

#: weight of a violation of the first tier's rows (the applied interval with the tube, eps after it)
#: relative to the tube-tightened rows: the recovery gives up tube before the true specs' side.
EPS_WEIGHT = 100.0

#: the safety filter's ``applied_weight``: the first tier's rows of the applied interval (the true specs
#: until the next sampling time) outweigh its later rows at eps (feasibility later) by this factor.
APPLIED_WEIGHT = 100.0

#: the row kinds made soft in the recovery problem (the state constraints).
SOFT_KINDS = (Spec.OBSTACLES, Spec.BOUNDARY, Spec.AGENTS, Spec.NEIGHBOURS)

#: the collision rows: never traded for connectivity (weighted COLLISION_WEIGHT times more, and ranked first).
COLLISION_KINDS = (Spec.OBSTACLES, Spec.BOUNDARY, Spec.AGENTS)

#: weight of a collision row's violation relative to a connectivity row's in the same tier.
COLLISION_WEIGHT = 100.0


class RecoveryOCP:
    """The recovery problem of one agent, from its :class:`AgentOCP`.

    Args:
        ocp: the agent's FHOCP (rows, parameters and cost are taken from it).
        rho: weight of the L1 violation (per m^2 of squared-distance row).
        mu: weight of the FHOCP's cost (a tie-breaker).
        max_iter: IPOPT iterations.
        applied_weight: extra weight of the first tier's rows of the applied interval (now and
            its constraint points: what decides the true specs until the next sampling time)
            over the first tier's later rows at eps, in the objective and in the ranking of
            :meth:`violations`; 1 (the default) weighs the first tier alike. The safety filter
            uses ``APPLIED_WEIGHT``.
    """

    def __init__(self, ocp: AgentOCP, rho: float = 100.0, mu: float = 1e-4, max_iter: int = 100,
                 applied_weight: float = 1.0) -> None:
        self.ocp = ocp
        K, nu = ocp.K, ocp.nu
        # the problem depends on the FHOCP's structure (rows, kinds, cost) and the weights alone: agents of
        # one structure share it (one IPOPT build, 0.12 s for a 6-agent team's FHOCP, instead of one each)
        key = (float(rho), float(mu), int(max_iter), float(applied_weight))
        table = ocp.structure.__dict__.setdefault("_recovery_problems", {})
        built = table.get(key)
        if built is None:
            built = table[key] = _build_recovery(ocp, rho, mu, max_iter, applied_weight)
        self.solver, self.soft_rows, self.hard_rows, self.collision, self.tier0_weights = built
        ns = len(self.soft_rows)
        ub = ocp.agent.input_bound
        self.lbx = np.concatenate([np.full(nu * K, -ub), np.zeros(2 * ns)])
        self.ubx = np.concatenate([np.full(nu * K, ub), np.full(2 * ns, np.inf)])
        self.n_g = 2 * ns + len(self.hard_rows)

    def violation(self, inputs: np.ndarray, p: np.ndarray) -> float:
        """Sum of the state-row violations (m^2) of ``inputs`` ``(K, m)``; 0 when every row holds."""
        g = self.ocp.constraint_values(inputs, p)
        return float(np.sum(np.maximum(-g[self.soft_rows], 0.0)))

    def violations(self, inputs: np.ndarray, p: np.ndarray, p_eps: np.ndarray) -> tuple[float, float, float, float, float]:
        """``(score, first-tier collision, first-tier connectivity, tube collision, tube connectivity)``
        (m^2): the violations of the collision and connectivity rows of ``p_eps`` (the applied
        interval with the tube, eps after it) and of ``p`` (the tube everywhere), and the score
        plans are ranked by, the recovery problem's own L1 penalty (``EPS_WEIGHT`` on the first
        tier, ``COLLISION_WEIGHT`` on collision rows), so its optimum is the best plan."""
        out = []
        for params, weights in ((p_eps, self.tier0_weights), (p, np.ones(len(self.soft_rows)))):
            g = self.ocp.constraint_values(inputs, params)[self.soft_rows]
            v = weights * np.maximum(-g, 0.0)
            out += [float(np.sum(v[self.collision])), float(np.sum(v[~self.collision]))]
        score = EPS_WEIGHT * (COLLISION_WEIGHT * out[0] + out[1]) + COLLISION_WEIGHT * out[2] + out[3]
        return (score, *out)

    def hard_ok(self, inputs: np.ndarray, p: np.ndarray, tol: float = 1e-6) -> bool:
        """Whether the hard rows (input ball, unseen-agent guard) hold."""
        if len(self.hard_rows) == 0:
            return True
        g = self.ocp.constraint_values(inputs, p)
        return bool(np.all(g[self.hard_rows] >= -tol))

    def solve(self, p: np.ndarray, p_eps: np.ndarray, warm: np.ndarray) -> SolveResult:
        """Solve from the warm start ``warm`` ``(K, m)``; ``p`` the FHOCP's parameters, ``p_eps``
        the same with the tube in the applied interval and at eps after it. ``success`` when the solver converged and the
        hard rows hold (the soft ones may not)."""
        K, nu = self.ocp.K, self.ocp.nu
        warm = np.asarray(warm, dtype=float).copy()
        # a small first input component avoids the unicycle's rank-deficient linearisation at v = 0
        warm[:, 0] = np.where(np.abs(warm[:, 0]) < 1e-3 * self.ocp.agent.input_bound,
                              1e-2 * self.ocp.agent.input_bound, warm[:, 0])
        g_t = self.ocp.constraint_values(warm, p)[self.soft_rows]
        g_0 = self.ocp.constraint_values(warm, p_eps)[self.soft_rows]
        x0 = np.concatenate([warm.reshape(-1), np.maximum(-g_t, 0.0), np.maximum(-g_0, 0.0)])
        both = np.concatenate([p, p_eps])
        t0 = time.perf_counter()
        sol = self.solver(x0=x0, p=both, lbx=self.lbx, ubx=self.ubx, lbg=np.zeros(self.n_g),
                          ubg=np.full(self.n_g, np.inf))
        ms = (time.perf_counter() - t0) * 1e3
        try:
            st: dict[str, Any] = self.solver.stats()
        except RuntimeError:
            st = {"success": False, "return_status": "no_status", "iter_count": -1}
        inputs = np.asarray(sol["x"]).reshape(-1)[: nu * K].reshape(K, nu)
        status = str(st.get("return_status", "unknown"))
        ok = (bool(st.get("success", False)) or status == "Solve_Succeeded") and bool(np.all(np.isfinite(inputs)))
        if ok and not self.hard_ok(inputs, p):
            ok, status = False, f"hard rows violated ({status})"
        return SolveResult(inputs, ok, f"recovery: {status}", ms, int(st.get("iter_count", -1)))


def _build_recovery(ocp: AgentOCP, rho: float, mu: float, max_iter: int,
                    applied_weight: float) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The recovery problem of ``ocp``'s structure (see :class:`RecoveryOCP`): ``(IPOPT solver, soft rows,
    hard rows, collision flags of the soft rows, first-tier weights of the soft rows)``."""
    K, nu = ocp.K, ocp.nu
    U = ca.SX.sym("u", nu * K)
    p = ca.SX.sym("p", ocp.n_p)
    p0 = ca.SX.sym("p0", ocp.n_p)  # the same rows with the tube in the applied interval, at eps after it
    w_full = ca.vertcat(U, ca.DM.ones(ocp.n_slack) * 1e9) if ocp.n_slack else U
    g = ocp.g_fun(w_full, p)
    g0 = ocp.g_fun(w_full, p0)
    keep = np.flatnonzero(ocp._keep)
    soft = np.array([i for i in keep if ocp.kinds[i][0] in SOFT_KINDS])
    hard = np.array([i for i in keep if ocp.kinds[i][0] not in SOFT_KINDS])
    #: which soft rows are collision rows (obstacles, boundary, agents); the others keep connectivity
    collision = np.array([ocp.kinds[i][0] in COLLISION_KINDS for i in soft], dtype=bool)
    #: per soft row, the weight of its first-tier violation (``applied_weight`` in the applied interval)
    tier0_weights = np.array([applied_weight if ocp.kinds[i][1] < ocp.n_first else 1.0 for i in soft])
    ns = len(soft)
    s = ca.SX.sym("s", ns)  # violation of the tube-tightened rows
    s0 = ca.SX.sym("s0", ns)  # violation of the rows at margin eps: the true specs' side, weighted far more
    if ocp.n_slack == 0:
        J = ocp.solver.oracle()(U, p)[0]  # the FHOCP's own cost
    else:
        J = ca.sumsqr(U)
    kind_w = np.where(collision, COLLISION_WEIGHT, 1.0)  # collision rows before connectivity
    f = (rho * (ca.dot(kind_w, s) + EPS_WEIGHT * ca.dot(kind_w * tier0_weights, s0))
         + 1e-3 * rho * (ca.sumsqr(s) + ca.sumsqr(s0))
         + mu * J)  # the small quadratic keeps the problem strictly convex in the slacks
    parts = [g[soft.tolist()] + s, g0[soft.tolist()] + s0]
    if len(hard):
        parts.append(g[hard.tolist()])
    nlp = {"x": ca.vertcat(U, s, s0), "p": ca.vertcat(p, p0), "f": f, "g": ca.vertcat(*parts)}
    # IPOPT: the interior point method handles the many slacks robustly (sqpmethod's
    # qpOASES fails on this problem's first QP); recovery is rare, so its cost matters little.
    opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.max_iter": int(max_iter),
            "ipopt.tol": 1e-6}
    solver = ca.nlpsol(f"recovery_{ocp.agent.name}", "ipopt", nlp, opts)
    return solver, soft, hard, collision, tier0_weights


#: row tolerance (m^2, on the squared-distance rows) of the round's check: the tolerance of the check of
#: a solver's iterate in :meth:`AgentOCP.solve`, so a plan the solver returned passes.
APPLIED_TOL = 1e-6


# -- the round checked as a whole ----------------------------------------------------------------
#
# Within a round an agent plans against the plans published before it. A repass (``repass_on_stop``)
# leaves the agents frozen on a backup or recovery plan with plans made against the others' plans of
# an earlier pass; if one of those then changes, or an agent later in the round follows a recovery plan
# that breaks the pair's rows, the pair was never checked against what both do. The functions below
# take the coordinator (``dnmpc_gym.controllers.dnmpc._Coordinator``, duck-typed: this module is
# imported by it) and check each agent's applied interval against the plans all others finally
# published.


def applied_rows(ocp: AgentOCP) -> np.ndarray:
    """Indices of ``ocp``'s rows that decide the true specs until the next sampling time: the state
    rows (obstacles, boundary, agents, neighbours) and the unseen-agent rows at the constraint points
    of the applied interval."""
    return np.array([r for r, (kind, pt, _) in enumerate(ocp.kinds)
                     if pt < ocp.n_first and (kind in SOFT_KINDS or kind == "unseen")], dtype=int)


def applied_violation(coord: Any, i: int, x: np.ndarray, positions: np.ndarray, t: float,
                      unseen_guard: bool) -> float:
    """How far (m^2, summed over rows, less ``APPLIED_TOL`` each) agent i's published plan
    ``coord.plans[i]`` misses the rows of its applied interval, tightened by its own tube and the
    tubes of the plans the others published (as they are now, ``coord.plans``); ``x`` is its
    measured state, ``positions`` ``(N, n)`` everyone's, ``t`` the time (s), ``unseen_guard``
    whether its solve held the unseen-agent displacement bound."""
    ocp = coord.ocps[i]
    h = coord.scenario.sampling_time
    q, bo, bi, _, _ = coord._slot_data(i, positions, t, coord.plans, tube_until=h)
    c0 = np.where(ocp.point_times <= h + 1e-9, coord.c[i], 0.0)
    delta = float(coord.delta[i]) if unseen_guard else FAR
    p = ocp.params(x, coord.reference(i, x, t), q, bo, bi, c0, delta, None)
    cache = coord.__dict__.setdefault("_applied_rows", {})
    rows = cache.get(id(ocp))
    if rows is None:
        rows = cache[id(ocp)] = (ocp, applied_rows(ocp))
    g = ocp.constraint_values(coord.plans[i].inputs, p)[rows[1]]
    return float(np.sum(np.maximum(-g - APPLIED_TOL, 0.0)))


def same_plan(seen: Any, final: Any) -> bool:
    """Whether a plan an agent planned against (``seen``: a published plan or ``None``) is
    ``final``, the plan its owner finally published: the same object, or the plan of the period
    before, of which ``final`` is the shift completed with a stop (what the round's tube for a
    plan of age h assumed)."""
    if seen is final:
        return True
    if seen is None or final is None or not float(seen.times[0]) < float(final.times[0]):
        return False
    shifted = np.vstack([seen.inputs[1:], np.zeros_like(seen.inputs[:1])])
    return bool(np.allclose(final.inputs, shifted))


def unverified_agents(plans: list[Any], seen: dict[int, dict[int, Any]], checked: dict[int, bool]) -> list[int]:
    """The agents whose applied interval is not known to hold against the final ``plans``.

    ``seen[i]`` maps each agent j in i's problem to the plan of j that i planned against,
    ``checked[i]`` whether i's applied plan meets all its tightened rows (fallback levels 0 to 2).
    The pair (i, j) is covered when i planned against j's final plan (a re-solve would do the
    same), or j planned against i's final plan and j's rows hold: the pair's rows are the same from
    both sides (the tube of both agents, ``eps + c_i(s) + c_j(s)`` at age 0). Agent i is listed
    when some pair of it is not covered; only those need the (costlier) numeric check."""
    out = []
    for i, saw in seen.items():
        for j, pl in saw.items():
            if same_plan(pl, plans[j]):
                continue
            if checked.get(j, False) and j in seen and i in seen[j] and same_plan(seen[j][i], plans[i]):
                continue
            out.append(i)
            break
    return sorted(out)


def verify_round(coord: Any, state: np.ndarray, t: float, proposed: dict[str, np.ndarray] | None,
                 actions: dict[str, np.ndarray], saved: tuple[list[np.ndarray], dict[int, np.ndarray]],
                 max_solves: int | None = None) -> tuple[int, list[int]]:
    """Check every uncovered agent's applied interval against the plans the others finally
    published, and solve again (the whole fallback chain, from the period's warm start ``saved``,
    against those plans) the agents whose rows fail, in the round's order, until every agent
    passes or has been solved against the plans as they are (at most ``max_solves``, default 2N).

    ``coord`` is the coordinator after its round (``plans``, ``last_info``, ``_seen`` and
    ``_checked`` of this round), ``actions`` its result (updated in place). The fallback counts,
    recoveries and applied-plan sources of a replaced result are taken back. Returns
    ``(re-solves, agents whose applied interval still misses a row)``."""
    states = coord.split_state(state)
    positions = np.array([x[: coord.n] for x in states])
    agents = coord.scenario.agents
    N = len(agents)
    limit = 2 * N if max_solves is None else int(max_solves)
    solved_against: dict[int, list[int]] = {}  # the plans (ids) an agent's re-solve saw
    resolves = 0
    failing: list[int] = []
    while True:
        cand = unverified_agents(coord.plans, coord._seen, coord._checked)
        current = [id(pl) for pl in coord.plans]
        failing = [i for i in cand if coord.plans[i] is not None and coord.applied_violation_of(i, states, positions, t) > 0.0]
        todo = [i for i in failing if solved_against.get(i) != current]
        if not todo or resolves >= limit:
            break
        i = todo[0]
        resolve_agent(coord, i, states, positions, t, proposed, actions, saved)
        resolves += 1
        solved_against[i] = [id(pl) for pl in coord.plans]
    return resolves, failing


def resolve_agent(coord: Any, i: int, states: list[np.ndarray], positions: np.ndarray, t: float,
                  proposed: dict[str, np.ndarray] | None, actions: dict[str, np.ndarray],
                  saved: tuple[list[np.ndarray], dict[int, np.ndarray]]) -> None:
    """Solve agent i again (the whole fallback chain) from the period's warm start ``saved``
    against the plans as they are now, replacing its result of the round: ``actions``,
    ``coord.plans`` and ``coord.last_info`` are updated in place, and the fallback counts,
    recoveries and applied-plan source of the replaced result are taken back. Shared by the
    DNMPC's :func:`verify_round` and the safety filter's round check."""
    name = coord.scenario.agents[i].name
    old = coord.last_info[name]
    coord.warm[i] = saved[0][i].copy()
    coord._prev_inputs.pop(i, None)
    if i in saved[1]:
        coord._prev_inputs[i] = saved[1][i]
    u_prop = None if proposed is None else proposed[name]
    u, plan, info = coord.solve_agent(i, states[i], positions, t, coord.plans, u_prop)
    if old["fallback_level"]:
        coord.fallbacks[old["fallback_level"]] -= 1
    if old["recovering"]:
        coord.recoveries -= 1
    coord.sources[old["applied_plan"]] -= 1
    if info["fallback_level"]:
        coord.fallbacks[info["fallback_level"]] += 1
    info["passes"] = old["passes"] + 1
    coord.plans[i] = plan
    actions[name] = u
    coord.last_info[name] = info
