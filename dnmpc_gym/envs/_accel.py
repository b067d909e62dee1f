"""The compiled (numba) back-end of the engine's per-period geometry.

:func:`period_check` is the per-copy spec check (one separable function of the period's sub-step states, see
:mod:`dnmpc_gym.envs.checks` for its numpy twin); :func:`post_kernel` runs it for a batch of copies and builds
the observations, the goal errors and the running cost in the same loop. Same floating-point operations in the
same order as the numpy reference (:mod:`dnmpc_gym.envs._reference`), so the results are bit-identical (the
tests compare them with ``np.array_equal``). Compiled on first use and cached on disk where a cache can be written.

``accelerator="numba"`` (the default; numba is a core dependency) or ``"numpy"`` (the reference) selects the
back-end; the environment variable ``DNMPC_GYM_ACCELERATOR`` sets the default.
"""

from __future__ import annotations

import os
from typing import Any

import numba
import numpy as np

from dnmpc_gym._jit import njit_cached, njit_free
from dnmpc_gym.envs import _pairs
from dnmpc_gym.envs._laststep import continuous_finite, last_substep_into

__all__ = ["HAVE_NUMBA", "resolve_accelerator", "entry", "period_check", "post_kernel", "post_rows", "post_scratch",
           "finish_kernel"]

HAVE_NUMBA = True


def resolve_accelerator(choice: str | None) -> str:
    """``"numba"`` or ``"numpy"`` for a user choice ``"auto"``/``"numba"``/``"numpy"``/``None``."""
    if choice is None:
        choice = os.environ.get("DNMPC_GYM_ACCELERATOR", "auto")
    choice = str(choice).lower()
    if choice not in ("auto", "numba", "numpy"):
        raise ValueError(f"accelerator must be 'auto', 'numba' or 'numpy', got {choice!r}")
    return "numba" if choice == "auto" else choice


def entry(dispatcher: Any, *args: Any) -> Any:
    """The compiled entry point of ``dispatcher`` for the types of ``args`` (compiled if needed): a callable
    without numba's type dispatch (about 0.2 us less per array argument). Only for arguments of exactly
    these types; falls back to the dispatcher itself."""
    sig = tuple(numba.typeof(a) for a in args)
    dispatcher.compile(sig)
    try:
        return dispatcher.overloads[sig].entry_point
    except (KeyError, AttributeError):  # pragma: no cover - another numba version's layout
        return dispatcher


_jit = njit_cached
_jit_free = njit_free  # (for a kernel that allocates nothing)


@_jit
def period_check(traj, cidx, targets, offset, sign, source, starts, ends, party, D_last, P):  # pragma: no cover
    """Spec check of one copy over one period.

    Args:
        traj: ``(S + 1, sum n_x)`` flat states at the sub-step boundaries (row
            0 the period's start, which the previous period checked).
        cidx: ``(n, N)`` flat index of coordinate k of agent i.
        targets, offset, sign, source, starts, ends, party: the
            :class:`~dnmpc_gym.constraints.ClearanceLayout`.
        D_last, P: outputs, the distances at the last sub-step ``(N, T)`` and
            the last positions coordinate-major ``(n, N)``.

    Returns ``(clear (4, N), s_first (4, N), who (4, N), finite)``: per-spec
    minimum clearance over the sub-steps 1..S (metres, ``+inf`` where
    nothing is checked), the first violating sub-step (1-based: the breach
    is at ``t0 + s dt``) and the other party there (-1 where the spec holds),
    and whether every state of the period is finite.
    """
    S = traj.shape[0] - 1
    N = cidx.shape[1]
    T = N + targets.shape[0]
    clear = np.empty((4, N))
    s_first = np.empty((4, N), dtype=np.int64)
    who = np.empty((4, N), dtype=np.int64)
    finite = period_check_into(traj, cidx, targets, offset, sign, source, starts, ends, party, D_last, P,
                               np.empty((S + 2, N, T)), clear, s_first, who)
    return clear, s_first, who, finite


@_jit_free
def period_check_into(traj, cidx, targets, offset, sign, source, starts, ends, party, D_last, P, D2,
                      clear, s_first, who):  # pragma: no cover
    """:func:`period_check` writing into preallocated outputs; returns ``finite``.

    ``D2`` ``(S + 2, N, T)`` scratch: rows ``0 .. S - 1`` the squared distances at the sub-steps, rows ``S``
    and ``S + 1`` their minimum and maximum over the sub-steps (a later sub-step replaces the running
    value only when strictly smaller / larger). Each clearance column then reads the extremum of its
    source (the minimum for ``sign > 0``, the maximum otherwise): per column the same value as a scan
    over the sub-steps, with one scan per source instead of one per column (the squared distances
    are summed over the coordinates in order, ``((d_0^2 + d_1^2) + d_2^2) ...``, as before).
    """
    S = traj.shape[0] - 1
    n = cidx.shape[0]
    N = cidx.shape[1]
    T = N + targets.shape[0]
    finite = True
    for s in range(1, S + 1):
        for c in range(traj.shape[1]):
            if not np.isfinite(traj[s, c]):
                finite = False
    L1 = T - N
    lo_ = S  # D2[S]: the running minimum, D2[S + 1]: the maximum (indexed, not views: a view costs refcounts)
    hi_ = S + 1
    for s in range(S):
        for k in range(n):
            for i in range(N):
                P[k, i] = traj[s + 1, cidx[k, i]]
        for i in range(N):
            x0 = P[0, i]
            for t in range(N):
                d = x0 - P[0, t]
                D2[s, i, t] = d * d
            for k in range(1, n):
                xk = P[k, i]
                for t in range(N):
                    d = xk - P[k, t]
                    D2[s, i, t] = D2[s, i, t] + d * d
            for o in range(L1):
                d = x0 - targets[o, 0]
                acc = d * d
                for k in range(1, n):
                    d = P[k, i] - targets[o, k]
                    acc = acc + d * d
                D2[s, i, N + o] = acc
            if s == 0:
                for t in range(T):
                    D2[lo_, i, t] = D2[0, i, t]
                    D2[hi_, i, t] = D2[0, i, t]
            else:
                for t in range(T):  # (NaN-propagating, as numpy's min and max: a NaN stays once it is in)
                    v = D2[s, i, t]
                    m1 = D2[lo_, i, t]
                    D2[lo_, i, t] = m1 if (m1 <= v or m1 != m1) else v
                    m2 = D2[hi_, i, t]
                    D2[hi_, i, t] = m2 if (m2 >= v or m2 != m2) else v
    clear[...] = np.inf
    for b in range(4):
        for c in range(starts[b], ends[b]):
            src = source[c]
            sg = sign[c]
            r = lo_ if sg > 0 else hi_
            for i in range(N):
                cval = np.sqrt(D2[r, i, src]) * sg + offset[i, c]
                if cval != cval:  # a NaN column makes the spec's minimum NaN (numpy's, positive)
                    clear[b, i] = np.nan
                elif cval < clear[b, i]:
                    clear[b, i] = cval
    for i in range(N):
        for t in range(T):
            D_last[i, t] = np.sqrt(D2[S - 1, i, t])
    s_first[...] = -1
    who[...] = -1
    for b in range(4):
        for i in range(N):
            if not clear[b, i] <= 0.0:
                continue
            for s in range(S):
                best = np.inf
                arg = -1
                for c in range(starts[b], ends[b]):
                    cval = np.sqrt(D2[s, i, source[c]]) * sign[c] + offset[i, c]
                    if arg < 0 or cval < best:
                        best = cval
                        arg = c
                if best <= 0.0:
                    s_first[b, i] = s + 1
                    who[b, i] = party[arg]
                    break
    return finite


@_jit
def _wrap(x):  # pragma: no cover
    """``(x + pi) % (2 pi) - pi`` (Python's float ``%``: ``fmod``, then ``+ 2 pi`` for a negative
    remainder, ``+0.0`` for a zero one) without the ``fmod`` call where its result is known exactly:
    ``fmod(y, 2 pi) = y`` for ``|y| < 2 pi`` (``y + 0.0`` turns ``-0.0`` into ``+0.0``)."""
    two_pi = 2 * np.pi
    y = x + np.pi
    if 0.0 <= y < two_pi:
        r = y + 0.0
    elif -two_pi < y < 0.0:
        r = y + two_pi
    else:
        r = y % two_pi
    return r - np.pi


@_jit
def _clip32(v, lo, hi):  # pragma: no cover
    return np.float32(lo if v < lo else (hi if v > hi else v))


@_jit
def post_kernel(
    idx, traj, U,
    cidx, sign, source, starts, ends, party,
    xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
    offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
    X, clear_o, sfirst_o, who_o, obs_o, err_o, perr_o, herr_o, F_o, finite_o,
):  # pragma: no cover
    """Check, observe and cost a batch of copies after their integration.

    For copy ``b = idx[j]`` with sub-step states ``traj[j]`` and held input
    ``U[j]``: the running cost ``F = z' W z`` (``z = [e, u]``) at the
    period's start state ``traj[j, 0]``; the spec check over the sub-steps;
    the heading features (cos, sin of the angles as integrated); the wrapped
    end state into ``X[b]``; the goal errors, position/heading errors and
    the float32 observations (clipped to ``[lo, hi]``) at the end state.
    """
    post_rows(idx, traj, U, cidx, sign, source, starts, ends, party,
              xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
              offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
              X, clear_o, sfirst_o, who_o, obs_o, err_o, perr_o, herr_o, F_o, finite_o,
              *post_scratch(traj.shape[1] - 1, cidx.shape[0], cidx.shape[1], targets.shape[1], Wc.shape[2]),
              traj[:, 1:], no_pairs(offset.shape[0], cidx.shape[1]))


@_jit
def no_pairs(B, N):  # pragma: no cover
    """The ``pairs`` argument of :func:`post_rows` that keeps the all-pairs path."""
    return (np.int64(2**62), False, np.zeros(N, np.int64), 0, 0, 0.0, np.full(B, np.inf), np.zeros((B, N)))


@_jit
def post_scratch(S, n, N, L1, nz):  # pragma: no cover
    """The scratch arrays of :func:`post_rows` for ``S`` sub-steps (any fewer also fit)."""
    T = N + L1
    return (np.empty((N, T)), np.empty((n, N)), np.empty((S + 2, N, T)), np.empty(N, dtype=np.int64), np.empty(N),
            np.empty(nz))


@_jit
def post_rows(
    idx, traj, U,
    cidx, sign, source, starts, ends, party,
    xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
    offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
    X, clear_o, sfirst_o, who_o, obs_o, err_o, perr_o, herr_o, F_o, finite_o,
    D_last, P, D2, order, key, z, W, pairs,
):  # pragma: no cover
    """:func:`post_kernel` with its scratch arrays given (:func:`post_scratch`), over the candidate pairs of
    :mod:`dnmpc_gym.envs._pairs` where they apply.

    ``W`` ``(J, S, sum n_x)`` the disturbances, ``pairs`` the broad phase's arguments
    (:func:`~dnmpc_gym.envs._pairs.period`). Returns ``(used, ptr, lst)`` of the last copy: whether it took
    the candidates, and their lists. With ``pairs[1]`` (the continuous check runs next), a copy that check
    decides gets only the last sub-step's distances and positions (:mod:`~dnmpc_gym.envs._laststep`): its
    clearance, first sub-step and other-party rows are left for that check to write."""
    ptr = np.zeros(1, np.int64)
    lst = ptr
    used = False
    N = cidx.shape[1]
    n = cidx.shape[0]
    K = N - 1
    S = traj.shape[1] - 1
    L = targets.shape[1] - 1
    for j in range(idx.shape[0]):
        b = idx[j]
        # running cost at the start of the period
        for i in range(N):
            nz = 0
            for k in range(nxs[i]):
                e = traj[j, 0, xidx[i, k]] - goals[b, i, k]
                z[k] = e
            for q in range(nas[i]):
                k = angl[i, q]
                z[k] = _wrap(z[k])
            nz = nxs[i]
            for k in range(ms[i]):
                z[nz + k] = U[j, uidx[i, k]]
            nz += ms[i]
            F = 0.0
            for k in range(nz):
                acc = Wc[b, i, k, 0] * z[0]
                for m in range(1, nz):
                    acc = acc + Wc[b, i, k, m] * z[m]
                if k == 0:
                    F = z[k] * acc
                else:
                    F = F + z[k] * acc
            F_o[b, i] = F
        used = False
        if N >= pairs[0]:
            used, ptr, lst = _pairs.period(traj, U, W, j, b, cidx, targets, offset, sign, source, starts, ends, party,
                                           nb_idx, nvalid, mask, pairs, D_last, P, clear_o, sfirst_o, who_o, key)
        if used or (pairs[1] and continuous_finite(traj, U, W, j)):  # (the continuous check decides the specs)
            finite_o[b] = True
            if not used:
                last_substep_into(traj, j, cidx, targets[b], D_last, P)
        else:
            finite_o[b] = period_check_into(traj[j], cidx, targets[b], offset[b], sign, source, starts, ends,
                                            party, D_last, P, D2, clear_o[b], sfirst_o[b], who_o[b])
        for c in range(traj.shape[2]):
            X[b, c] = traj[j, S, c]
        for i in range(N):
            for q in range(nas[i]):
                k = angf[i, q]
                X[b, k] = _wrap(X[b, k])
        for i in range(N):
            for k in range(nxs[i]):
                err_o[b, i, k] = X[b, xidx[i, k]] - goals[b, i, k]
            for q in range(nas[i]):
                k = angl[i, q]
                err_o[b, i, k] = _wrap(err_o[b, i, k])
            acc = 0.0
            for k in range(npos):
                acc += err_o[b, i, k] * err_o[b, i, k]
            perr_o[b, i] = np.sqrt(acc)
            hmax = 0.0
            for q in range(nas[i]):
                v = abs(err_o[b, i, angl[i, q]])
                if q == 0 or v > hmax or v != v:
                    hmax = v
            herr_o[b, i] = hmax if hmax == hmax else np.nan  # (NaN propagated, positive, as numpy's max)
            # -- the observation of agent i
            col = 0
            for k in range(n):
                obs_o[b, i, col] = _clip32(P[k, i] - targets[b, L, k], lo[i, col], hi[i, col])
                col += 1
            for q in range(nas[i]):
                obs_o[b, i, col] = _clip32(np.cos(traj[j, S, angf[i, q]]), lo[i, col], hi[i, col])
                col += 1
            for q in range(nas[i]):
                obs_o[b, i, col] = _clip32(np.sin(traj[j, S, angf[i, q]]), lo[i, col], hi[i, col])
                col += 1
            for q in range(nrs[i]):
                obs_o[b, i, col] = _clip32(X[b, restf[i, q]], lo[i, col], hi[i, col])
                col += 1
            for k in range(nxs[i]):
                obs_o[b, i, col] = _clip32(err_o[b, i, k], lo[i, col], hi[i, col])
                col += 1
            if used:  # others in range, nearest first, from the candidates
                col = _pairs.others_obs(i, ptr, lst, D_last, P, sensing[b, i], mask[b, i], obs_o[b, i], lo[i], hi[i],
                                        col, order, key)
            # others, nearest first (stable insertion sort: ties by index, as numpy's stable argsort)
            m = 0
            for jj in range(N if not used else 0):
                if jj == i:
                    continue
                dj = D_last[i, jj]
                pos = m
                while pos > 0 and (key[pos - 1] > dj or (key[pos - 1] != key[pos - 1] and dj == dj)):  # NaN last
                    key[pos] = key[pos - 1]
                    order[pos] = order[pos - 1]
                    pos -= 1
                key[pos] = dj
                order[pos] = jj
                m += 1
            for q in range(K if not used else 0):
                jj = order[q]
                pres = 1.0 if key[q] < sensing[b, i] else 0.0
                for k in range(n):
                    obs_o[b, i, col] = _clip32((P[k, jj] - P[k, i]) * pres + 0.0, lo[i, col], hi[i, col])
                    col += 1
                v = 1.0 if (mask[b, i, jj] and pres > 0.0) else 0.0
                obs_o[b, i, col] = _clip32(v, lo[i, col], hi[i, col])
                obs_o[b, i, col + 1] = _clip32(pres, lo[i, col + 1], hi[i, col + 1])
                col += 2
            for q in range(K):  # (zero padded: +0.0; the candidates' D_last holds the valid prefix only)
                if used and nvalid[b, i, q] == 0.0:
                    for c in range(col, col + K - q):  # (the bounds hold 0, observations.py)
                        obs_o[b, i, c] = 0.0
                    col += K - q
                    break
                v = (nb_off[b, i, q] - D_last[i, nb_idx[b, i, q]]) * nvalid[b, i, q] + 0.0
                obs_o[b, i, col] = _clip32(v, lo[i, col], hi[i, col])
                col += 1
            for o in range(L):
                for k in range(n):
                    obs_o[b, i, col] = _clip32(targets[b, o, k] - P[k, i], lo[i, col], hi[i, col])
                    col += 1
                v = D_last[i, N + o] + offset[b, i, starts[2] + o]
                obs_o[b, i, col] = _clip32(v, lo[i, col], hi[i, col])
                col += 1
            v = offset[b, i, starts[3]] - D_last[i, N + L]
            obs_o[b, i, col] = _clip32(v, lo[i, col], hi[i, col])
            col += 1
            for c in range(col, obs_o.shape[2]):
                obs_o[b, i, c] = 0.0
        if not finite_o[b]:  # one NaN (positive) in the state and errors: NaN payloads follow no order
            _one_nan(X[b])
            _one_nan(perr_o[b])
            _one_nan(err_o[b].reshape(-1))
    return used, ptr, lst


@_jit
def _one_nan(a):  # pragma: no cover
    for c in range(a.shape[0]):
        if a[c] != a[c]:
            a[c] = np.nan


@_jit
def finish_kernel(
    t0, h, dt, penalty, terminating, goal_tol, max_steps, F, clear, sfirst, finite, perr, obs,
    steps, t, ep_viol, vt, mpc, rewards, violated, arrived, success, numerr, terminated, truncated,
):  # pragma: no cover
    """Times, violation times, rewards, terminations of every copy after :func:`post_kernel`.

    See :meth:`dnmpc_gym.envs.engine.Engine.step`; numpy twin
    :func:`dnmpc_gym.envs._reference.finish_numpy`.
    """
    B = F.shape[0]
    N = F.shape[1]
    for b in range(B):
        steps[b] += 1
        t[b] = steps[b] * h
        stop = False
        for k in range(4):
            for i in range(N):
                s = sfirst[b, k, i]
                vt[b, k, i] = t0[b] + s * dt if s > 0 else np.inf
                if clear[b, k, i] <= 0.0:
                    ep_viol[b, k] += 1
                    if terminating[k]:
                        stop = True
        ok = True
        for i in range(N):
            bad = False
            for k in range(4):
                if clear[b, k, i] <= 0.0:
                    bad = True
            violated[b, i] = bad
            mpc[b, i] = F[b, i] * h
            r = F[b, i] * -h
            if bad:
                r = r - penalty
            rewards[b, i] = r
            arrived[b, i] = perr[b, i] <= goal_tol[b]
            if not arrived[b, i]:
                ok = False
        success[b] = ok
        numerr[b] = not finite[b]
        if not finite[b]:
            for i in range(N):
                rewards[b, i] = -penalty
                mpc[b, i] = np.nan
                for c in range(obs.shape[2]):
                    if np.isnan(obs[b, i, c]):
                        obs[b, i, c] = 0.0
        terminated[b] = stop or ok or not finite[b]
        truncated[b] = (not terminated[b]) and steps[b] >= max_steps[b]
