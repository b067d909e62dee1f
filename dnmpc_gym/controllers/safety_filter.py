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

from typing import Any

import casadi as ca
import numpy as np

from dnmpc_gym.controllers.dnmpc import _Coordinator
from dnmpc_gym.controllers.filter_config import _TAIL_REFERENCES, _WARM_STARTS, SafetyFilterConfig
from dnmpc_gym.controllers.filter_config import PASS_THROUGH_TOL as PASS_THROUGH_TOL  # re-exported
from dnmpc_gym.controllers.filter_projection import FilterProjection
from dnmpc_gym.controllers.filter_projection import _ball as _ball  # re-exported
from dnmpc_gym.controllers.filter_report import FilterReport
from dnmpc_gym.controllers.filter_round import FilterRoundCheck

__all__ = ["SafetyFilter", "SafetyFilterConfig"]


class SafetyFilter(FilterReport, FilterRoundCheck, FilterProjection, _Coordinator):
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
