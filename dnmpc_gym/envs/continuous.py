"""Continuous-time spec checks: the smallest clearance over the whole control period.

The environment integrates each control period in ``S`` sub-steps of ``dt``
seconds, with the input ``u_i`` held over the period and the disturbance
``w_i`` held over each sub-step. Checking the specs only at the sub-step
states misses what happens between them (two unicycles crossing head-on at
30 m/s relative can overlap by 11 mm between two samples that both look
clear). This module decides every spec over the continuous period.

**What "the motion between sub-steps" is.** Within sub-step ``s`` the motion
is the model's exact flow from the sub-step's start state ``x_s`` (the state
the simulator's RK4 produced) with ``u_i`` and ``w_{s,i}`` held: the single
integrator moves on the segment ``p_s + (u + w) tau``; the unicycle turns at
the constant rate ``Omega = omega + w3`` and its position is an arc plus the
drift ``(w1, w2) tau`` (:meth:`~dnmpc_gym.dynamics.Unicycle.substep_position`).
The exact flow's end point and the RK4 end point ``x_{s+1}`` differ by about
1e-10 m for the unicycle (not at all for the single integrator); the checked
set is the union of the exact arcs and the RK4 states ``x_0 .. x_S``, so the
continuous clearance is never larger than the sampled one.

**How it is decided cheaply.** For every sub-step and every column of the
flat layout (agent ``i`` against: N agent columns, N neighbour columns, L
obstacles, 1 boundary; ``clearance = sign * distance + offset`` with ``sign``
+1 keep-out, -1 keep-in), take the chord between the relative positions at
the sub-step's start and end. The true relative position deviates from the
chord by at most ``e = dt^2 / 8 (A_i + A_j)`` where ``A = max |p''|`` (0 for the
single integrator, ``|v| |omega + w3|`` for the unicycle; 0 for an obstacle or
the workspace centre). So a keep-out column's distance over the sub-step is at
least (distance from the origin to the chord segment) - ``e``, and a keep-in
column's is at most max(end-point distances) + ``e`` (the norm is convex on
the chord); both are sharpened with the deviation profile ``lam (1 - lam) K``
(``K = dt^2 A / 2``, zero at the ends) and the tangents of the chord's norm at
its ends, so a sub-step over which the clearance moves monotonically is
decided by its end points. For two unicycles the relative curvature bound is
the smaller of ``A_i + A_j`` and ``|a_i(0) - a_j(0)| + dt (|v_i| Omega_i^2 +
|v_j| Omega_j^2)`` (agents turning alike curve alike).

The search is a branch and bound per (agent, spec): only the minimum over
the spec's columns is reported, so a region whose certified lower bound is
``>= U - tol`` (``U`` the running minimum, an exact value of the motion) needs
no refinement. ``U`` starts at the columns' values at the period's ends; a
column is decided for the whole period when ``(V_0 + V_S - vp h - J) / 2 >=
U - tol`` (``vp`` the pair's speed bound ``|v| + |(w1, w2)|`` or ``|u + w|``,
``J`` the summed jumps below); the others get their sub-step values (``U``
drops to the sampled minimum); then a sub-step is decided by the cheapest
bound that suffices: the speed bound from its start ``V_s - vp dt`` or from
both ends ``(V_s + V_{s+1} - vp dt - e_s) / 2`` (keep-in: or the larger end
distance plus the chord's deviation ``K / 4 + e_s``), the chord in squares
(keep-out: the segment's distance from the origin against the threshold plus
``K / 4 + e_s``, no root), the chord bound with ``A_i + A_j``, with the
tighter curvature (a column's sub-steps are first screened by its end-state test with the period's bounds,
two comparisons each; a sub-step whose start is its minimum, certified by the second-order model at the
start below, needs no refinement). The rest are refined: Newton's method on ``h' = 2 r . r'``
(``h = |r|^2``, exact closed-form ``r``, ``r'``, ``r''``) finds the sub-step's
stationary point ``t*``, and the second-order Taylor model of ``h`` at ``t*``
with the remainder ``H3 |d|^3 / 6`` (``H3 = 2 (3 vp A + D J)`` bounds the third
derivative of ``h`` over the sub-step from the speed bound ``vp``, the
curvature bound ``A``, ``D >= |r|`` and the jerk bound ``J = sum |v|
Omega^2``) certifies the extremum in one step where ``sgn h''(t*) / 2 >= H3
|d| / 6`` over the interval; only where it does not are the intervals
bisected (the exact positions evaluated at the split times and at the chord's
closest point, the model tried again on each piece) until the minimum is
known to ``tol`` (1e-6 m). When both parties move on segments (``e = 0``) the
chord *is* the motion and its closest point is exact. An agent pair's two
columns ``(i, j)`` and ``(j, i)`` with the same offset are one function:
refined once, against the larger of the two running minima (valid for both),
and searched once for their first crossing. ``e_s`` bounds the jump between
the exact arc's end and the next RK4 state: RK4 on the unicycle's held-input
motion is Simpson's rule on its velocity, so the jump is at most ``dt^5 /
2880 |v| Omega^4`` plus rounding (0 plus rounding for the single integrator).
The violation flags and times are then searched only where a sub-step's bound
does not already clear 0.

Result per (spec, agent): ``clearance`` with ``true_min <= clearance <=
true_min + tol`` (metres), the time of the first violation (the earliest
time in the period at which the spec's clearance is ``<= 0``, to
:data:`TIME_TOLERANCE` seconds: in a sub-step whose end is violated by
bracketed Newton's method on ``sgn (|r|^2 - off^2)`` from the secant's zero,
certified by the same Taylor model (violated at the time returned, clear up
to the tolerance before it), otherwise, or where that certificate fails, by a
left-first search that moves past the stretches a bound proves clear and
halves the rest), the other party of
that first violation, and the other party of the minimum.

**Back-ends.** The branch and bound is one set of plain functions (``math``
module, loops, numbers for the helpers' arguments) that run as plain Python
on the numpy reference path and numba-compiled on the fast path (scratch
allocated once per batch); the sub-step values are vectorised numpy on the
reference path, with the same arithmetic, so both paths return bit-identical
numbers.

**Models.** The closed form exists for :class:`~dnmpc_gym.dynamics.SingleIntegrator`
(positions of 1 to 3 dimensions) and :class:`~dnmpc_gym.dynamics.Unicycle`. A
:class:`~dnmpc_gym.dynamics.Dynamics` subclass without one is refused by
:func:`model_codes` with a :class:`ContinuousTimeUnavailable` error that names
the agent and the model; callers (the environment) then fall back to the
sub-step check and say so.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dnmpc_gym.constraints import ConstraintSet
from dnmpc_gym.dynamics import Dynamics, SingleIntegrator, Unicycle
from dnmpc_gym.envs._ct_loops import (
    _FAST_BATCH,
    HAVE_NUMBA,
    _fast,
    _period_numpy,
    _scratch,
)
from dnmpc_gym.envs._ct_scalar import (
    MODEL_SINGLE_INTEGRATOR,
    MODEL_UNICYCLE,
    TIME_TOLERANCE,
    TOLERANCE,
)

__all__ = [
    "TOLERANCE",
    "TIME_TOLERANCE",
    "MODEL_SINGLE_INTEGRATOR",
    "MODEL_UNICYCLE",
    "ContinuousTimeUnavailable",
    "model_codes",
    "period_clearances",
    "PeriodClearances",
    "ColumnLayout",
    "ContinuousChecker",
    "BatchChecker",
    "column_blocks",
    "HAVE_NUMBA",
]


class ContinuousTimeUnavailable(ValueError):
    """A model has no closed-form motion within a sub-step, so the continuous check cannot run."""


def model_codes(dynamics: Sequence[Dynamics], agent_names: Sequence[str] | None = None) -> np.ndarray:
    """``(N,)`` int64 model code per agent for :func:`period_clearances`.

    Raises :class:`ContinuousTimeUnavailable` naming the agent and the model
    when a model has no closed form (only the single integrator, in 1 to 3
    dimensions, and the unicycle have one).
    """
    names = list(agent_names) if agent_names is not None else [f"agent_{i}" for i in range(len(dynamics))]
    out = np.empty(len(dynamics), dtype=np.int64)
    for i, d in enumerate(dynamics):
        if isinstance(d, Unicycle):
            out[i] = MODEL_UNICYCLE
        elif isinstance(d, SingleIntegrator) and d.position_dim <= 3:
            out[i] = MODEL_SINGLE_INTEGRATOR
        elif isinstance(d, SingleIntegrator):
            raise ContinuousTimeUnavailable(
                f"{names[i]} is a single integrator in {d.position_dim} dimensions; continuous-time checks "
                "support positions of 1 to 3 dimensions (the environment falls back to checking the sub-step "
                "states)"
            )
        else:
            raise ContinuousTimeUnavailable(
                f"{names[i]} has dynamics {d!r}, which has no closed-form motion within a sub-step; "
                "continuous-time checks support the single integrator and the unicycle "
                "(the environment falls back to checking the sub-step states)"
            )
    return out


class BatchChecker:
    """The continuous-time check of a batched engine's copies (one team, each copy its own geometry).

    Args:
        dynamics: the agents' models (:class:`ContinuousTimeUnavailable` if one
            has no closed form).
        layout: the team's :class:`~dnmpc_gym.constraints.ClearanceLayout`
            (signs, sources, spec blocks, parties; the per-copy offsets and
            targets are given to :meth:`check`).
        xo, uo: ``(N + 1,)`` offsets of the agents' states and inputs in the
            flat arrays (agents of different sizes are padded per call).
        backend: ``"numba"`` or ``"numpy"`` (bit-identical).
        tol: clearance tolerance (m).
    """

    def __init__(self, dynamics: Sequence[Dynamics], layout: Any, xo: np.ndarray, uo: np.ndarray,
                 backend: str = "numba", agent_names: Sequence[str] | None = None, tol: float = TOLERANCE) -> None:
        if backend not in ("numpy", "numba"):
            raise ValueError(f"backend must be 'numpy' or 'numba', got {backend!r}")
        self.model = model_codes(dynamics, agent_names)
        self.layout = layout
        self.block = column_blocks(layout.starts, layout.ends)
        self.xo = np.asarray(xo, dtype=np.int64)
        self.uo = np.asarray(uo, dtype=np.int64)
        self.N = len(dynamics)
        self.padded = len(set(np.diff(self.xo).tolist())) > 1 or len(set(np.diff(self.uo).tolist())) > 1
        self.nx = int(np.diff(self.xo).max())
        self.nu = int(np.diff(self.uo).max())
        self.backend = backend
        self.tol = float(tol)
        self._args = (self.model, self.nx, self.nu, None, None, np.ascontiguousarray(layout.sign, dtype=float),
                      np.ascontiguousarray(layout.source, dtype=np.int64), self.block,
                      np.ascontiguousarray(layout.starts, dtype=np.int64),
                      np.ascontiguousarray(layout.ends, dtype=np.int64),
                      np.ascontiguousarray(layout.party, dtype=np.int64), self.tol, TIME_TOLERANCE)
        if backend == "numba":
            _fast()

    def _pad(self, traj: np.ndarray, U: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        N, nxm, num = self.N, self.nx, self.nu
        J, S1 = traj.shape[:2]
        tp = np.zeros((J, S1, N * nxm))
        up = np.zeros((J, N * num))
        wp = np.zeros((J, S1 - 1, N * nxm))
        for i in range(N):
            a, b = int(self.xo[i]), int(self.xo[i + 1])
            tp[:, :, i * nxm : i * nxm + b - a] = traj[:, :, a:b]
            wp[:, :, i * nxm : i * nxm + b - a] = W[:, :, a:b]
            c, d = int(self.uo[i]), int(self.uo[i + 1])
            up[:, i * num : i * num + d - c] = U[:, c:d]
        return tp, up, wp

    def check(self, idx: np.ndarray, traj: np.ndarray, U: np.ndarray, W: np.ndarray, dt: float, t0: np.ndarray,
              offset: np.ndarray, targets: np.ndarray, clearance: np.ndarray, other: np.ndarray,
              violation_time: np.ndarray, first_substep: np.ndarray) -> None:
        """Decide the copies ``idx`` over their continuous period; write rows ``idx`` of the outputs.

        Args:
            idx: ``(J,)`` copy indices; ``traj`` ``(J, S + 1, sum n_x)``,
                ``U`` ``(J, sum m)``, ``W`` ``(J, S, sum n_x)``: those copies'
                sub-step states (row 0 the start), inputs and disturbances.
            dt: sub-step (s); ``t0`` ``(B,)`` period start times (s).
            offset ``(B, N, M)``, targets ``(B, L + 1, n)``: every copy's geometry.
            clearance, other, violation_time, first_substep: ``(B, 4, N)``
                outputs: the continuous minimum (m), the other party of the
                first violation (-1 where none), its absolute time (s, ``inf``
                where none) and sub-step (1..S, -1). Copies with a non-finite
                entry are left as they are.
        """
        if self.padded:
            traj, U, W = self._pad(traj, U, W)
        B = clearance.shape[0]
        N = self.N
        a = self._args
        if self.backend == "numba":
            if not _FAST_BATCH:  # e.g. unpickled in a new process
                _fast()
            scratch = self.__dict__.get("_scratch")
            S = W.shape[1]
            if (scratch is None or scratch[0].shape[0] != B or scratch[2][0].shape != (N, N + targets.shape[1], S + 1)
                    or scratch[2][3].shape != (S, N, offset.shape[2])):  # the kernel's unused outputs and scratch, kept
                scratch = self._scratch = (np.empty((B, 4, N)), np.empty((B, 4, N), dtype=np.int64),
                                           _scratch(S, N, offset.shape[2], targets.shape[2], targets.shape[1]))
            if not (type(idx) is np.ndarray and type(t0) is np.ndarray and idx.dtype == np.int64
                    and idx.flags.c_contiguous and traj.flags.c_contiguous
                    and U.flags.c_contiguous and W.flags.c_contiguous and t0.dtype == np.float64
                    and t0.flags.c_contiguous):
                idx, traj, U, W = (np.ascontiguousarray(idx, dtype=np.int64), np.ascontiguousarray(traj),
                                   np.ascontiguousarray(U), np.ascontiguousarray(W))
                t0 = np.ascontiguousarray(t0, dtype=float)
            _FAST_BATCH[0](idx, traj, U, W, float(dt), a[0], a[1], a[2], targets, offset, *a[5:], t0, clearance,
                           scratch[0], other, scratch[1], violation_time, first_substep, scratch[2])
            return
        S = W.shape[1]
        for j, b in enumerate(np.asarray(idx).tolist()):
            if not (np.isfinite(traj[j]).all() and np.isfinite(U[j]).all() and np.isfinite(W[j]).all()):
                continue
            fixed = np.ascontiguousarray(targets[b].T)
            clear, tf, who_first, _ = _period_numpy(a[0], traj[j].reshape(S + 1, N, self.nx),
                                                    U[j].reshape(N, self.nu), W[j].reshape(S, N, self.nx), float(dt),
                                                    fixed, offset[b], *a[5:])
            clearance[b] = clear
            other[b] = who_first
            hit = tf >= 0.0
            violation_time[b] = np.where(hit, t0[b] + tf, np.inf)
            first_substep[b] = np.where(hit, np.minimum(np.floor(tf / dt).astype(np.int64) + 1, S), -1)


# ---------------------------------------------------------------------------
# Public entry points
# ---------------------------------------------------------------------------
@dataclass(frozen=True)
class ColumnLayout:
    """The flat (agent x other party) layout of the specs, as the kernels read it.

    N agents, L obstacles, n position dimensions, ``M = 2N + L + 1`` columns
    (N agent-agent, N connectivity, L obstacles, 1 boundary) and ``T = N + L +
    1`` targets (the agents, the obstacle centres, the workspace centre).

    Attributes:
        fixed: ``(n, L + 1)`` float, coordinate-major fixed targets (obstacle
            centres, then the workspace centre), metres.
        offset: ``(N, M)`` float: clearance = sign * distance + offset
            (metres, ``+inf`` where there is nothing to check: i = j, j not a
            neighbour).
        sign: ``(M,)`` float, +1 keep-out, -1 keep-in.
        source: ``(M,)`` int64, target of each column (``< N``: an agent).
        block: ``(M,)`` int64, spec of each column (0..3, SAFETY_SPECS order).
        starts, ends: ``(4,)`` int64, column range of each spec.
        party: ``(M,)`` int64, other party of each column (agent or obstacle
            index, -1 for the boundary).
    """

    fixed: np.ndarray
    offset: np.ndarray
    sign: np.ndarray
    source: np.ndarray
    block: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    party: np.ndarray

    @classmethod
    def from_constraints(cls, constraints: ConstraintSet, margin: float = 0.0) -> ColumnLayout:
        """The layout of a :class:`~dnmpc_gym.constraints.ConstraintSet` (``margin`` added on the safe side),
        from its :meth:`~dnmpc_gym.constraints.ConstraintSet.layout`."""
        return cls.from_layout(constraints.layout(margin))

    @classmethod
    def from_layout(cls, lay: Any, offset: np.ndarray | None = None, targets: np.ndarray | None = None
                    ) -> ColumnLayout:
        """From a :class:`~dnmpc_gym.constraints.ClearanceLayout` (optionally another copy's ``offset``
        ``(N, M)`` and ``targets`` ``(L + 1, n)``)."""
        offset = lay.offset if offset is None else offset
        targets = lay.targets if targets is None else targets
        return cls(
            fixed=np.ascontiguousarray(np.asarray(targets, dtype=float).T),
            offset=np.ascontiguousarray(offset, dtype=float),
            sign=np.ascontiguousarray(lay.sign, dtype=float),
            source=np.ascontiguousarray(lay.source, dtype=np.int64),
            block=column_blocks(lay.starts, lay.ends),
            starts=np.ascontiguousarray(lay.starts, dtype=np.int64),
            ends=np.ascontiguousarray(lay.ends, dtype=np.int64),
            party=np.ascontiguousarray(lay.party, dtype=np.int64),
        )


def column_blocks(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """``(M,)`` int64: the spec (0..3) of each column, from the specs' column ranges."""
    block = np.empty(int(ends[-1]), dtype=np.int64)
    for b in range(4):
        block[int(starts[b]) : int(ends[b])] = b
    return block


@dataclass(frozen=True)
class PeriodClearances:
    """Result of :func:`period_clearances` for one copy (all ``(4, N)``, SAFETY_SPECS order).

    Attributes:
        clearance: smallest clearance over the continuous period (m), within
            ``[true, true + tol]``; ``+inf`` where the spec has nothing to
            check; NaN everywhere if any input is not finite.
        first_violation_time: earliest time in the period (s from its start)
            at which the spec's clearance is ``<= 0``, to :data:`TIME_TOLERANCE`
            (at most that late); -1 where the spec holds.
        first_violation_party: other party of that first violation (agent or
            obstacle index, -1 for the boundary or none).
        minimum_party: other party of the minimum (agent or obstacle index, -1
            for the boundary or none).
    """

    clearance: np.ndarray
    first_violation_time: np.ndarray
    first_violation_party: np.ndarray
    minimum_party: np.ndarray


def period_clearances(
    states: np.ndarray,
    inputs: np.ndarray,
    disturbances: np.ndarray,
    dt: float,
    model: np.ndarray,
    layout: ColumnLayout,
    tol: float = TOLERANCE,
    backend: str = "numpy",
) -> PeriodClearances:
    """The specs of one copy decided over one continuous control period.

    Args:
        states: ``(S + 1, N, n_x)`` float: the state at the period's start and
            at the end of each of the S sub-steps (the simulator's RK4 states;
            angles wrapped or not). The first ``n`` components are the position
            (metres); for the unicycle the third is the heading (rad).
        inputs: ``(N, m)`` float, the input held over the period (unicycle
            ``[v, omega]`` in m/s and rad/s; single integrator the velocity).
        disturbances: ``(S, N, n_x)`` float, the disturbance held over each
            sub-step (added to the state derivative).
        dt: sub-step length, seconds.
        model: ``(N,)`` int64 model codes (:func:`model_codes`); agents with
            different state sizes are padded to the largest ``n_x``/``m``.
        layout: the specs' :class:`ColumnLayout`.
        tol: clearance tolerance, metres (> 0).
        backend: ``"numpy"`` (the reference) or ``"numba"``; bit-identical.

    Returns: a :class:`PeriodClearances`.
    """
    if backend not in ("numpy", "numba"):
        raise ValueError(f"backend must be 'numpy' or 'numba', got {backend!r}")
    if not tol > 0.0:
        raise ValueError(f"tol must be a positive number of metres, got {tol!r}")
    states = np.ascontiguousarray(states, dtype=float)
    inputs = np.ascontiguousarray(inputs, dtype=float)
    disturbances = np.ascontiguousarray(disturbances, dtype=float)
    S1, N, _ = states.shape
    if disturbances.shape[:2] != (S1 - 1, N) or inputs.shape[0] != N or model.shape != (N,):
        raise ValueError(
            f"shapes do not match: states {states.shape} (S + 1, N, n_x), disturbances {disturbances.shape} "
            f"(S, N, n_x), inputs {inputs.shape} (N, m), model {model.shape} (N,)"
        )
    if not (np.isfinite(states).all() and np.isfinite(inputs).all() and np.isfinite(disturbances).all()):
        nan = np.full((4, N), np.nan)
        neg = np.full((4, N), -1, dtype=np.int64)
        return PeriodClearances(nan, nan.copy(), neg, neg.copy())
    lo = layout
    args = (model, states, inputs, disturbances, float(dt), lo.fixed, lo.offset, lo.sign, lo.source, lo.block,
            lo.starts, lo.ends, lo.party, float(tol), TIME_TOLERANCE)
    fn = _fast() if backend == "numba" else _period_numpy
    clear, t_first, who_first, who = fn(*args)
    return PeriodClearances(clear, t_first, who_first, who)


class ContinuousChecker:
    """Continuous-time spec checks for one scenario (binds the layout and the model codes).

    Args:
        constraints: the scenario's :class:`~dnmpc_gym.constraints.ConstraintSet`.
        dynamics: the agents' models (raises :class:`ContinuousTimeUnavailable`
            for a model without a closed form).
        margin: added to every bound on the safe side (0: the paper's specs).
        tol: clearance tolerance, metres.
        backend: ``"numpy"`` or ``"numba"``.
    """

    def __init__(self, constraints: ConstraintSet, dynamics: Sequence[Dynamics], margin: float = 0.0,
                 tol: float = TOLERANCE, backend: str = "numpy") -> None:
        self.layout = ColumnLayout.from_constraints(constraints, margin)
        self.model = model_codes(dynamics, constraints.agent_names)
        self.nx = max(d.state_dim for d in dynamics)
        self.nu = max(d.input_dim for d in dynamics)
        self.tol = float(tol)
        self.backend = backend

    def period(self, states: np.ndarray, inputs: np.ndarray, disturbances: np.ndarray, dt: float) -> PeriodClearances:
        """:func:`period_clearances` with this scenario's layout (shapes as there)."""
        return period_clearances(states, inputs, disturbances, dt, self.model, self.layout, self.tol, self.backend)
