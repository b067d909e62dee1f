"""The formation shift's per-run work and its point checks, compiled (numba).

:func:`run_shifts` is the body of :func:`~dnmpc_gym.controllers.formation_shift.shift_round_obstacles`
for one run of samples in the plane: per sample and direction the shortest clear shift
(``_shortest_clear``), then the dynamic programme over the run's shift options with the segment
check between consecutive options (``segments_clear``), as one compiled loop instead of numpy calls
per sample. The same floating-point operations on every number that decides: the two products of a
planar dot product or squared norm added (two terms: either order is the same sum), the root, the
same comparisons; the shortest clear shift is the least candidate that no interval holds (the
numpy code's sorted sweep finds that same value); options in direction order, the zero option first;
ties of the programme to the first option, as ``np.argmin``. :func:`inside_bands_flags` is
``inside_bands`` (a point inside an obstacle's band) by a box per sample instead of a k-d tree of
every point: the same norm (squares summed in coordinate order, the root) and comparison on every
pair the box test leaves (a superset of the pairs within reach). :func:`shifted_and_moved` adds the
shifts and takes the longest step per sample in one pass; :func:`blend_points` makes the formation's
references from the centroid and the offsets in one pass; :func:`largest_need_ratio` the formation's
largest pair need ratio over every pair (the k-d trees' value: the pairs they leave out have smaller ratios).
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym._jit import njit_cached

__all__ = ["run_shifts", "inside_bands_flags", "shifted_and_moved", "blend_points", "largest_need_ratio"]


@njit_cached
def _shortest_clear_2d(P, centres, band, dirs, longest, mags_row, rel0, rel1, sqd, bsq):  # pragma: no cover - compiled
    """``_shortest_clear`` of the points ``P`` ``(N, 2)`` into ``mags_row`` ``(D,)``; ``rel0``,
    ``rel1``, ``sqd``, ``bsq`` are scratch arrays of length ``N L``."""
    N = P.shape[0]
    L = centres.shape[0]
    D = dirs.shape[0]
    lim = longest + 1e-6
    count = 0
    for i in range(N):
        for ob in range(L):
            r0 = P[i, 0] - centres[ob, 0]
            r1 = P[i, 1] - centres[ob, 1]
            s = r0 * r0 + r1 * r1
            if np.sqrt(s) < band[i, ob] + lim:
                rel0[count] = r0
                rel1[count] = r1
                sqd[count] = s
                bsq[count] = band[i, ob] * band[i, ob]
                count += 1
    if count == 0:
        for d in range(D):
            mags_row[d] = 0.0
        return
    lo = np.empty(count)
    hi = np.empty(count)
    for d in range(D):
        d0 = dirs[d, 0]
        d1 = dirs[d, 1]
        for q in range(count):
            b = rel0[q] * d0 + rel1[q] * d1
            c = sqd[q] - bsq[q]
            disc = b * b - c
            if disc > 0:
                root = np.sqrt(disc)
                lo[q] = -b - root
                hi[q] = -b + root
            else:
                lo[q] = np.inf
                hi[q] = -np.inf
        # the least candidate (0, or an upper end hi + 1e-9 of an interval reaching the positive
        # shifts), at most ``longest``, that no interval (lo, hi) with hi > 0 holds
        best = np.inf
        for q in range(-1, count):
            if q < 0:
                cand = 0.0
            else:
                if not hi[q] > 0:
                    continue
                cand = hi[q] + 1e-9
            if not cand <= longest or not cand < best:
                continue
            free = True
            for p in range(count):
                if hi[p] > 0 and lo[p] < cand and hi[p] > cand:
                    free = False
                    break
            if free:
                best = cand
        mags_row[d] = best


@njit_cached
def _segments_clear_2d(Pk, Pprev, prev_opt, n_prev, opt, n_opt, centres, dist, kn, step, shift, clear):  # pragma: no cover - compiled
    """``segments_clear`` of the options: ``clear[o, p]`` whether every agent's segment from
    ``Pprev + prev_opt[p]`` to ``Pk + opt[o]`` keeps its ``kn`` from every obstacle, checked over the
    agents and obstacles of the pairs nearer than ``kn + step + shift + 1e-6`` (``dist`` the agents'
    distances from the obstacles at this sample)."""
    N = Pk.shape[0]
    L = centres.shape[0]
    rows = np.zeros(N, dtype=np.bool_)
    cols = np.zeros(L, dtype=np.bool_)
    for i in range(N):
        reach = step[i] + shift + 1e-6
        for ob in range(L):
            if dist[i, ob] < kn[i, ob] + reach:
                rows[i] = True
                cols[ob] = True
    ai = np.flatnonzero(rows)
    ol = np.flatnonzero(cols)
    for o in range(n_opt):
        for p in range(n_prev):
            ok = True
            for ii in range(len(ai)):
                i = ai[ii]
                a0 = (Pk[i, 0] - Pk[i, 0]) + Pprev[i, 0] + prev_opt[p, 0]
                a1 = (Pk[i, 1] - Pk[i, 1]) + Pprev[i, 1] + prev_opt[p, 1]
                e0 = (Pk[i, 0] + opt[o, 0]) - a0
                e1 = (Pk[i, 1] + opt[o, 1]) - a1
                dd = max(e0 * e0 + e1 * e1, 1e-12)
                for jj in range(len(ol)):
                    ob = ol[jj]
                    c0 = centres[ob, 0]
                    c1 = centres[ob, 1]
                    t = ((c0 - a0) * e0 + (c1 - a1) * e1) / dd
                    if t < 0.0:
                        t = 0.0
                    elif t > 1.0:
                        t = 1.0
                    g0 = (a0 + t * e0) - c0
                    g1 = (a1 + t * e1) - c1
                    if not np.sqrt(g0 * g0 + g1 * g1) >= kn[i, ob]:
                        ok = False
                        break
                if not ok:
                    break
            clear[o, p] = ok


@njit_cached
def run_shifts(Prun, centres, bn, kn, dirs, longest, back_mask, need_run, ramp, smooth, V_run):  # pragma: no cover - compiled
    """One run of ``shift_round_obstacles`` in the plane: the shifts ``V_run`` ``(R + 1, 2)`` of the
    run's samples and the sample after it (no shift), chosen by the dynamic programme; False when
    some sample has no option or no sequence of options is clear (the caller's ``None``).

    ``Prun`` ``(R + 2, N', 2)``: the near agents' references at the sample before the run, the run's
    ``R`` samples and the one after; ``bn``, ``kn`` ``(N', L)`` their bands and keep-outs; ``dirs``
    ``(D, 2)``; ``back_mask`` ``(R, D)`` the directions back along the formation's way per sample;
    ``need_run`` ``(R,)`` the samples that need a shift."""
    R = Prun.shape[0] - 2
    N = Prun.shape[1]
    L = centres.shape[0]
    D = dirs.shape[0]
    # every agent's distance from every obstacle at every sample of the run and after it
    dist = np.empty((R + 2, N, L))
    for r in range(R + 2):
        for i in range(N):
            for ob in range(L):
                e0 = Prun[r, i, 0] - centres[ob, 0]
                e1 = Prun[r, i, 1] - centres[ob, 1]
                dist[r, i, ob] = np.sqrt(e0 * e0 + e1 * e1)
    step = np.empty((R + 1, N))
    for r in range(R + 1):
        for i in range(N):
            e0 = Prun[r + 1, i, 0] - Prun[r, i, 0]
            e1 = Prun[r + 1, i, 1] - Prun[r, i, 1]
            step[r, i] = np.sqrt(e0 * e0 + e1 * e1)
    mags = np.empty((R, D))
    rel0 = np.empty(N * L)
    rel1 = np.empty(N * L)
    sqd = np.empty(N * L)
    bsq = np.empty(N * L)
    for r in range(R):
        _shortest_clear_2d(Prun[r + 1], centres, bn, dirs, longest, mags[r], rel0, rel1, sqd, bsq)
        for d in range(D):
            if back_mask[r, d]:
                mags[r, d] = np.inf
    needed = np.flatnonzero(need_run)
    options = np.zeros((R + 1, D + 1, 2))
    n_options = np.zeros(R + 1, dtype=np.intp)
    back = np.zeros((R + 1, D + 1), dtype=np.intp)
    prev_cost = np.zeros(D + 1)
    prev_len = np.zeros(D + 1)
    n_prev = 1  # the unshifted sample before the run
    prev_opt = np.zeros((D + 1, 2))
    m = np.empty(D)
    opt_len = np.empty(D + 1)
    clear = np.empty((D + 1, D + 1), dtype=np.bool_)
    cost = np.empty(D + 1)
    for r in range(R + 1):
        opt = options[r]
        n_opt_r = 0
        if r < R:
            for d in range(D):
                m[d] = mags[r, d]
            if not need_run[r]:  # a sample of the ramp: toward the nearest sample's shift that needs one
                near = needed[0]
                for q in range(1, len(needed)):
                    if abs(needed[q] - r) < abs(near - r):
                        near = needed[q]
                w = max(0.0, 1.0 - abs(near - r) / (ramp + 1))
                for d in range(D):
                    x = m[d]
                    y = w * mags[near, d]
                    if np.isnan(x) or np.isnan(y):
                        m[d] = np.nan
                    elif y > x:
                        m[d] = y
                inband = False
                for i in range(N):
                    for ob in range(L):
                        if dist[r + 1, i, ob] < bn[i, ob]:
                            inband = True
                if not inband:  # a sample of the ramp may stay where it is
                    opt[0, 0] = 0.0
                    opt[0, 1] = 0.0
                    n_opt_r = 1
            for d in range(D):
                if np.isfinite(m[d]) and m[d] > 0:
                    opt[n_opt_r, 0] = dirs[d, 0] * m[d]
                    opt[n_opt_r, 1] = dirs[d, 1] * m[d]
                    n_opt_r += 1
            if n_opt_r == 0:
                return False
        else:  # the sample after the run: no shift
            opt[0, 0] = 0.0
            opt[0, 1] = 0.0
            n_opt_r = 1
        n_options[r] = n_opt_r
        shift = -np.inf
        for o in range(n_opt_r):
            opt_len[o] = np.sqrt(opt[o, 0] * opt[o, 0] + opt[o, 1] * opt[o, 1])
            shift = max(shift, opt_len[o])
        for p in range(n_prev):
            shift = max(shift, prev_len[p])
        _segments_clear_2d(Prun[r + 1], Prun[r], prev_opt, n_prev, opt, n_opt_r, centres, dist[r + 1], kn, step[r],
                           shift, clear)
        for o in range(n_opt_r):
            best = np.inf
            arg = 0
            for p in range(n_prev):
                if clear[o, p]:
                    e0 = opt[o, 0] - prev_opt[p, 0]
                    e1 = opt[o, 1] - prev_opt[p, 1]
                    total = prev_cost[p] + smooth * np.sqrt(e0 * e0 + e1 * e1)
                else:
                    total = np.inf
                if total < best:
                    best = total
                    arg = p
            back[r, o] = arg
            cost[o] = opt_len[o] + best
        for o in range(n_opt_r):
            prev_cost[o] = cost[o]
            prev_len[o] = opt_len[o]
            prev_opt[o, 0] = opt[o, 0]
            prev_opt[o, 1] = opt[o, 1]
        n_prev = n_opt_r
    if not np.isfinite(prev_cost[0]):
        return False
    j = 0
    for r in range(R, -1, -1):
        V_run[r, 0] = options[r, j, 0]
        V_run[r, 1] = options[r, j, 1]
        j = back[r, j]
    return True


@njit_cached
def inside_bands_flags(pts, centres, band, out):  # pragma: no cover - compiled
    """``out[i, k]`` set where agent i's point k ``pts[i, k]`` is inside some obstacle's band:
    ``|p - c_l| < band[i, ob]`` (squares summed in coordinate order, the root). Per sample, only the
    obstacles whose largest band reaches the box of the sample's points are checked."""
    N, K, n = pts.shape
    L = centres.shape[0]
    reach = np.empty(L)
    for ob in range(L):
        mx = -np.inf
        for i in range(N):
            if band[i, ob] > mx:
                mx = band[i, ob]
        reach[ob] = mx * (1 + 1e-9) + 1e-9
    lo = np.empty(n)
    hi = np.empty(n)
    for k in range(K):
        for c in range(n):
            lo[c] = np.inf
            hi[c] = -np.inf
        for i in range(N):
            for c in range(n):
                v = pts[i, k, c]
                if v < lo[c]:
                    lo[c] = v
                if v > hi[c]:
                    hi[c] = v
        for ob in range(L):
            gap = 0.0
            for c in range(n):
                g = max(lo[c] - centres[ob, c], centres[ob, c] - hi[c], 0.0)
                gap += g * g
            if not np.sqrt(gap) <= reach[ob]:  # every point farther than the largest band (or not finite)
                if np.isfinite(gap):
                    continue
            for i in range(N):
                s = 0.0
                for c in range(n):
                    e = pts[i, k, c] - centres[ob, c]
                    if c == 0:
                        s = e * e
                    else:
                        s += e * e
                if np.sqrt(s) < band[i, ob]:
                    out[i, k] = True


@njit_cached
def shifted_and_moved(pts, V, shifted, moved_sq):  # pragma: no cover - compiled
    """``shifted = pts + V[None]`` and ``moved_sq[k]`` the largest over the agents of the squared
    step ``|shifted[i, k + 1] - shifted[i, k]|^2`` (squares summed in coordinate order)."""
    N, K, n = pts.shape
    for i in range(N):
        for k in range(K):
            for c in range(n):
                shifted[i, k, c] = pts[i, k, c] + V[k, c]
    for k in range(K - 1):
        mx = -np.inf
        for i in range(N):
            s = 0.0
            for c in range(n):
                e = shifted[i, k + 1, c] - shifted[i, k, c]
                if c == 0:
                    s = e * e
                else:
                    s += e * e
            if np.isnan(s) or np.isnan(mx):
                mx = np.nan
            elif s > mx:
                mx = s
        moved_sq[k] = mx


@njit_cached
def blend_points(centre, scale, rest, lam, o0, o1, out):  # pragma: no cover - compiled
    """``out[i, k] = centre[k] + scale[k] * (rest[k] * o0[i] + lam[k] * o1[i])`` (the formation's
    references: the centroid plus the scaled blend of the start and goal offsets, ``rest = 1 - lam``),
    each number with numpy's operations on the broadcast arrays."""
    N, n = o0.shape
    K = centre.shape[0]
    for i in range(N):
        for k in range(K):
            for c in range(n):
                out[i, k, c] = centre[k, c] + scale[k] * (rest[k] * o0[i, c] + lam[k] * o1[i, c])


@njit_cached
def largest_need_ratio(offs, need):  # pragma: no cover - compiled
    """``max need[i, j] / |offs[m, i] - offs[m, j]|`` over the rows m and the pairs ``i < j`` (the
    squares summed in coordinate order, the root, the quotient), by every pair."""
    M, N, n = offs.shape
    best = -np.inf
    for m in range(M):
        for i in range(N):
            for j in range(i + 1, N):
                s = 0.0
                for c in range(n):
                    e = offs[m, i, c] - offs[m, j, c]
                    if c == 0:
                        s = e * e
                    else:
                        s += e * e
                d = np.sqrt(s)
                if d > 0:
                    r = need[i, j] / d
                elif need[i, j] > 0:  # numpy's quotients by zero
                    r = np.inf
                elif need[i, j] < 0:
                    r = -np.inf
                else:
                    r = np.nan
                if np.isnan(r):
                    return np.nan
                if r > best:
                    best = r
    return best
