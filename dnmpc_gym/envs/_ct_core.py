"""One copy's continuous-time check (:mod:`dnmpc_gym.envs.continuous`): the branch and bound of
:func:`_batch_core` (copy after copy) and the first-violation search of :func:`_first_violations`.

Plain loops over numbers (the helpers of :mod:`dnmpc_gym.envs._ct_scalar`): they run as Python on the
reference path and numba-compiled on the fast path (:func:`dnmpc_gym.envs._ct_loops._fast` compiles these
code objects in a namespace where they call each other's compiled versions), so both paths return the same
numbers bit for bit.

The work is ordered so that the common case costs comparisons, not square roots or trigonometry:

1. per agent and sub-step: the speed bound ``|u + w|`` (``|v| + |(w1, w2)|``), the curvature bound ``|v|
   |omega + w3|`` and the jump bound (:func:`~dnmpc_gym.envs._ct_scalar._jump`);
2. the squared distances of every agent to every target at every sub-step state (``D2``; agent pairs once);
3. per column its sampled extreme (one square root), so the running minimum ``U`` of each (agent, spec) is
   the sampled minimum before any bound is tried;
4. a column whose sampled minimum minus half the pair's motion over a sub-step (``(vp dt + e) / 2``) is
   ``>= U - tol`` is decided for the whole period; in the others each sub-step is decided by the first
   bound that suffices: the same test on its two end states (squared distances against a squared
   threshold), the two-end speed bound ``(V_s + V_{s+1} - vp dt - e) / 2``, the chord between the two RK4
   states minus the jump (curvature ``A_i + A_j``, then the pair's tighter curvature from the heading
   difference, no trigonometry), and only then the exact closed-form motion is refined
   (:func:`~dnmpc_gym.envs._ct_scalar._refine`: Newton's method and a certified second-order model,
   bisection where the model does not decide). Keep-in sub-steps also use the chord's deviation ``K / 4
   + e`` on the larger end distance, keep-out ones the chord in squares (no root) before any root. Before
   a sub-step's own tests, the column's end-state test with the period's bounds (one squared threshold per
   column, two comparisons per sub-step) skips the sub-steps it decides (the own test would decide them
   too), and a sub-step whose start is its minimum (:func:`~dnmpc_gym.envs._ct_scalar._start_holds`: the
   start at relative rest or moving apart, certified from ``|r|^2`` and its first two derivatives there
   with the third-derivative bound) is decided without refining.
5. an agent pair's two columns with the same offset (one function of time, bit for bit) share one
   refinement (against the larger running minimum) and one first-crossing search (small per-copy caches).

A sub-step's motion is the exact arc from the RK4 state ``x_s``; its end is within the jump ``e`` of
``x_{s+1}``, so at the fraction ``lam`` of the sub-step the relative position is within ``lam (1 - lam) K +
lam e`` of the chord between the RK4 states (``K = dt^2 A / 2``): the chord bound minus ``e`` holds.
"""

from __future__ import annotations

import math

from dnmpc_gym.envs._ct_scalar import _chord_lower, _jump, _refine, _start_holds
from dnmpc_gym.envs._ct_search import (
    _chord_clear,
    _chord_ends,
    _first_violations,
    _motion,
    _pair_curvature,
    _pair_lookup,
    _pair_store,
)

#: the branch and bound's pruning (False only in the tests, which compare against the unpruned search)
_PRUNE = True
#: entries of the per-copy pair caches (refined sub-steps and first crossings of agent pairs)
_PAIR_CACHE = 64


def _finite(traj, U, W, j):
    """Whether every state, input and disturbance of copy row ``j`` is finite (``x - x`` is NaN otherwise;
    independent comparisons, no chain of additions)."""
    ok = True
    for s in range(traj.shape[1]):
        for q in range(traj.shape[2]):
            v = traj[j, s, q]
            if not v - v == 0.0:
                ok = False
    for q in range(U.shape[1]):
        v = U[j, q]
        if not v - v == 0.0:
            ok = False
    for s in range(W.shape[1]):
        for q in range(W.shape[2]):
            v = W[j, s, q]
            if not v - v == 0.0:
                ok = False
    return ok


def _column(cand, cptr, clst, starts, i, kc):
    """Agent ``i``'s ``kc``-th column: ``kc`` itself, or with the candidate pairs ``clst[cptr[i]:cptr[i + 1]]``
    (:mod:`dnmpc_gym.envs._pairs`) its candidates' agent-agent columns, their connectivity columns, then the
    obstacle and boundary columns (ascending)."""
    if not cand:
        return kc
    deg = cptr[i + 1] - cptr[i]
    if kc < deg:
        return starts[0] + clst[cptr[i] + kc]
    if kc < 2 * deg:
        return starts[1] + clst[cptr[i] + kc - deg]
    return starts[2] + kc - 2 * deg


def _batch_core(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, prefilled, scratch, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o, cptr, clst):
    """The continuous period of the copies ``idx`` (see :func:`~dnmpc_gym.envs.continuous.period_clearances`),
    in the scratch given, one copy after the other.

    Copy ``b = idx[j]``: ``traj[j]`` ``(S + 1, N nx)`` sub-step states, ``U[j]`` ``(N nu)`` inputs, ``W[j]``
    ``(S, N nx)`` disturbances (agent ``i``'s entries from ``i nx``, ``i nu``), ``targets[b]`` ``(L1, n)``,
    ``offset[b]`` ``(N, M)``. Results into rows ``b`` of the ``(B, 4, N)`` outputs: the minimum clearance,
    the time of the first violation in the period (-1 where none), its party, the party of the minimum, the
    absolute time ``t0[b] + ...`` (``inf`` where none) and the sub-step (1..S, -1). Copies with a non-finite
    entry are skipped (their rows keep what the caller put there).

    ``scratch`` (:func:`~dnmpc_gym.envs._ct_loops._scratch`): ``D2`` ``(N, N + L1, S + 1)`` squared
    distances of agent ``i`` to target ``t`` (agent pairs in the row of the smaller index) and ``pmin``,
    ``pmax`` ``(N, N + L1)`` their extremes over the period (filled here unless ``prefilled``, which holds for
    one copy only), ``lbs`` ``(S, N, M)`` sub-step lower bounds (NaN where a comparison decided the sub-step),
    ``lbc``, ``colx`` ``(N, M)`` whole-column bound and sampled extreme, ``state`` ``(N, M)`` int64 (0
    inactive, 1 decided per sub-step, 2 for the whole period), ``vs``, ``jmp``, ``acb``, ``cva`` ``(S, N)``
    speed, jump, curvature bounds and ``v Omega``, ``vmax``, ``emax`` ``(N,)``, ``mot``, ``P1``, ``P1done``
    (:func:`_motion`), the bisection stack, ``tmin`` ``(4, N)`` the minimum's time and ``argc`` ``(4, N)``
    int64 its column.

    ``cptr``, ``clst``: one copy's candidate pairs (``cptr`` ``(N + 1,)``; any other length: all pairs). With
    them only the candidates' agent columns are filled and searched: every other agent column would be
    decided for the whole period by the first bound (the broad phase's test), so the results are the same."""
    S = W.shape[1]
    N = offset.shape[1]
    M = offset.shape[2]
    n = targets.shape[2]
    T = N + targets.shape[1]
    cand = _PRUNE and cptr.shape[0] == N + 1
    (D2, pmin, pmax, lbs, lbc, colx, state, vs, jmp, acb, cva, vmax, emax, mot, P1, P1done, stk_t, stk_r, tmin,
     argc, ncache, rkeys, rvals, _fkeys, _fvals, amax, _thv) = scratch
    for j in range(idx.shape[0]):
        b = idx[j]
        if not _finite(traj, U, W, j):
            continue
        ncache[0] = 0  # the pair caches hold this copy's entries only
        ncache[1] = 0
        clear = clear_o[b]
        who = whomin_o[b]
        t_first = tfirst_o[b]
        who_first = whofirst_o[b]
        # 1. per agent and sub-step: speed, curvature and jump bounds
        for i in range(N):
            uni = model[i] == 1
            x0 = i * nx
            vm = 0.0
            em = 0.0
            am = 0.0
            for s in range(S):
                if uni:
                    v = U[j, i * nu]
                    om = U[j, i * nu + 1] + W[j, s, x0 + 2]
                    w1 = W[j, s, x0]
                    w2 = W[j, s, x0 + 1]
                    sp = abs(v) + math.sqrt(w1 * w1 + w2 * w2)
                    acb[s, i] = abs(v) * abs(om)
                    cva[s, i] = v * om
                else:
                    v = 0.0
                    om = 0.0
                    acc = 0.0
                    for k in range(n):
                        q = U[j, i * nu + k] + W[j, s, x0 + k]
                        acc = acc + q * q
                    sp = math.sqrt(acc)
                    acb[s, i] = 0.0
                    cva[s, i] = 0.0
                vs[s, i] = sp
                if sp > vm:
                    vm = sp
                if acb[s, i] > am:
                    am = acb[s, i]
                pabs = 0.0
                for k in range(n):
                    pabs = pabs + abs(traj[j, s + 1, x0 + k])
                e = _jump(model[i], v, om, pabs, dt)
                jmp[s, i] = e
                if e > em:
                    em = e
                P1done[s, i] = False
            vmax[i] = vm
            emax[i] = em
            amax[i] = am
        # 2. squared distances at every sub-step state, agent pairs once (row the smaller index), and their
        # extremes over the period
        if not prefilled:
            for i in range(N):
                xi = i * nx
                deg = cptr[i + 1] - cptr[i] if cand else 0
                for kt in range(deg + T - N if cand else T - i - 1):
                    t = i + 1 + kt
                    if cand:  # the candidates, then the fixed targets
                        t = clst[cptr[i] + kt] if kt < deg else N + kt - deg
                        if t <= i:
                            continue
                    mn = math.inf
                    mx = -math.inf
                    if n == 2:  # the common case without the coordinate loop (the same sums: 0 + d0^2 = d0^2)
                        ag = t < N
                        xt = t * nx
                        f0 = 0.0
                        f1 = 0.0
                        if not ag:
                            f0 = targets[b, t - N, 0]
                            f1 = targets[b, t - N, 1]
                        for s in range(S + 1):
                            if ag:
                                f0 = traj[j, s, xt]
                                f1 = traj[j, s, xt + 1]
                            d0 = traj[j, s, xi] - f0
                            d1 = traj[j, s, xi + 1] - f1
                            acc = d0 * d0 + d1 * d1
                            D2[i, t, s] = acc
                            mn = acc if acc < mn else mn
                            mx = acc if acc > mx else mx
                    else:
                        for s in range(S + 1):
                            acc = 0.0
                            if t < N:
                                for k in range(n):
                                    d = traj[j, s, xi + k] - traj[j, s, t * nx + k]
                                    acc = acc + d * d
                            else:
                                for k in range(n):
                                    d = traj[j, s, xi + k] - targets[b, t - N, k]
                                    acc = acc + d * d
                            D2[i, t, s] = acc
                            mn = acc if acc < mn else mn
                            mx = acc if acc > mx else mx
                    pmin[i, t] = mn
                    pmax[i, t] = mx
        for q in range(4):
            for i in range(N):
                clear[q, i] = math.inf
                tmin[q, i] = -1.0
                who[q, i] = -1
                t_first[q, i] = -1.0
                who_first[q, i] = -1
                argc[q, i] = -1
        # 3. sampled extremes: the running minimum starts at the sampled minimum
        for i in range(N):
            for kc in range(2 * (cptr[i + 1] - cptr[i]) + M - starts[2] if cand else M):
                c = _column(cand, cptr, clst, starts, i, kc)
                off = offset[b, i, c]
                if off == math.inf:
                    state[i, c] = 0
                    continue
                state[i, c] = 1
                t = source[c]
                r = i if i < t else t
                u = t if i < t else i
                ve = sign[c] * math.sqrt(pmin[r, u] if sign[c] > 0 else pmax[r, u]) + off
                colx[i, c] = ve
                q = block[c]
                if ve < clear[q, i]:
                    clear[q, i] = ve
                    who[q, i] = party[c]
                    argc[q, i] = c
        for q in range(4):  # the time of each sampled minimum: its column's first extreme sub-step state
            for i in range(N):
                c = argc[q, i]
                if c < 0:
                    continue
                t = source[c]
                r = i if i < t else t
                u = t if i < t else i
                x = pmin[r, u] if sign[c] > 0 else pmax[r, u]
                for s in range(S + 1):
                    if D2[r, u, s] == x:
                        tmin[q, i] = s * dt
                        break
        # 4. whole columns, then sub-steps, by the cheapest bound that suffices
        for i in range(N):
            for kc in range(2 * (cptr[i + 1] - cptr[i]) + M - starts[2] if cand else M):
                c = _column(cand, cptr, clst, starts, i, kc)
                if state[i, c] == 0:
                    continue
                t = source[c]
                ag = t < N
                q = block[c]
                sg = sign[c]
                off = offset[b, i, c]
                vp = vmax[i] + vmax[t] if ag else vmax[i]
                ep = emax[i] + emax[t] if ag else emax[i]
                half = 0.5 * (vp * dt + ep)
                if sg < 0:  # keep-in: |r| <= the larger end distance + K / 4 + e over every sub-step
                    cv = 0.125 * dt * dt * (amax[i] + amax[t] if ag else amax[i]) + ep
                    if cv < half:
                        half = cv
                lo = colx[i, c] - half
                if _PRUNE and lo >= clear[q, i] - tol:
                    state[i, c] = 2
                    lbc[i, c] = lo
                    continue
                r = i if i < t else t
                u = t if i < t else i
                # the end-state test below with the period's bounds and the current running minimum (which
                # only falls): a sub-step it decides, the sub-step's own test decides too, so it is skipped
                # at the cost of two comparisons
                if sg > 0:
                    thc = clear[q, i] - tol - off + half
                else:
                    thc = off - (clear[q, i] - tol) - half
                thc2 = thc * thc
                for s in range(S):
                    if _PRUNE:
                        if sg > 0:
                            if thc <= 0.0 or (D2[r, u, s] >= thc2 and D2[r, u, s + 1] >= thc2):
                                lbs[s, i, c] = math.nan
                                continue
                        elif thc >= 0.0 and D2[r, u, s] <= thc2 and D2[r, u, s + 1] <= thc2:
                            lbs[s, i, c] = math.nan
                            continue
                    lim = clear[q, i] - tol
                    vps = vs[s, i] + vs[s, t] if ag else vs[s, i]
                    e = jmp[s, i] + jmp[s, t] if ag else jmp[s, i]
                    half = 0.5 * (vps * dt + e)
                    da2 = D2[r, u, s]
                    db2 = D2[r, u, s + 1]
                    A = acb[s, i] + acb[s, t] if ag else acb[s, i]
                    cv = 0.125 * dt * dt * A + e  # the arc's largest deviation from the chord, plus the jump
                    if _PRUNE:  # min (keep-out) / max (keep-in) of the two end distances against a threshold
                        if sg > 0:
                            th = lim - off + half
                            m2 = da2 if da2 < db2 else db2
                            if th <= 0.0 or m2 >= th * th:
                                lbs[s, i, c] = math.nan
                                continue
                        else:
                            th = off - lim - (cv if cv < half else half)
                            m2 = da2 if da2 > db2 else db2
                            if th >= 0.0 and m2 <= th * th:
                                lbs[s, i, c] = math.nan
                                continue
                    # the chord between the RK4 states, minus the jump
                    a0, a1, a2, b0, b1, b2 = _chord_ends(traj, targets, j, b, s, i, t, nx, n, N, ag)
                    if _PRUNE and sg > 0:  # the chord, in squares, against the threshold plus the deviation
                        th = lim - off + cv
                        if th <= 0.0 or _chord_clear(a0, a1, a2, b0, b1, b2, th):
                            lbs[s, i, c] = math.nan
                            continue
                    lb = 0.5 * (sg * math.sqrt(da2) + off + sg * math.sqrt(db2) + off - vps * dt - e)
                    if _PRUNE and lb >= lim:
                        lbs[s, i, c] = lb
                        continue
                    cl, lam = _chord_lower(a0, a1, a2, b0, b1, b2, sg, off, dt * dt * 0.5 * A)
                    if cl - e > lb:
                        lb = cl - e
                    if (not _PRUNE or lb < lim) and ag and A > 0.0:
                        A2 = _pair_curvature(model, traj, U, W, j, nx, nu, acb, cva, s, i, t, dt)
                        if A2 < A:
                            A = A2
                            cl, lam = _chord_lower(a0, a1, a2, b0, b1, b2, sg, off, dt * dt * 0.5 * A)
                            if cl - e > lb:
                                lb = cl - e
                    if not _PRUNE or lb < lim:  # the exact motion
                        # an agent pair's two columns (i, t) and (t, i) with the same offset are one function:
                        # refined once, against the larger of the two running minima (valid for both)
                        hit = -1
                        if ag:
                            r = i if i < t else t
                            u = t if i < t else i
                            hit = _pair_lookup(rkeys, rvals, ncache[0], s, r, u, sg, off)
                            if hit >= 0 and not (rvals[hit, 4] > 0.0 or clear[q, i] <= rvals[hit, 1]):
                                hit = -1  # refined against a lower minimum than this one: not certified here
                        if hit >= 0:
                            U2 = rvals[hit, 2]
                            tU = rvals[hit, 3]
                            imp = rvals[hit, 4] > 0.0
                        else:
                            _motion(model, traj, U, W, j, nx, nu, n, s, i, dt, mot, P1, P1done)
                            fx = 0.0
                            fy = 0.0
                            fz = 0.0
                            Uref = clear[q, i]
                            if ag:
                                _motion(model, traj, U, W, j, nx, nu, n, s, t, dt, mot, P1, P1done)
                                rb0 = P1[s, i, 0] - P1[s, t, 0]
                                rb1 = P1[s, i, 1] - P1[s, t, 1]
                                rb2 = P1[s, i, 2] - P1[s, t, 2]
                                for c2 in range(starts[q], ends[q]):  # the twin column, if it is the same function
                                    if source[c2] == i and offset[b, t, c2] == off and clear[q, t] > Uref:
                                        Uref = clear[q, t]
                            else:
                                fx = targets[b, t - N, 0]
                                if n > 1:
                                    fy = targets[b, t - N, 1]
                                if n > 2:
                                    fz = targets[b, t - N, 2]
                                rb0 = P1[s, i, 0] - fx
                                rb1 = P1[s, i, 1] - fy
                                rb2 = P1[s, i, 2] - fz
                            # the start as the sub-step's minimum (both end values not below the running one)
                            if (_PRUNE and sg * math.sqrt(a0 * a0 + a1 * a1 + a2 * a2) + off >= Uref
                                    and sg * math.sqrt(rb0 * rb0 + rb1 * rb1 + rb2 * rb2) + off >= Uref
                                    and _start_holds(model, mot, s, i, t, N, fx, fy, fz, dt, sg, A, vps)):
                                U2 = Uref
                                tU = tmin[q, i]
                                imp = False
                            else:
                                U2, tU, imp = _refine(model, mot, s, i, t, N, fx, fy, fz, dt, sg, off, tol, Uref,
                                                      tmin[q, i], A, a0, a1, a2, rb0, rb1, rb2, stk_t, stk_r, vps)
                            if ag:
                                k = _pair_store(rkeys, rvals, ncache[0], s, r, u, sg, off)
                                if k >= 0:
                                    ncache[0] = k + 1
                                    rvals[k, 1] = Uref
                                    rvals[k, 2] = U2
                                    rvals[k, 3] = tU
                                    rvals[k, 4] = 1.0 if imp else 0.0
                        if imp and U2 < clear[q, i]:
                            clear[q, i] = U2
                            tmin[q, i] = tU
                            who[q, i] = party[c]
                        if U2 - tol > lb:  # the sub-step's minimum is now known to be >= U2 - tol
                            lb = U2 - tol
                    lbs[s, i, c] = lb
        for q in range(2 if cand else 0):  # a violated agent's other agent columns: inactive (all clear)
            for i in range(N):
                if clear[q, i] <= 0.0:
                    e = cptr[i]
                    for c in range(starts[q], ends[q]):
                        if e < cptr[i + 1] and clst[e] == c - starts[q]:
                            e += 1
                        else:
                            state[i, c] = 0
        hit = False  # the first-violation search only where a spec is violated
        for q in range(4):
            for i in range(N):
                if clear[q, i] <= 0.0:
                    hit = True
        if hit:
            _first_violations(model, traj, U, W, j, b, nx, nu, dt, targets, offset, sign, source, starts, ends,
                              party, ttol, scratch, clear, t_first, who_first)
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


