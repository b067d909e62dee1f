"""The continuous-time check's scalar functions (:mod:`dnmpc_gym.envs.continuous`).

Plain Python with the ``math`` module and loops: the reference path calls them as
they are, the fast path compiles the same code objects with numba
(:func:`dnmpc_gym.envs._ct_loops._fast`). The helpers take numbers, not arrays
(an array argument costs two atomic reference-count updates per call in the
compiled loops): positions are 3-vectors (``z = 0`` in 2-D) and each agent's
motion over a sub-step is a record of 9 numbers (:func:`_pos`).
"""

from __future__ import annotations

import math

from dnmpc_gym.envs._ct_taylor import _first_newton, _half_arc, _jerk, _rel3, _taylor, _taylor_lower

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
def _pos(kind, c0, c1, c2, c3, c4, c5, c6, ct, st, tau):
    """Exact position ``(x, y, z)`` at ``tau`` seconds into a sub-step from the agent's motion record.

    Unicycle (``kind == 1``): the record is ``(x, y, theta, v, Omega, w1, w2)`` with ``Omega = omega +
    w3`` and ``(ct, st) = (cos, sin)(theta)``: an arc plus the drift (the turned half-angle's sine and
    cosine give both the chord length and its direction). Single integrator: ``(x, y, z, vx, vy, vz,
    0)`` with ``v = u + w`` (zeros beyond the dimension): a segment.
    """
    if kind == 1:
        c, sh, ch = _half_arc(c3, c4, tau)
        return c0 + c5 * tau + c * (ct * ch - st * sh), c1 + c6 * tau + c * (st * ch + ct * sh), 0.0
    return c0 + c3 * tau, c1 + c4 * tau, c2 + c5 * tau


def _start(kind, c0, c1, c2):
    """The position at the sub-step's start from the motion record."""
    if kind == 1:
        return c0, c1, 0.0
    return c0, c1, c2


def _norm3(x, y, z):
    return math.sqrt(x * x + y * y + z * z)


def _chord_lower(ax, ay, az, bx, by, bz, sgn, off, K):
    """Certified lower bound on a column's clearance over an interval whose ends have the relative
    positions ``a`` and ``b`` (m).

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
    da = _norm3(ax, ay, az)
    db = _norm3(bx, by, bz)
    if sgn > 0:
        dx = bx - ax
        dy = by - ay
        dz = bz - az
        dd = dx * dx + dy * dy + dz * dz
        rd = ax * dx + ay * dy + az * dz
        sd = bx * dx + by * dy + bz * dz
        lam = 0.0
        if dd > 0.0:
            lam = -rd / dd
            if lam < 0.0:
                lam = 0.0
            elif lam > 1.0:
                lam = 1.0
        best = _norm3(ax + lam * dx, ay + lam * dy, az + lam * dz) - 0.25 * K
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


def _pair_accel_free(ci, cj, dth, di, dj, dt):
    """Bound on the second derivative of the relative position of two unicycles over a sub-step (m/s^2).

    ``p'' = c (-sin, cos)(theta)`` with ``c = v Omega``, so at the sub-step's start ``|a_i - a_j|^2 = c_i^2 +
    c_j^2 - 2 c_i c_j cos(dth)``, at most ``(c_i - c_j)^2 + c_i c_j dth^2`` when ``c_i c_j > 0`` (``cos x >=
    1 - x^2 / 2``; ``dth`` the heading difference reduced to about [-pi, pi]); each ``p''`` turns at
    ``Omega``, so it moves by at most ``|v| Omega^2 t`` (``di``, ``dj``). The smaller of that plus ``dt (d_i +
    d_j)`` and ``|c_i| + |c_j|`` (two agents turning alike have almost no relative curvature).
    """
    tri = abs(ci) + abs(cj)
    if not (ci * cj > 0.0 and abs(dth) < 100.0):  # (a huge difference would lose digits in the reduction)
        return tri
    if dth > math.pi or dth < -math.pi:
        dth = dth - 2.0 * math.pi * math.floor(dth / (2.0 * math.pi) + 0.5)
    dc = ci - cj
    rot = math.sqrt(dc * dc + ci * cj * dth * dth) + dt * (di + dj)
    return rot if rot < tri else tri


def _jump(kind, v, om, pabs, dt):
    """Bound (m) on ``|x_{s+1} - phi(dt)|``: an agent's RK4 end state of a sub-step against the exact
    flow's end point (the next arc starts at the RK4 state, so the checked motion jumps by this much).

    With the input and the disturbance held, the unicycle's heading is linear in time and its position
    derivative ``v (cos, sin)(theta(t)) + (w1, w2)`` does not depend on the position, so RK4's stages
    ``k2 = k3`` make its step Simpson's rule on that derivative: the error is at most
    ``dt^5 / 2880 max |d^4 p / dt^4| = dt^5 / 2880 |v| Omega^4`` (Simpson's Peano kernel has one sign,
    so the bound holds for the vector). The single integrator's RK4 is exact. Plus ``1e-14 (1 + |p|_1)``
    (``pabs = |p|_1`` of the end state) for the rounding of both (a few dozen ulps of the coordinates).
    """
    e = 1e-14 * (1.0 + pabs)
    if kind == 1:
        om2 = om * om
        e = e + dt * dt * dt * dt * dt / 2880.0 * abs(v) * om2 * om2
    return e


def _rel(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz, tau):
    """Relative position ``p_i(tau) - q(tau)``: ``q`` the agent with record ``b`` or, if ``fixed``, the
    point ``(fx, fy, fz)``."""
    px, py, pz = _pos(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, tau)
    if fixed:
        return px - fx, py - fy, pz - fz
    qx, qy, qz = _pos(kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, tau)
    return px - qx, py - qy, pz - qz


def _start_holds(model, mot, s, i, src, N, fx, fy, fz, dt, sgn, A, vp):
    """Whether the clearance of one (agent, column) never drops below its value at the start of sub-step ``s``
    (arguments as :func:`_refine`'s): with ``h = |r|^2`` and its derivatives ``h1``, ``h2`` at the start,
    ``sgn h(tau) >= sgn h + tau (sgn h1 + c tau)`` over ``[0, dt]`` with ``c = sgn h2 / 2 - H3 dt / 6`` (``H3``
    the bound on the third derivative of ``h``, :func:`_refine`), so ``sgn h1 >= 0`` and ``sgn h1 + c dt >= 0``
    prove it. (A sub-step that starts at rest, or moving away, whose minimum is its start: no refinement.)"""
    ki = model[i]
    a0, a1, a2, a3, a4 = mot[s, i, 0], mot[s, i, 1], mot[s, i, 2], mot[s, i, 3], mot[s, i, 4]
    a5, a6, a7, a8 = mot[s, i, 5], mot[s, i, 6], mot[s, i, 7], mot[s, i, 8]
    fixed = src >= N
    kj = ki
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = a0, a1, a2, a3, a4, a5, a6, a7, a8
    if not fixed:
        kj = model[src]
        b0, b1, b2, b3, b4 = mot[s, src, 0], mot[s, src, 1], mot[s, src, 2], mot[s, src, 3], mot[s, src, 4]
        b5, b6, b7, b8 = mot[s, src, 5], mot[s, src, 6], mot[s, src, 7], mot[s, src, 8]
    x0, x1, x2, v0, v1, v2, c0, c1, c2 = _rel3(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5,
                                                b6, b7, b8, fixed, fx, fy, fz, 0.0)
    h1 = sgn * 2.0 * (x0 * v0 + x1 * v1 + x2 * v2)
    if not h1 >= 0.0:
        return False
    J = _jerk(ki, a3, a4) + (0.0 if fixed else _jerk(kj, b3, b4))
    h = x0 * x0 + x1 * x1 + x2 * x2
    H3 = 2.0 * (3.0 * vp * A + (math.sqrt(h) + vp * dt) * J)
    cc = sgn * (v0 * v0 + v1 * v1 + v2 * v2 + x0 * c0 + x1 * c1 + x2 * c2) - H3 * dt / 6.0
    return h1 + cc * dt >= 0.0


def _refine(model, mot, s, i, src, N, fx, fy, fz, dt, sgn, off, tol, U, tU, A, ra0, ra1, ra2, rb0, rb1, rb2,
            stk_t, stk_r, vp):
    """Smallest clearance of one (agent, column) over sub-step ``s``, merged into the running minimum.

    ``mot`` ``(S, N, 9)`` holds the motion records (:func:`_pos`, then the heading's cosine and sine); the column's other party is agent
    ``src`` or (``src >= N``) the fixed point ``(fx, fy, fz)``; ``ra``, ``rb`` are the relative
    positions at the sub-step's ends (the exact motion's), ``A`` the bound on the relative position's
    second derivative. ``U`` (m) is the current minimum of the (agent, spec), ``tU`` its time in
    the period (s). Returns ``(U, tU, improved)``: the new minimum, its time and whether this column
    lowered it. On return the column's true minimum over the sub-step is ``>= U - tol``.

    ``stk_t`` ``(cap, 2)`` and ``stk_r`` ``(cap, 6)`` are the bisection stack (interval ends and
    relative positions there); ``vp`` (m/s) bounds the relative speed over the sub-step.

    The first interval the chord bound cannot decide gets the second-order model: :func:`_taylor` finds
    the stationary point of ``|r|^2`` (its value lowers ``U``), :func:`_taylor_lower` bounds the clearance
    on any interval from the model (the third derivative of ``|r|^2`` is at most ``2 (3 vp A + D J)``,
    ``D`` bounding ``|r|`` and ``J`` the jerk, :func:`_jerk`); intervals the model decides are dropped,
    the others bisected as before.
    """
    ki = model[i]
    a0, a1, a2, a3, a4 = mot[s, i, 0], mot[s, i, 1], mot[s, i, 2], mot[s, i, 3], mot[s, i, 4]
    a5, a6, a7, a8 = mot[s, i, 5], mot[s, i, 6], mot[s, i, 7], mot[s, i, 8]
    fixed = src >= N
    kj = ki
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = a0, a1, a2, a3, a4, a5, a6, a7, a8
    if not fixed:
        kj = model[src]
        b0, b1, b2, b3, b4 = mot[s, src, 0], mot[s, src, 1], mot[s, src, 2], mot[s, src, 3], mot[s, src, 4]
        b5, b6, b7, b8 = mot[s, src, 5], mot[s, src, 6], mot[s, src, 7], mot[s, src, 8]
    t0 = s * dt
    improved = False
    # the second-order model of |r|^2 about its stationary point (tried once, where the chord cannot decide)
    tried = False
    have = False
    ts = 0.0
    th = 0.0
    th1 = 0.0
    th2 = 0.0
    H3 = 0.0
    J = _jerk(ki, a3, a4) + (0.0 if fixed else _jerk(kj, b3, b4))
    # End-point values are exact values of the motion.
    va = sgn * _norm3(ra0, ra1, ra2) + off
    vb = sgn * _norm3(rb0, rb1, rb2) + off
    if va < U:
        U = va
        tU = t0
        improved = True
    if vb < U:
        U = vb
        tU = t0 + dt
        improved = True
    stk_t[0, 0] = 0.0
    stk_t[0, 1] = dt
    stk_r[0, 0], stk_r[0, 1], stk_r[0, 2], stk_r[0, 3], stk_r[0, 4], stk_r[0, 5] = ra0, ra1, ra2, rb0, rb1, rb2
    top = 1
    cap = stk_t.shape[0]
    while top > 0:
        top -= 1
        a = stk_t[top, 0]
        b = stk_t[top, 1]
        x0, x1, x2, y0, y1, y2 = stk_r[top, 0], stk_r[top, 1], stk_r[top, 2], stk_r[top, 3], stk_r[top, 4], \
            stk_r[top, 5]
        w = b - a
        K = w * w * 0.5 * A
        lb, lam = _chord_lower(x0, x1, x2, y0, y1, y2, sgn, off, K)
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
            c0, c1, c2 = _rel(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz, tc)
            vc = _norm3(c0, c1, c2) + off
            if vc < U:
                U = vc
                tU = t0 + tc
                improved = True
            if lb >= U - tol:
                continue
        if have:
            if _taylor_lower(sgn, off, ts, th, th1, th2, H3, a, b) >= U - tol:
                continue
        elif not tried:
            tried = True
            tau0 = a + lam * w if sgn > 0 and 0.0 < lam < 1.0 else a + 0.5 * w
            have, ts, th, th1, th2 = _taylor(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6,
                                             b7, b8, fixed, fx, fy, fz, tau0, dt, sgn, tol)
            if have:
                dm = math.sqrt(th)
                vt = sgn * dm + off  # an exact value of the motion
                if vt < U:
                    U = vt
                    tU = t0 + ts
                    improved = True
                # bound on the third derivative of h: 2 (3 |r'| |r''| + |r| J), |r| <= |r(ts)| + vp |tau - ts|
                H3 = 2.0 * (3.0 * vp * A + (dm + vp * (ts if ts > dt - ts else dt - ts)) * J)
                if _taylor_lower(sgn, off, ts, th, th1, th2, H3, a, b) >= U - tol:
                    continue
        if not w > dt * 1e-15 or top + 2 > cap:
            # Cannot split further (only with non-finite or absurd data): keep the certified bound.
            if lb < U:
                U = lb
                tU = t0 + a
                improved = True
            continue
        m = a + 0.5 * w
        m0, m1, m2 = _rel(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz, m)
        vm = sgn * _norm3(m0, m1, m2) + off
        if vm < U:
            U = vm
            tU = t0 + m
            improved = True
        # right half below: the left is refined first
        stk_t[top, 0] = m
        stk_t[top, 1] = b
        stk_r[top, 0], stk_r[top, 1], stk_r[top, 2], stk_r[top, 3], stk_r[top, 4], stk_r[top, 5] = m0, m1, m2, y0, \
            y1, y2
        top += 1
        stk_t[top, 0] = a
        stk_t[top, 1] = m
        stk_r[top, 0], stk_r[top, 1], stk_r[top, 2], stk_r[top, 3], stk_r[top, 4], stk_r[top, 5] = x0, x1, x2, m0, \
            m1, m2
        top += 1
    return U, tU, improved


def _first_time(model, mot, s, i, src, N, fx, fy, fz, dt, sgn, off, ttol, A, vp, stk_t, stk_r, y0, y1, y2):
    """Earliest time (s, from the start of sub-step ``s``) at which the column's clearance is ``<= 0``.

    Left-first search with certified advances, to ``ttol`` seconds. On an interval ``[a, b]`` whose
    start is clear (``f(a) > 0``) the clearance cannot reach 0 before ``a + x (b - a)``, ``x`` the
    larger of the speed bound's ``f(a) / (vp (b - a))`` and the first possible zero of the chord
    bound's tangent at ``a`` minus the curvature term ``lam K``; so ``a`` moves there (and is returned
    if the clearance is ``<= 0`` there: no earlier point can be). When that moves ``a`` by less than
    half the interval, the interval is also halved (the right half waits on the stack), so the
    intervals shrink at least as fast as by bisection; when the end ``b`` is violated the split is at a
    probe just past the secant's zero instead, and a violated probe becomes the new end (the first zero is
    before it), so a transversal crossing is bracketed to ``ttol`` in a few steps. An interval whose chord bound stays above 0
    holds no violation; one not longer than ``ttol`` returns its end if that is violated (at most
    ``ttol`` late) and is dropped otherwise (a dip smaller than the motion over ``ttol``). ``-1.0``
    if there is none in the sub-step.

    Arguments as :func:`_refine`'s, ``y`` the relative position at the sub-step's end (the exact motion's,
    :func:`_rel` at ``dt``); ``A`` the curvature bound, ``vp`` bounds the speed of the relative
    position (m/s): an interval whose end values ``v_a``, ``v_b`` give ``(v_a + v_b - vp w) / 2 >
    _SCREEN_MARGIN`` (the lowest the clearance can reach between them) holds no violation and is
    dropped at once (the same result).
    """
    ki = model[i]
    a0, a1, a2, a3, a4 = mot[s, i, 0], mot[s, i, 1], mot[s, i, 2], mot[s, i, 3], mot[s, i, 4]
    a5, a6, a7, a8 = mot[s, i, 5], mot[s, i, 6], mot[s, i, 7], mot[s, i, 8]
    fixed = src >= N
    kj = ki
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = a0, a1, a2, a3, a4, a5, a6, a7, a8
    if not fixed:
        kj = model[src]
        b0, b1, b2, b3, b4 = mot[s, src, 0], mot[s, src, 1], mot[s, src, 2], mot[s, src, 3], mot[s, src, 4]
        b5, b6, b7, b8 = mot[s, src, 5], mot[s, src, 6], mot[s, src, 7], mot[s, src, 8]
    p0, p1, p2 = _start(ki, a0, a1, a2)
    if fixed:
        x0, x1, x2 = p0 - fx, p1 - fy, p2 - fz
    else:
        q0, q1, q2 = _start(kj, b0, b1, b2)
        x0, x1, x2 = p0 - q0, p1 - q1, p2 - q2
    if sgn * _norm3(x0, x1, x2) + off <= 0.0:
        return 0.0
    if sgn * off < 0.0 and sgn * _norm3(y0, y1, y2) + off <= 0.0:  # a crossing: Newton's method, certified
        tv = _first_newton(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx,
                           fy, fz, dt, sgn, off, ttol, A, vp, x0, x1, x2, y0, y1, y2)
        if tv >= 0.0:
            return tv
    stk_t[0, 0] = 0.0
    stk_t[0, 1] = dt
    stk_r[0, 0], stk_r[0, 1], stk_r[0, 2], stk_r[0, 3], stk_r[0, 4], stk_r[0, 5] = x0, x1, x2, y0, y1, y2
    top = 1
    cap = stk_t.shape[0]
    while top > 0:
        top -= 1
        a = stk_t[top, 0]
        b = stk_t[top, 1]
        x0, x1, x2, y0, y1, y2 = stk_r[top, 0], stk_r[top, 1], stk_r[top, 2], stk_r[top, 3], stk_r[top, 4], \
            stk_r[top, 5]
        while True:  # [a, b] with f(a) > 0, x and y the relative positions at its ends
            w = b - a
            da = _norm3(x0, x1, x2)
            db = _norm3(y0, y1, y2)
            fa = sgn * da + off
            fb = sgn * db + off
            if fa + fb - vp * w > 2.0 * _SCREEN_MARGIN:
                break
            K = w * w * 0.5 * A
            lb, lam = _chord_lower(x0, x1, x2, y0, y1, y2, sgn, off, K)
            if lb > 0.0:
                break
            if w <= ttol or top + 2 > cap:
                if fb <= 0.0:
                    return b
                break  # a dip smaller than the motion over ttol: within the tolerance
            # certified advance: f > 0 on [a, a + x w)
            x = fa / (vp * w) if vp > 0.0 else 0.0
            if sgn > 0:  # keep-out: f >= f(a) + lam (s_a - K), s_a = r_a . (r_b - r_a) / d_a
                sa = 0.0
                if da > 0.0:
                    sa = (x0 * (y0 - x0) + x1 * (y1 - x1) + x2 * (y2 - x2)) / da
                den = K - sa
            else:  # keep-in: f >= f(a) - lam (d_b - d_a + K)
                den = db - da + K
            if den > 0.0:
                x2_ = fa / den
                if x2_ > x:
                    x = x2_
            if x >= 1.0:
                if fb <= 0.0:
                    return b
                break
            c = a + x * w
            moved = c > a
            if moved:
                c0, c1, c2 = _rel(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz,
                                  c)
                if sgn * _norm3(c0, c1, c2) + off <= 0.0:
                    return c
                a = c
                x0, x1, x2 = c0, c1, c2
            m = a + 0.5 * (b - a)
            probe = False
            if fb <= 0.0:  # a bracket: probe just past the secant's zero, to pull b in (a zero there is the first)
                fa = sgn * _norm3(x0, x1, x2) + off
                if fa > fb:
                    p = a + (b - a) * (fa / (fa - fb))
                    p = p + 0.5 * ttol + 1e-3 * (p - a)
                    if a < p < b:
                        m = p
                        probe = True
            if probe or x < 0.5 or not moved:  # little progress (or none, in rounding): split, the left first
                m0, m1, m2 = _rel(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz,
                                  m)
                if probe and sgn * _norm3(m0, m1, m2) + off <= 0.0:  # the first zero is in [a, m]
                    b = m
                    y0, y1, y2 = m0, m1, m2
                    continue
                stk_t[top, 0] = m
                stk_t[top, 1] = b
                stk_r[top, 0], stk_r[top, 1], stk_r[top, 2], stk_r[top, 3], stk_r[top, 4], stk_r[top, 5] = m0, m1, \
                    m2, y0, y1, y2
                top += 1
                b = m
                y0, y1, y2 = m0, m1, m2
    return -1.0
