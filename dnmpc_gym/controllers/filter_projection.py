"""The filter's projection of one agent's proposal.

A part of :class:`~dnmpc_gym.controllers.safety_filter.SafetyFilter`.

Pass-through candidates, the held first input, the FHOCP solve from its warm starts and its
retries (second convexification, second QP solver, IPOPT), and the filter's recovery weights;
see the module docstring of :mod:`dnmpc_gym.controllers.safety_filter`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dnmpc_gym.controllers.filter_config import PASS_THROUGH_TOL
from dnmpc_gym.controllers.ocp import AgentOCP, SolveResult
from dnmpc_gym.controllers.recovery import APPLIED_WEIGHT, RecoveryOCP

__all__ = ["FilterProjection"]


#: margin (m^2) beyond the solver's tolerances by which a row of the applied interval must miss at the
#: held first input for the held solve to be known to fail (see :func:`held_solve_fails`)
HELD_FAIL_MARGIN = 1e-4


def first_input_rows(ocp: AgentOCP) -> np.ndarray:
    """Indices of ``ocp``'s kept rows that depend on the first input ``u_0`` alone (and on ``p``):
    the rows whose structural Jacobian (CasADi's sparsity of ``g_fun``) has no entry in the columns of
    ``u_1 .. u_{K-1}`` and the slacks. Cached per FHOCP structure."""
    st = ocp.structure
    rows = st.__dict__.get("_first_input_rows")
    if rows is None:
        sp = ocp.g_fun.sparsity_jac(0, 0)  # (n_g, nu K + n_slack)
        later = np.zeros(ocp.n_g, dtype=bool)
        row, col = (np.asarray(v, dtype=int) for v in sp.get_triplet())
        later[row[col >= ocp.nu]] = True
        rows = st.__dict__["_first_input_rows"] = np.flatnonzero(np.asarray(ocp._keep, bool) & ~later)
    return rows


def held_solve_fails(ocp: AgentOCP, p: np.ndarray, start: np.ndarray) -> bool:
    """Whether :meth:`AgentOCP.solve` from ``start`` with ``first_input=start[0]`` is known to fail
    before it runs: a kept row that depends on ``u_0`` alone misses at ``start[0]`` by more than
    ``1e-6 + HELD_FAIL_MARGIN`` m^2.

    Why it cannot succeed: sqpmethod reports success only when its primal infeasibility over the
    bounds and the rows is below ``tol_pr`` (1e-6), so a successful iterate has ``u_0`` within 1e-6 of
    the held input (its bounds) and every row above -1e-6, and :meth:`AgentOCP.solve` checks the
    returned rows at 1e-6 again; a row of ``u_0`` alone changes by far less than ``HELD_FAIL_MARGIN``
    when ``u_0`` moves by 1e-6 (squared distances of positions over one sampling interval ``h``: their
    gradient in ``u_0`` is at most about ``2 d h`` for distances ``d``, 4e-6 m^2 for d = 20 m and h = 0.1 s;
    the input-ball row's ``2 sqrt(2) u~`` times 1e-6, 4e-5 m^2 for u~ = 15). Only for sqpmethod with ``tol_pr <= 1e-6`` (the
    FHOCP's own setting); ``False`` otherwise."""
    st = ocp.structure
    if st.plugin != "sqpmethod" or float(st.opts.get("tol_pr", 1e-6)) > 1e-6:  # the argument is sqpmethod's at 1e-6
        return False
    rows = first_input_rows(ocp)
    if not len(rows):
        return False
    g = ocp.constraint_values(start, p)[rows]
    return bool(np.min(g) < -1e-6 - HELD_FAIL_MARGIN)


def as_failed_solve(ocp: AgentOCP) -> None:
    """Leave ``ocp``'s solver state as a failed :meth:`AgentOCP.solve` leaves it (a memory checked
    out, then retired; no multipliers kept), without solving."""
    if "_ev" not in ocp.__dict__:
        ocp._bind()
    ocp._lam = None
    ocp.reset_memory()


def _ball(u: np.ndarray, bound: float) -> np.ndarray:
    """Radial projection onto ``||u|| <= bound`` (the env's projection)."""
    nrm = float(np.linalg.norm(u))
    return u * (bound / nrm) if nrm > bound * (1 + 1e-9) else u


class FilterProjection:
    """One agent's projection with its solves and retries (a part of the safety filter)."""

    def _solve(self, i: int, p: np.ndarray, u_prop: np.ndarray | None) -> SolveResult:
        ocp = self.ocps[i]
        assert u_prop is not None
        u0 = _ball(u_prop, self.scenario.agents[i].input_bound)
        t0 = time.perf_counter()
        own = getattr(self, "_proposed_tails", {}).get(i)
        if own is not None and self.config.tail_reference == "proposal":
            p = ocp.with_tail_reference(p, own)  # the cost only: every row is the same
        cfg = self.config
        held_tried = False

        def passes(tail: np.ndarray) -> SolveResult | None:
            cand = np.vstack([u0[None], tail])
            if ocp.is_feasible(cand, p, tol=PASS_THROUGH_TOL):
                return SolveResult(cand, True, "pass_through", (time.perf_counter() - t0) * 1e3, 0)
            return None

        def held() -> SolveResult | None:
            # the proposal held as u_0, the later inputs solved for (toward the tail reference):
            # if a checked continuation exists, the proposal is applied exactly
            nonlocal held_tried
            held_tried = True
            start = self.warm[i].copy() if own is None else np.vstack([u0[None], own])
            start[0] = u0
            if held_solve_fails(ocp, p, start):  # u_0 itself breaks a row of the applied interval
                self.held_skipped = self.__dict__.get("held_skipped", 0) + 1
                as_failed_solve(ocp)
                return None
            res = ocp.solve(p, start, first_input=u0)
            if not res.success:
                return None
            cand = res.inputs.copy()
            cand[0] = u0  # held by its bounds; written back so that applied == proposed bit for bit
            if not ocp.is_feasible(cand, p, tol=PASS_THROUGH_TOL):
                return None
            return SolveResult(cand, True, "held_first_input", (time.perf_counter() - t0) * 1e3,
                               max(res.iterations, 0), res.lam_g)

        if cfg.pass_through:
            candidates: list[Any] = []
            if own is not None:  # the proposer's own plan, else the continuation nearest to it
                candidates += [own] + ([held] if cfg.hold_first_input else [])
            candidates.append(np.zeros((self.K - 1, ocp.nu)))
            prev = self._prev_inputs.get(i)
            if prev is not None and np.any(prev[1:]):
                candidates.append(prev[1:])
            for cand in candidates:
                out = cand() if callable(cand) else passes(cand)
                if out is not None:
                    return out
        if cfg.hold_first_input and not held_tried:
            out = held()
            if out is not None:
                return out
        check_ms = (time.perf_counter() - t0) * 1e3
        mode = self.config.warm_start
        with_prop = self.warm[i].copy()
        with_prop[0] = u0
        res = ocp.solve(p, with_prop if mode == "proposal" else self.warm[i])
        if not res.success and mode == "previous_then_proposal":
            first = res
            res = ocp.solve(p, with_prop)
            res.solve_ms += first.solve_ms
            res.iterations += max(first.iterations, 0)
            if not res.success:
                res.status = f"{first.status}; retry: {res.status}"
        cfg = self.config
        retries = ((cfg.second_convexification, self._second_ocp, cfg.second_convexification, False),
                   (cfg.second_qpsol, self._qpsol_ocp, cfg.second_qpsol, False),
                   (cfg.robust_retry, self._robust_ocp, "ipopt", True))
        for enabled, ocp_of, label, robust in retries:  # the sqp's retries in order, each after a failure
            if res.success or not enabled or cfg.solver != "sqp":
                continue
            first = res
            res = ocp_of(i).solve(p, self.warm[i])
            res.solve_ms += first.solve_ms
            res.iterations += max(first.iterations, 0)
            res.status = f"{first.status}; {label}: {res.status}"
            if robust:
                self.robust_retries += 1
                self.robust_successes += res.success
        res.solve_ms += check_ms
        return res

    def _recover(self, i, p, p_eps, prev, res, backups):
        """The coordinator's recovery (level 3) with the applied interval's rows first: the filter's
        recovery problem weighs a violation of the true specs until the next sampling time
        ``APPLIED_WEIGHT`` times a violation of the later rows at eps (the DNMPC's weighs them alike)."""
        ocp = self.ocps[i]
        key = (i, ocp.slots)
        rec = self._recovery.get(key)
        if rec is None or rec.ocp is not ocp:
            self._recovery[key] = RecoveryOCP(ocp, applied_weight=APPLIED_WEIGHT)
        return super()._recover(i, p, p_eps, prev, res, backups)

    def _reseed(self, i: int, p: np.ndarray, backups: list[Any]) -> np.ndarray | None:
        """The coordinator's re-solve from the least-violating move-away backup, then (if it fails)
        the same with the second convexification (``second_convexification``)."""
        out = super()._reseed(i, p, backups)
        if out is not None or not self.config.second_convexification or self.config.solver != "sqp":
            return out
        if not any(b.name != "stop" for b in backups):
            return None
        return super()._reseed(i, p, backups, solve_with=self._second_ocp(i))

    def _alt_ocp(self, i: int, name: str, solver: str, **options: Any) -> AgentOCP:
        """Agent i's FHOCP of its current slot class (same rows, parameters and cost) with another
        ``solver`` and ``options``, made at its first use, kept in ``self._<name>`` per (agent, slots) and
        shared per structure through ``self._<name>_shared``."""
        ocp = self.ocps[i]
        table = self.__dict__.setdefault(f"_{name}", {})
        alt = table.get((i, ocp.slots))
        if alt is None:
            cfg = self.config
            shared = self.__dict__.setdefault(f"_{name}_shared", {})
            alt = AgentOCP(self.scenario, i, self.K, cfg.points_first, cfg.points_later, ocp.slots, self.cost,
                           solver=solver, shared=shared, **options, **self._ocp_options())
            table[(i, ocp.slots)] = alt
        return alt

    def _second_ocp(self, i: int) -> AgentOCP:
        """Agent i's FHOCP with sqpmethod's ``second_convexification``."""
        cfg = self.config
        return self._alt_ocp(i, "second", "sqp", max_iter=cfg.max_iter,
                             solver_options={**cfg.solver_options, "convexify_strategy": cfg.second_convexification})

    def _qpsol_ocp(self, i: int) -> AgentOCP:
        """Agent i's FHOCP solved by sqpmethod with the QP solver ``second_qpsol``."""
        cfg = self.config
        return self._alt_ocp(i, "qpsol", "sqp", max_iter=cfg.max_iter,
                             solver_options={**cfg.solver_options, "qpsol": cfg.second_qpsol,
                                             "qpsol_options": {"error_on_fail": False}})

    def _robust_ocp(self, i: int) -> AgentOCP:
        """Agent i's FHOCP with IPOPT."""
        return self._alt_ocp(i, "robust", "ipopt", max_iter=int(self.config.robust_max_iter))
