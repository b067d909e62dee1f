"""The compiled (numba) twin of :meth:`PotentialFieldPrior.reference`, row by row.

Same operations in the same order as the numpy reference (a 2-vector dot product is
``a0 b0 + a1 b1``, a norm ``sqrt(a0^2 + a1^2)``), so the actions agree to rounding (the tests
compare them at 1e-12). The numpy reference costs 3-5 ms per call for the 3-6 agents of one
team (about 200 small array operations); the filter's policy forecast calls it K - 1 = 5 times
per step, which made it the largest single cost of an episode behind the filter (RESULTS.md).
"""

from __future__ import annotations

import math

import numpy as np

from dnmpc_gym._jit import njit_cached

__all__ = ["prior_rows", "PARAMS"]

#: the order of the float parameters in ``params`` (PriorConfig fields).
PARAMS = ("v_max", "k_goal", "obstacle_influence", "obstacle_stop", "k_obstacle", "agent_influence", "agent_stop",
          "k_agent", "boundary_influence", "k_boundary", "neighbour_keep", "sensing_range", "k_neighbour",
          "neighbour_ahead", "k_side", "k_stretch_side", "agent_radius", "k_heading", "action_limit", "gamma",
          "clearance_floor")


_jit = njit_cached


@_jit
def _bound(lo, hi, ux, allowed):  # pragma: no cover - compiled
    allowed = max(allowed, 0.0)
    if ux > 1e-6:
        hi = min(hi, allowed / ux)
    elif ux < -1e-6:
        lo = max(lo, allowed / ux)
    return lo, hi


@_jit
def prior_rows(o, params, agents_at, obstacles_at, boundary_at, n_max, l_max, reverse, out):  # pragma: no cover
    """The prior's actions ``out (M, 2)`` for padded body-frame observations ``o (M, width)`` (float64)."""
    v_max, k_goal, obs_inf, obs_stop, k_obs = params[0], params[1], params[2], params[3], params[4]
    ag_inf, ag_stop, k_ag, b_inf, k_b = params[5], params[6], params[7], params[8], params[9]
    keep, rng, k_n, ahead_tol, k_side = params[10], params[11], params[12], params[13], params[14]
    k_stretch, radius, k_head, limit, gamma, floor = params[15], params[16], params[17], params[18], params[19], \
        params[20]
    eps = 1e-9
    Km = n_max - 1
    M = o.shape[0]
    span = max(rng - keep, eps)
    for r in range(M):
        g0, g1 = -o[r, 4], -o[r, 5]
        dg = math.sqrt(g0 * g0 + g1 * g1)
        gh0, gh1 = g0 / max(dg, eps), g1 / max(dg, eps)
        speed = min(v_max, k_goal * dg)
        v0, v1 = gh0 * speed, gh1 * speed
        p0, p1 = 0.0, 0.0
        lo, hi = -np.inf, np.inf
        # neighbours: centroid and stretch pull
        c0, c1, cnt = 0.0, 0.0, 0
        pl0, pl1 = 0.0, 0.0
        for k in range(Km):
            b = agents_at + 4 * k
            q0, q1 = o[r, b], o[r, b + 1]
            nm = (o[r, b + 2] > 0.5) and (o[r, b + 3] > 0.5)
            if nm:
                c0 += q0
                c1 += q1
                cnt += 1
            dq = math.sqrt(q0 * q0 + q1 * q1)
            st = min(max((dq - keep) / span, 0.0), 1.0)
            f = st * (1.0 if nm else 0.0)
            pl0 += q0 / max(dq, eps) * f
            pl1 += q1 / max(dq, eps) * f
        c0, c1 = c0 / max(cnt, 1), c1 / max(cnt, 1)
        dc = math.sqrt(c0 * c0 + c1 * c1)
        ch0, ch1 = c0 / max(dc, eps), c1 / max(dc, eps)
        sr0 = gh0 + k_side * ch0 + k_stretch * pl0
        sr1 = gh1 + k_side * ch1 + k_stretch * pl1
        # obstacles (padding repeats earlier ones: skip exact repeats)
        for k in range(l_max):
            b = obstacles_at + 3 * k
            seen = False
            for j in range(k):
                bj = obstacles_at + 3 * j
                d = max(abs(o[r, b] - o[r, bj]), abs(o[r, b + 1] - o[r, bj + 1]), abs(o[r, b + 2] - o[r, bj + 2]))
                if d < 1e-6:
                    seen = True
                    break
            q0, q1, c = o[r, b], o[r, b + 1], o[r, b + 2]
            dp = math.sqrt(q0 * q0 + q1 * q1)
            ph0, ph1 = q0 / max(dp, eps), q1 / max(dp, eps)
            w = min(max((obs_inf - c) / (obs_inf - obs_stop), 0.0), 1.0)
            if seen:
                w = 0.0
            toward = v0 * ph0 + v1 * ph1
            t0, t1 = -ph1, ph0
            sd = t0 * sr0 + t1 * sr1
            side = -1.0 if sd < 0.0 else (1.0 if sd >= 0.0 else sd)  # np.sign, with 0 -> 1 (NaN stays NaN)
            t0, t1 = t0 * side, t1 * side
            sp = math.sqrt(v0 * v0 + v1 * v1)
            a = w * max(toward, 0.0)
            v0, v1 = v0 - a * ph0, v1 - a * ph1
            a = (w if toward > 0 else 0.0) * sp
            v0, v1 = v0 + a * t0, v1 + a * t1
            a = k_obs * w**2
            p0, p1 = p0 - a * ph0, p1 - a * ph1
            if not seen:
                lo, hi = _bound(lo, hi, ph0, gamma * (c - floor))
            else:
                lo, hi = _bound(lo, hi, 0.0, gamma * (c - floor))
        # other agents and neighbours
        for k in range(Km):
            b = agents_at + 4 * k
            q0, q1 = o[r, b], o[r, b + 1]
            neigh, present = o[r, b + 2] > 0.5, o[r, b + 3] > 0.5
            dq = math.sqrt(q0 * q0 + q1 * q1)
            qh0, qh1 = q0 / max(dq, eps), q1 / max(dq, eps)
            c = dq - 2 * radius
            w = min(max((ag_inf - c) / (ag_inf - ag_stop), 0.0), 1.0)
            if not present:
                w = 0.0
            toward = v0 * qh0 + v1 * qh1
            a = w * max(toward, 0.0)
            v0, v1 = v0 - a * qh0, v1 - a * qh1
            a = k_ag * w**2
            p0, p1 = p0 - a * qh0, p1 - a * qh1
            lo, hi = _bound(lo, hi, qh0 if present else 0.0, 0.5 * gamma * (c - floor))
            wn = min(max((dq - keep) / span, 0.0), 1.0)
            lagging = qh0 * gh0 + qh1 * gh1 < ahead_tol
            hold = neigh and present and lagging
            if not hold:
                wn = 0.0
            away = v0 * -qh0 + v1 * -qh1
            a = wn * max(away, 0.0)
            v0, v1 = v0 - a * -qh0, v1 - a * -qh1
            a = k_n * wn
            p0, p1 = p0 + a * qh0, p1 + a * qh1
            lo, hi = _bound(lo, hi, -qh0 if hold else 0.0, gamma * (rng - floor - 0.05 - dq))
        # workspace boundary: the own position relative to the centre is the outward normal
        x0, x1 = o[r, 0], o[r, 1]
        dx = math.sqrt(x0 * x0 + x1 * x1)
        n0, n1 = x0 / max(dx, eps), x1 / max(dx, eps)
        bd = o[r, boundary_at]
        w = min(max((b_inf - bd) / b_inf, 0.0), 1.0)
        ot = v0 * n0 + v1 * n1
        a = w * max(ot, 0.0)
        v0, v1 = v0 - a * n0, v1 - a * n1
        a = k_b * w**2
        p0, p1 = p0 - a * n0, p1 - a * n1
        lo, hi = _bound(lo, hi, n0, gamma * (bd - floor))
        v0, v1 = v0 + p0, v1 + p1
        sp = math.sqrt(v0 * v0 + v1 * v1)
        scale = min(1.0, v_max / max(sp, eps))
        v0, v1 = v0 * scale, v1 * scale
        sp = min(sp, v_max)
        alpha = math.atan2(v1, v0)
        lin = sp * math.cos(alpha)
        if lo <= hi:
            lin = min(max(lin, lo), hi)
        else:
            lin = 0.0
        if reverse and abs(alpha) > np.pi / 2:
            alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
        ang = k_head * alpha
        if sp < 1e-6:
            lin, ang = 0.0, 0.0
        out[r, 0] = min(max(lin, -limit), limit)
        out[r, 1] = min(max(ang, -limit), limit)
    return out
