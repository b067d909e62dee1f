"""The filter's report per agent and its statistics.

A part of :class:`~dnmpc_gym.controllers.safety_filter.SafetyFilter`.

The keys of ``last_info[agent]`` and of :meth:`FilterReport.stats` are listed in the module
docstring of :mod:`dnmpc_gym.controllers.safety_filter`.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dnmpc_gym.controllers.filter_projection import _ball

__all__ = ["FilterReport"]


class FilterReport:
    """The per-agent report (``last_info``), the blank report of reset and :meth:`stats`."""

    def solve_agent(self, i, x, positions, t, published, u_prop=None):
        """One agent's projection with fallbacks: ``(applied u_0, published plan, info)``."""
        t0 = time.perf_counter()
        a = self.scenario.agents[i]
        u_prop = np.asarray(u_prop, dtype=float)
        u, plan, info = super().solve_agent(i, x, positions, t, published, u_prop)
        ms = (time.perf_counter() - t0) * 1e3 + self._round_ms.get(i, 0.0)  # summed over the round's passes
        self._round_ms[i] = ms
        correction = float(np.linalg.norm(u - u_prop))
        tol = self.config.intervention_tol * a.input_bound
        projected = bool(np.linalg.norm(u_prop) > a.input_bound * (1 + 1e-9))
        intervened = correction > tol
        beyond_ball = float(np.linalg.norm(u - _ball(u_prop, a.input_bound))) > tol
        passed = info["solver_status"] == "pass_through"
        held = info["solver_status"] == "held_first_input"
        if held:  # the coordinator counts every solved plan as "solve"
            self.sources["solve"] -= 1
            if not self.sources["solve"]:
                del self.sources["solve"]
            self.sources["held_first_input"] = self.sources.get("held_first_input", 0) + 1
            info["applied_plan"] = "held_first_input"
        info.update(
            proposed=u_prop.copy(),
            applied=u.copy(),
            intervened=intervened,
            correction=correction,
            input_projected=projected,
            pass_through=passed,
            held_first_input=held,
            filter_ms=ms,
            _beyond_ball=beyond_ball,
        )
        return u, plan, info

    def blank_report(self, agent: str) -> dict[str, Any]:
        """The report of an agent before its first :meth:`filter` call: the keys of
        ``last_info[agent]`` with neutral values (no proposal yet, nothing applied), so that
        infos have the same keys at reset and at every step."""
        a = self.scenario.agent(agent)
        zero = np.zeros(a.dynamics.input_dim)
        return {
            "solver_status": "reset", "success": True, "fallback_level": 0, "solve_ms": 0.0, "iterations": 0,
            "in_problem": [], "unseen_guard": False, "applied_plan": "none", "checked": True,
            "recovering": False, "row_violation": 0.0, "applied_violation": 0.0, "certified": True,
            "no_certified_input": False, "passes": 0, "proposed": zero.copy(),
            "applied": zero.copy(), "intervened": False, "correction": 0.0, "input_projected": False,
            "pass_through": False, "held_first_input": False, "filter_ms": 0.0,
        }

    # -- reporting -----------------------------------------------------------
    def stats(self) -> dict[str, Any]:
        """Counts since :meth:`reset` (an episode, when reset with the env).

        Keys, besides the solver statistics of the DNMPC (``solves`` counts
        pass-throughs too; ``median_ms``/``p99_ms`` are of ``solve_ms``):
        ``agent_steps``; ``interventions`` and ``intervention_rate`` (per
        agent-step); ``interventions_beyond_input_ball`` (those not explained
        by the radial projection onto the input ball alone); ``input_projections``;
        ``pass_throughs``; ``held_first_inputs`` (proposals applied as the first input of a
        solved continuation); ``repasses`` (agent-steps whose round was solved
        again after a stop); ``verify_resolves`` (agent-solves of the round's check) and
        ``unverified_rounds`` (rounds where an agent still misses a row of its applied interval:
        a squeezed recovery); ``robust_retries`` / ``robust_successes`` (IPOPT after failed SQP
        solves); ``mean_correction`` (over all agent-steps) and
        ``mean_correction_intervened``; ``fallbacks`` (levels 1 and 2);
        ``filter_median_ms``, ``filter_p99_ms``, ``filter_max_ms`` (the whole
        per-agent filter time).
        """
        out = super().stats()
        n = max(self.agent_steps, 1)
        corr = np.array(self.corrections) if self.corrections else np.zeros(1)
        hit = np.array(self._intervened, dtype=bool) if self._intervened else np.zeros(1, dtype=bool)
        ms = np.array(self.filter_ms) if self.filter_ms else np.zeros(1)
        out.update(
            agent_steps=self.agent_steps,
            interventions=self.interventions,
            intervention_rate=self.interventions / n,
            interventions_beyond_input_ball=self.interventions_beyond_input_ball,
            input_projections=self.input_projections,
            pass_throughs=self.pass_throughs,
            held_first_inputs=self.held_first_inputs,
            repasses=self.repasses,
            verify_resolves=self.verify_resolves,
            unverified_rounds=self.unverified_rounds,
            robust_retries=self.robust_retries,
            robust_successes=self.robust_successes,
            mean_correction=float(corr.mean()),
            mean_correction_intervened=float(corr[hit].mean()) if hit.any() else 0.0,
            filter_median_ms=float(np.median(ms)),
            filter_p99_ms=float(np.percentile(ms, 99)),
            filter_max_ms=float(ms.max()),
        )
        return out
