"""The continuous-time check's scalar functions (:mod:`dnmpc_gym.envs.continuous`).

Plain Python with the ``math`` module and loops: the reference path calls them as
they are, the fast path compiles the same code objects with numba
(:func:`dnmpc_gym.envs._ct_loops._fast`).
"""

from __future__ import annotations

import math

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
