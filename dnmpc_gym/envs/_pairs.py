"""The engine's broad phase: the agent pairs of one period that can matter, from a uniform grid (numba).

The spec check, the observations and the continuous-time check read, for agent ``i``, its distance to
every other agent at every sub-step: O(N^2 S) work, most of it on pairs far apart. Over one control
period agent ``i``'s positions (the sub-step states and, for the continuous check, the exact motion
between them) lie in the ball of centre ``p_i(t0)`` and radius ``rho_i = max_s ||p_i,s - p_i(t0)|| +
v_i dt`` (``v_i`` the period's speed bound ``|u + w|`` or ``|v| + |(w1, w2)|``, as the continuous check
bounds it). A pair is a *candidate* when ``||p_i(t0) - p_j(t0)|| <= R + rho_i + rho_j`` (a uniform grid
of cells ``R + 2 max rho`` wide finds them in O(N + candidates)), or when it is a connectivity pair
(``j`` in ``N_i`` or ``i`` in ``N_j``; fixed). Any other pair stays more than the *reach* ``R`` apart
over the whole period.

The reach ``R`` of a copy is 1.25 times the larger of the largest sensing range and the largest ``r_i +
r_j`` (:func:`~dnmpc_gym.envs._params.scenario_params`, ``pair_reach``), so a non-candidate is out of
sensing range (its observation slot is zeros) and clear of its agent-agent bound. The candidates give
agent ``i`` the same answers as all pairs when its smallest agent-agent clearance over them is at most
``R + min_j (-(r_i + r_j)) - slack`` (``slack`` = 1 mm plus twice the largest motion over a sub-step): a
non-candidate then has a larger clearance at every instant, so it is neither the agent's minimum nor a
violation, nor a column the continuous check would refine (it prunes a column whose sampled minimum minus
half the pair's motion over a sub-step is not below the running minimum). An agent that fails the test (no
other agent near enough) takes every agent as a candidate (and is one of every agent's: the lists stay
symmetric). A copy with a non-finite state, or whose candidates are more than a third of all pairs, is
computed over all pairs. Only the agent-agent and connectivity columns use the candidates; obstacles and
the boundary are L + 1 columns per agent and are checked in full. In every case the results are those of
the all-pairs kernels, bit for bit (the tests compare them).
"""

from __future__ import annotations

import math

import numpy as np

from dnmpc_gym._jit import njit_cached

__all__ = ["PAIRS_FROM_N", "period", "finite_row", "candidates", "check_pairs", "others_obs"]

#: the broad phase is used from this many agents on (below, all pairs are faster: measured crossover 32-48)
PAIRS_FROM_N = 40


_jit = njit_cached


@_jit
def finite_row(traj, j):  # pragma: no cover
    """Whether every state of copy row ``j``'s period is finite."""
    for s in range(traj.shape[1]):
        for c in range(traj.shape[2]):
            if not np.isfinite(traj[j, s, c]):
                return False
    return True


@_jit
def _near(traj, j, cidx, i, t, lim):  # pragma: no cover
    """``||p_i(t0) - p_t(t0)|| <= lim`` (the same arithmetic whichever of the two comes first)."""
    r = i if i < t else t
    u = t if i < t else i
    acc = 0.0
    for k in range(cidx.shape[0]):
        d = traj[j, 0, cidx[k, r]] - traj[j, 0, cidx[k, u]]
        acc = acc + d * d
    return acc <= lim * lim


@_jit
def _add_pair(rep, cnt, lst, i, t):  # pragma: no cover
    """The pair ``(i, t)`` into both agents' lists: counted on the first pass (``rep == 0``), stored at the
    running ends ``cnt`` on the second."""
    if rep != 0:
        lst[cnt[i]] = t
        lst[cnt[t]] = i
    cnt[i] += 1
    cnt[t] += 1


@_jit
def candidates(traj, j, cidx, reach, extra, nb_idx, nvalid, mask):  # pragma: no cover
    """The candidate pairs of copy row ``j`` (module docstring) as sorted per-agent lists.

    ``extra`` ``(N,)``: what each ball radius adds to the sampled motion (``v_i dt``, or 0). ``nb_idx``,
    ``nvalid`` ``(N, N - 1)`` (the valid entries first, as :func:`~dnmpc_gym.envs._params.scenario_params`
    writes them) and ``mask`` ``(N, N)``: the copy's connectivity. Returns ``(ptr, lst)``:
    agent ``i``'s candidates are ``lst[ptr[i]:ptr[i + 1]]``, ascending (symmetric: ``j`` is a candidate of
    ``i`` exactly when ``i`` is one of ``j``)."""
    S = traj.shape[1] - 1
    n = cidx.shape[0]
    N = cidx.shape[1]
    rho = np.empty(N)
    rmax = 0.0
    for i in range(N):
        m = 0.0
        for s in range(1, S + 1):
            acc = 0.0
            for k in range(n):
                d = traj[j, s, cidx[k, i]] - traj[j, 0, cidx[k, i]]
                acc = acc + d * d
            if acc > m:
                m = acc
        rho[i] = math.sqrt(m) + extra[i]
        if rho[i] > rmax:
            rmax = rho[i]
    pad = 1e-6 + 1e-9 * reach
    hc = (reach + 2.0 * rmax + pad) * (1.0 + 1e-9) + 1e-9
    ny_dim = 1 if n > 1 else 0
    lo0 = math.inf
    hi0 = -math.inf
    lo1 = math.inf
    hi1 = -math.inf
    for i in range(N):
        x = traj[j, 0, cidx[0, i]]
        y = traj[j, 0, cidx[ny_dim, i]]
        lo0 = min(lo0, x)
        hi0 = max(hi0, x)
        lo1 = min(lo1, y)
        hi1 = max(hi1, y)
    while True:
        ncx = int((hi0 - lo0) / hc) + 1
        ncy = int((hi1 - lo1) / hc) + 1
        if ncx * ncy <= 4 * N + 16:
            break
        hc *= 2.0
    cell = np.empty(N, np.int64)
    cstart = np.zeros(ncx * ncy + 1, np.int64)
    for i in range(N):
        cx = min(int((traj[j, 0, cidx[0, i]] - lo0) / hc), ncx - 1)
        cy = min(int((traj[j, 0, cidx[ny_dim, i]] - lo1) / hc), ncy - 1)
        cell[i] = cx * ncy + cy
        cstart[cell[i] + 1] += 1
    for c in range(ncx * ncy):
        cstart[c + 1] += cstart[c]
    fill = cstart[:-1].copy()
    members = np.empty(N, np.int64)
    for i in range(N):  # agents by cell, ascending within a cell
        members[fill[cell[i]]] = i
        fill[cell[i]] += 1
    cnt = np.zeros(N + 1, np.int64)
    ptr = np.zeros(N + 1, np.int64)
    lst = np.empty(0, np.int64)
    for rep in range(2):  # count, then fill
        for i in range(N):
            cx = cell[i] // ncy
            cy = cell[i] - cx * ncy
            for ax in range(max(cx - 1, 0), min(cx + 2, ncx)):
                for ay in range(max(cy - 1, 0), min(cy + 2, ncy)):
                    c = ax * ncy + ay
                    for q in range(cstart[c], cstart[c + 1]):
                        t = members[q]
                        if t <= i or not _near(traj, j, cidx, i, t, reach + rho[i] + rho[t] + pad):
                            continue
                        _add_pair(rep, cnt, lst, i, t)
            for q in range(nvalid.shape[1]):  # the connectivity pairs that are not near (a valid prefix)
                if nvalid[i, q] == 0.0:
                    break
                t = nb_idx[i, q]
                if t == i or (t < i and mask[t, i]) or _near(traj, j, cidx, i, t, reach + rho[i] + rho[t] + pad):
                    continue
                _add_pair(rep, cnt, lst, i, t)
        if rep == 0:
            for i in range(N):
                ptr[i + 1] = ptr[i] + cnt[i]
            lst = np.empty(ptr[N], np.int64)
            for i in range(N):
                cnt[i] = ptr[i]
    for i in range(N):  # ascending per agent (insertion sort: a few entries each)
        for e in range(ptr[i] + 1, ptr[i + 1]):
            v = lst[e]
            p = e
            while p > ptr[i] and lst[p - 1] > v:
                lst[p] = lst[p - 1]
                p -= 1
            lst[p] = v
    return ptr, lst


@_jit
def _with_full(ptr, lst, full):  # pragma: no cover
    """The candidate lists with every agent of ``full`` a candidate of every other (still sorted, symmetric):
    O(candidates + N x full agents)."""
    N = ptr.shape[0] - 1
    fl = np.flatnonzero(full)
    nptr = np.zeros(N + 1, np.int64)
    out = np.empty(ptr[N] + 2 * N * fl.shape[0], np.int64)
    k = 0
    for i in range(N):
        if full[i]:
            for t in range(N):
                if t != i:
                    out[k] = t
                    k += 1
        else:  # merge the list and the full agents
            e = ptr[i]
            f = 0
            while e < ptr[i + 1] or f < fl.shape[0]:
                a = lst[e] if e < ptr[i + 1] else N
                c = fl[f] if f < fl.shape[0] else N
                t = a if a < c else c
                if a == t:
                    e += 1
                if c == t:
                    f += 1
                out[k] = t
                k += 1
        nptr[i + 1] = k
    return nptr, out[:k].copy()


@_jit
def _d2(traj, j, s, cidx, i, t):  # pragma: no cover
    """Squared distance of agents ``i`` and ``t`` at state row ``s``, summed as the all-pairs kernel does."""
    d = traj[j, s, cidx[0, i]] - traj[j, s, cidx[0, t]]
    acc = d * d
    for k in range(1, cidx.shape[0]):
        d = traj[j, s, cidx[k, i]] - traj[j, s, cidx[k, t]]
        acc = acc + d * d
    return acc


@_jit
def _d2t(traj, j, s, cidx, i, tg, o):  # pragma: no cover
    """Squared distance of agent ``i`` to the fixed target ``tg[o]`` at state row ``s``."""
    d = traj[j, s, cidx[0, i]] - tg[o, 0]
    acc = d * d
    for k in range(1, cidx.shape[0]):
        d = traj[j, s, cidx[k, i]] - tg[o, k]
        acc = acc + d * d
    return acc


@_jit
def check_pairs(traj, j, cidx, tg, off, sign, source, starts, ends, party, nb_idx, nvalid, mask, reach, omin,
                extra, vmax_dt, D_last, P, clear, s_first, who):  # pragma: no cover
    """:func:`~dnmpc_gym.envs._accel.period_check_into` of copy row ``j`` over the candidate pairs.

    ``tg`` ``(L1, n)``, ``off`` ``(N, M)``, ``nb_idx``, ``nvalid``, ``mask``: the copy's; ``reach`` its
    reach, ``omin`` ``(N,)`` ``min_j`` of the agent-agent offsets; ``extra``, ``vmax_dt``: each ball's added
    radius and the largest motion over a sub-step (0 without the continuous check). Writes what the
    all-pairs check writes (``D_last`` only for the candidates and the targets; ``P`` the end positions)
    and returns ``(ok, ptr, lst)``; ``ok`` False (nothing written) where the candidates are too many."""
    S = traj.shape[1] - 1
    n = cidx.shape[0]
    N = cidx.shape[1]
    L1 = tg.shape[0]
    ptr, lst = candidates(traj, j, cidx, reach, extra, nb_idx, nvalid, mask)
    if 3 * ptr[N] > N * (N - 1):
        return False, ptr, lst
    slack = 1e-3 + 2.0 * vmax_dt
    full = np.zeros(N, np.bool_)
    nfull = 0
    for i in range(N):  # the agents without another agent near enough take every agent as a candidate
        om = omin[i]
        if om == np.inf:
            continue
        lim = reach + om - slack
        best = np.inf
        for e in range(ptr[i], ptr[i + 1]):
            t = lst[e]
            m = np.inf
            for s in range(S):
                v = _d2(traj, j, s + 1, cidx, i, t)
                m = v if v < m else m
            cval = np.sqrt(m) + off[i, t]
            best = cval if cval < best else best
        if not (lim >= 0.0 and best <= lim):
            full[i] = True
            nfull += 1
    if nfull:
        ptr, lst = _with_full(ptr, lst, full)
    clear[...] = np.inf
    tmn = np.empty(L1)
    tmx = np.empty(L1)
    for i in range(N):
        for e in range(ptr[i], ptr[i + 1]):
            t = lst[e]
            mn = 0.0
            mx = 0.0
            v = 0.0
            for s in range(S):
                v = _d2(traj, j, s + 1, cidx, i, t)
                if s == 0:
                    mn = v
                    mx = v
                else:
                    mn = v if v < mn else mn
                    mx = v if v > mx else mx
            D_last[i, t] = np.sqrt(v)
            for q in range(2):
                c = starts[q] + t
                sg = sign[c]
                cval = np.sqrt(mn if sg > 0 else mx) * sg + off[i, c]
                if cval < clear[q, i]:
                    clear[q, i] = cval
        for o in range(L1):
            v = 0.0
            for s in range(S):
                v = _d2t(traj, j, s + 1, cidx, i, tg, o)
                if s == 0:
                    tmn[o] = v
                    tmx[o] = v
                else:
                    tmn[o] = v if v < tmn[o] else tmn[o]
                    tmx[o] = v if v > tmx[o] else tmx[o]
            D_last[i, N + o] = np.sqrt(v)
        for q in range(2, 4):
            for c in range(starts[q], ends[q]):
                sg = sign[c]
                o = source[c] - N
                cval = np.sqrt(tmn[o] if sg > 0 else tmx[o]) * sg + off[i, c]
                if cval < clear[q, i]:
                    clear[q, i] = cval
    for k in range(n):
        for i in range(N):
            P[k, i] = traj[j, S, cidx[k, i]]
    s_first[...] = -1
    who[...] = -1
    for q in range(4):
        for i in range(N):
            if not clear[q, i] <= 0.0:
                continue
            for s in range(S):
                best = np.inf
                arg = -1
                if q < 2:
                    for e in range(ptr[i], ptr[i + 1]):
                        c = starts[q] + lst[e]
                        cval = np.sqrt(_d2(traj, j, s + 1, cidx, i, lst[e])) * sign[c] + off[i, c]
                        if arg < 0 or cval < best:
                            best = cval
                            arg = c
                else:
                    for c in range(starts[q], ends[q]):
                        cval = np.sqrt(_d2t(traj, j, s + 1, cidx, i, tg, source[c] - N)) * sign[c] + off[i, c]
                        if arg < 0 or cval < best:
                            best = cval
                            arg = c
                if best <= 0.0:
                    s_first[q, i] = s + 1
                    who[q, i] = party[arg]
                    break
    return True, ptr, lst


@_jit
def _clip32(v, lo, hi):  # pragma: no cover
    return np.float32(lo if v < lo else (hi if v > hi else v))


@_jit
def others_obs(i, ptr, lst, D_last, P, sensing_i, mask_i, obs_i, lo_i, hi_i, col, order, key):  # pragma: no cover
    """Agent ``i``'s slots of the other agents from its candidates: those in sensing range nearest first
    (ties by index), then zeros, as the all-pairs kernel writes them. Returns the next column."""
    n = P.shape[0]
    K = P.shape[1] - 1
    m = 0
    for e in range(ptr[i], ptr[i + 1]):
        jj = lst[e]
        dj = D_last[i, jj]
        if not dj < sensing_i:
            continue
        pos = m
        while pos > 0 and key[pos - 1] > dj:
            key[pos] = key[pos - 1]
            order[pos] = order[pos - 1]
            pos -= 1
        key[pos] = dj
        order[pos] = jj
        m += 1
    for q in range(K):
        if q < m:
            jj = order[q]
            for k in range(n):
                obs_i[col] = _clip32((P[k, jj] - P[k, i]) * 1.0 + 0.0, lo_i[col], hi_i[col])
                col += 1
            v = 1.0 if mask_i[jj] else 0.0
            obs_i[col] = _clip32(v, lo_i[col], hi_i[col])
            obs_i[col + 1] = _clip32(1.0, lo_i[col + 1], hi_i[col + 1])
        else:  # (the slots' bounds hold 0: +-min(d_i, 2 r_D) and [0, 1], observations.py)
            for k in range(n + 2):
                obs_i[col + k] = 0.0
            col += n
        col += 2
    return col


@_jit
def speed_dt(model, U, W, j, nx, nu, n, N, dt, extra):  # pragma: no cover
    """Each agent's motion bound over a sub-step, ``v_i dt`` into ``extra`` (``v_i`` the period's largest speed
    bound, as the continuous check computes it); returns the largest."""
    vmm = 0.0
    for i in range(N):
        x0 = i * nx
        vm = 0.0
        for s in range(W.shape[1]):
            if model[i] == 1:
                w1 = W[j, s, x0]
                w2 = W[j, s, x0 + 1]
                sp = abs(U[j, i * nu]) + math.sqrt(w1 * w1 + w2 * w2)
            else:
                acc = 0.0
                for k in range(n):
                    q = U[j, i * nu + k] + W[j, s, x0 + k]
                    acc = acc + q * q
                sp = math.sqrt(acc)
            if sp > vm:
                vm = sp
        extra[i] = vm * dt * (1.0 + 1e-12) + 1e-12
        if extra[i] > vmm:
            vmm = extra[i]
    return vmm


@_jit
def period(traj, U, W, j, b, cidx, targets, offset, sign, source, starts, ends, party, nb_idx, nvalid, mask, pairs,
           D_last, P, clear, s_first, who, extra):  # pragma: no cover
    """The spec check of copy ``b`` (row ``j``) over its candidates, if they apply (:func:`check_pairs`).

    ``pairs``: ``(from_n, continuous, model, nx, nu, dt, reach, omin)``: with ``continuous`` the balls cover
    the motion between the sub-steps (the model codes and sizes of the continuous check); ``reach`` ``(B,)``,
    ``omin`` ``(B, N)`` per copy. ``extra`` ``(N,)`` scratch.
    Returns ``(used, ptr, lst)``."""
    _from_n, cont, model, nx, nu, dt, reach, omin = pairs
    N = cidx.shape[1]
    if not (reach[b] < np.inf and finite_row(traj, j)):
        return False, np.zeros(1, np.int64), np.zeros(1, np.int64)
    vdt = 0.0
    if cont:
        vdt = speed_dt(model, U, W, j, nx, nu, cidx.shape[0], N, dt, extra)
    else:
        extra[:] = 0.0
    used, ptr, lst = check_pairs(traj, j, cidx, targets[b], offset[b], sign, source, starts, ends, party, nb_idx[b],
                                 nvalid[b], mask[b], reach[b], omin[b], extra, vdt, D_last, P, clear[b], s_first[b],
                                 who[b])
    return used, ptr, lst
