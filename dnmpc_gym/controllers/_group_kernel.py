"""The group schedule's clearance check of one chunk of delays, compiled (numba).

:func:`chunk_clear` is the loop of :func:`~dnmpc_gym.controllers.group_schedule.group_schedule`
over a group's members for one chunk of candidate delays, each member checked with
:func:`~dnmpc_gym.controllers.path_checks._clear` against the placed agents it may meet, written
as one compiled loop: the same screens in the same floating-point operations (squares summed in
order, the root of the least square; the window boxes; ``need + (_STRIDE - 1) step``), so the
same delays, without a numpy call per member.
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym._jit import njit_cached

__all__ = ["chunk_clear"]


@njit_cached
def _least_square(base, i, idx, row, step, other, j, count):  # pragma: no cover - compiled
    """The least squared distance between member ``i``'s delayed samples ``base[i, idx[row, u * step]]``
    and ``other[j, u]`` over ``u < count`` (squares summed in coordinate order, as numpy's ``sum``)."""
    n = base.shape[2]
    mn = np.inf
    for u in range(count):
        t = idx[row, u * step]
        s = 0.0
        for d in range(n):
            e = base[i, t, d] - other[j, u, d]
            if d == 0:
                s = e * e
            else:
                s += e * e
        if s < mn:
            mn = s
    return mn


@njit_cached
def chunk_clear(lo, n_rows, meeting, close_ptr, close_idx, placed, base, idx, trajs, coarse, box_lo, box_hi,
                need, speeds, dt, stride, window, block):  # pragma: no cover - compiled
    """Per delay ``lo .. lo + n_rows - 1`` of the chunk, whether every member in ``meeting`` (in
    order) delayed by it keeps ``need`` clear of every placed agent it may meet (``close_idx
    [close_ptr[i]:close_ptr[i + 1]]`` with ``placed``), as the per-member ``_clear`` calls decide it:
    the members' delayed samples ``base[i][idx[k]]``, the placed agents' timed paths ``trajs``,
    their every ``stride``-th sample ``coarse`` and window boxes ``box_lo``/``box_hi`` (``window``
    coarse samples each); with more than ``2 block`` others the ones the box test puts farther than
    ``need + (stride - 1) step`` from the member's remaining delays are left out first; a coarse gap
    below need fails, one at least ``need + (stride - 1) step`` passes, the rest is checked at every
    sample. A delay that fails a member is not tried on the next ones; the loop stops when none is
    left."""
    T = base.shape[1]
    n = base.shape[2]
    Tc = coarse.shape[1]
    W = box_lo.shape[1]
    ok = np.ones(n_rows, dtype=np.bool_)
    js = np.empty(close_idx.shape[0], dtype=np.intp)
    keep = np.empty(close_idx.shape[0], dtype=np.bool_)
    lo_c = np.empty((W, n))
    hi_c = np.empty((W, n))
    for m in range(meeting.shape[0]):
        i = meeting[m]
        nj = 0
        for q in range(close_ptr[i], close_ptr[i + 1]):
            j = close_idx[q]
            if placed[j]:
                js[nj] = j
                nj += 1
        if nj == 0:
            continue
        for a in range(nj):
            keep[a] = True
        if nj > 2 * block:  # the box test: the boxes of the member's remaining delays per window
            for w in range(W):
                for d in range(n):
                    lo_c[w, d] = np.inf
                    hi_c[w, d] = -np.inf
            for r in range(n_rows):
                if not ok[r]:
                    continue
                for u in range(Tc):
                    t = idx[lo + r, u * stride]
                    w = u // window
                    for d in range(n):
                        v = base[i, t, d]
                        if v < lo_c[w, d]:
                            lo_c[w, d] = v
                        if v > hi_c[w, d]:
                            hi_c[w, d] = v
            for a in range(nj):
                j = js[a]
                box = np.inf
                for w in range(W):
                    s = 0.0
                    for d in range(n):
                        g = max(max(box_lo[j, w, d] - hi_c[w, d], lo_c[w, d] - box_hi[j, w, d]), 0.0)
                        if d == 0:
                            s = g * g
                        else:
                            s += g * g
                    s = np.sqrt(s)
                    if s < box:
                        box = s
                far = need[i, j] + (stride - 1) * ((speeds[i] + speeds[j]) * dt)
                keep[a] = box <= far * (1 + 1e-9) + 1e-9
        any_ok = False
        for r in range(n_rows):
            if not ok[r]:
                continue
            for a in range(nj):
                if not keep[a]:
                    continue
                j = js[a]
                nd = need[i, j]
                gap = np.sqrt(_least_square(base, i, idx, lo + r, stride, coarse, j, Tc))
                if not gap >= nd:
                    ok[r] = False
                    break
                if gap - (stride - 1) * ((speeds[i] + speeds[j]) * dt) < nd:  # unsure: every sample
                    if not np.sqrt(_least_square(base, i, idx, lo + r, 1, trajs, j, T)) >= nd:
                        ok[r] = False
                        break
            if ok[r]:
                any_ok = True
        if not any_ok:
            break
    return ok


@njit_cached
def sample_segments(t01, p01, dt, times, rows, out):  # pragma: no cover - compiled
    """``out[rows[m], t] = p01[m, 0] (1 - w) + p01[m, 1] w`` with ``w = clip((times[t] - t01[m, 0]) / dt[m],
    0, 1)`` (numpy's ``clip``: the bound where the ratio is not beyond it, a NaN kept): the two-vertex
    paths of :func:`~dnmpc_gym.controllers.path_checks._sample_untimed` sampled element by element with
    numpy's floating-point operations, without its ``(M, T, n)`` temporaries."""
    n = out.shape[2]
    for m in range(rows.shape[0]):
        i = rows[m]
        t0 = t01[m, 0]
        span = dt[m]
        for t in range(times.shape[0]):
            w = (times[t] - t0) / span
            if not np.isnan(w):
                w = w if w > 0.0 else 0.0  # numpy's clip: max(a, b) = a > b ? a : b, then the min
                w = w if w < 1.0 else 1.0
            v = 1.0 - w
            for d in range(n):
                out[i, t, d] = p01[m, 0, d] * v + p01[m, 1, d] * w


@njit_cached
def longest_step_sq(P):  # pragma: no cover - compiled
    """The largest squared step ``max_{i, t} |P[i, t + 1] - P[i, t]|^2`` of paths ``P`` ``(N, T, n)`` (squares
    summed in coordinate order, as :func:`~dnmpc_gym.controllers.path_checks._sq_norm`), at least 0; NaN if
    some step is NaN (as numpy's ``max``)."""
    n = P.shape[2]
    mx = 0.0
    for i in range(P.shape[0]):
        for t in range(P.shape[1] - 1):
            s = 0.0
            for d in range(n):
                e = P[i, t + 1, d] - P[i, t, d]
                if d == 0:
                    s = e * e
                else:
                    s += e * e
            if np.isnan(s):
                return s
            if s > mx:
                mx = s
    return mx


@njit_cached
def mark_cell_pairs(key, agent, offsets, mark):  # pragma: no cover - compiled
    """``mark[a, b] = mark[b, a] = True`` for every two entries ``(key, agent)`` whose keys differ by one of
    ``offsets`` (``key`` sorted): the hash grid's pairs of
    :func:`~dnmpc_gym.controllers.path_checks._close_pairs` (its diagonal is cleared by the caller)."""
    E = key.shape[0]
    for o in range(offsets.shape[0]):
        off = offsets[o]
        for e in range(E):
            q = key[e] + off
            left = np.searchsorted(key, q, side="left")
            right = np.searchsorted(key, q, side="right")
            a = agent[e]
            for f in range(left, right):
                b = agent[f]
                mark[a, b] = True
                mark[b, a] = True


@njit_cached
def pair_coarse_far(Q, coarse, ua, ub):  # pragma: no cover - compiled
    """Per pair ``(ua[p], ub[p])`` the largest distance over the samples ``coarse`` of paths ``Q`` ``(N, T, n)``:
    ``_norm(Q[ua][:, coarse] - Q[ub][:, coarse]).max(axis=1)`` as the root of the largest square (squares
    summed in coordinate order; the correctly rounded root is monotone: the same numbers; NaN kept)."""
    n = Q.shape[2]
    out = np.empty(ua.shape[0])
    for p in range(ua.shape[0]):
        a = ua[p]
        b = ub[p]
        mx = -np.inf
        for c in range(coarse.shape[0]):
            t = coarse[c]
            s = 0.0
            for d in range(n):
                e = Q[a, t, d] - Q[b, t, d]
                if d == 0:
                    s = e * e
                else:
                    s += e * e
            if np.isnan(s):
                mx = s
                break
            if s > mx:
                mx = s
        out[p] = np.sqrt(mx)
    return out


@njit_cached
def delay_rows(trajs, base, mem, shift):  # pragma: no cover - compiled
    """``trajs[mem] = base[mem][:, idx]`` with ``idx[t] = max(t - shift, 0)``: the rows ``mem`` delayed by
    ``shift`` samples (the start held, then the path), copied element by element."""
    T = base.shape[1]
    n = base.shape[2]
    for m in range(mem.shape[0]):
        i = mem[m]
        for t in range(T):
            src = t - shift
            if src < 0:
                src = 0
            for d in range(n):
                trajs[i, t, d] = base[i, src, d]
