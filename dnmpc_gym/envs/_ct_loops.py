"""The continuous-time check's period loops (:mod:`dnmpc_gym.envs.continuous`): one copy's branch and
bound (:func:`_period_core`, plain loops: run as Python on the reference path and numba-compiled on the fast
path), the scratch it works in, the batch loop of the fast path, and their compilation."""

from __future__ import annotations

import math
import types

import numpy as np

from dnmpc_gym.envs._ct_scalar import (  # noqa: F401 - the compiled namespace needs every scalar function
    _MAX_DEPTH,
    _SCREEN_MARGIN,
    MODEL_UNICYCLE,
    _chord_lower,
    _first_time,
    _jump,
    _norm3,
    _pair_accel,
    _pos,
    _refine,
    _rel,
    _speed_bounds,
    _start,
    _turn,
)

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False

#: the branch and bound's pruning (False only in the tests, which compare against the unpruned search)
_PRUNE = True


def _value(n, N, states, fixed, s, i, src, sg, off):
    """The column's clearance at the sub-step state ``s`` (m)."""
    acc = 0.0
    for k in range(n):
        qk = states[s, src, k] if src < N else fixed[k, src - N]
        d = states[s, i, k] - qk
        if k == 0:
            acc = d * d
        else:
            acc = acc + d * d
    return sg * math.sqrt(acc) + off


def _fill_numpy(n, N, states, fixed, offset, sign, source, V):
    """``V`` (``(S + 1, N, M)``) for every sub-step state and column, vectorised with the loops' arithmetic
    (the reference path's :func:`_value`)."""
    P = states[:, :, :n]  # (S + 1, N, n)
    agent_cols = source < N
    Q = np.empty((P.shape[0], source.shape[0], n))
    Q[:, agent_cols] = P[:, source[agent_cols]]
    Q[:, ~agent_cols] = fixed.T[source[~agent_cols] - N][None]
    R = P[:, :, None, :] - Q[:, None, :, :]  # (S + 1, N, M, n)
    acc = R[..., 0] * R[..., 0]
    for k in range(1, n):
        acc = acc + R[..., k] * R[..., k]
    V[...] = sign * np.sqrt(acc) + offset


def _period_core(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol,
                 prefilled, V, lbs, state, vmax, jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, clear, tmin, who,
                 t_first, who_first):
    """One copy's period (see :func:`period_clearances`), in the scratch arrays given (no allocation).

    Scratch: ``V`` ``(S + 1, N, M)`` sub-step values (filled here unless ``prefilled``), ``lbs`` ``(S, N, M)``
    certified lower bounds per sub-step, ``state`` ``(N, M)`` int64 (0 inactive, 1 decided per sub-step, 2
    decided for the whole period, its bound in ``lbs[0]``), ``vmax``, ``jb`` ``(N,)``, ``jmp``, ``acb``
    ``(S, N)``, ``mot`` ``(S, N, 9)`` motion records, ``P1`` ``(S, N, 3)`` the exact sub-step end positions
    (``P1done``), the stack. Outputs ``(4, N)``: ``clear``, ``tmin`` (time of the minimum), ``who`` (its
    party), ``t_first``, ``who_first``.

    The order is branch and bound per (agent, spec): the running minimum ``U`` starts from the columns' values
    at the period's ends; a column whose whole-period bound ``(V_0 + V_S - vp h - jumps) / 2`` is ``>= U -
    tol`` is decided at once; the others get their sub-step values (``U`` drops to the sampled minimum), then
    each sub-step is decided by the cheapest certified bound that suffices (the speed bound from its start and
    from both ends, the chord bound with ``A_i + A_j``, with the tighter curvature) and only the rest is
    refined (:func:`_refine`). Every skipped region has a lower bound ``>= U - tol`` for the ``U`` of that
    moment, so for the final (smaller) one too."""
    S = dists.shape[0]
    N = states.shape[1]
    n = fixed.shape[0]
    M = offset.shape[1]
    h = S * dt
    _speed_bounds(model, n, inputs, dists, vmax)
    for i in range(N):  # motion records, jumps between the arcs (RK4 state vs exact flow end), max |p''|
        uni = model[i] == 1
        acc = 0.0
        for s in range(S):
            if uni:
                v = inputs[i, 0]
                om = inputs[i, 1] + dists[s, i, 2]
                mot[s, i, 0] = states[s, i, 0]
                mot[s, i, 1] = states[s, i, 1]
                mot[s, i, 2] = states[s, i, 2]
                mot[s, i, 3] = v
                mot[s, i, 4] = om
                mot[s, i, 5] = dists[s, i, 0]
                mot[s, i, 6] = dists[s, i, 1]
                acb[s, i] = abs(v) * abs(om)
            else:
                v = 0.0
                om = 0.0
                for k in range(3):
                    if k < n:
                        mot[s, i, k] = states[s, i, k]
                        mot[s, i, 3 + k] = inputs[i, k] + dists[s, i, k]
                    else:
                        mot[s, i, k] = 0.0
                        mot[s, i, 3 + k] = 0.0
                mot[s, i, 6] = 0.0
                acb[s, i] = 0.0
            pabs = 0.0
            for k in range(n):
                pabs = pabs + abs(states[s + 1, i, k])
            e = _jump(model[i], v, om, pabs, dt)
            jmp[s, i] = e
            acc = acc + e
            P1done[s, i] = False
        jb[i] = acc  # summed over the period
    for b in range(4):
        for i in range(N):
            clear[b, i] = math.inf
            tmin[b, i] = -1.0
            who[b, i] = -1
            t_first[b, i] = -1.0
            who_first[b, i] = -1
    # values at the period's ends
    for i in range(N):
        for c in range(M):
            off = offset[i, c]
            if off == math.inf:
                state[i, c] = 0
                continue
            state[i, c] = 1
            if not prefilled:
                V[0, i, c] = _value(n, N, states, fixed, 0, i, source[c], sign[c], off)
                V[S, i, c] = _value(n, N, states, fixed, S, i, source[c], sign[c], off)
    for s in (0, S):
        for i in range(N):
            for c in range(M):
                if state[i, c] == 0:
                    continue
                b = block[c]
                if V[s, i, c] < clear[b, i]:
                    clear[b, i] = V[s, i, c]
                    tmin[b, i] = s * dt
                    who[b, i] = party[c]
    # whole-period bounds; sub-step values of the columns they do not decide
    for i in range(N):
        for c in range(M):
            if state[i, c] == 0:
                continue
            src = source[c]
            b = block[c]
            vp = vmax[i] + vmax[src] if src < N else vmax[i]
            jp = jb[i] + jb[src] if src < N else jb[i]
            lo = 0.5 * (V[0, i, c] + V[S, i, c] - vp * h - jp)
            if _PRUNE and lo >= clear[b, i] - tol:
                state[i, c] = 2
                lbs[0, i, c] = lo
                continue
            for s in range(1, S):
                if not prefilled:
                    V[s, i, c] = _value(n, N, states, fixed, s, i, src, sign[c], offset[i, c])
                if V[s, i, c] < clear[b, i]:
                    clear[b, i] = V[s, i, c]
                    tmin[b, i] = s * dt
                    who[b, i] = party[c]
    # sub-steps
    for i in range(N):
        ki = model[i]
        for c in range(M):
            if state[i, c] != 1:
                continue
            src = source[c]
            fx = 0.0
            fy = 0.0
            fz = 0.0
            if src >= N:
                fx = fixed[0, src - N]
                if n > 1:
                    fy = fixed[1, src - N]
                if n > 2:
                    fz = fixed[2, src - N]
            b = block[c]
            sg = sign[c]
            off = offset[i, c]
            vp = vmax[i] + vmax[src] if src < N else vmax[i]
            for s in range(S):
                U = clear[b, i]
                lb = V[s, i, c] - vp * dt  # the arc starts at the RK4 state
                e = jmp[s, i] + jmp[s, src] if src < N else jmp[s, i]
                lb2 = 0.5 * (V[s, i, c] + V[s + 1, i, c] - vp * dt - e)  # and ends within e of x_{s+1}
                if lb2 > lb:
                    lb = lb2
                if _PRUNE and lb >= U - tol:
                    lbs[s, i, c] = lb
                    continue
                for q in range(2):
                    j = i if q == 0 else src
                    if j < N and not P1done[s, j]:  # the heading's cosine and sine, the exact end position
                        mot[s, j, 7] = math.cos(mot[s, j, 2]) if model[j] == 1 else 0.0
                        mot[s, j, 8] = math.sin(mot[s, j, 2]) if model[j] == 1 else 0.0
                        x, y, z = _pos(model[j], mot[s, j, 0], mot[s, j, 1], mot[s, j, 2], mot[s, j, 3], mot[s, j, 4],
                                       mot[s, j, 5], mot[s, j, 6], mot[s, j, 7], mot[s, j, 8], dt)
                        P1[s, j, 0] = x
                        P1[s, j, 1] = y
                        P1[s, j, 2] = z
                        P1done[s, j] = True
                p0, p1, p2 = _start(ki, mot[s, i, 0], mot[s, i, 1], mot[s, i, 2])
                if src < N:
                    q0, q1, q2 = _start(model[src], mot[s, src, 0], mot[s, src, 1], mot[s, src, 2])
                    ra0, ra1, ra2 = p0 - q0, p1 - q1, p2 - q2
                    rb0, rb1, rb2 = (P1[s, i, 0] - P1[s, src, 0], P1[s, i, 1] - P1[s, src, 1],
                                     P1[s, i, 2] - P1[s, src, 2])
                else:
                    ra0, ra1, ra2 = p0 - fx, p1 - fy, p2 - fz
                    rb0, rb1, rb2 = P1[s, i, 0] - fx, P1[s, i, 1] - fy, P1[s, i, 2] - fz
                # the cheap curvature bound A_i + A_j first; the tighter one (trigonometry) only if needed
                A = acb[s, i] + acb[s, src] if src < N else acb[s, i]
                cl, lam = _chord_lower(ra0, ra1, ra2, rb0, rb1, rb2, sg, off, dt * dt * 0.5 * A)
                if cl > lb:
                    lb = cl
                if (not _PRUNE or lb < U - tol) and src < N and A > 0.0:
                    axi, ayi, dri = _turn(ki, mot[s, i, 7], mot[s, i, 8], mot[s, i, 3], mot[s, i, 4])
                    axj, ayj, drj = _turn(model[src], mot[s, src, 7], mot[s, src, 8], mot[s, src, 3], mot[s, src, 4])
                    A = _pair_accel(acb[s, i], acb[s, src], axi, ayi, axj, ayj, dri, drj, dt)
                    cl, lam = _chord_lower(ra0, ra1, ra2, rb0, rb1, rb2, sg, off, dt * dt * 0.5 * A)
                    if cl > lb:
                        lb = cl
                if not _PRUNE or lb < U - tol:
                    U2, tU, imp = _refine(model, mot, s, i, src, N, fx, fy, fz, dt, sg, off, tol, U, tmin[b, i], A,
                                          ra0, ra1, ra2, rb0, rb1, rb2, stk_t, stk_r)
                    if imp:
                        clear[b, i] = U2
                        tmin[b, i] = tU
                        who[b, i] = party[c]
                    if U2 - tol > lb:  # the sub-step's minimum is now known to be >= U2 - tol
                        lb = U2 - tol
                lbs[s, i, c] = lb
    # first violations
    for b in range(4):
        for i in range(N):
            if not clear[b, i] <= 0.0:
                continue
            found = False
            for s in range(S):
                best_t = -1.0
                best_c = -1
                for c in range(starts[b], ends[b]):
                    st = state[i, c]
                    if st == 0:
                        continue
                    if st == 2:
                        if lbs[0, i, c] > _SCREEN_MARGIN:  # the whole period clear
                            continue
                    elif lbs[s, i, c] > _SCREEN_MARGIN:  # this sub-step clear
                        continue
                    off = offset[i, c]
                    src = source[c]
                    vp = vmax[i] + vmax[src] if src < N else vmax[i]
                    # the sub-step's start value minus the speed bound over dt (once a column of the spec is
                    # violated at best_t, only an earlier crossing matters): clear of 0 by more than rounding,
                    # _first_time would find nothing
                    if (_value(n, N, states, fixed, s, i, src, sign[c], off)
                            - vp * (best_t if best_c >= 0 else dt) > _SCREEN_MARGIN):
                        continue
                    for q in range(2):
                        j = i if q == 0 else src
                        if j < N and not P1done[s, j]:
                            mot[s, j, 7] = math.cos(mot[s, j, 2]) if model[j] == 1 else 0.0
                            mot[s, j, 8] = math.sin(mot[s, j, 2]) if model[j] == 1 else 0.0
                            x, y, z = _pos(model[j], mot[s, j, 0], mot[s, j, 1], mot[s, j, 2], mot[s, j, 3],
                                           mot[s, j, 4], mot[s, j, 5], mot[s, j, 6], mot[s, j, 7], mot[s, j, 8], dt)
                            P1[s, j, 0] = x
                            P1[s, j, 1] = y
                            P1[s, j, 2] = z
                            P1done[s, j] = True
                    fx = 0.0
                    fy = 0.0
                    fz = 0.0
                    A = acb[s, i]
                    if src >= N:
                        fx = fixed[0, src - N]
                        if n > 1:
                            fy = fixed[1, src - N]
                        if n > 2:
                            fz = fixed[2, src - N]
                    elif acb[s, i] + acb[s, src] > 0.0:
                        axi, ayi, dri = _turn(model[i], mot[s, i, 7], mot[s, i, 8], mot[s, i, 3], mot[s, i, 4])
                        axj, ayj, drj = _turn(model[src], mot[s, src, 7], mot[s, src, 8], mot[s, src, 3], mot[s, src, 4])
                        A = _pair_accel(acb[s, i], acb[s, src], axi, ayi, axj, ayj, dri, drj, dt)
                    else:
                        A = 0.0
                    tf = _first_time(model, mot, s, i, src, N, fx, fy, fz, dt, sign[c], off, ttol, A, vp, stk_t,
                                     stk_r)
                    if tf >= 0.0 and (best_c < 0 or tf < best_t):
                        best_t = tf
                        best_c = c
                if best_c >= 0:
                    t_first[b, i] = s * dt + best_t
                    who_first[b, i] = party[best_c]
                    found = True
                    break
            if not found:
                # only at the final RK4 state, or a dip within the tolerance: the minimum's own time
                t_first[b, i] = tmin[b, i]
                who_first[b, i] = -1


def _scratch(S, N, M, n, L1):
    """The scratch of :func:`_period_core` (``S`` sub-steps, ``N`` agents, ``M`` columns, ``n`` dimensions), ``fixed``
    ``(n, L1)``."""
    cap = 2 * _MAX_DEPTH + 4
    return (np.empty((S + 1, N, M)), np.empty((S, N, M)), np.empty((N, M), dtype=np.int64), np.empty(N),
            np.empty(N), np.empty((S, N)), np.empty((S, N)), np.empty((S, N, 9)), np.empty((S, N, 3)),
            np.zeros((S, N), dtype=np.bool_), np.empty((cap, 2)), np.empty((cap, 6)), np.empty((n, L1)))


def _outputs(N):
    return (np.empty((4, N)), np.empty((4, N)), np.empty((4, N), np.int64), np.empty((4, N)), np.empty((4, N), np.int64))


def _period_loop(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The fast path for one copy (numba). See :func:`period_clearances`."""
    S = dists.shape[0]
    N = states.shape[1]
    V, lbs, state, vmax, jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, _ = _scratch(S, N, offset.shape[1],
                                                                                  fixed.shape[0], fixed.shape[1])
    clear, tmin, who, t_first, who_first = _outputs(N)
    _period_core(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol,
                 False, V, lbs, state, vmax, jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, clear, tmin, who, t_first,
                 who_first)
    return clear, t_first, who_first, who


def _period_numpy(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The reference path: the sub-step values vectorised, the branch and bound as plain Python (the same
    functions as the fast path, so the results are bit-identical)."""
    S = dists.shape[0]
    N = states.shape[1]
    n = fixed.shape[0]
    V, lbs, state, vmax, jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, _ = _scratch(S, N, offset.shape[1], n,
                                                                                  fixed.shape[1])
    _fill_numpy(n, N, states, fixed, offset, sign, source, V)
    clear, tmin, who, t_first, who_first = _outputs(N)
    _period_core(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol,
                 True, V, lbs, state, vmax, jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, clear, tmin, who, t_first,
                 who_first)
    return clear, t_first, who_first, who


def _jit(fn, inline: bool = False):  # pragma: no cover - depends on the environment
    opts = {"inline": "always"} if inline else {}
    try:
        return numba.njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:  # no cache locator (read-only install): compile per process
        return numba.njit(cache=False, nogil=True, **opts)(fn)


def _batch_loop(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o, scratch, outputs):
    """The fast path for a batch of copies of a homogeneous team (numba).

    ``traj`` ``(J, S + 1, N nx)``, ``U`` ``(J, N nu)``, ``W`` ``(J, S, N nx)`` for the copies ``idx`` ``(J,)``;
    ``targets`` ``(B, L + 1, n)`` and ``offset`` ``(B, N, M)`` per copy; results into rows ``idx`` of the
    ``(B, 4, N)`` outputs, with ``vtime_o`` the absolute time of the first violation (``t0[b]`` + the time in the
    period, ``inf`` where none) and ``fsub_o`` its sub-step (1..S, -1 where none). Copies with a non-finite entry
    are skipped (their rows keep what the caller put there). ``scratch``, ``outputs``: the caller's
    :func:`_scratch` and :func:`_outputs`, kept between calls (new ones are made if their shapes do not fit).
    """
    N = offset.shape[1]
    S = W.shape[1]
    n = targets.shape[2]
    L1 = targets.shape[1]
    if scratch[0].shape != (S + 1, N, offset.shape[2]) or scratch[12].shape != (n, L1):
        scratch = _scratch(S, N, offset.shape[2], n, L1)
    V, lbs, state, vmax, jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, fixed = scratch
    clear, tmin, who, t_first, who_first = outputs if outputs[0].shape[1] == N else _outputs(N)
    for j in range(idx.shape[0]):
        b = idx[j]
        z = 0.0  # stays 0 unless an entry is inf or nan (x * 0 is nan then)
        for s in range(S + 1):
            for q in range(traj.shape[2]):
                z = z + traj[j, s, q] * 0.0
        for q in range(U.shape[1]):
            z = z + U[j, q] * 0.0
        for s in range(S):
            for q in range(W.shape[2]):
                z = z + W[j, s, q] * 0.0
        if z != 0.0:
            continue
        for k in range(n):
            for q in range(L1):
                fixed[k, q] = targets[b, q, k]
        _period_core(model, traj[j].reshape((S + 1, N, nx)), U[j].reshape((N, nu)), W[j].reshape((S, N, nx)), dt,
                     fixed, offset[b], sign, source, block, starts, ends, party, tol, ttol, False, V, lbs, state, vmax,
                     jb, jmp, acb, mot, P1, P1done, stk_t, stk_r, clear, tmin, who, t_first, who_first)
        for q in range(4):
            for i in range(N):
                clear_o[b, q, i] = clear[q, i]
                tfirst_o[b, q, i] = t_first[q, i]
                whofirst_o[b, q, i] = who_first[q, i]
                whomin_o[b, q, i] = who[q, i]
                tf = t_first[q, i]
                if tf >= 0.0:
                    vtime_o[b, q, i] = t0[b] + tf
                    k = int(math.floor(tf / dt)) + 1
                    fsub_o[b, q, i] = k if k < S else S
                else:
                    vtime_o[b, q, i] = math.inf
                    fsub_o[b, q, i] = -1


_SCALARS = ("_pos", "_start", "_norm3", "_chord_lower", "_pair_accel", "_jump", "_rel", "_turn",
            "_speed_bounds", "_refine", "_first_time", "_value", "_period_core", "_scratch", "_outputs")
#: small helpers inlined into their callers on the fast path
_INLINE = frozenset(("_pos", "_start", "_norm3", "_chord_lower", "_pair_accel", "_jump", "_rel", "_turn",
                     "_speed_bounds", "_value"))
_FAST = None


def _fast():
    """The numba-compiled fast path (compiled on first use, cached on disk): the scalar functions compiled from
    the same code objects as the reference path's, in a namespace where they call each other's compiled versions."""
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
