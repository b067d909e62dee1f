"""The safety filter: proposed actions projected through the DNMPC's tightened constraints.

Usage (a policy wrapper, outside any env; the env wrapper is
:class:`dnmpc_gym.envs.wrappers.SafetyFilterWrapper`)::

    from dnmpc_gym import scenarios
    from dnmpc_gym.controllers import SafetyFilter
    from dnmpc_gym.envs import navigation_v0

    sc = scenarios.paper()
    env = navigation_v0.parallel_env(scenario=sc)
    sf = SafetyFilter(sc)                 # same defaults as DNMPC: tightening="dynamics" (the model's tube)
    env.reset(seed=0); sf.reset()
    while env.agents:
        proposed = {a: env.action_space(a).sample() for a in env.agents}
        env.step(sf.filter(env.state(), env.t, proposed))
    print(sf.stats())

Per agent and sampling time, in the scenario's order (the DNMPC's round
robin; agents publish the *filter's* plans, so agents later in the round see
the plans of the earlier ones for this period), the filter solves the DNMPC's
FHOCP with the cost replaced (:class:`~dnmpc_gym.controllers.ocp.AgentOCP`,
``cost="filter"``)::

    min  ||u_0 - u_prop||^2 + filter_regularisation * sum_{k>=1} ||u_k - u_k^ref||^2

subject to the nominal dynamics, the input ball ``||u_k|| <= u~``, and the
tightened constraint set of the DNMPC (same tightening, slots, published
plans, unseen-agent guard; :class:`~dnmpc_gym.controllers.dnmpc._Coordinator`
holds that machinery once for both). The tail reference ``u^ref``
(``tail_reference="proposal"``, the default) is the proposer's own plan when it
gives one (``filter(..., plans=...)``: the DNMPC's plans, or the forecast of an
observation-based policy, :class:`~dnmpc_gym.controllers.policy_forecast.PolicyForecast`
through ``SafetyFilterWrapper(env, policy=...)``), else zero (a stop);
``tail_reference="stop"`` always regularises toward the stop. The small weight
(default ``1e-3``) makes the optimum unique.

Why the reference matters: with the stop as reference the tail is pulled to
the slowest continuation the rows allow, and ``u_0`` is pushed off the proposal
to shorten it wherever a stop is not admissible (e.g. a follower whose leader
drives away: ``test_forecast_tail_reference_lets_through_what_the_stop_reference_corrects``
computes the correction by hand, ``2.02 reg`` m/s there), and the published tail
says "I stop" to the agents that plan against it, which then find their own
plans blocked: measured with a PPO policy on the paper scenario under the
sinusoid, the stop reference corrected 6 % of agent-steps, the policy's forecast
as reference 0 % (with the held first input below; see the ``hold_first_input``
measurements in :class:`SafetyFilterConfig`).

**Pass-through** (``pass_through=True``, the default). Before solving, the
proposal (projected radially onto the input ball, as the env would) is tried
as the first input of checked plans, in this order: (c) followed by the
proposer's own later inputs, if it gave a plan; (h) if it gave one and
``hold_first_input`` is on: the FHOCP solved over ``u_1 .. u_{K-1}`` alone with
``u_0`` held at the proposal (its bounds set to it), toward the proposer's
plan, from that plan (a checked continuation nearest to the plan); (a)
followed by a stop (``u = 0``, both kinematic models stand still); (b) followed
by the rest of the filter's previous plan, shifted; and, without a plan of the
proposer, (h) after (a) and (b), toward the stop, from the shifted previous
plan. The first candidate whose rows all hold (to ``PASS_THROUGH_TOL``, the
tolerance the solver's iterates are checked with) is applied and published.
Each is a plan whose first input is ``proj(u_prop)``, the least any admissible
``u_0`` can cost (``||proj(u_prop) - u_prop||^2``), so the proposal is corrected
only when *no* checked plan starts with it (or the solver found none: the
held solve is an SQP from a start that misses some rows). The candidates differ
in the tail that is published: the proposer's plan first, so a proposer's plan
is published as the proposer's other agents assumed it, and the held tail
before the stop, so that a policy's published intent is not "stop" (the
cascade above). So ``applied == proposed`` exactly (bit for bit, ``u_0`` is
written back after the held solve) for any admissible proposal, the DNMPC's
own first input passes (with its plan), and the filter costs one or two
constraint evaluations when far from every constraint. ``solver_status`` is
then ``"pass_through"``, or ``"held_first_input"`` (``applied_plan`` too) after
the held solve.

Measured on the paper preset's five training seeds (0-4, 8.5 min each at load 13-22; held-out
reset seeds 555000 + i), PPO behind ``SafetyFilterWrapper(env, policy=...)``: under the ball
(100 episodes per seed) and the sinusoid (deterministic: one distinct episode per seed) 100 %
success, no violation and no agent-step corrected; the filtered ball episodes have the same MPC
cost as the unfiltered ones to the last bit. The filter before these changes (stop reference, no
held stage, ``"eigen-reflect"``) on the same models under the sinusoid: seeds 2 and 4 stalled
(0 % success, 90 % and 82 % of agent-steps corrected), seeds 0, 1, 3 passed with 18 %, 6 % and
32 % corrected. Under the worst-case models at the bound (all seven, one episode per seed and
model, ``terminate_on=None``) no dense violation (an independent check at 1,000 points per
period), least clearance 0.0100 m (the margin eps).

**What "corrected" means.** ``intervened`` is ``||applied - proposed|| >
intervention_tol * u~`` (default ``1e-4 u~``, 1.5 mm/s for the paper's ``u~ =
15``): a pass-through or held first input is never intervened (exactly equal,
unless the proposal lies outside the input ball), a solve is intervened when
its ``u_0`` moved by more than the tolerance, a fallback (levels 1 to 3) when
its first input differs by more than that.

**Convexification.** The filter's FHOCPs use sqpmethod's
``convexify_strategy="regularize"`` (the DNMPC's keep ``"eigen-reflect"``):
measured on the paper scenario behind a PPO policy under the sinusoid, with
``"eigen-reflect"`` qpOASES failed on most of the filter's QPs (165 of 300
agent-steps fell back to the previous plan, a stop, and the team stalled: 0 %
success); with ``"regularize"`` the same episode passed (see
:mod:`dnmpc_gym.controllers.ocp`).

**Solve and fallbacks.** Otherwise the FHOCP is solved (sqpmethod + qpOASES
by default), warm started from the previous plan shifted by one period; if
that solve fails, once more from the same plan with ``proj(u_prop)`` in slot
0 (``warm_start="previous_then_proposal"``). The shifted plan is the better
first start: it is (nearly) feasible, whereas the proposal in slot 0 is, by
construction, infeasible whenever a solve is needed, and the SQP's linearised
QP then often fails. Measured with the real filter on the paper scenario, 8
episodes of uniformly random actions (before the solver-memory fix of
:meth:`AgentOCP.reset_memory`): proposal-first 491 failed solves, 6 stops and
a violating episode; previous-first 176 and 8; previous then proposal 51 and
1, no violation. With ``robust_retry`` (off by default), if both SQP solves fail
the same FHOCP (same rows and parameters) is solved once more with IPOPT from
the shifted plan. The solution is applied only if the solver reports success
*and* the iterate satisfies every row (checked in :meth:`AgentOCP.solve`).
Else the DNMPC's chain (see :class:`~dnmpc_gym.controllers.DNMPC`): level 1,
the previous plan shifted and completed with a stop, if it satisfies the
current rows; level 2, the first checked backup of
:mod:`~dnmpc_gym.controllers.backup` (the stop, then turn-and-move-away plans)
whose rows all hold with the tube; level 3, the recovery problem of
:mod:`~dnmpc_gym.controllers.recovery` (soft rows, exact L1 penalty) when no
plan meets the tightened rows; the filter's recovery weighs the rows of the
applied interval (the true specs until the next sampling time)
``APPLIED_WEIGHT`` times the first tier's later rows, in the objective and in the
weighted score candidate plans are ranked by (magnitudes counted, collision rows
``COLLISION_WEIGHT`` times connectivity rows; the DNMPC's weighs the first tier
alike). Measured before the weights on a random team with constant proposals: an agent
squeezed between a neighbour driving away and an agent driving in then broke
connectivity 139 mm deep within the period to keep rows it missed only later. Unlike the DNMPC, a failed solve's iterate is
never applied, even if it happens to be feasible. If an agent ends on a
backup or recovery plan after agents earlier in the round planned against its
previous plan, the round is solved again with that plan published
(``repass_on_stop``, see ``_Coordinator._round``): otherwise an earlier agent
would follow a plan made for a neighbour that no longer follows it (measured:
3 of 100 random-action episodes on the paper scenario collided or broke
connectivity that way).

**The round checked as a whole** (``verify_round``). A repass leaves the
agents frozen on a backup or recovery plan with plans made against the others'
plans of an earlier pass; when one of those then changes (measured: two
agents in recovery, each against the other's stale plan, drove 14 mm into
each other on a random team with constant proposals), the pair was never
checked against what both do. After the round every agent's applied
interval is checked against the plans all others finally published (age 0,
the pair tube of both); an agent whose rows fail is solved again against them
(:meth:`SafetyFilter._verify`).

**The round's certificate** (:mod:`~dnmpc_gym.controllers.certify`). An agent
whose applied interval still misses a row after that (its chain ended in the
recovery problem, or every solve failed) is given, among cheap candidates (the
last certified plan shifted, the previous plan, the stop, the proposal followed
by the proposer's plan, a stop or the previous tail, the FHOCP's and the
recovery's last iterates even if their solver reported a failure, the
maximal-escape backups), the one nearest the proposal that passes the same
check; if none passes, a neighbour's cheap escape, then the joint escape of the agent and the agents in
its problem (their first inputs found together so that each passes); if none passes, the one with
the best worst-case margin, reported as
``no_certified_input=True`` and counted (``stats()["uncertified_inputs"]``). No
unchecked action is passed through silently (safe-control-gym's MPSC does pass
the RL action when its solve fails; this filter does not).

**What is and is not guaranteed.** Every applied input of levels 0 to 2
satisfies the tightened rows of the nominal model over the whole horizon
(with the inter-sample terms of the FHOCP between its constraint points) and,
after the round's check, the rows of its applied interval against the final
plans of all others: the true system keeps every spec until the next
sampling time as far as the tube covers the disturbance (the default
``"dynamics"`` tube is derived from the model, see
:class:`~dnmpc_gym.controllers.tightening.DynamicsTube`). That a solve, a
backup or the recovery exists at the next sampling time (recursive
feasibility) is not proven: it is measured (``bench/safety_worst_case.py``).
A level-3 (recovery) input is checked too, but it does not meet every
tightened row by definition: it is the plan with the least violation found,
reported with ``recovering=True``, its ``row_violation`` and its
``applied_violation`` (m^2, 0 when the applied interval's rows hold). Every
applied input either passed the round's check of its applied interval against
the final plans (``certified=True``) or is reported with
``no_certified_input=True`` (no candidate passed: the true state is outside
what the tube can bring back within one period).

**Reporting.** ``last_info[agent]``: ``proposed`` and ``applied`` actions,
``intervened`` (``||applied - proposed|| > intervention_tol * u~``, default
``1e-4 u~``, 1.5e-3 for the paper's ``u~ = 15``), ``correction`` (that norm),
``input_projected`` (the proposal was outside the input ball),
``pass_through``, ``held_first_input``, ``solver_status``, ``fallback_level`` (0 to 3),
``applied_plan`` (``"pass_through"``, ``"held_first_input"``, ``"solve"``, ``"previous_plan"``,
``"stop"``, ``"move_away"``, ``"recovery"``, ``"certify:<candidate>"``...), ``checked`` (the applied plan
meets every tightened row), ``certified`` / ``no_certified_input`` (the applied interval passed
the round's check against the final plans / no candidate did), ``recovering`` (level 3) and ``row_violation``
(m^2, the recovery plan's summed row violation), ``solve_ms`` (the
projection: pass-through checks plus the solve) and ``filter_ms`` (everything
for this agent in this round, summed over its passes: slots, projection,
fallbacks, the published plan), ``passes`` (1 unless the round was solved
again after a stop), plus the
DNMPC's keys (``in_problem``, ``unseen_guard``, ``iterations``, ``success``).
:meth:`stats` aggregates them since :meth:`reset`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

from dnmpc_gym.controllers.certify import certify_round
from dnmpc_gym.controllers.dnmpc import DNMPCConfig, _Coordinator, config_dict
from dnmpc_gym.controllers.ocp import FAR, AgentOCP, SolveResult
from dnmpc_gym.controllers.recovery import APPLIED_WEIGHT, SOFT_KINDS, RecoveryOCP, resolve_agent

__all__ = ["SafetyFilter", "SafetyFilterConfig"]


@dataclass
class SafetyFilterConfig:
    """Safety-filter settings; the shared ones default to :class:`DNMPCConfig`'s.

    Args:
        horizon, tightening, disturbance, scheme, solver, points_first,
            points_later, slots, unseen_guard, allow_empty_tightened_set,
            max_iter, solver_options, workers, share_solvers: as :class:`DNMPCConfig`.
        filter_regularisation: weight of ``sum_{k>=1} ||u_k||^2`` in the cost.
        intervention_tol: ``intervened`` when ``||applied - proposed||`` exceeds
            ``intervention_tol * u~`` (relative to the agent's input bound).
        pass_through: try the proposal as the first input of a checked plan
            before solving (see the module docstring).
        warm_start: ``"previous_then_proposal"`` (default: solve from the
            previous plan shifted; if that fails, once more with
            ``proj(u_prop)`` in slot 0), ``"previous"`` or ``"proposal"``
            (only the one start).
        repass_on_stop: when an agent falls back to the stop after agents
            earlier in the round planned against its previous plan, solve the
            round again with the stop published (see ``_Coordinator._round``).
        verify_round: after the round, check every agent's applied interval against
            the plans the others finally published (this period's, age 0) and solve
            again, against those, the agents whose rows fail (see :meth:`SafetyFilter._verify`).
        tail_reference: ``"proposal"`` (the default): regularise ``u_1 .. u_{K-1}`` toward the
            proposer's own plan when it gives one (a stop otherwise); ``"stop"``: always toward
            zero (the filter before the policy hook). See the module docstring.
        hold_first_input: before projecting, solve for a checked continuation of the proposal
            itself (``u_0`` held, the later inputs toward the tail reference; see the module
            docstring). Measured on the paper scenario, PPO (training seed 3) behind the filter
            given the policy, under the sinusoid (one deterministic episode, 114 agent-steps):
            held + proposal reference 0 % of agent-steps corrected; held + stop reference 6.1 %;
            no held stage + proposal reference 12.3 %; neither 6.1 %; under the ball
            (30 episodes) held + proposal reference 0.0 %.
        second_convexification: when both SQP starts fail (and when the re-solve from a
            backup fails), solve the same FHOCP once more with sqpmethod's
            ``convexify_strategy`` set to this (built at its first use; ``None``: no second
            try). The filter's own is ``"regularize"`` (see the module docstring), which solves
            most QPs of a policy's proposals but needed more than ``max_iter`` iterations from a
            start outside the tightened set where ``"eigen-reflect"`` found a checked plan
            (``tests/test_dnmpc_fallback.py``, the edge start facing the obstacle).
        second_qpsol: when the SQP solves (both starts and the second convexification) fail, solve
            the same FHOCP once more with sqpmethod using this QP solver of CasADi's (e.g. ``"daqp"``,
            ``"highs"``, ``"osqp"``; built at its first use, its status and rows checked as every
            solve's). Off by default: on 63 FHOCPs of the filter whose qpOASES solve failed
            (``QP_failed_no_status``, random scenario 46 of ``bench/safety_worst_case.py`` under
            ``"eigen-reflect"``), DAQP with ``"regularize"`` solved the same 42 as qpOASES with
            ``"regularize"`` (3x faster), HiGHS 38, DAQP with ``"eigen-reflect"`` none: the
            failures are the convexification's and the NLP's, not qpOASES'; none of the 21 left was
            solved by another QP solver.
        robust_retry: when the SQP solves fail, solve the same FHOCP once more with IPOPT
            (``robust_max_iter`` iterations; built at its first use) before the fallback
            chain. Off by default: measured on the drift test (pushed sideways toward an
            obstacle, then reversing) IPOPT's optima kept the agent 0.19 m clear where the
            fallback chain let it escape to 1.01 m.
    """

    horizon: float = DNMPCConfig.horizon
    tightening: Any = DNMPCConfig.tightening
    disturbance: Any = None
    scheme: str = DNMPCConfig.scheme
    solver: str = DNMPCConfig.solver
    points_first: int = DNMPCConfig.points_first
    points_later: int = DNMPCConfig.points_later
    slots: int | None = None
    unseen_guard: bool = DNMPCConfig.unseen_guard
    allow_empty_tightened_set: bool = False
    max_iter: int = DNMPCConfig.max_iter
    solver_options: dict[str, Any] = field(default_factory=dict)
    workers: int | None = None
    share_solvers: bool = True
    filter_regularisation: float = 1e-3
    intervention_tol: float = 1e-4
    pass_through: bool = True
    warm_start: str = "previous_then_proposal"
    repass_on_stop: bool = True
    verify_round: bool = True
    robust_retry: bool = False
    robust_max_iter: int = 100
    tail_reference: str = "proposal"
    hold_first_input: bool = True
    second_convexification: str | None = "eigen-reflect"
    second_qpsol: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return config_dict(self)


#: row tolerance (m^2, on the squared-distance rows) of the pass-through check: the same as the
#: check of a solver's iterate in :meth:`AgentOCP.solve`, so a plan the DNMPC's solver returned passes.
PASS_THROUGH_TOL = 1e-6

_WARM_STARTS = ("previous_then_proposal", "previous", "proposal")
_TAIL_REFERENCES = ("proposal", "stop")


def _ball(u: np.ndarray, bound: float) -> np.ndarray:
    """Radial projection onto ``||u|| <= bound`` (the env's projection)."""
    nrm = float(np.linalg.norm(u))
    return u * (bound / nrm) if nrm > bound * (1 + 1e-9) else u


class SafetyFilter(_Coordinator):
    """Proposed actions in, safe actions out: ``filter(state, t, proposed) -> {agent: input}``.

    Args:
        scenario: the :class:`~dnmpc_gym.scenario.Scenario` (or ``"paper"``).
        config: a :class:`SafetyFilterConfig`; keyword arguments override its fields.

    Attributes:
        last_info: per agent, the report of the last :meth:`filter` call
            (see the module docstring).
        plans: the published plans (:class:`~dnmpc_gym.controllers.dnmpc.Plan`),
            the filter's own, as the other agents see them.
        certificate: the tightening certificate (as the DNMPC's).

    Raises:
        EmptyTightenedSetError: as :class:`~dnmpc_gym.controllers.DNMPC`.
    """

    cost = "filter"
    config_class = SafetyFilterConfig
    accept_failed_iterate = False

    def __init__(self, scenario: Any, config: SafetyFilterConfig | None = None, **overrides: Any) -> None:
        super().__init__(scenario, config, **overrides)
        if self.config.warm_start not in _WARM_STARTS:
            raise ValueError(f"warm_start must be one of {_WARM_STARTS}, got {self.config.warm_start!r}")
        if self.config.tail_reference not in _TAIL_REFERENCES:
            raise ValueError(f"tail_reference must be one of {_TAIL_REFERENCES}, got {self.config.tail_reference!r}")
        self.repass_on_stop = bool(self.config.repass_on_stop)
        qp = self.config.second_qpsol
        if qp is not None and (not isinstance(qp, str) or not ca.has_conic(qp)):
            raise ValueError(f"second_qpsol must be the name of a QP solver CasADi has (e.g. 'daqp', 'highs', "
                             f"'osqp') or None, got {qp!r}")

    def _ocp_options(self) -> dict[str, Any]:
        return {"filter_regularisation": float(self.config.filter_regularisation)}

    def reset(self) -> None:
        """Forget plans, warm starts and statistics (call with ``env.reset``)."""
        super().reset()
        for o in [*self.__dict__.get("_robust", {}).values(), *self.__dict__.get("_second", {}).values(),
                  *self.__dict__.get("_qpsol", {}).values()]:
            o.reset_memory()
        self.filter_ms: list[float] = []
        self.corrections: list[float] = []
        self._intervened: list[bool] = []
        self.agent_steps = 0
        self.interventions = 0
        self.interventions_beyond_input_ball = 0
        self.input_projections = 0
        self.pass_throughs = 0
        self.held_first_inputs = 0
        self.repasses = 0
        #: agent-solves of the verification pass (see :meth:`_verify`) and rounds left unverified
        self.verify_resolves = 0
        self.unverified_rounds = 0
        #: IPOPT retries after failed SQP solves (see ``robust_retry``) and how many succeeded
        self.robust_retries = 0
        self.robust_successes = 0
        self._round_ms = {}

    # -- the filter ----------------------------------------------------------
    def filter(
        self,
        state: np.ndarray,
        t: float | None,
        proposed: dict[str, Any],
        plans: dict[str, Any] | None = None,
    ) -> dict[str, np.ndarray]:
        """Safe inputs for every agent.

        Args:
            state: the global state ``env.state()`` (flat states, then time).
            t: time in seconds (``None``: the state's trailing time).
            proposed: ``{agent: action (m,)}`` for every agent of the scenario.
            plans: optional ``{agent: inputs (K, m)}``, the proposer's own plan
                over the horizon (e.g. ``DNMPC.plans[i].inputs``). Its later
                inputs are the first tail tried for the pass-through, so a
                proposer whose plan meets the tightened rows is passed
                through *and* published as it planned (what its other agents
                assumed). Row 0 is ignored: ``proposed`` is the first input.

        Raises:
            ValueError: an agent has no proposal, or a proposal (or plan) of
                the wrong shape or with non-finite entries (the message names
                the agent).
        """
        self._proposed_tails: dict[int, np.ndarray] = {}
        for i, a in enumerate(self.scenario.agents):
            if plans is None or plans.get(a.name) is None:
                continue
            plan = np.asarray(plans[a.name], dtype=float)
            if plan.shape != (self.K, a.dynamics.input_dim) or not np.all(np.isfinite(plan)):
                raise ValueError(
                    f"proposed plan for {a.name} must be a finite ({self.K}, {a.dynamics.input_dim}) array, "
                    f"got shape {plan.shape}"
                )
            self._proposed_tails[i] = plan[1:]
        clean: dict[str, np.ndarray] = {}
        for a in self.scenario.agents:
            if a.name not in proposed:
                raise ValueError(f"no proposed action for {a.name}; got actions for {sorted(proposed)}")
            try:
                u = np.asarray(proposed[a.name], dtype=float)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"proposed action for {a.name} is not numeric: {proposed[a.name]!r}") from exc
            if u.shape != (a.dynamics.input_dim,):
                raise ValueError(f"proposed action for {a.name} has shape {u.shape}, expected ({a.dynamics.input_dim},)")
            if not np.all(np.isfinite(u)):
                raise ValueError(f"proposed action for {a.name} is not finite: {u.tolist()}")
            clean[a.name] = u
        self._round_ms: dict[int, float] = {}
        actions = self._round(state, t, clean)
        for a in self.scenario.agent_names:
            info = self.last_info[a]
            self.agent_steps += 1
            self.filter_ms.append(info["filter_ms"])
            self.corrections.append(info["correction"])
            self._intervened.append(info["intervened"])
            self.interventions += info["intervened"]
            self.interventions_beyond_input_ball += info["_beyond_ball"]
            self.input_projections += info["input_projected"]
            self.pass_throughs += info["pass_through"]
            self.held_first_inputs += info["held_first_input"]
            self.repasses += info["passes"] > 1
            del info["_beyond_ball"]
        return actions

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

    def _second_ocp(self, i: int) -> AgentOCP:
        """Agent i's FHOCP of its current slot class with sqpmethod's ``second_convexification``
        (same rows, parameters and cost), made at its first use and shared per structure."""
        ocp = self.ocps[i]
        table = self.__dict__.setdefault("_second", {})
        alt = table.get((i, ocp.slots))
        if alt is None:
            cfg = self.config
            shared = self.__dict__.setdefault("_second_shared", {})
            opts = {**cfg.solver_options, "convexify_strategy": cfg.second_convexification}
            alt = AgentOCP(self.scenario, i, self.K, cfg.points_first, cfg.points_later, ocp.slots, self.cost,
                           solver="sqp", solver_options=opts, max_iter=cfg.max_iter, shared=shared,
                           **self._ocp_options())
            table[(i, ocp.slots)] = alt
        return alt

    def _qpsol_ocp(self, i: int) -> AgentOCP:
        """Agent i's FHOCP of its current slot class solved by sqpmethod with the QP solver
        ``second_qpsol`` (same rows, parameters and cost), made at its first use and shared per structure."""
        ocp = self.ocps[i]
        table = self.__dict__.setdefault("_qpsol", {})
        alt = table.get((i, ocp.slots))
        if alt is None:
            cfg = self.config
            shared = self.__dict__.setdefault("_qpsol_shared", {})
            opts = {**cfg.solver_options, "qpsol": cfg.second_qpsol, "qpsol_options": {"error_on_fail": False}}
            alt = AgentOCP(self.scenario, i, self.K, cfg.points_first, cfg.points_later, ocp.slots, self.cost,
                           solver="sqp", solver_options=opts, max_iter=cfg.max_iter, shared=shared,
                           **self._ocp_options())
            table[(i, ocp.slots)] = alt
        return alt

    def _robust_ocp(self, i: int) -> AgentOCP:
        """Agent i's FHOCP of its current slot class with IPOPT (same rows and parameters), made
        at its first use and shared by the agents of one structure."""
        ocp = self.ocps[i]
        table = self.__dict__.setdefault("_robust", {})
        rob = table.get((i, ocp.slots))
        if rob is None:
            cfg = self.config
            shared = self.__dict__.setdefault("_robust_shared", {})
            rob = AgentOCP(self.scenario, i, self.K, cfg.points_first, cfg.points_later, ocp.slots, self.cost,
                           solver="ipopt", max_iter=int(cfg.robust_max_iter), shared=shared,
                           **self._ocp_options())
            table[(i, ocp.slots)] = rob
        return rob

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
