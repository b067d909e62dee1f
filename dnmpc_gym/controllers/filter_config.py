"""The safety filter's settings (:class:`SafetyFilterConfig`) and the constants its checks use.

How the settings act is told in :mod:`dnmpc_gym.controllers.safety_filter`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from dnmpc_gym.controllers.dnmpc import DNMPCConfig, config_dict

__all__ = ["PASS_THROUGH_TOL", "SafetyFilterConfig"]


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
            before solving (see :mod:`~dnmpc_gym.controllers.safety_filter`).
        warm_start: ``"previous_then_proposal"`` (default: solve from the
            previous plan shifted; if that fails, once more with
            ``proj(u_prop)`` in slot 0), ``"previous"`` or ``"proposal"``
            (only the one start).
        repass_on_stop: when an agent falls back to the stop after agents
            earlier in the round planned against its previous plan, solve the
            round again with the stop published (see ``_Coordinator._round``).
        verify_round: after the round, check every agent's applied interval against
            the plans the others finally published (this period's, age 0) and solve
            again, against those, the agents whose rows fail (see
            :meth:`~dnmpc_gym.controllers.safety_filter.SafetyFilter._verify`).
        tail_reference: ``"proposal"`` (the default): regularise ``u_1 .. u_{K-1}`` toward the
            proposer's own plan when it gives one (a stop otherwise); ``"stop"``: always toward
            zero (the filter before the policy hook). See :mod:`~dnmpc_gym.controllers.safety_filter`.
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
            try). The filter's own is ``"regularize"`` (see :mod:`~dnmpc_gym.controllers.safety_filter`), which solves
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
