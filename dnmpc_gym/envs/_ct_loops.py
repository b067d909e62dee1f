"""The continuous-time check's period loops (:mod:`dnmpc_gym.envs.continuous`): the
per-copy loop (reference and numba), the numpy screening of the reference path, the
batch loop of the fast path, and their compilation."""

from __future__ import annotations

import math
import types

import numpy as np

from dnmpc_gym.envs._ct_scalar import (  # noqa: F401 - the compiled namespace needs every scalar function
    _MAX_DEPTH,
    _SCREEN_MARGIN,
    MODEL_UNICYCLE,
    _accel_bound,
    _chord_lower,
    _first_time,
    _norm,
    _pair_accel,
    _position,
    _push,
    _refine,
    _relative,
    _sinc,
    _speed_bounds,
)

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def _violation_times(model, n, N, states, inputs, dists, fixed, dt, sign, source, offset, starts, ends, party, clear,
                     tmin, ttol, t_first, who_first, stk_t, stk_r, wk, V0, vmax):
    """Fills ``t_first`` / ``who_first`` ``(4, N)`` for every violated (spec, agent) (``clear <= 0``).

    ``V0`` ``(N, M)`` start clearances and ``vmax`` ``(N,)`` speed bounds skip
    the columns that cannot reach 0 within the period.
    """
    S = dists.shape[0]
    h = S * dt
    for b in range(4):
        for i in range(N):
            if not clear[b, i] <= 0.0:
                continue
            found = False
            for s in range(S):
                best_t = -1.0
                best_c = -1
                for c in range(starts[b], ends[b]):
                    off = offset[i, c]
                    if off == math.inf:
                        continue
                    src = source[c]
                    vp = vmax[i] + vmax[src] if src < N else vmax[i]
                    if V0[i, c] - vp * h > 0.0:
                        continue
                    # The sub-step's start value (the exact motion's value at tau = 0) minus the speed
                    # bound over dt: clear of 0 by more than rounding, _first_time would find nothing.
                    acc = 0.0
                    for k in range(n):
                        qk = states[s, src, k] if src < N else fixed[k, src - N]
                        d = states[s, i, k] - qk
                        if k == 0:
                            acc = d * d
                        else:
                            acc = acc + d * d
                    # (once a column of the spec is violated at best_t, only an earlier crossing matters)
                    if sign[c] * math.sqrt(acc) + off - vp * (best_t if best_c >= 0 else dt) > _SCREEN_MARGIN:
                        continue
                    tf = _first_time(model, n, N, states, inputs, dists, fixed, dt, s, i, source[c], sign[c], off,
                                     ttol, stk_t, stk_r, wk, vp)
                    if tf >= 0.0 and (best_c < 0 or tf < best_t):
                        best_t = tf
                        best_c = c
                if best_c >= 0:
                    t_first[b, i] = s * dt + best_t
                    who_first[b, i] = party[best_c]
                    found = True
                    break
            if not found:
                # Only at the final RK4 state, or a dip within the tolerance: the minimum's own time.
                t_first[b, i] = tmin[b, i]
                who_first[b, i] = -1


def _column(model, n, N, states, inputs, dists, fixed, dt, i, src, sg, off, tol, U, tU, vpair, P1, P1done, vals,
            stk_t, stk_r, wk):
    """One (agent, column) over the period, merged into the running minimum ``U`` of its (agent, spec).

    ``vals[0]`` holds the column's clearance at the period's start. Adds the
    RK4 states ``x_1 .. x_S``, then screens every sub-step: skipped if its
    start value minus ``vpair * dt`` (the speed bound) or the chord bound
    cannot go below ``U - tol``, refined otherwise. ``P1`` ``(S, N, n)`` holds
    the closed-form sub-step end positions, computed on demand (``P1done``).
    Returns ``(U, tU, improved)``.
    """
    S = dists.shape[0]
    improved = False
    for s in range(1, S + 1):
        acc = 0.0
        for k in range(n):
            qk = states[s, src, k] if src < N else fixed[k, src - N]
            d = states[s, i, k] - qk
            if k == 0:
                acc = d * d
            else:
                acc = acc + d * d
        v = sg * math.sqrt(acc) + off
        vals[s] = v
        if v < U:
            U = v
            tU = s * dt
            improved = True
    for s in range(S):
        if vals[s] - vpair * dt >= U - tol:
            continue
        if not P1done[s, i]:
            _position(model, n, states, inputs, dists, s, i, dt, P1[s], i)
            P1done[s, i] = True
        if src < N and not P1done[s, src]:
            _position(model, n, states, inputs, dists, s, src, dt, P1[s], src)
            P1done[s, src] = True
        for k in range(n):
            if src < N:
                wk[3, k] = states[s, i, k] - states[s, src, k]
                wk[4, k] = P1[s, i, k] - P1[s, src, k]
            else:
                wk[3, k] = states[s, i, k] - fixed[k, src - N]
                wk[4, k] = P1[s, i, k] - fixed[k, src - N]
        # The cheap curvature bound A_i + A_j first; the tighter one (trigonometry) only if it is needed.
        A = _accel_bound(model, inputs, dists, s, i)
        if src < N:
            A = A + _accel_bound(model, inputs, dists, s, src)
        lb, lam = _chord_lower(wk, 3, 4, n, sg, off, dt * dt * 0.5 * A)
        if lb < U - tol and src < N and A > 0.0:
            A = _pair_accel(model, states, inputs, dists, s, i, src, N, dt)
            lb, lam = _chord_lower(wk, 3, 4, n, sg, off, dt * dt * 0.5 * A)
        if lb < U - tol:
            U, tU, imp = _refine(model, n, N, states, inputs, dists, fixed, dt, s, i, src, sg, off, tol, U, tU,
                                 stk_t, stk_r, wk)
            if imp:
                improved = True
    return U, tU, improved


def _start_values(n, N, states, fixed, offset, sign, source, V0):
    """``V0[i, c]``: every column's clearance at the period's start (``+inf`` where inactive)."""
    for i in range(N):
        for c in range(offset.shape[1]):
            off = offset[i, c]
            if off == math.inf:
                V0[i, c] = math.inf
                continue
            src = source[c]
            acc = 0.0
            for k in range(n):
                qk = states[0, src, k] if src < N else fixed[k, src - N]
                d = states[0, i, k] - qk
                if k == 0:
                    acc = d * d
                else:
                    acc = acc + d * d
            V0[i, c] = sign[c] * math.sqrt(acc) + off


def _period_loop(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The fast path (numba): screening and refinement in loops. See :func:`period_clearances`."""
    S = dists.shape[0]
    N = states.shape[1]
    n = fixed.shape[0]
    M = offset.shape[1]
    clear = np.full((4, N), np.inf)
    tmin = np.full((4, N), -1.0)
    who = np.full((4, N), -1, dtype=np.int64)
    V0 = np.empty((N, M))
    _start_values(n, N, states, fixed, offset, sign, source, V0)
    for i in range(N):
        for c in range(M):
            b = block[c]
            if V0[i, c] < clear[b, i]:
                clear[b, i] = V0[i, c]
                tmin[b, i] = 0.0
                who[b, i] = party[c]
    vmax = np.empty(N)
    _speed_bounds(model, n, inputs, dists, vmax)
    h = S * dt
    P1 = np.empty((S, N, n))
    P1done = np.zeros((S, N), dtype=np.bool_)
    vals = np.empty(S + 1)
    cap = 2 * _MAX_DEPTH + 4
    stk_t = np.empty((cap, 2))
    stk_r = np.empty((cap, 2, n))
    wk = np.empty((5, n))
    for i in range(N):
        for c in range(M):
            off = offset[i, c]
            if off == math.inf:
                continue
            src = source[c]
            b = block[c]
            vpair = vmax[i] + vmax[src] if src < N else vmax[i]
            if V0[i, c] - vpair * h >= clear[b, i] - tol:  # the whole period cannot lower the minimum
                continue
            vals[0] = V0[i, c]
            u_new, t_new, improved = _column(model, n, N, states, inputs, dists, fixed, dt, i, src, sign[c], off, tol,
                                             clear[b, i], tmin[b, i], vpair, P1, P1done, vals, stk_t, stk_r, wk)
            if improved:
                clear[b, i] = u_new
                tmin[b, i] = t_new
                who[b, i] = party[c]
    t_first = np.full((4, N), -1.0)
    who_first = np.full((4, N), -1, dtype=np.int64)
    _violation_times(model, n, N, states, inputs, dists, fixed, dt, sign, source, offset, starts, ends, party, clear,
                     tmin, ttol, t_first, who_first, stk_t, stk_r, wk, V0, vmax)
    return clear, t_first, who_first, who


def _period_numpy(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The reference path: the start values and the period bound vectorised, the rest as plain Python
    (the same scalar functions as the fast path, so the results are bit-identical)."""
    S = dists.shape[0]
    N = states.shape[1]
    n = fixed.shape[0]
    M = offset.shape[1]
    agent_cols = source < N
    P0 = states[0, :, :n]  # (N, n)
    Q = np.empty((M, n))
    Q[agent_cols] = P0[source[agent_cols]]
    Q[~agent_cols] = fixed.T[source[~agent_cols] - N]
    R = P0[:, None, :] - Q[None, :, :]  # (N, M, n)
    acc = R[..., 0] * R[..., 0]
    for k in range(1, n):
        acc = acc + R[..., k] * R[..., k]
    V0 = sign * np.sqrt(acc) + offset  # (N, M), +inf where inactive
    clear = np.full((4, N), np.inf)
    tmin = np.full((4, N), -1.0)
    who = np.full((4, N), -1, dtype=np.int64)
    rows = np.arange(N)
    for b in range(4):
        lo, hi = int(starts[b]), int(ends[b])
        if hi > lo:
            arg = V0[:, lo:hi].argmin(axis=1)
            val = V0[rows, lo + arg]
            ok = val < np.inf
            clear[b] = val
            tmin[b] = np.where(ok, 0.0, -1.0)
            who[b] = np.where(ok, party[lo + arg], -1)
    vmax = np.empty(N)
    _speed_bounds(model, n, inputs, dists, vmax)
    vcol = np.broadcast_to(vmax[:, None], (N, M)).copy()
    vcol[:, agent_cols] = vmax[:, None] + vmax[source[agent_cols]][None, :]
    h = S * dt
    coarse = V0 - vcol * h
    cand = np.isfinite(offset) & (coarse < clear[block].T - tol)  # with the initial minimum: a superset
    P1 = np.empty((S, N, n))
    P1done = np.zeros((S, N), dtype=bool)
    vals = np.empty(S + 1)
    cap = 2 * _MAX_DEPTH + 4
    stk_t = np.empty((cap, 2))
    stk_r = np.empty((cap, 2, n))
    wk = np.empty((5, n))
    for i, c in zip(*(a.tolist() for a in np.nonzero(cand)), strict=True):  # order: agent, column
        b = int(block[c])
        if not coarse[i, c] < clear[b, i] - tol:  # the fast path's test with the running minimum
            continue
        vals[0] = V0[i, c]
        u_new, t_new, improved = _column(model, n, N, states, inputs, dists, fixed, dt, i, int(source[c]),
                                         float(sign[c]), float(offset[i, c]), tol, float(clear[b, i]),
                                         float(tmin[b, i]), float(vcol[i, c]), P1, P1done, vals, stk_t, stk_r, wk)
        if improved:
            clear[b, i] = u_new
            tmin[b, i] = t_new
            who[b, i] = party[c]
    t_first = np.full((4, N), -1.0)
    who_first = np.full((4, N), -1, dtype=np.int64)
    if (clear <= 0.0).any():
        _violation_times(model, n, N, states, inputs, dists, fixed, dt, sign, source, offset, starts, ends, party,
                         clear, tmin, ttol, t_first, who_first, stk_t, stk_r, wk, V0, vmax)
    return clear, t_first, who_first, who


def _jit(fn, inline: bool = False):  # pragma: no cover - depends on the environment
    opts = {"inline": "always"} if inline else {}
    try:
        return numba.njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:  # no cache locator (read-only install): compile per process
        return numba.njit(cache=False, nogil=True, **opts)(fn)


def _batch_loop(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o):
    """The fast path for a batch of copies of a homogeneous team (numba).

    ``traj`` ``(J, S + 1, N nx)``, ``U`` ``(J, N nu)``, ``W`` ``(J, S, N nx)``
    for the copies ``idx`` ``(J,)``; ``targets`` ``(B, L + 1, n)`` and
    ``offset`` ``(B, N, M)`` per copy; results into rows ``idx`` of the
    ``(B, 4, N)`` outputs, with ``vtime_o`` the absolute time of the first
    violation (``t0[b]`` + the time in the period, ``inf`` where none) and
    ``fsub_o`` its sub-step (1..S, -1 where none). Copies with a non-finite
    entry are skipped (their rows keep what the caller put there).
    """
    N = offset.shape[1]
    S = W.shape[1]
    for j in range(idx.shape[0]):
        b = idx[j]
        ok = True
        for s in range(S + 1):
            for q in range(traj.shape[2]):
                if not math.isfinite(traj[j, s, q]):
                    ok = False
        for q in range(U.shape[1]):
            if not math.isfinite(U[j, q]):
                ok = False
        for s in range(S):
            for q in range(W.shape[2]):
                if not math.isfinite(W[j, s, q]):
                    ok = False
        if not ok:
            continue
        states = traj[j].reshape((S + 1, N, nx))
        inputs = U[j].reshape((N, nu))
        dists = W[j].reshape((S, N, nx))
        fixed = np.ascontiguousarray(targets[b].T)
        clear, t_first, who_first, who = _period_loop(model, states, inputs, dists, dt, fixed, offset[b], sign,
                                                      source, block, starts, ends, party, tol, ttol)
        clear_o[b] = clear
        tfirst_o[b] = t_first
        whofirst_o[b] = who_first
        whomin_o[b] = who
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


_SCALARS = ("_sinc", "_position", "_accel_bound", "_speed_bounds", "_relative", "_norm", "_chord_lower", "_pair_accel",
            "_push", "_refine", "_first_time", "_violation_times", "_column", "_start_values")
#: small helpers inlined into their callers on the fast path (a call with array arguments costs more than they do)
_INLINE = frozenset(("_sinc", "_position", "_accel_bound", "_relative", "_norm", "_chord_lower", "_pair_accel",
                     "_push", "_column", "_start_values", "_speed_bounds"))
_FAST = None


def _fast():
    """The numba-compiled fast path (compiled on first use, cached on disk).

    The scalar functions are compiled from the same code objects as the
    reference path's, in a namespace where they call each other's compiled
    versions.
    """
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
