"""The round schedule of the DNMPC (paper Fig. 3): who solves when, against which plans.

:class:`RoundSchedule` (a part of :class:`~dnmpc_gym.controllers.dnmpc._Coordinator`)
orders a sampling time's solves as groups (one agent each in the round robin, the colour
classes of the constraint graph, or everyone at once), solves a group's FHOCPs in
parallel threads, publishes each plan, and starts the round again when an agent falls
back to a backup or recovery plan that others planned against (``repass_on_stop``).
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from dnmpc_gym.controllers.colouring import colour_classes, constraint_edges, greedy_colouring
from dnmpc_gym.controllers.exchange import Plan
from dnmpc_gym.controllers.neighbourhood import Neighbourhood
from dnmpc_gym.controllers.ocp import FAR, SolveResult, quiet_stdout

__all__ = ["RoundSchedule"]


class RoundSchedule:
    """The round: solve order, parallel groups and the repass (a part of the coordinator)."""

    def _groups(self, nb: Neighbourhood) -> list[np.ndarray]:
        """The round's solve order as groups solved together: one agent each (round robin),
        the colour classes (colouring), or everyone (concurrent)."""
        N = self.scenario.n_agents
        scheme = self.config.scheme
        if scheme == "round_robin":
            return [np.array([i]) for i in range(N)]
        if scheme == "concurrent":
            return [np.arange(N)]
        edges = constraint_edges([nb.seen(i)[0] for i in range(N)])
        self.last_colouring = greedy_colouring(N, edges)
        return colour_classes(self.last_colouring)

    def _presolve(self, group: np.ndarray, states, positions, t, source, proposed) -> None:
        """Solve the FHOCPs of one group in parallel threads (CasADi releases the GIL in a
        solve; each agent has its own solver memory). :meth:`solve_agent` then picks the
        result up if its parameters are the same (they are: the group's agents see none of
        each other's new plans)."""
        jobs = []
        overflows = self.slot_overflows  # counted when solve_agent builds the same slots
        for i in group.tolist():
            x = states[i]
            u_prop = None if proposed is None else proposed[self.scenario.agents[i].name]
            q, b_out, b_in, unseen, _ = self._slot_data(i, positions, t, source)
            delta = float(self.delta[i]) if (unseen and self.config.unseen_guard) else FAR
            p = self.ocps[i].params(x, self.reference(i, x, t), q, b_out, b_in, self.c[i], delta, u_prop)
            jobs.append((i, p, u_prop))
        self.slot_overflows = overflows
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self._workers or os.cpu_count() or 1)
        quiet = [self.ocps[i].quiet for i, _, _ in jobs]
        with quiet_stdout():  # once for the batch: redirecting fd 1 is not thread-safe
            for i, _, _ in jobs:
                self.ocps[i].quiet = False
            try:
                results = list(self._pool.map(lambda job: self._solve(*job), jobs))
            finally:
                for (i, _, _), qt in zip(jobs, quiet, strict=True):
                    self.ocps[i].quiet = qt
        self._presolved = {i: (p, res) for (i, p, _), res in zip(jobs, results, strict=True)}

    def _solve_presolved(self, i: int, p: np.ndarray, u_prop: np.ndarray | None) -> SolveResult:
        """The parallel pass's result for agent i if it solved these parameters, else a solve."""
        hit = self.__dict__.get("_presolved", {}).pop(i, None)
        if hit is not None and np.array_equal(hit[0], p, equal_nan=True):
            return hit[1]
        return self._solve(i, p, u_prop)

    # -- the per-agent loop --------------------------------------------------
    def _round(
        self, state: np.ndarray, t: float | None, proposed: dict[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]:
        """One sampling time: every agent in the scenario order solves its FHOCP and
        publishes its plan; ``proposed`` gives the filter cost's ``u_prop`` per agent.

        With ``repass_on_stop`` (the default of both configs), an agent that falls
        back to the stop, another backup or a recovery plan (level 2 or 3) after another
        agent planned against its *previous* plan (one earlier in the round,
        or any with the concurrent scheme) makes the round start again: the
        stopped agents keep the stop, which is now published, and every other
        agent solves again from the same warm start against the plans
        published so far. Without it, the earlier agent would execute a plan
        made for a neighbour that is no longer following its plan (the
        collisions seen with random actions under the filter). At most N
        passes: each one adds a stopped agent. Fallbacks are counted for the
        applied results; solves, failures and solver statuses for every solve.
        """
        states = self.split_state(state)
        if t is None:
            t = float(np.asarray(state)[-1])
        positions = np.array([x[: self.n] for x in states])
        agents = self.scenario.agents
        names = self.scenario.agent_names
        published = list(self.plans)
        saved = ([w.copy() for w in self.warm], dict(self._prev_inputs)) if self.repass_on_stop else None
        #: per agent of this round, the plans it planned against ({j: plan}) and whether its rows hold
        self._seen: dict[int, dict[int, Plan | None]] = {}
        self._checked: dict[int, bool] = {}
        frozen: set[int] = set()
        results: dict[int, tuple[np.ndarray, dict[str, Any]]] = {}
        nb = self._neighbourhood(positions)
        for i in range(len(agents)):
            self._select_ocp(i, len(nb.seen(i)[0]))
        groups = self._groups(nb)
        rank = np.empty(len(agents), dtype=int)
        for g, group in enumerate(groups):
            rank[group] = g
        for n_pass in range(1, len(agents) + 1):
            stops = []
            for group in groups:
                todo = [i for i in group.tolist() if i not in frozen]
                if n_pass > 1 and saved is not None:  # the same starting point as the first pass
                    for i in todo:
                        self.warm[i] = saved[0][i].copy()
                        self._prev_inputs.pop(i, None)
                        if i in saved[1]:
                            self._prev_inputs[i] = saved[1][i]
                # a group's agents plan against the plans published before the group
                source = published if len(todo) == 1 else list(published)
                if len(todo) > 1 and self._workers > 1:
                    self._presolve(np.array(todo), states, positions, t, source, proposed)
                for i in todo:
                    u_prop = None if proposed is None else proposed[agents[i].name]
                    u, plan, info = self.solve_agent(i, states[i], positions, t, source, u_prop)
                    published[i] = plan
                    results[i] = (u, info)
                    if info["fallback_level"] >= 2:
                        stops.append(i)
                self._presolved = {}
            # agents that planned against the previous plan of an agent that now follows a backup
            # or recovery plan (a missing plan, or one that predicted this plan already, changes nothing),
            # before it in the round, or in its group (concurrent: everyone)
            changed = [j for j in stops if self.plans[j] is not None and not np.allclose(
                published[j].inputs, np.vstack([self.plans[j].inputs[1:], np.zeros_like(self.plans[j].inputs[:1])]))]
            affected = [
                i for i in results if i not in frozen and i not in stops
                and any(names[j] in results[i][1]["in_problem"] and rank[i] <= rank[j] for j in changed)
            ]
            if not (self.repass_on_stop and affected):
                break
            frozen.update(stops)
        actions: dict[str, np.ndarray] = {}
        for i, a in enumerate(agents):
            u, info = results[i]
            info["passes"] = n_pass
            if info["fallback_level"]:
                self.fallbacks[info["fallback_level"]] += 1
            actions[a.name] = u
            self.last_info[a.name] = info
        self.plans = published
        return actions

    def _solve(self, i: int, p: np.ndarray, u_prop: np.ndarray | None) -> SolveResult:
        """Solve agent i's FHOCP for the parameters ``p`` (warm start: the shifted plan)."""
        return self.ocps[i].solve(p, self.warm[i])
