"""The continuous-time check's second-order models (:mod:`dnmpc_gym.envs.continuous`): the exact relative
position, velocity and acceleration of a sub-step's motion, Newton's method for the clearance's stationary
point and for a crossing, and the certified Taylor bounds that decide them (used by
:func:`~dnmpc_gym.envs._ct_scalar._refine` and :func:`~dnmpc_gym.envs._ct_scalar._first_time`).

Plain Python with the ``math`` module, compiled with the same code objects on the fast path, like
:mod:`dnmpc_gym.envs._ct_scalar`.
"""

from __future__ import annotations

import math


def _half_arc(v, omega, tau):
    """A unicycle arc of speed ``v`` and turn rate ``omega`` over ``tau`` seconds: its chord length
    ``v tau sinc(omega tau / 2)`` (a series below a half-angle of 1e-3) and the half-angle's sine and cosine,
    which turn the heading onto the chord's direction."""
    half = 0.5 * omega * tau
    if half == 0.0:  # (a sub-step's start, or no turn): sin(+-0) = +-0 and cos(+-0) = 1 exactly, no libm call
        sh = half
        ch = 1.0
    else:
        sh = math.sin(half)
        ch = math.cos(half)
    if abs(half) < 1e-3:
        a2 = half * half
        sinc = 1.0 - a2 / 6.0 * (1.0 - a2 / 20.0)
    else:
        sinc = sh / half
    return v * tau * sinc, sh, ch


def _pos3(kind, c0, c1, c2, c3, c4, c5, c6, ct, st, tau):
    """Position, velocity and acceleration (9 numbers) at ``tau`` seconds into a sub-step (:func:`_pos`'s
    record). Unicycle: the heading ``theta + Omega tau`` from the half-angle's sine and cosine, velocity ``v
    (cos, sin) + (w1, w2)``, acceleration ``v Omega (-sin, cos)``; single integrator: constant velocity."""
    if kind == 1:
        c, sh, ch = _half_arc(c3, c4, tau)
        e0 = ct * ch - st * sh  # (cos, sin)(theta + half)
        e1 = st * ch + ct * sh
        cth = e0 * ch - e1 * sh  # (cos, sin)(theta + 2 half)
        sth = e1 * ch + e0 * sh
        k = c3 * c4
        return (c0 + c5 * tau + c * e0, c1 + c6 * tau + c * e1, 0.0, c3 * cth + c5, c3 * sth + c6, 0.0,
                -k * sth, k * cth, 0.0)
    return c0 + c3 * tau, c1 + c4 * tau, c2 + c5 * tau, c3, c4, c5, 0.0, 0.0, 0.0


def _jerk(kind, c3, c4):
    """Bound on the third derivative of ``p`` over a sub-step (m/s^3): ``|v| Omega^2`` for the unicycle, 0 for the integrator."""
    if kind == 1:
        return abs(c3) * c4 * c4
    return 0.0


def _rel3(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz, tau):
    """Relative position, velocity and acceleration (9 numbers) of agent ``a`` against agent ``b`` or, if
    ``fixed``, the point ``(fx, fy, fz)``."""
    p0, p1, p2, v0, v1, v2, c0, c1, c2 = _pos3(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, tau)
    if fixed:
        return p0 - fx, p1 - fy, p2 - fz, v0, v1, v2, c0, c1, c2
    q0, q1, q2, u0, u1, u2, d0, d1, d2 = _pos3(kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, tau)
    return p0 - q0, p1 - q1, p2 - q2, v0 - u0, v1 - u1, v2 - u2, c0 - d0, c1 - d1, c2 - d2


def _taylor(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy, fz,
            tau, w, sgn, tol):
    """Newton's method on ``h' = 2 r . r'`` (``h = |r|^2``, ``r`` the relative position) from ``tau`` in
    ``[0, w]``, for the stationary point of the clearance (a minimum of ``|r|`` keep-out, a maximum keep-in).

    Stops when ``|h'| w <= tol |r| / 2`` (then the certificate gives away at most ``tol / 4``) or after 6
    steps. Returns ``(ok, tau,
    h, h1, h2)`` at the last point (``h1 = h'``, ``h2 = h''``); ``ok`` False where ``sgn h'' <= 0`` (not
    the extremum sought) or ``r = 0``."""
    for _ in range(6):
        x0, x1, x2, v0, v1, v2, c0, c1, c2 = _rel3(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3,
                                                    b4, b5, b6, b7, b8, fixed, fx, fy, fz, tau)
        h = x0 * x0 + x1 * x1 + x2 * x2
        h1 = 2.0 * (x0 * v0 + x1 * v1 + x2 * v2)
        h2 = 2.0 * (v0 * v0 + v1 * v1 + v2 * v2 + x0 * c0 + x1 * c1 + x2 * c2)
        if not (sgn * h2 > 0.0 and h > 0.0):
            return False, tau, h, h1, h2
        if h1 * h1 * w * w <= 0.25 * tol * tol * h:  # |h'| w <= tol |r| / 2: the certificate loses <= tol / 4
            return True, tau, h, h1, h2
        nt = tau - h1 / h2
        if nt < 0.0:
            nt = 0.0
        elif nt > w:
            nt = w
        if nt == tau:
            return True, tau, h, h1, h2
        tau = nt
    return True, tau, h, h1, h2


def _taylor_lower(sgn, off, ts, h, h1, h2, H3, a, b):
    """Certified lower bound on the clearance over ``[a, b]`` from the second-order Taylor expansion of
    ``h = |r|^2`` at ``ts`` (``h1``, ``h2`` its first two derivatives there, ``H3`` a bound on the third derivative
    over the sub-step): ``sgn h(ts + d) >= sgn h - |h1| |d| + d^2 (sgn h2 / 2 - H3 |d| / 6)``, so when the
    bracket is ``>= 0`` up to the farthest ``|d|`` the smallest ``sgn h`` on the interval is at least
    ``sgn h - |h1| dmax`` (plus the bracket times the nearest ``d^2``). ``-inf`` where the bracket is
    negative (the model does not decide the interval)."""
    da = a - ts
    db = b - ts
    dmax = abs(da) if abs(da) > abs(db) else abs(db)
    c2 = 0.5 * sgn * h2 - H3 * dmax / 6.0
    if not c2 >= 0.0:
        return -math.inf
    dmin = 0.0
    if da > 0.0:
        dmin = da
    elif db < 0.0:
        dmin = -db
    g = sgn * h - abs(h1) * dmax + c2 * dmin * dmin
    if sgn > 0:
        return math.sqrt(g if g > 0.0 else 0.0) + off
    return off - math.sqrt(-g if g < 0.0 else 0.0)


def _first_newton(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4, b5, b6, b7, b8, fixed, fx, fy,
                  fz, dt, sgn, off, ttol, A, vp, x0, x1, x2, y0, y1, y2):
    """The first crossing of a sub-step whose start is clear and whose end is violated, by Newton's method
    with a certificate; ``-1.0`` where the certificate does not hold (the caller then searches).

    With ``phi = sgn (|r|^2 - off^2)`` (``<= 0`` exactly where the clearance is, for ``sgn off < 0``), Newton
    from the secant's zero (bracketed, bisecting where a step leaves the bracket) converges to a crossing
    ``tau``; once its step is below ``ttol / 4``, the time ``tv = tau + step + ttol / 2`` is returned if the
    second-order Taylor model at ``tau`` with the remainder ``H3 |d|^3 / 6`` (``H3`` bounding the third
    derivative of ``|r|^2``, :func:`_refine`) proves ``phi(tv) < 0`` and ``phi > 0`` on ``[0, tv - ttol]``
    (there ``phi(tau - x) >= phi - phi' x + phi'' x^2 / 2 - H3 x^3 / 6``, increasing while convex as
    ``phi' < 0``, then concave: positive at both ends means positive between). So ``tv`` is at most
    ``ttol`` after the first zero and not before it."""
    o2 = off * off
    p0 = sgn * (x0 * x0 + x1 * x1 + x2 * x2 - o2)
    p1 = sgn * (y0 * y0 + y1 * y1 + y2 * y2 - o2)
    if not (p0 > 0.0 and p1 <= 0.0):
        return -1.0
    J = _jerk(ki, a3, a4) + (0.0 if fixed else _jerk(kj, b3, b4))
    lo = 0.0
    hi = dt
    tau = dt * (p0 / (p0 - p1))
    for _ in range(10):
        r0, r1, r2, v0, v1, v2, c0, c1, c2 = _rel3(ki, a0, a1, a2, a3, a4, a5, a6, a7, a8, kj, b0, b1, b2, b3, b4,
                                                    b5, b6, b7, b8, fixed, fx, fy, fz, tau)
        h = r0 * r0 + r1 * r1 + r2 * r2
        phi = sgn * (h - o2)
        d1 = 2.0 * sgn * (r0 * v0 + r1 * v1 + r2 * v2)
        if phi > 0.0:
            lo = tau
        else:
            hi = tau
        if not d1 < 0.0:
            tau = 0.5 * (lo + hi)
            continue
        step = -phi / d1
        if abs(step) <= 0.25 * ttol:
            d2 = 2.0 * sgn * (v0 * v0 + v1 * v1 + v2 * v2 + r0 * c0 + r1 * c1 + r2 * c2)
            dv = step + 0.5 * ttol
            tv = tau + dv
            if not tv <= dt:
                return -1.0
            H3 = 2.0 * (3.0 * vp * A + (math.sqrt(h) + vp * tv) * J)
            up = phi + d1 * dv + 0.5 * d2 * dv * dv + H3 * dv * dv * dv / 6.0
            if not up < 0.0:
                return -1.0
            xa = ttol - dv
            if tau > xa:
                ga = phi - d1 * xa + 0.5 * d2 * xa * xa - H3 * xa * xa * xa / 6.0
                gb = phi - d1 * tau + 0.5 * d2 * tau * tau - H3 * tau * tau * tau / 6.0
                if not (ga > 0.0 and gb > 0.0):
                    return -1.0
            return tv
        nt = tau + step
        if not (lo < nt < hi):
            nt = 0.5 * (lo + hi)
        tau = nt
    return -1.0
