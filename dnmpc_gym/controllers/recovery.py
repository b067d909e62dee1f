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
plans are ranked lexicographically, collision first (:meth:`RecoveryOCP.violations`);
the first tier makes the problem give up tube before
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
from dnmpc_gym.controllers.ocp import AgentOCP, SolveResult

__all__ = ["RecoveryOCP", "SOFT_KINDS", "COLLISION_KINDS", "EPS_WEIGHT", "COLLISION_WEIGHT", "APPLIED_WEIGHT"]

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
        applied_weight: ``None`` (the default, the DNMPC's): the first tier weighed alike and
            plans ranked collision first. A number (the safety filter: ``APPLIED_WEIGHT``): the
            first tier's rows of the applied interval (now and its constraint points: what
            decides the true specs until the next sampling time) weigh that much more than its
            later rows at eps, and plans are ranked by the applied interval's violation first
            (collision rows weighted ``COLLISION_WEIGHT``, so magnitudes count: a plan that
            keeps collision rows by breaking connectivity 0.1 m deep within the period does not
            beat one that misses a collision row by micrometres only later), then the later rows.
    """

    def __init__(self, ocp: AgentOCP, rho: float = 100.0, mu: float = 1e-4, max_iter: int = 100,
                 applied_weight: float | None = None) -> None:
        self.ocp = ocp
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
        self.soft_rows, self.hard_rows = soft, hard
        #: which soft rows are collision rows (obstacles, boundary, agents); the others keep connectivity
        self.collision = np.array([ocp.kinds[i][0] in COLLISION_KINDS for i in soft], dtype=bool)
        #: per soft row, the weight of its first-tier violation (``applied_weight`` in the applied interval)
        self.applied_first = applied_weight is not None
        self.applied = np.array([ocp.kinds[i][1] < ocp.n_first for i in soft], dtype=bool)
        self.tier0_weights = np.where(self.applied, 1.0 if applied_weight is None else applied_weight, 1.0)
        ns = len(soft)
        s = ca.SX.sym("s", ns)  # violation of the tube-tightened rows
        s0 = ca.SX.sym("s0", ns)  # violation of the rows at margin eps: the true specs' side, weighted far more
        if ocp.n_slack == 0:
            J = ocp.solver.oracle()(U, p)[0]  # the FHOCP's own cost
        else:
            J = ca.sumsqr(U)
        kind_w = np.where(self.collision, COLLISION_WEIGHT, 1.0)  # collision rows before connectivity
        f = (rho * (ca.dot(kind_w, s) + EPS_WEIGHT * ca.dot(kind_w * self.tier0_weights, s0))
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
        self.solver = ca.nlpsol(f"recovery_{ocp.agent.name}", "ipopt", nlp, opts)
        ub = ocp.agent.input_bound
        self.lbx = np.concatenate([np.full(nu * K, -ub), np.zeros(2 * ns)])
        self.ubx = np.concatenate([np.full(nu * K, ub), np.full(2 * ns, np.inf)])
        self.n_g = 2 * ns + len(hard)

    def violation(self, inputs: np.ndarray, p: np.ndarray) -> float:
        """Sum of the state-row violations (m^2) of ``inputs`` ``(K, m)``; 0 when every row holds."""
        g = self.ocp.constraint_values(inputs, p)
        return float(np.sum(np.maximum(-g[self.soft_rows], 0.0)))

    def violations(self, inputs: np.ndarray, p: np.ndarray, p_eps: np.ndarray) -> tuple[float, float, float, float]:
        """The order plans are ranked in (m^2, lexicographic): the collision rows of ``p_eps`` (the
        applied interval with the tube, eps after it), its connectivity rows, then the collision
        rows and the connectivity rows with the tube everywhere (``p``). A collision row is never
        traded for connectivity. With ``applied_weight`` (the filter) the first two are instead the
        weighted violations of ``p_eps``'s applied-interval rows and of its later rows."""
        out = []
        for params in (p_eps, p):
            g = self.ocp.constraint_values(inputs, params)[self.soft_rows]
            v = np.maximum(-g, 0.0)
            if self.applied_first and params is p_eps:  # the filter: the applied interval first, magnitudes count
                kw = np.where(self.collision, COLLISION_WEIGHT, 1.0) * v
                out += [float(np.sum(kw[self.applied])), float(np.sum(kw[~self.applied]))]
            else:
                out += [float(np.sum(v[self.collision])), float(np.sum(v[~self.collision]))]
        return tuple(out)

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
