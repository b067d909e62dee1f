"""The continuous-time check's per-copy helpers and its first-violation search
(:mod:`dnmpc_gym.envs.continuous`, called from :func:`~dnmpc_gym.envs._ct_core._batch_core`): the motion
records, the pair curvature bound, the agent pairs' caches, the chord test in squares, and the search of
every violated (spec, agent)'s first violation.

Plain loops over numbers, run as Python on the reference path and compiled with the same code objects on
the fast path (:func:`dnmpc_gym.envs._ct_loops._fast`).
"""

from __future__ import annotations

import math

from dnmpc_gym.envs._ct_scalar import _SCREEN_MARGIN, _first_time, _pair_accel_free, _pos


def _motion(model, traj, U, W, j, nx, nu, n, s, a, dt, mot, P1, P1done):
    """Fill agent ``a``'s motion record of sub-step ``s`` of copy row ``j`` (:func:`~dnmpc_gym.envs._ct_scalar._pos`,
    then the heading's cosine and sine) and the exact end position ``P1[s, a]``, once."""
    if P1done[s, a]:
        return
    x0 = a * nx
    u0 = a * nu
    if model[a] == 1:
        mot[s, a, 0] = traj[j, s, x0]
        mot[s, a, 1] = traj[j, s, x0 + 1]
        mot[s, a, 2] = traj[j, s, x0 + 2]
        mot[s, a, 3] = U[j, u0]
        mot[s, a, 4] = U[j, u0 + 1] + W[j, s, x0 + 2]
        mot[s, a, 5] = W[j, s, x0]
        mot[s, a, 6] = W[j, s, x0 + 1]
        mot[s, a, 7] = math.cos(traj[j, s, x0 + 2])
        mot[s, a, 8] = math.sin(traj[j, s, x0 + 2])
    else:
        for k in range(3):
            if k < n:
                mot[s, a, k] = traj[j, s, x0 + k]
                mot[s, a, 3 + k] = U[j, u0 + k] + W[j, s, x0 + k]
            else:
                mot[s, a, k] = 0.0
                mot[s, a, 3 + k] = 0.0
        mot[s, a, 6] = 0.0
        mot[s, a, 7] = 0.0
        mot[s, a, 8] = 0.0
    x, y, z = _pos(model[a], mot[s, a, 0], mot[s, a, 1], mot[s, a, 2], mot[s, a, 3], mot[s, a, 4], mot[s, a, 5],
                   mot[s, a, 6], mot[s, a, 7], mot[s, a, 8], dt)
    P1[s, a, 0] = x
    P1[s, a, 1] = y
    P1[s, a, 2] = z
    P1done[s, a] = True


def _pair_curvature(model, traj, U, W, j, nx, nu, acb, cva, s, a, c, dt):
    """Bound on ``|p_a'' - p_c''|`` over sub-step ``s`` (m/s^2): for two unicycles from their heading
    difference (:func:`~dnmpc_gym.envs._ct_scalar._pair_accel_free`, no trigonometry), else ``A_a + A_c``.
    Symmetric bit for bit (computed in index order), so both columns of a pair see the same bound."""
    if a > c:
        a, c = c, a
    if model[a] != 1 or model[c] != 1:
        return acb[s, a] + acb[s, c]
    da = acb[s, a] * abs(U[j, a * nu + 1] + W[j, s, a * nx + 2])
    dc = acb[s, c] * abs(U[j, c * nu + 1] + W[j, s, c * nx + 2])
    return _pair_accel_free(cva[s, a], cva[s, c], traj[j, s, a * nx + 2] - traj[j, s, c * nx + 2], da, dc, dt)


def _pair_lookup(keys, vals, count, s, r, u, sg, off):
    """Index of the cache entry of the agent pair ``r < u`` in sub-step ``s`` with the column's sign and offset
    (the same clearance function, bit for bit: the relative position only changes sign), -1 if none (``keys``
    ``(cap, 4)`` int64 ``[s, r, u, sign > 0]``, ``vals[:, 0]`` the offset, ``count`` entries)."""
    sp = 1 if sg > 0 else 0
    for k in range(count):
        if keys[k, 0] == s and keys[k, 1] == r and keys[k, 2] == u and keys[k, 3] == sp and vals[k, 0] == off:
            return k
    return -1


def _pair_store(keys, vals, count, s, r, u, sg, off):
    """A new cache entry's index (its key and offset written), -1 if the cache is full."""
    if count >= keys.shape[0]:
        return -1
    keys[count, 0] = s
    keys[count, 1] = r
    keys[count, 2] = u
    keys[count, 3] = 1 if sg > 0 else 0
    vals[count, 0] = off
    return count


def _chord_ends(traj, targets, j, b, s, i, t, nx, n, N, ag):
    """The ends ``a``, ``b`` (zeros beyond ``n``) of the chord of agent ``i``'s offset from its target ``t``
    (agent ``t`` if ``ag``, else fixed target ``t - N`` of copy ``b``) over sub-step ``s`` of row ``j``:
    the relative positions at the sub-step's two RK4 states."""
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    b0 = 0.0
    b1 = 0.0
    b2 = 0.0
    for k in range(n):
        qa = traj[j, s, t * nx + k] if ag else targets[b, t - N, k]
        qb = traj[j, s + 1, t * nx + k] if ag else targets[b, t - N, k]
        ra = traj[j, s, i * nx + k] - qa
        rb = traj[j, s + 1, i * nx + k] - qb
        if k == 0:
            a0 = ra
            b0 = rb
        elif k == 1:
            a1 = ra
            b1 = rb
        else:
            a2 = ra
            b2 = rb
    return a0, a1, a2, b0, b1, b2


def _chord_clear(a0, a1, a2, b0, b1, b2, th):
    """Whether every point of the segment from ``a`` to ``b`` is at least ``th > 0`` from the origin, in
    squares (no root, no division): the closest point is an end unless the origin projects inside, where
    the squared distance is ``(|a|^2 |d|^2 - (a . d)^2) / |d|^2`` (``d = b - a``)."""
    d0 = b0 - a0
    d1 = b1 - a1
    d2 = b2 - a2
    ad = a0 * d0 + a1 * d1 + a2 * d2
    t2 = th * th
    if ad >= 0.0:
        return a0 * a0 + a1 * a1 + a2 * a2 >= t2
    if b0 * d0 + b1 * d1 + b2 * d2 <= 0.0:
        return b0 * b0 + b1 * b1 + b2 * b2 >= t2
    dd = d0 * d0 + d1 * d1 + d2 * d2
    return (a0 * a0 + a1 * a1 + a2 * a2) * dd - ad * ad >= t2 * dd


def _first_violations(model, traj, U, W, j, b, nx, nu, dt, targets, offset, sign, source, starts, ends, party, ttol,
                      scratch, clear, t_first, who_first):
    """The first violation of every violated (spec, agent) of copy ``b`` (row ``j``): its sub-steps in order,
    in each the columns a bound does not clear of 0 searched left first
    (:func:`~dnmpc_gym.envs._ct_scalar._first_time`)."""
    S = W.shape[1]
    N = offset.shape[1]
    n = targets.shape[2]
    (D2, _pmin, _pmax, lbs, lbc, _colx, state, vs, jmp, acb, cva, vmax, emax, mot, P1, P1done, stk_t, stk_r,
     tmin, _argc, ncache, _rkeys, _rvals, fkeys, fvals, amax, thv) = scratch
    for q in range(4):
        for i in range(N):
            if not clear[q, i] <= 0.0:
                continue
            # each column's end-state threshold with the period's bounds: a sub-step whose two end states pass
            # it passes the sub-step's own end-state test below (its bounds are smaller), so it is skipped
            for c in range(starts[q], ends[q]):
                if state[i, c] == 0:
                    continue
                t = source[c]
                ag = t < N
                half = 0.5 * ((vmax[i] + vmax[t] if ag else vmax[i]) * dt + (emax[i] + emax[t] if ag else emax[i]))
                if sign[c] > 0:
                    thv[c] = _SCREEN_MARGIN - offset[b, i, c] + half
                else:
                    cv = 0.125 * dt * dt * (amax[i] + amax[t] if ag else amax[i]) + (emax[i] + emax[t] if ag else
                                                                                       emax[i])
                    thv[c] = offset[b, i, c] - _SCREEN_MARGIN - (cv if cv < half else half)
            found = False
            for s in range(S):
                best_t = -1.0
                best_c = -1
                for c in range(starts[q], ends[q]):
                    st = state[i, c]
                    if st == 0:
                        continue
                    if st == 2 and lbc[i, c] > _SCREEN_MARGIN:  # the whole period clear
                        continue
                    if st == 1 and lbs[s, i, c] > _SCREEN_MARGIN:  # this sub-step clear
                        continue
                    t = source[c]
                    sg = sign[c]
                    r = i if i < t else t
                    u = t if i < t else i
                    da2 = D2[r, u, s]
                    db2 = D2[r, u, s + 1]
                    th = thv[c]
                    if sg > 0:
                        if th <= 0.0 or (da2 >= th * th and db2 >= th * th):
                            continue
                    elif th >= 0.0 and da2 <= th * th and db2 <= th * th:
                        continue
                    ag = t < N
                    off = offset[b, i, c]
                    vps = vs[s, i] + vs[s, t] if ag else vs[s, i]
                    e = jmp[s, i] + jmp[s, t] if ag else jmp[s, i]
                    # both end states clear of 0 by more than half the motion over the sub-step (keep-in: or the
                    # chord's deviation), then (keep-out) the chord between them by more than its deviation
                    half = 0.5 * (vps * dt + e)
                    cv = 0.125 * dt * dt * (acb[s, i] + acb[s, t] if ag else acb[s, i]) + e
                    if sg > 0:
                        th = _SCREEN_MARGIN - off + half
                        m2 = da2 if da2 < db2 else db2
                        if th <= 0.0 or m2 >= th * th:
                            continue
                        th = _SCREEN_MARGIN - off + cv
                        a0, a1, a2, b0, b1, b2 = _chord_ends(traj, targets, j, b, s, i, t, nx, n, N, ag)
                        if th <= 0.0 or _chord_clear(a0, a1, a2, b0, b1, b2, th):
                            continue
                    else:
                        th = off - _SCREEN_MARGIN - (cv if cv < half else half)
                        m2 = da2 if da2 > db2 else db2
                        if th >= 0.0 and m2 <= th * th:
                            continue
                    # the sub-step's start value minus the speed bound over dt (once a column of the spec is
                    # violated at best_t, only an earlier crossing matters)
                    if sg * math.sqrt(da2) + off - vps * (best_t if best_c >= 0 else dt) > _SCREEN_MARGIN:
                        continue
                    hit = -1
                    if ag:  # the twin column (t, i) with the same offset crosses at the same time, bit for bit
                        r = i if i < t else t
                        u = t if i < t else i
                        hit = _pair_lookup(fkeys, fvals, ncache[1], s, r, u, sg, off)
                    if hit >= 0:
                        tf = fvals[hit, 1]
                    else:
                        _motion(model, traj, U, W, j, nx, nu, n, s, i, dt, mot, P1, P1done)
                        fx = 0.0
                        fy = 0.0
                        fz = 0.0
                        if ag:
                            _motion(model, traj, U, W, j, nx, nu, n, s, t, dt, mot, P1, P1done)
                            A = acb[s, i] + acb[s, t]
                            if A > 0.0:
                                A2 = _pair_curvature(model, traj, U, W, j, nx, nu, acb, cva, s, i, t, dt)
                                if A2 < A:
                                    A = A2
                        else:
                            A = acb[s, i]
                            fx = targets[b, t - N, 0]
                            if n > 1:
                                fy = targets[b, t - N, 1]
                            if n > 2:
                                fz = targets[b, t - N, 2]
                        tf = _first_time(model, mot, s, i, t, N, fx, fy, fz, dt, sg, off, ttol, A, vps, stk_t, stk_r,
                                         P1[s, i, 0] - (P1[s, t, 0] if ag else fx),
                                         P1[s, i, 1] - (P1[s, t, 1] if ag else fy),
                                         P1[s, i, 2] - (P1[s, t, 2] if ag else fz))
                        if ag:
                            k = _pair_store(fkeys, fvals, ncache[1], s, r, u, sg, off)
                            if k >= 0:
                                ncache[1] = k + 1
                                fvals[k, 1] = tf
                    if tf >= 0.0 and (best_c < 0 or tf < best_t):
                        best_t = tf
                        best_c = c
                if best_c >= 0:
                    t_first[q, i] = s * dt + best_t
                    who_first[q, i] = party[best_c]
                    found = True
                    break
            if not found:
                # only at the final RK4 state, or a dip within the tolerance: the minimum's own time
                t_first[q, i] = tmin[q, i]
                who_first[q, i] = -1
