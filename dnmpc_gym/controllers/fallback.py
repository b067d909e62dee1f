"""The fallback chain of one agent's solve (levels 0 to 3, see :mod:`~dnmpc_gym.controllers.dnmpc`).

:class:`FallbackChain` (a part of :class:`~dnmpc_gym.controllers.dnmpc._Coordinator`):
the FHOCP solve, then the previous plan shifted, the failed iterate, the checked backups
(:mod:`~dnmpc_gym.controllers.backup`), a re-solve from the least violating backup, and
the recovery problem (:mod:`~dnmpc_gym.controllers.recovery`); the applied plan is
published and counted.
"""

from __future__ import annotations

import logging

import numpy as np

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.backup import (
    Backup,
    away_directions,
    backup_candidates,
    constraint_normals,
)
from dnmpc_gym.controllers.certify import note_iterate
from dnmpc_gym.controllers.exchange import Plan
from dnmpc_gym.controllers.ocp import FAR, AgentOCP, SolveResult
from dnmpc_gym.controllers.recovery import RecoveryOCP, applied_violation

__all__ = ["FallbackChain"]

_log = logging.getLogger("dnmpc_gym.controllers.dnmpc")


class FallbackChain:
    """One agent's solve with its fallbacks, and the checks of an applied plan (a part of the
    coordinator)."""

    def solve_agent(
        self,
        i: int,
        x: np.ndarray,
        positions: np.ndarray,
        t: float,
        published: list[Plan | None],
        u_prop: np.ndarray | None = None,
    ):
        """One agent's FHOCP with fallbacks: ``(u_0, published plan, info)``."""
        ocp = self.ocps[i]
        a = self.scenario.agents[i]
        q, b_out, b_in, unseen, chosen = self._slot_data(i, positions, t, published)
        delta = float(self.delta[i]) if (unseen and self.config.unseen_guard) else FAR
        ref = self.reference(i, x, t)
        p = ocp.params(x, ref, q, b_out, b_in, self.c[i], delta, u_prop)
        res = self._solve_presolved(i, p, u_prop)
        self.solve_ms.append(res.solve_ms)
        self.iterations.append(res.iterations)
        self.status_counts[res.status] = self.status_counts.get(res.status, 0) + 1
        level = 0
        inputs = res.inputs
        source = "solve" if res.status != "pass_through" else "pass_through"
        violation = 0.0
        if not res.success:
            self.failures += 1
            note_iterate(self, i, "failed_iterate", res.inputs)
            _log.debug("t=%.2f s %s: solve failed (%s, %d iterations)", t, a.name, res.status, res.iterations)
            prev = self._prev_inputs.get(i)
            if prev is not None and ocp.is_feasible(prev, p):
                inputs, level, source = prev, 1, "previous_plan"
            elif self.accept_failed_iterate and ocp.is_feasible(res.inputs, p):
                inputs, level, source = res.inputs, 1, "failed_iterate"
            else:
                backups = self._backups(i, x, q, b_out, b_in)
                passed = next((b for b in backups if ocp.is_feasible(b.inputs, p)), None)
                reseeded = None if passed is not None else self._reseed(i, p, backups)
                if passed is not None:
                    inputs, level, source = passed.inputs, 2, passed.name
                elif reseeded is not None:
                    inputs, level, source = reseeded, 1, "resolve_from_backup"  # a verified FHOCP solution
                else:
                    # the first tier of the recovery: the rows of the applied interval with the tube
                    # (the true specs until the next sampling time), the later rows at eps
                    h = self.scenario.sampling_time
                    q0, bo0, bi0 = self._slot_data(i, positions, t, published, tube_until=h)[:3]
                    c0 = np.where(ocp.point_times <= h + 1e-9, self.c[i], 0.0)
                    p_eps = ocp.params(x, ref, q0, bo0, bi0, c0, delta, u_prop)
                    inputs, violation, source = self._recover(i, p, p_eps, prev, res, backups)
                    level = 3
        recovering = level == 3
        if recovering:
            self.recoveries += 1
        self.__dict__.setdefault("_seen", {})[i] = {int(j): published[j] for j in chosen}
        self.__dict__.setdefault("_checked", {})[i] = level <= 2
        self.sources[source] = self.sources.get(source, 0) + 1
        pts, nodes = ocp.trajectory(x, inputs)
        plan = Plan(
            times=np.concatenate([[t], t + ocp.point_times]),
            positions=np.vstack([x[: self.n], pts]),
            inputs=inputs,
            nodes=nodes,
        )
        # warm start for the next period: shift by one interval, repeat the last input
        self.warm[i] = np.vstack([inputs[1:], inputs[-1:]])
        self._prev_inputs[i] = np.vstack([inputs[1:], np.zeros((1, ocp.nu))])
        info = {
            "solver_status": res.status,
            "success": res.success,
            "fallback_level": level,
            "solve_ms": res.solve_ms,
            "iterations": res.iterations,
            "in_problem": [self._names[j] for j in chosen],
            "unseen_guard": delta < FAR,
            "applied_plan": source,
            "checked": violation <= 0.0,
            "recovering": recovering,
            "row_violation": violation,
        }
        return inputs[0].copy(), plan, info

    def applied_violation_of(self, i: int, states: list[np.ndarray], positions: np.ndarray, t: float) -> float:
        """How far (m^2) agent i's published plan misses the rows of its applied interval against the
        plans the others published as they are now (:func:`~dnmpc_gym.controllers.recovery.applied_violation`)."""
        guard = bool(self.last_info[self._names[i]]["unseen_guard"])
        return applied_violation(self, i, states[i], positions, t, guard)

    def _backups(self, i: int, x: np.ndarray, q: np.ndarray, b_out: np.ndarray, b_in: np.ndarray) -> list[Backup]:
        """Agent i's candidate backup plans (:mod:`~dnmpc_gym.controllers.backup`), in the order tried."""
        a = self.scenario.agents[i]
        n = self.n
        b = self.cs.bounds(self.scenario.margin)
        normals, clear = constraint_normals(
            x[:n], self.cs.obstacle_centres, b[Spec.OBSTACLES][i], self.cs.workspace_centre,
            float(b[Spec.BOUNDARY][i]), q[:, 0, :], np.asarray(b_out).reshape(len(q), -1)[:, 0],
            np.asarray(b_in).reshape(len(q), -1)[:, 0],
        )
        dirs = away_directions(x[:n], normals, clear)
        return backup_candidates(a.dynamics, x, a.input_bound, self.K, self.scenario.sampling_time, dirs)

    def _reseed(self, i: int, p: np.ndarray, backups: list[Backup],
                solve_with: AgentOCP | None = None) -> np.ndarray | None:
        """No backup passes as it is: solve the FHOCP once more from the move-away backup that
        violates the rows least (a start on the right side of the constraint often converges
        where the shifted plan did not). The result is applied only if the solve succeeds and
        its rows are verified (:meth:`AgentOCP.solve`). ``solve_with`` is another build of the
        same problem (same rows and parameters) to solve with, agent i's FHOCP by default."""
        ocp = self.ocps[i]
        moving = [b for b in backups if b.name != "stop"]
        if not moving:
            return None
        g = [ocp.constraint_values(b.inputs, p)[ocp._keep] for b in moving]
        best = moving[int(np.argmin([float(np.sum(np.maximum(-v, 0.0))) for v in g]))]
        res = (ocp if solve_with is None else solve_with).solve(p, best.inputs)
        self.solve_ms.append(res.solve_ms)
        self.iterations.append(res.iterations)
        self.status_counts[res.status] = self.status_counts.get(res.status, 0) + 1
        if not res.success:
            note_iterate(self, i, "reseed_iterate", res.inputs)
        return res.inputs if res.success else None

    def _recover(self, i: int, p: np.ndarray, p_eps: np.ndarray, prev: np.ndarray | None, res: SolveResult,
                 backups: list[Backup]) -> tuple[np.ndarray, float, str]:
        """The recovery problem (level 3): among the recovery optimum, the backups, the previous
        plan and the failed iterate, the plan with the least violation of ``p_eps`` (the applied
        interval's rows with the tube, the later rows at margin eps: the true specs' side), then
        of all the tube-tightened rows (``p``); an optimum that meets every row is polished by
        one FHOCP solve from it (the recovery weighs the cost only as a tie-breaker).
        Returns ``(inputs, tube violation in m^2, source)``."""
        ocp = self.ocps[i]
        key = (i, ocp.slots)  # the FHOCP of this agent and slot class (see _ocp_for)
        rec = self._recovery.get(key)
        if rec is None or rec.ocp is not ocp:
            rec = self._recovery[key] = RecoveryOCP(ocp)
        cands: list[tuple[str, np.ndarray]] = [(bk.name, bk.inputs) for bk in backups]
        if prev is not None:
            cands.append(("previous_plan", prev))
        if self.accept_failed_iterate and np.all(np.isfinite(res.inputs)):
            cands.append(("failed_iterate", res.inputs))
        scored = [(rec.violations(u, p, p_eps), name, u) for name, u in cands if rec.hard_ok(u, p)]
        scored.sort(key=lambda c: c[0])
        best = scored[0]  # the stop always meets the hard rows (input ball, displacement bound)
        sol = rec.solve(p, p_eps, best[2])
        self.solve_ms.append(sol.solve_ms)
        self.status_counts[sol.status] = self.status_counts.get(sol.status, 0) + 1
        note_iterate(self, i, "recovery_iterate", sol.inputs)  # checked by the round's certificate, success or not
        if np.all(np.isfinite(sol.inputs)) and rec.hard_ok(sol.inputs, p):
            v = rec.violations(sol.inputs, p, p_eps)
            if v <= best[0]:
                if v[3] + v[4] <= 0.0:  # the optimum meets every tightened row: polish its cost with the FHOCP
                    res2 = ocp.solve(p, sol.inputs)
                    self.solve_ms.append(res2.solve_ms)
                    self.status_counts[res2.status] = self.status_counts.get(res2.status, 0) + 1
                    if res2.success:
                        return res2.inputs, 0.0, "resolve_from_recovery"
                return sol.inputs, v[3] + v[4], "recovery"
        return best[2], best[0][3] + best[0][4], f"recovery:{best[1]}"
