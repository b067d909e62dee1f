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
|v_j| Omega_j^2)`` (agents turning alike curve alike). Before any chord, a
column is skipped when its start value minus the period's speed bound
(``|v| + |(w1, w2)|``, ``|u + w|``) times ``h`` cannot reach the current
minimum of the (agent, spec) minus the tolerance, and a sub-step when its
start value minus the speed bound times ``dt`` cannot. The rest are bisected
(the exact closed-form positions are evaluated at the split times and at the
chord's closest point) until the minimum is known to ``tol`` (1e-6 m). When
both parties move on segments (``e = 0``) the chord *is* the motion and its
closest point is exact.

Result per (spec, agent): ``clearance`` with ``true_min <= clearance <=
true_min + tol`` (metres), the time of the first violation (the earliest
time in the period at which the spec's clearance is ``<= 0``, found by a
left-first bisection to :data:`TIME_TOLERANCE` seconds), the other party of
that first violation, and the other party of the minimum.

**Back-ends.** The refinement is one set of scalar functions (``math``
module, plain loops) that run as plain Python on the numpy reference path
and numba-compiled on the fast path; the screening of all sub-steps and
columns is vectorised numpy on the reference path and a loop on the fast
path, with the same arithmetic, so both paths return bit-identical numbers.

**Models.** The closed form exists for :class:`~dnmpc_gym.dynamics.SingleIntegrator`
(any dimension) and :class:`~dnmpc_gym.dynamics.Unicycle`. A
:class:`~dnmpc_gym.dynamics.Dynamics` subclass without one is refused by
:func:`model_codes` with a :class:`ContinuousTimeUnavailable` error that names
the agent and the model; callers (the environment) then fall back to the
sub-step check and say so.
"""

from __future__ import annotations

import math
import types
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dnmpc_gym.constraints import ConstraintSet
from dnmpc_gym.dynamics import Dynamics, SingleIntegrator, Unicycle

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False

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

#: Clearance tolerance (m): the reported minimum is within this of the true one (never above it by more).
TOLERANCE = 1e-6
#: Time tolerance (s) of the first violation time.
TIME_TOLERANCE = 1e-9

MODEL_SINGLE_INTEGRATOR = 0
MODEL_UNICYCLE = 1

#: margin (m) of the sub-step screen of the first-violation search: far above the rounding of the
#: positions (~1e-14 m), so a screened sub-step is one the bisection would find no violation in
_SCREEN_MARGIN = 1e-9
_MAX_DEPTH = 60  # bisection depth guard (never reached with finite data: e shrinks by 4 per level)


class ContinuousTimeUnavailable(ValueError):
    """A model has no closed-form motion within a sub-step, so the continuous check cannot run."""


def model_codes(dynamics: Sequence[Dynamics], agent_names: Sequence[str] | None = None) -> np.ndarray:
    """``(N,)`` int64 model code per agent for :func:`period_clearances`.

    Raises :class:`ContinuousTimeUnavailable` naming the agent and the model
    when a model has no closed form (only the single integrator and the
    unicycle have one).
    """
    names = list(agent_names) if agent_names is not None else [f"agent_{i}" for i in range(len(dynamics))]
    out = np.empty(len(dynamics), dtype=np.int64)
    for i, d in enumerate(dynamics):
        if isinstance(d, Unicycle):
            out[i] = MODEL_UNICYCLE
        elif isinstance(d, SingleIntegrator):
            out[i] = MODEL_SINGLE_INTEGRATOR
        else:
            raise ContinuousTimeUnavailable(
                f"{names[i]} has dynamics {d!r}, which has no closed-form motion within a sub-step; "
                "continuous-time checks support the single integrator and the unicycle "
                "(the environment falls back to checking the sub-step states)"
            )
    return out


# ---------------------------------------------------------------------------
# Scalar functions (plain Python on the reference path, numba-compiled on the fast path)
# ---------------------------------------------------------------------------
def _sinc(a):
    """``sin(a) / a`` (1 at 0), accurate to rounding for every ``a``."""
    if abs(a) < 1e-3:
        a2 = a * a
        return 1.0 - a2 / 6.0 * (1.0 - a2 / 20.0)
    return math.sin(a) / a


def _position(model, n, states, inputs, dists, s, i, tau, out, o):
    """Writes the exact position of agent ``i`` at ``tau`` seconds into sub-step ``s`` into ``out[o, :n]``."""
    if model[i] == 1:  # unicycle: arc plus drift
        rate = inputs[i, 1] + dists[s, i, 2]
        half = 0.5 * rate * tau
        c = inputs[i, 0] * tau * _sinc(half)
        ang = states[s, i, 2] + half
        out[o, 0] = states[s, i, 0] + dists[s, i, 0] * tau + c * math.cos(ang)
        out[o, 1] = states[s, i, 1] + dists[s, i, 1] * tau + c * math.sin(ang)
    else:  # single integrator: segment
        for k in range(n):
            out[o, k] = states[s, i, k] + (inputs[i, k] + dists[s, i, k]) * tau


def _accel_bound(model, inputs, dists, s, i):
    """``max |p''|`` of agent ``i`` over sub-step ``s`` (m/s^2)."""
    if model[i] == 1:
        return abs(inputs[i, 0]) * abs(inputs[i, 1] + dists[s, i, 2])
    return 0.0


def _relative(model, n, N, states, inputs, dists, fixed, s, i, src, tau, wk, row):
    """``wk[row] = p_i(tau) - q(tau)``: ``q`` is agent ``src`` (``src < N``) or the fixed target ``src - N``.

    ``wk`` is an ``(R, n)`` work array whose rows 0 and 1 are scratch.
    """
    _position(model, n, states, inputs, dists, s, i, tau, wk, 0)
    if src < N:
        _position(model, n, states, inputs, dists, s, src, tau, wk, 1)
        for k in range(n):
            wk[row, k] = wk[0, k] - wk[1, k]
    else:
        for k in range(n):
            wk[row, k] = wk[0, k] - fixed[k, src - N]


def _norm(r, o, n):
    """Euclidean norm of row ``o`` of ``r`` (first ``n`` entries)."""
    acc = r[o, 0] * r[o, 0]
    for k in range(1, n):
        acc = acc + r[o, k] * r[o, k]
    return math.sqrt(acc)


def _chord_lower(wk, ia, ib, n, sgn, off, K):
    """Certified lower bound on a column's clearance over an interval (rows ``ia``, ``ib`` of ``wk``:
    the relative positions at its ends).

    ``K = w^2 A / 2`` for an interval of ``w`` seconds and ``A`` the bound on
    the relative position's second derivative: at the fraction ``lam`` of the
    interval the motion is within ``lam (1 - lam) K`` of the chord ``l(lam)``
    (at most ``K / 4 = w^2 A / 8`` at the middle, 0 at the ends).

    Keep-out (``sgn > 0``): the distance is at least ``max`` of three bounds,
    each minimised over ``lam`` in closed form: the chord's distance from the
    origin minus ``K / 4``, and the tangents of the (convex) ``|l|`` at either
    end minus the deviation (so a sub-step over which the distance grows or
    shrinks fast enough is decided by its end points alone). Keep-in: ``|l|``
    is below the line between the end distances, so the distance is at most
    ``max_lam (1 - lam) d_a + lam d_b + lam (1 - lam) K``.

    Returns ``(lb, lam)``: the clearance bound (m) and, keep-out, the chord's
    closest-point parameter in [0, 1] (0.5 keep-in).
    """
    da = _norm(wk, ia, n)
    db = _norm(wk, ib, n)
    if sgn > 0:
        dd = 0.0
        rd = 0.0
        sd = 0.0
        for k in range(n):
            d = wk[ib, k] - wk[ia, k]
            dd = dd + d * d
            rd = rd + wk[ia, k] * d
            sd = sd + wk[ib, k] * d
        lam = 0.0
        if dd > 0.0:
            lam = -rd / dd
            if lam < 0.0:
                lam = 0.0
            elif lam > 1.0:
                lam = 1.0
        acc = 0.0
        for k in range(n):
            c = wk[ia, k] + lam * (wk[ib, k] - wk[ia, k])
            acc = acc + c * c
        best = math.sqrt(acc) - 0.25 * K
        # Tangent at the start: |l(lam)| >= d_a + lam sa, sa = (ra . D) / d_a; minus lam (1 - lam) K.
        if da > 0.0:
            sa = rd / da
            x = 0.5 * (K - sa) / K if K > 0.0 else (0.0 if sa >= 0.0 else 1.0)
            x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
            v = da + x * sa - x * (1.0 - x) * K
            if v > best:
                best = v
        # Tangent at the end: |l(lam)| >= d_b + (1 - lam) sb, sb = -(rb . D) / d_b.
        if db > 0.0:
            sb = -sd / db
            y = 0.5 * (K - sb) / K if K > 0.0 else (0.0 if sb >= 0.0 else 1.0)  # y = 1 - lam
            y = 0.0 if y < 0.0 else (1.0 if y > 1.0 else y)
            v = db + y * sb - y * (1.0 - y) * K
            if v > best:
                best = v
        return best + off, lam
    # Keep-in: f(lam) = d_a + lam (d_b - d_a + K) - lam^2 K, concave.
    g = db - da + K
    x = 0.5 * g / K if K > 0.0 else (1.0 if g > 0.0 else 0.0)
    x = 0.0 if x < 0.0 else (1.0 if x > 1.0 else x)
    big = da + x * g - x * x * K
    return -big + off, 0.5


def _speed_bounds(model, n, inputs, dists, vmax):
    """``vmax[i]``: bound on agent ``i``'s speed |p'| over the period (m/s): ``|u + w|`` for the single
    integrator, ``|v| + |(w1, w2)|`` for the unicycle, the largest over the sub-steps."""
    for i in range(vmax.shape[0]):
        best = 0.0
        for s in range(dists.shape[0]):
            if model[i] == 1:
                v = abs(inputs[i, 0]) + math.sqrt(dists[s, i, 0] * dists[s, i, 0] + dists[s, i, 1] * dists[s, i, 1])
            else:
                acc = 0.0
                for k in range(n):
                    q = inputs[i, k] + dists[s, i, k]
                    acc = acc + q * q
                v = math.sqrt(acc)
            if v > best:
                best = v
        vmax[i] = best


def _pair_accel(model, states, inputs, dists, s, i, src, N, dt):
    """Bound on the second derivative of the relative position ``p_i - q`` over sub-step ``s`` (m/s^2).

    ``A_i`` against a fixed target. Against agent ``j`` the smaller of
    ``A_i + A_j`` and ``|a_i(0) - a_j(0)| + dt (|v_i| Omega_i^2 + |v_j| Omega_j^2)``:
    the unicycle's ``p'' = v Omega (-sin, cos)(theta)`` turns at ``Omega``, so it
    moves by at most ``|v| Omega^2 t`` (two agents turning alike have almost no
    relative curvature).
    """
    Ai = _accel_bound(model, inputs, dists, s, i)
    if src >= N:
        return Ai
    Aj = _accel_bound(model, inputs, dists, s, src)
    tri = Ai + Aj
    ax = 0.0
    ay = 0.0
    drift = 0.0
    if model[i] == 1:
        om = inputs[i, 1] + dists[s, i, 2]
        c = inputs[i, 0] * om
        ax = -c * math.sin(states[s, i, 2])
        ay = c * math.cos(states[s, i, 2])
        drift = abs(inputs[i, 0]) * om * om
    if model[src] == 1:
        om = inputs[src, 1] + dists[s, src, 2]
        c = inputs[src, 0] * om
        ax = ax + c * math.sin(states[s, src, 2])
        ay = ay - c * math.cos(states[s, src, 2])
        drift = drift + abs(inputs[src, 0]) * om * om
    rot = math.sqrt(ax * ax + ay * ay) + dt * drift
    return rot if rot < tri else tri


def _push(stk_t, stk_r, top, a, b, wk, row_a, row_b, n):
    stk_t[top, 0] = a
    stk_t[top, 1] = b
    for k in range(n):
        stk_r[top, 0, k] = wk[row_a, k]
        stk_r[top, 1, k] = wk[row_b, k]
    return top + 1


def _refine(model, n, N, states, inputs, dists, fixed, dt, s, i, src, sgn, off, tol, U, tU, stk_t, stk_r, wk):
    """Smallest clearance of one (agent, column) over sub-step ``s``, merged into the running minimum.

    ``U`` (m) is the current minimum of the (agent, spec), ``tU`` its time in
    the period (s). Returns ``(U, tU, improved)``: the new minimum, its time
    and whether this column lowered it. On return the column's true minimum
    over the sub-step is ``>= U - tol``.

    ``stk_t`` ``(cap, 2)`` and ``stk_r`` ``(cap, 2, n)`` are the bisection
    stack (interval ends and relative positions there), ``wk`` ``(5, n)``
    scratch.
    """
    A = _pair_accel(model, states, inputs, dists, s, i, src, N, dt)
    t0 = s * dt
    improved = False
    _relative(model, n, N, states, inputs, dists, fixed, s, i, src, 0.0, wk, 3)
    _relative(model, n, N, states, inputs, dists, fixed, s, i, src, dt, wk, 4)
    # End-point values are exact values of the motion.
    va = sgn * _norm(wk, 3, n) + off
    vb = sgn * _norm(wk, 4, n) + off
    if va < U:
        U = va
        tU = t0
        improved = True
    if vb < U:
        U = vb
        tU = t0 + dt
        improved = True
    top = _push(stk_t, stk_r, 0, 0.0, dt, wk, 3, 4, n)
    cap = stk_t.shape[0]
    while top > 0:
        top -= 1
        a = stk_t[top, 0]
        b = stk_t[top, 1]
        for k in range(n):
            wk[3, k] = stk_r[top, 0, k]
            wk[4, k] = stk_r[top, 1, k]
        w = b - a
        K = w * w * 0.5 * A
        lb, lam = _chord_lower(wk, 3, 4, n, sgn, off, K)
        if lb >= U - tol:
            continue
        if K == 0.0:
            if sgn > 0 and lb < U:  # both parties on segments: the chord's closest point is exact
                U = lb
                tU = t0 + a + lam * w
                improved = True
            continue
        if sgn > 0 and 0.0 < lam < 1.0:  # exact value at the chord's closest point
            tc = a + lam * w
            _relative(model, n, N, states, inputs, dists, fixed, s, i, src, tc, wk, 2)
            vc = _norm(wk, 2, n) + off
            if vc < U:
                U = vc
                tU = t0 + tc
                improved = True
            if lb >= U - tol:
                continue
        if not w > dt * 1e-15 or top + 2 > cap:
            # Cannot split further (only with non-finite or absurd data): keep the certified bound.
            if lb < U:
                U = lb
                tU = t0 + a
                improved = True
            continue
        m = a + 0.5 * w
        _relative(model, n, N, states, inputs, dists, fixed, s, i, src, m, wk, 2)
        vm = sgn * _norm(wk, 2, n) + off
        if vm < U:
            U = vm
            tU = t0 + m
            improved = True
        top = _push(stk_t, stk_r, top, m, b, wk, 2, 4, n)  # right half below: the left is refined first
        top = _push(stk_t, stk_r, top, a, m, wk, 3, 2, n)
    return U, tU, improved


def _first_time(model, n, N, states, inputs, dists, fixed, dt, s, i, src, sgn, off, ttol, stk_t, stk_r, wk, vp):
    """Earliest time (s, from the start of sub-step ``s``) at which the column's clearance is ``<= 0``.

    Left-first bisection with the chord bound, to ``ttol`` seconds (the right
    end of the first interval shorter than ``ttol`` whose end is violated, so
    at most ``ttol`` late). ``-1.0`` if there is none in the sub-step.

    ``vp`` bounds the speed of the relative position (m/s): an interval whose end values
    ``v_a``, ``v_b`` give ``(v_a + v_b - vp w) / 2 > _SCREEN_MARGIN`` (the lowest the clearance
    can reach between them) holds no violation and is not bisected (the same result).
    """
    A = _pair_accel(model, states, inputs, dists, s, i, src, N, dt)
    _relative(model, n, N, states, inputs, dists, fixed, s, i, src, 0.0, wk, 3)
    if sgn * _norm(wk, 3, n) + off <= 0.0:
        return 0.0
    _relative(model, n, N, states, inputs, dists, fixed, s, i, src, dt, wk, 4)
    top = _push(stk_t, stk_r, 0, 0.0, dt, wk, 3, 4, n)
    cap = stk_t.shape[0]
    while top > 0:
        top -= 1
        a = stk_t[top, 0]
        b = stk_t[top, 1]
        for k in range(n):
            wk[3, k] = stk_r[top, 0, k]
            wk[4, k] = stk_r[top, 1, k]
        w = b - a
        if (sgn * _norm(wk, 3, n) + off) + (sgn * _norm(wk, 4, n) + off) - vp * w > 2.0 * _SCREEN_MARGIN:
            continue
        lb, lam = _chord_lower(wk, 3, 4, n, sgn, off, w * w * 0.5 * A)
        if lb > 0.0:
            continue
        if w <= ttol or top + 2 > cap:
            if sgn * _norm(wk, 4, n) + off <= 0.0:
                return b
            continue  # a dip smaller than the motion over ttol: within the tolerance
        m = a + 0.5 * w
        _relative(model, n, N, states, inputs, dists, fixed, s, i, src, m, wk, 2)
        top = _push(stk_t, stk_r, top, m, b, wk, 2, 4, n)
        top = _push(stk_t, stk_r, top, a, m, wk, 3, 2, n)
    return -1.0


def _violation_times(model, n, N, states, inputs, dists, fixed, dt, sign, source, offset, starts, ends, party, clear,
                     tmin, ttol, t_first, who_first, stk_t, stk_r, wk, V0, vmax):
    """Fills ``t_first`` / ``who_first`` ``(4, N)`` for every violated (spec, agent) (``clear <= 0``).

    ``V0`` ``(N, M)`` start clearances and ``vmax`` ``(N,)`` speed bounds skip
    the columns that cannot reach 0 within the period.
    """
    S = dists.shape[0]
    h = S * dt
    for b in range(4):
        for i in range(N):
            if not clear[b, i] <= 0.0:
                continue
            found = False
            for s in range(S):
                best_t = -1.0
                best_c = -1
                for c in range(starts[b], ends[b]):
                    off = offset[i, c]
                    if off == math.inf:
                        continue
                    src = source[c]
                    vp = vmax[i] + vmax[src] if src < N else vmax[i]
                    if V0[i, c] - vp * h > 0.0:
                        continue
                    # The sub-step's start value (the exact motion's value at tau = 0) minus the speed
                    # bound over dt: clear of 0 by more than rounding, _first_time would find nothing.
                    acc = 0.0
                    for k in range(n):
                        qk = states[s, src, k] if src < N else fixed[k, src - N]
                        d = states[s, i, k] - qk
                        if k == 0:
                            acc = d * d
                        else:
                            acc = acc + d * d
                    # (once a column of the spec is violated at best_t, only an earlier crossing matters)
                    if sign[c] * math.sqrt(acc) + off - vp * (best_t if best_c >= 0 else dt) > _SCREEN_MARGIN:
                        continue
                    tf = _first_time(model, n, N, states, inputs, dists, fixed, dt, s, i, source[c], sign[c], off,
                                     ttol, stk_t, stk_r, wk, vp)
                    if tf >= 0.0 and (best_c < 0 or tf < best_t):
                        best_t = tf
                        best_c = c
                if best_c >= 0:
                    t_first[b, i] = s * dt + best_t
                    who_first[b, i] = party[best_c]
                    found = True
                    break
            if not found:
                # Only at the final RK4 state, or a dip within the tolerance: the minimum's own time.
                t_first[b, i] = tmin[b, i]
                who_first[b, i] = -1


def _column(model, n, N, states, inputs, dists, fixed, dt, i, src, sg, off, tol, U, tU, vpair, P1, P1done, vals,
            stk_t, stk_r, wk):
    """One (agent, column) over the period, merged into the running minimum ``U`` of its (agent, spec).

    ``vals[0]`` holds the column's clearance at the period's start. Adds the
    RK4 states ``x_1 .. x_S``, then screens every sub-step: skipped if its
    start value minus ``vpair * dt`` (the speed bound) or the chord bound
    cannot go below ``U - tol``, refined otherwise. ``P1`` ``(S, N, n)`` holds
    the closed-form sub-step end positions, computed on demand (``P1done``).
    Returns ``(U, tU, improved)``.
    """
    S = dists.shape[0]
    improved = False
    for s in range(1, S + 1):
        acc = 0.0
        for k in range(n):
            qk = states[s, src, k] if src < N else fixed[k, src - N]
            d = states[s, i, k] - qk
            if k == 0:
                acc = d * d
            else:
                acc = acc + d * d
        v = sg * math.sqrt(acc) + off
        vals[s] = v
        if v < U:
            U = v
            tU = s * dt
            improved = True
    for s in range(S):
        if vals[s] - vpair * dt >= U - tol:
            continue
        if not P1done[s, i]:
            _position(model, n, states, inputs, dists, s, i, dt, P1[s], i)
            P1done[s, i] = True
        if src < N and not P1done[s, src]:
            _position(model, n, states, inputs, dists, s, src, dt, P1[s], src)
            P1done[s, src] = True
        for k in range(n):
            if src < N:
                wk[3, k] = states[s, i, k] - states[s, src, k]
                wk[4, k] = P1[s, i, k] - P1[s, src, k]
            else:
                wk[3, k] = states[s, i, k] - fixed[k, src - N]
                wk[4, k] = P1[s, i, k] - fixed[k, src - N]
        # The cheap curvature bound A_i + A_j first; the tighter one (trigonometry) only if it is needed.
        A = _accel_bound(model, inputs, dists, s, i)
        if src < N:
            A = A + _accel_bound(model, inputs, dists, s, src)
        lb, lam = _chord_lower(wk, 3, 4, n, sg, off, dt * dt * 0.5 * A)
        if lb < U - tol and src < N and A > 0.0:
            A = _pair_accel(model, states, inputs, dists, s, i, src, N, dt)
            lb, lam = _chord_lower(wk, 3, 4, n, sg, off, dt * dt * 0.5 * A)
        if lb < U - tol:
            U, tU, imp = _refine(model, n, N, states, inputs, dists, fixed, dt, s, i, src, sg, off, tol, U, tU,
                                 stk_t, stk_r, wk)
            if imp:
                improved = True
    return U, tU, improved


def _start_values(n, N, states, fixed, offset, sign, source, V0):
    """``V0[i, c]``: every column's clearance at the period's start (``+inf`` where inactive)."""
    for i in range(N):
        for c in range(offset.shape[1]):
            off = offset[i, c]
            if off == math.inf:
                V0[i, c] = math.inf
                continue
            src = source[c]
            acc = 0.0
            for k in range(n):
                qk = states[0, src, k] if src < N else fixed[k, src - N]
                d = states[0, i, k] - qk
                if k == 0:
                    acc = d * d
                else:
                    acc = acc + d * d
            V0[i, c] = sign[c] * math.sqrt(acc) + off


def _period_loop(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The fast path (numba): screening and refinement in loops. See :func:`period_clearances`."""
    S = dists.shape[0]
    N = states.shape[1]
    n = fixed.shape[0]
    M = offset.shape[1]
    clear = np.full((4, N), np.inf)
    tmin = np.full((4, N), -1.0)
    who = np.full((4, N), -1, dtype=np.int64)
    V0 = np.empty((N, M))
    _start_values(n, N, states, fixed, offset, sign, source, V0)
    for i in range(N):
        for c in range(M):
            b = block[c]
            if V0[i, c] < clear[b, i]:
                clear[b, i] = V0[i, c]
                tmin[b, i] = 0.0
                who[b, i] = party[c]
    vmax = np.empty(N)
    _speed_bounds(model, n, inputs, dists, vmax)
    h = S * dt
    P1 = np.empty((S, N, n))
    P1done = np.zeros((S, N), dtype=np.bool_)
    vals = np.empty(S + 1)
    cap = 2 * _MAX_DEPTH + 4
    stk_t = np.empty((cap, 2))
    stk_r = np.empty((cap, 2, n))
    wk = np.empty((5, n))
    for i in range(N):
        for c in range(M):
            off = offset[i, c]
            if off == math.inf:
                continue
            src = source[c]
            b = block[c]
            vpair = vmax[i] + vmax[src] if src < N else vmax[i]
            if V0[i, c] - vpair * h >= clear[b, i] - tol:  # the whole period cannot lower the minimum
                continue
            vals[0] = V0[i, c]
            u_new, t_new, improved = _column(model, n, N, states, inputs, dists, fixed, dt, i, src, sign[c], off, tol,
                                             clear[b, i], tmin[b, i], vpair, P1, P1done, vals, stk_t, stk_r, wk)
            if improved:
                clear[b, i] = u_new
                tmin[b, i] = t_new
                who[b, i] = party[c]
    t_first = np.full((4, N), -1.0)
    who_first = np.full((4, N), -1, dtype=np.int64)
    _violation_times(model, n, N, states, inputs, dists, fixed, dt, sign, source, offset, starts, ends, party, clear,
                     tmin, ttol, t_first, who_first, stk_t, stk_r, wk, V0, vmax)
    return clear, t_first, who_first, who


def _period_numpy(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The reference path: the start values and the period bound vectorised, the rest as plain Python
    (the same scalar functions as the fast path, so the results are bit-identical)."""
    S = dists.shape[0]
    N = states.shape[1]
    n = fixed.shape[0]
    M = offset.shape[1]
    agent_cols = source < N
    P0 = states[0, :, :n]  # (N, n)
    Q = np.empty((M, n))
    Q[agent_cols] = P0[source[agent_cols]]
    Q[~agent_cols] = fixed.T[source[~agent_cols] - N]
    R = P0[:, None, :] - Q[None, :, :]  # (N, M, n)
    acc = R[..., 0] * R[..., 0]
    for k in range(1, n):
        acc = acc + R[..., k] * R[..., k]
    V0 = sign * np.sqrt(acc) + offset  # (N, M), +inf where inactive
    clear = np.full((4, N), np.inf)
    tmin = np.full((4, N), -1.0)
    who = np.full((4, N), -1, dtype=np.int64)
    rows = np.arange(N)
    for b in range(4):
        lo, hi = int(starts[b]), int(ends[b])
        if hi > lo:
            arg = V0[:, lo:hi].argmin(axis=1)
            val = V0[rows, lo + arg]
            ok = val < np.inf
            clear[b] = val
            tmin[b] = np.where(ok, 0.0, -1.0)
            who[b] = np.where(ok, party[lo + arg], -1)
    vmax = np.empty(N)
    _speed_bounds(model, n, inputs, dists, vmax)
    vcol = np.broadcast_to(vmax[:, None], (N, M)).copy()
    vcol[:, agent_cols] = vmax[:, None] + vmax[source[agent_cols]][None, :]
    h = S * dt
    coarse = V0 - vcol * h
    cand = np.isfinite(offset) & (coarse < clear[block].T - tol)  # with the initial minimum: a superset
    P1 = np.empty((S, N, n))
    P1done = np.zeros((S, N), dtype=bool)
    vals = np.empty(S + 1)
    cap = 2 * _MAX_DEPTH + 4
    stk_t = np.empty((cap, 2))
    stk_r = np.empty((cap, 2, n))
    wk = np.empty((5, n))
    for i, c in zip(*(a.tolist() for a in np.nonzero(cand)), strict=True):  # order: agent, column
        b = int(block[c])
        if not coarse[i, c] < clear[b, i] - tol:  # the fast path's test with the running minimum
            continue
        vals[0] = V0[i, c]
        u_new, t_new, improved = _column(model, n, N, states, inputs, dists, fixed, dt, i, int(source[c]),
                                         float(sign[c]), float(offset[i, c]), tol, float(clear[b, i]),
                                         float(tmin[b, i]), float(vcol[i, c]), P1, P1done, vals, stk_t, stk_r, wk)
        if improved:
            clear[b, i] = u_new
            tmin[b, i] = t_new
            who[b, i] = party[c]
    t_first = np.full((4, N), -1.0)
    who_first = np.full((4, N), -1, dtype=np.int64)
    if (clear <= 0.0).any():
        _violation_times(model, n, N, states, inputs, dists, fixed, dt, sign, source, offset, starts, ends, party,
                         clear, tmin, ttol, t_first, who_first, stk_t, stk_r, wk, V0, vmax)
    return clear, t_first, who_first, who


def _jit(fn, inline: bool = False):  # pragma: no cover - depends on the environment
    opts = {"inline": "always"} if inline else {}
    try:
        return numba.njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:  # no cache locator (read-only install): compile per process
        return numba.njit(cache=False, nogil=True, **opts)(fn)


def _batch_loop(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o):
    """The fast path for a batch of copies of a homogeneous team (numba).

    ``traj`` ``(J, S + 1, N nx)``, ``U`` ``(J, N nu)``, ``W`` ``(J, S, N nx)``
    for the copies ``idx`` ``(J,)``; ``targets`` ``(B, L + 1, n)`` and
    ``offset`` ``(B, N, M)`` per copy; results into rows ``idx`` of the
    ``(B, 4, N)`` outputs, with ``vtime_o`` the absolute time of the first
    violation (``t0[b]`` + the time in the period, ``inf`` where none) and
    ``fsub_o`` its sub-step (1..S, -1 where none). Copies with a non-finite
    entry are skipped (their rows keep what the caller put there).
    """
    N = offset.shape[1]
    S = W.shape[1]
    for j in range(idx.shape[0]):
        b = idx[j]
        ok = True
        for s in range(S + 1):
            for q in range(traj.shape[2]):
                if not math.isfinite(traj[j, s, q]):
                    ok = False
        for q in range(U.shape[1]):
            if not math.isfinite(U[j, q]):
                ok = False
        for s in range(S):
            for q in range(W.shape[2]):
                if not math.isfinite(W[j, s, q]):
                    ok = False
        if not ok:
            continue
        states = traj[j].reshape((S + 1, N, nx))
        inputs = U[j].reshape((N, nu))
        dists = W[j].reshape((S, N, nx))
        fixed = np.ascontiguousarray(targets[b].T)
        clear, t_first, who_first, who = _period_loop(model, states, inputs, dists, dt, fixed, offset[b], sign,
                                                      source, block, starts, ends, party, tol, ttol)
        clear_o[b] = clear
        tfirst_o[b] = t_first
        whofirst_o[b] = who_first
        whomin_o[b] = who
        for q in range(4):
            for i in range(N):
                tf = t_first[q, i]
                if tf >= 0.0:
                    vtime_o[b, q, i] = t0[b] + tf
                    k = int(math.floor(tf / dt)) + 1
                    fsub_o[b, q, i] = k if k < S else S
                else:
                    vtime_o[b, q, i] = math.inf
                    fsub_o[b, q, i] = -1


_SCALARS = ("_sinc", "_position", "_accel_bound", "_speed_bounds", "_relative", "_norm", "_chord_lower", "_pair_accel",
            "_push", "_refine", "_first_time", "_violation_times", "_column", "_start_values")
#: small helpers inlined into their callers on the fast path (a call with array arguments costs more than they do)
_INLINE = frozenset(("_sinc", "_position", "_accel_bound", "_relative", "_norm", "_chord_lower", "_pair_accel",
                     "_push", "_column", "_start_values", "_speed_bounds"))
_FAST = None


def _fast():
    """The numba-compiled fast path (compiled on first use, cached on disk).

    The scalar functions are compiled from the same code objects as the
    reference path's, in a namespace where they call each other's compiled
    versions.
    """
    global _FAST
    if _FAST is None:
        if not HAVE_NUMBA:  # pragma: no cover
            raise ImportError("backend='numba' needs numba: pip install numba (or use backend='numpy')")
        ns = dict(globals())
        for name in (*_SCALARS, "_period_loop", "_batch_loop"):
            fn = globals()[name]
            ns[name] = _jit(types.FunctionType(fn.__code__, ns, name), inline=name in _INLINE)
        _FAST = ns["_period_loop"]
        _FAST_BATCH.append(ns["_batch_loop"])
    return _FAST


_FAST_BATCH: list = []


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
            if scratch is None or scratch[0].shape[0] != B:  # the kernel's unused outputs, kept between calls
                scratch = self._scratch = (np.empty((B, 4, N)), np.empty((B, 4, N), dtype=np.int64))
            if not (type(idx) is np.ndarray and type(t0) is np.ndarray and idx.dtype == np.int64
                    and idx.flags.c_contiguous and traj.flags.c_contiguous
                    and U.flags.c_contiguous and W.flags.c_contiguous and t0.dtype == np.float64
                    and t0.flags.c_contiguous):
                idx, traj, U, W = (np.ascontiguousarray(idx, dtype=np.int64), np.ascontiguousarray(traj),
                                   np.ascontiguousarray(U), np.ascontiguousarray(W))
                t0 = np.ascontiguousarray(t0, dtype=float)
            _FAST_BATCH[0](idx, traj, U, W, float(dt), a[0], a[1], a[2], targets, offset, *a[5:], t0, clearance,
                           scratch[0], other, scratch[1], violation_time, first_substep)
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
