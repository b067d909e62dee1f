"""The filter's round checked as a whole.

A part of :class:`~dnmpc_gym.controllers.safety_filter.SafetyFilter`.

After the coordinator's round, every applied interval is checked against the plans the others
finally published (``verify_round``), and an agent that still misses a row gets the round's
certificate (:mod:`~dnmpc_gym.controllers.certify`); see the module docstring of
:mod:`dnmpc_gym.controllers.safety_filter`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.controllers.certify import certify_round
from dnmpc_gym.controllers.filter_config import PASS_THROUGH_TOL
from dnmpc_gym.controllers.ocp import FAR, AgentOCP
from dnmpc_gym.controllers.recovery import SOFT_KINDS, resolve_agent

__all__ = ["FilterRoundCheck"]


class FilterRoundCheck:
    """The round's check of every applied interval and its certificate (a part of the safety filter)."""

    def _round(self, state: np.ndarray, t: float | None, proposed: dict[str, np.ndarray] | None = None):
        saved = ([w.copy() for w in self.warm], dict(self._prev_inputs))
        actions = super()._round(state, t, proposed)
        self._verify(state, t, proposed, actions, saved)
        # the round's certificate (:mod:`~dnmpc_gym.controllers.certify`): an agent whose applied
        # interval still misses a row gets the nearest checked candidate, or is reported
        todo = [i for i, a in enumerate(self.scenario.agent_names) if self.last_info[a]["applied_violation"] > 0.0]
        certify_round(self, state, t, proposed, actions, saved, todo)
        return actions

    def applied_rows(self, ocp: AgentOCP) -> np.ndarray:
        """Indices of ``ocp``'s rows that decide the true specs until the next sampling time: the
        state rows (obstacles, boundary, agents, neighbours) and the unseen-agent rows at the
        constraint points of the applied interval."""
        key = id(ocp.structure)
        cache = self.__dict__.setdefault("_applied_rows", {})
        rows = cache.get(key)
        if rows is None:
            rows = np.array([r for r, (kind, pt, _) in enumerate(ocp.kinds)
                             if pt < ocp.n_first and (kind in SOFT_KINDS or kind == "unseen")], dtype=int)
            cache[key] = rows
        return rows

    def applied_violation(self, i: int, x: np.ndarray, positions: np.ndarray, t: float) -> float:
        """How far (m^2, summed) agent i's published plan misses the rows of its applied interval,
        tightened by its own tube and the tubes of the plans the others published (as they are now)."""
        ocp = self.ocps[i]
        h = self.scenario.sampling_time
        q, bo, bi, _, _ = self._slot_data(i, positions, t, self.plans, tube_until=h)
        c0 = np.where(ocp.point_times <= h + 1e-9, self.c[i], 0.0)
        delta = float(self.delta[i]) if self.last_info[self._names[i]]["unseen_guard"] else FAR
        p = ocp.params(x, self.reference(i, x, t), q, bo, bi, c0, delta, None)
        g = ocp.constraint_values(self.plans[i].inputs, p)[self.applied_rows(ocp)]
        return float(np.sum(np.maximum(-g - PASS_THROUGH_TOL, 0.0)))

    def _verify(self, state, t, proposed, actions, saved) -> None:
        """Every applied interval checked against the plans the others finally published.

        Within a round an agent plans against the plans published before it: the previous
        period's for agents later in the round, and, after a repass (see
        ``_Coordinator._round``), agents frozen on a backup or recovery plan keep a plan made
        against another agent's plan of an earlier pass. If that other agent then changes its
        plan (measured: two agents in recovery, each against the other's stale plan, collided
        14 mm deep), the pair is not checked against what both will do. Here each agent's
        applied interval is checked against this period's plans of all others (age 0: the
        pair tube ``c_i(s) + c_j(s)``); the agents whose rows fail are solved again, in the
        round's order, from the period's warm start against those plans (the whole fallback
        chain), until every agent passes or has been solved against the plans as they are
        (at most 2N solves). ``applied_violation`` (m^2) in each agent's report is what is
        left; ``unverified_rounds`` counts the rounds where some agent still misses a row (an
        agent squeezed into recovery: its plan is still the recovery plan of the chain).
        """
        states = self.split_state(state)
        if t is None:
            t = float(np.asarray(state)[-1])
        positions = np.array([x[: self.n] for x in states])
        agents = self.scenario.agents
        N = len(agents)
        solved_against: dict[int, list[int]] = {}  # the plans (ids) an agent's re-solve saw
        checked: dict[int, tuple[tuple[Any, ...], float]] = {}  # agent -> (the plans it was checked against, m^2)

        def violation(i: int) -> float:  # applied_violation, once per agent and set of published plans
            plans = tuple(self.plans)  # held, so that no id is reused while compared
            hit = checked.get(i)
            if hit is not None and all(a is b for a, b in zip(hit[0], plans, strict=True)):
                return hit[1]
            v = self.applied_violation(i, states[i], positions, t)
            checked[i] = (plans, v)
            return v

        for _ in range(2 * N if self.config.verify_round else 0):
            current = [id(pl) for pl in self.plans]
            stale = [i for i in range(N) if solved_against.get(i) != current and violation(i) > 0.0]
            if not stale:
                break
            i = stale[0]
            resolve_agent(self, i, states, positions, t, proposed, actions, saved)
            self.verify_resolves += 1
            solved_against[i] = [id(pl) for pl in self.plans]
        for i in range(N):
            self.last_info[agents[i].name]["applied_violation"] = violation(i)
        if any(self.last_info[a.name]["applied_violation"] > 0.0 for a in agents):
            self.unverified_rounds += 1
