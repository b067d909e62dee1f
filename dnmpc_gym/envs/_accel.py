"""Optional numba kernels for the environment's per-step geometry.

Numba is *not* a dependency: when it is importable these kernels replace the
numpy code of :class:`~dnmpc_gym.envs.checks.PeriodChecker` (the spec check
over the sub-steps) and of the observations' neighbour/obstacle part, with
bit-identical results (same floating-point operations in the same order; the
tests compare both paths with ``np.array_equal``). The dynamics stay in
CasADi (their single definition); only model-independent geometry is here.

Select the path with ``navigation_v0.parallel_env(accelerator=...)``:
``"auto"`` (numba if importable, the default), ``"numba"`` (required) or
``"numpy"``; the environment variable ``DNMPC_GYM_ACCELERATOR`` sets the
default. Kernels are compiled on first use and cached on disk
(``cache=True``), so only the first process pays the compile time.
"""

from __future__ import annotations

import os

import numpy as np

__all__ = ["HAVE_NUMBA", "resolve_accelerator", "period_kernel", "common_obs_kernel", "step_kernel", "fused_kernel"]

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def resolve_accelerator(choice: str | None) -> str:
    """``"numba"`` or ``"numpy"`` for a user choice ``"auto"``/``"numba"``/``"numpy"``/``None``."""
    if choice is None:
        choice = os.environ.get("DNMPC_GYM_ACCELERATOR", "auto")
    choice = str(choice).lower()
    if choice not in ("auto", "numba", "numpy"):
        raise ValueError(f"accelerator must be 'auto', 'numba' or 'numpy', got {choice!r}")
    if choice == "auto":
        return "numba" if HAVE_NUMBA else "numpy"
    if choice == "numba" and not HAVE_NUMBA:
        raise ImportError("accelerator='numba' needs numba: pip install numba (or use accelerator='numpy')")
    return choice


def _period_kernel(traj, cidx, fixed, offset, sign, source, starts, ends, party):  # pragma: no cover - jitted
    """See :meth:`PeriodChecker.period` and :meth:`PeriodChecker.first_violations`.

    Returns ``(clear (4, N), D_last (N, T), s_first (4, N), party (4, N), coords_last (n, N))``.
    """
    S = traj.shape[0]
    n = cidx.shape[0]
    N = cidx.shape[1]
    T = N + fixed.shape[1]
    M = offset.shape[1]
    D2 = np.empty((S, N, T))
    P = np.empty((n, N))
    for s in range(S):
        for k in range(n):
            for i in range(N):
                P[k, i] = traj[s, cidx[k, i]]
        for i in range(N):
            for t in range(T):
                acc = 0.0
                for k in range(n):
                    if t < N:
                        d = P[k, i] - P[k, t]
                    else:
                        d = P[k, i] - fixed[k, t - N]
                    if k == 0:
                        acc = d * d
                    else:
                        acc = acc + d * d
                D2[s, i, t] = acc
    # Per-column period minima of the clearance: keep-out columns from the smallest
    # squared distance, keep-in columns from the largest.
    clear = np.full((4, N), np.inf)
    for i in range(N):
        for c in range(M):
            src = source[c]
            if sign[c] > 0:
                v = D2[0, i, src]
                for s in range(1, S):
                    if D2[s, i, src] < v:
                        v = D2[s, i, src]
            else:
                v = D2[0, i, src]
                for s in range(1, S):
                    if D2[s, i, src] > v:
                        v = D2[s, i, src]
            cval = np.sqrt(v) * sign[c] + offset[i, c]
            for b in range(4):
                if starts[b] <= c < ends[b]:
                    if cval < clear[b, i]:
                        clear[b, i] = cval
    D_last = np.sqrt(D2[S - 1])
    s_first = np.full((4, N), -1, dtype=np.int64)
    who = np.full((4, N), -1, dtype=np.int64)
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
                    s_first[b, i] = s
                    who[b, i] = party[arg]
                    break
    return clear, D_last, s_first, who, P


def _common_obs_kernel(P, D_last, sensing, mask, nb_idx, nb_off, nvalid, obst_centres, ob_off, bd_off):  # pragma: no cover
    """The dynamics-independent part of the observations, see ``NavigationEnv._observations``.

    ``P`` ``(n, N)`` positions, ``D_last`` ``(N, T)`` distances. Returns ``(N, K (n + 2) + K + L (n + 1) + 1)``.
    """
    n = P.shape[0]
    N = P.shape[1]
    K = N - 1
    L = obst_centres.shape[0]
    width = K * (n + 2) + K + L * (n + 1) + 1
    out = np.empty((N, width))
    order = np.empty(N, dtype=np.int64)
    key = np.empty(N)
    for i in range(N):
        # Stable insertion sort of the others by distance (ties by index), as numpy's stable argsort.
        m = 0
        for j in range(N):
            if j == i:
                continue
            dj = D_last[i, j]
            pos = m
            while pos > 0 and key[pos - 1] > dj:
                key[pos] = key[pos - 1]
                order[pos] = order[pos - 1]
                pos -= 1
            key[pos] = dj
            order[pos] = j
            m += 1
        col = 0
        for q in range(K):
            j = order[q]
            pres = 1.0 if key[q] < sensing[i] else 0.0
            for k in range(n):
                out[i, col] = (P[k, j] - P[k, i]) * pres
                col += 1
            out[i, col] = 1.0 if (mask[i, j] and pres > 0.0) else 0.0
            out[i, col + 1] = pres
            col += 2
        for q in range(K):
            out[i, col] = (nb_off[i, q] - D_last[i, nb_idx[i, q]]) * nvalid[i, q]
            col += 1
        for o in range(L):
            for k in range(n):
                out[i, col] = obst_centres[o, k] - P[k, i]
                col += 1
            out[i, col] = D_last[i, N + o] + ob_off[i, o]
            col += 1
        out[i, col] = bd_off[i] - D_last[i, N + L]
    return out


def _jit(fn):  # pragma: no cover - depends on the environment
    """``numba.njit`` with an on-disk cache where one can be written (else compile per process)."""
    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # "cannot cache function ...: no locator available" (read-only install)
        return numba.njit(cache=False, nogil=True)(fn)


def _clip32(v, bound):  # pragma: no cover - jitted
    """``v`` clipped to ``[-bound, bound]`` as float32 (the observation bounds)."""
    return np.float32(-bound if v < -bound else (bound if v > bound else v))


if HAVE_NUMBA:  # pragma: no cover - depends on the environment
    clip32 = _jit(_clip32)
    period_kernel = _jit(_period_kernel)
    common_obs_kernel = _jit(_common_obs_kernel)

    @_jit
    def step_kernel(
        traj, cidx, fixed, offset, sign, source, starts, ends, party,
        sensing, mask, nb_idx, nb_off, nvalid, obst_centres, ob_off, bd_off,
    ):
        """Both kernels in one call: ``(clear, s_first, party, P, common)``."""
        clear, D_last, s_first, who, P = period_kernel(traj, cidx, fixed, offset, sign, source, starts, ends, party)
        common = common_obs_kernel(P, D_last, sensing, mask, nb_idx, nb_off, nvalid, obst_centres, ob_off, bd_off)
        return clear, s_first, who, P, common
    @_jit
    def fused_kernel(
        traj, x, cosv, sinv,
        cidx, fixed, offset, sign, source, starts, ends, party,
        sensing, mask, nb_idx, nb_off, nvalid, obst_centres, ob_off, bd_off,
        ang_flat, xidx, goals, ang, rest, ws_centre, bound, npos,
        out_clear, out_sfirst, out_party, out_P, out_perr, out_herr, out_obs, out_e,
    ):
        """One call per step for a team with one dynamics model.

        Wraps the angles of the flat state ``x`` in place, checks the specs
        over ``traj`` and writes the clearances, first violations, last
        positions, position errors (norm of the first ``npos`` error
        components), heading errors (largest absolute angle error, 0 without
        angles), the float32 observations (clipped to ``+-bound``) and the
        goal errors into the ``out_*`` arrays. ``cosv``/``sinv`` ``(N, a)``
        are the heading features computed by numpy (so both paths use the
        same trigonometric functions). Returns the number of violated
        (spec, agent) pairs.
        """
        two_pi = 2 * np.pi
        for q in range(ang_flat.shape[0]):
            k = ang_flat[q]
            x[k] = (x[k] + np.pi) % two_pi - np.pi
        clear, D_last, s_first, who, P = period_kernel(traj, cidx, fixed, offset, sign, source, starts, ends, party)
        common = common_obs_kernel(P, D_last, sensing, mask, nb_idx, nb_off, nvalid, obst_centres, ob_off, bd_off)
        out_clear[:, :] = clear
        nbad = 0
        for b in range(4):
            for i in range(clear.shape[1]):
                if clear[b, i] <= 0.0:
                    nbad += 1
        out_sfirst[:, :] = s_first
        out_party[:, :] = who
        out_P[:, :] = P
        N = xidx.shape[0]
        nx = xidx.shape[1]
        n = P.shape[0]
        a = ang.shape[0]
        r = rest.shape[0]
        C = common.shape[1]
        for i in range(N):
            for k in range(nx):
                out_e[i, k] = x[xidx[i, k]] - goals[i, k]
            for q in range(a):
                k = ang[q]
                out_e[i, k] = (out_e[i, k] + np.pi) % two_pi - np.pi
            acc = 0.0
            for k in range(npos):
                acc += out_e[i, k] * out_e[i, k]
            out_perr[i] = np.sqrt(acc)
            h = 0.0
            for q in range(a):
                v = abs(out_e[i, ang[q]])
                if q == 0 or v > h:
                    h = v
            out_herr[i] = h
            col = 0
            for k in range(n):
                v = P[k, i] - ws_centre[k]
                out_obs[i, col] = clip32(v, bound)
                col += 1
            for q in range(a):
                v = cosv[i, q]
                out_obs[i, col] = clip32(v, bound)
                col += 1
            for q in range(a):
                v = sinv[i, q]
                out_obs[i, col] = clip32(v, bound)
                col += 1
            for q in range(r):
                v = x[xidx[i, rest[q]]]
                out_obs[i, col] = clip32(v, bound)
                col += 1
            for k in range(nx):
                v = out_e[i, k]
                out_obs[i, col] = clip32(v, bound)
                col += 1
            for c in range(C):
                v = common[i, c]
                out_obs[i, col] = clip32(v, bound)
                col += 1
        return nbad
else:  # pragma: no cover
    period_kernel = None
    common_obs_kernel = None
    step_kernel = None
    fused_kernel = None
