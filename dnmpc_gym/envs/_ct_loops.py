"""The continuous-time check's period loops (:mod:`dnmpc_gym.envs.continuous`): the scratch one copy's
check works in (:func:`dnmpc_gym.envs._ct_core._batch_core`), the reference path's vectorised squared
distances, the batch loop of the fast path, and their compilation."""

from __future__ import annotations

import hashlib
import math  # noqa: F401 - the compiled namespace needs it
import types
from pathlib import Path

import numpy as np

from dnmpc_gym.envs._ct_core import (  # noqa: F401 - compiled namespace
    _PAIR_CACHE,
    _PRUNE,
    _batch_core,
    _column,
    _finite,
)
from dnmpc_gym.envs._ct_scalar import (  # noqa: F401 - the compiled namespace needs every scalar function
    _MAX_DEPTH,
    _SCREEN_MARGIN,
    MODEL_UNICYCLE,
    _chord_lower,
    _first_time,
    _jump,
    _norm3,
    _pair_accel_free,
    _pos,
    _refine,
    _rel,
    _start,
    _start_holds,
)
from dnmpc_gym.envs._ct_search import (  # noqa: F401 - the compiled namespace needs every function
    _chord_clear,
    _chord_ends,
    _first_violations,
    _motion,
    _pair_curvature,
    _pair_lookup,
    _pair_store,
)
from dnmpc_gym.envs._ct_taylor import (  # noqa: F401 - the compiled namespace needs every function
    _first_newton,
    _half_arc,
    _jerk,
    _pos3,
    _rel3,
    _taylor,
    _taylor_lower,
)

try:  # pragma: no cover - exercised when numba is installed
    import numba

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover
    numba = None
    HAVE_NUMBA = False


def _fill_numpy(n, N, states, fixed, D2, pmin, pmax):
    """``D2`` ``(N, N + L1, S + 1)``: the squared distances of every agent to every agent and fixed target at
    every sub-step state, and their extremes over the period ``pmin``, ``pmax`` ``(N, N + L1)``, vectorised
    with the loops' arithmetic (the reference path's)."""
    P = states[:, :, :n]  # (S + 1, N, n)
    Q = np.concatenate([P, np.broadcast_to(fixed.T[None], (P.shape[0], fixed.shape[1], n))], axis=1)
    R = P[:, :, None, :] - Q[:, None, :, :]  # (S + 1, N, T, n)
    acc = 0.0 + R[..., 0] * R[..., 0]
    for k in range(1, n):
        acc = acc + R[..., k] * R[..., k]
    D2[...] = np.moveaxis(acc, 0, 2)
    pmin[...] = acc.min(axis=0)
    pmax[...] = acc.max(axis=0)


def _scratch(S, N, M, n, L1):
    """The scratch of :func:`~dnmpc_gym.envs._ct_core._batch_core` (``S`` sub-steps, ``N`` agents, ``M``
    columns, ``n`` dimensions, ``L1`` fixed targets)."""
    cap = 2 * _MAX_DEPTH + 4
    T = N + L1
    return (np.empty((N, T, S + 1)), np.empty((N, T)), np.empty((N, T)), np.empty((S, N, M)), np.empty((N, M)),
            np.empty((N, M)), np.empty((N, M), dtype=np.int64), np.empty((S, N)), np.empty((S, N)),
            np.empty((S, N)), np.empty((S, N)), np.empty(N), np.empty(N), np.empty((S, N, 9)), np.empty((S, N, 3)),
            np.zeros((S, N), dtype=np.bool_), np.empty((cap, 2)), np.empty((cap, 6)), np.empty((4, N)),
            np.empty((4, N), dtype=np.int64), np.zeros(2, dtype=np.int64), np.empty((_PAIR_CACHE, 4), dtype=np.int64),
            np.empty((_PAIR_CACHE, 5)), np.empty((_PAIR_CACHE, 4), dtype=np.int64), np.empty((_PAIR_CACHE, 2)),
            np.empty(N), np.empty(M))


def _one(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol,
         prefilled, scratch):
    """One copy through :func:`~dnmpc_gym.envs._ct_core._batch_core` (a batch of one); returns ``(clear,
    t_first, who_first, who)`` ``(4, N)``, NaN / -1 where an input is not finite."""
    S1, N, nx = states.shape
    nu = inputs.shape[1]
    clear = np.full((1, 4, N), np.nan)
    t_first = np.full((1, 4, N), np.nan)
    who_first = np.full((1, 4, N), -1, dtype=np.int64)
    who = np.full((1, 4, N), -1, dtype=np.int64)
    vtime = np.empty((1, 4, N))
    fsub = np.empty((1, 4, N), dtype=np.int64)
    _batch_core(np.zeros(1, dtype=np.int64), states.reshape((1, S1, N * nx)), inputs.reshape((1, N * nu)),
                dists.reshape((1, S1 - 1, N * nx)), dt, model, nx, nu, np.ascontiguousarray(fixed.T).reshape(
                    (1, fixed.shape[1], fixed.shape[0])), offset.reshape((1, N, offset.shape[1])), sign, source,
                block, starts, ends, party, tol, ttol, np.zeros(1), prefilled, scratch, clear, t_first, who_first, who,
                vtime, fsub, np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64))
    return clear[0], t_first[0], who_first[0], who[0]


def _period_loop(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The fast path for one copy (numba). See :func:`~dnmpc_gym.envs.continuous.period_clearances`."""
    scratch = _scratch(dists.shape[0], states.shape[1], offset.shape[1], fixed.shape[0], fixed.shape[1])
    return _one(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol,
                False, scratch)


def _period_numpy(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol):
    """The reference path: the squared distances vectorised, the branch and bound as plain Python (the same
    functions as the fast path, so the results are bit-identical)."""
    n = fixed.shape[0]
    N = states.shape[1]
    scratch = _scratch(dists.shape[0], N, offset.shape[1], n, fixed.shape[1])
    _fill_numpy(n, N, states, fixed, scratch[0], scratch[1], scratch[2])
    return _one(model, states, inputs, dists, dt, fixed, offset, sign, source, block, starts, ends, party, tol, ttol,
                True, scratch)


def _jit(fn, inline: bool = False, nrt: bool = True):  # pragma: no cover - depends on the environment
    opts: dict = {"inline": "always"} if inline else {}
    if not nrt:  # numba's flag for "no reference counting" (no array may be allocated then)
        opts["_nrt"] = False
    try:
        return numba.njit(cache=True, nogil=True, **opts)(fn)
    except RuntimeError:  # no cache locator (read-only install): compile per process
        return numba.njit(cache=False, nogil=True, **opts)(fn)


def _batch_loop(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o, scratch):
    """The fast path for a batch of copies of a homogeneous team (numba).

    ``traj`` ``(J, S + 1, N nx)``, ``U`` ``(J, N nu)``, ``W`` ``(J, S, N nx)`` for the copies ``idx`` ``(J,)``;
    ``targets`` ``(B, L + 1, n)`` and ``offset`` ``(B, N, M)`` per copy; results into rows ``idx`` of the
    ``(B, 4, N)`` outputs, with ``vtime_o`` the absolute time of the first violation (``t0[b]`` + the time in the
    period, ``inf`` where none) and ``fsub_o`` its sub-step (1..S, -1 where none). Copies with a non-finite entry
    are skipped (their rows keep what the caller put there). ``scratch``: the caller's :func:`_scratch` for these
    shapes, kept between calls (``ValueError`` if it does not fit). Compiled without reference counts (it
    allocates nothing: "all pairs" is an empty view of ``idx``).
    """
    N = offset.shape[1]
    S = W.shape[1]
    L1 = targets.shape[1]
    if scratch[0].shape != (N, N + L1, S + 1) or scratch[3].shape != (S, N, offset.shape[2]):
        raise ValueError("the continuous check's scratch does not fit the batch's shapes (make it with _scratch)")
    _batch_core(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, False, scratch, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o, idx[:0], idx[:0])


def _pairs_loop(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o, scratch, cptr, clst):
    """:func:`_batch_loop` for one copy with its candidate pairs ``cptr``, ``clst`` (:mod:`dnmpc_gym.envs._pairs`)."""
    N = offset.shape[1]
    S = W.shape[1]
    L1 = targets.shape[1]
    if scratch[0].shape != (N, N + L1, S + 1) or scratch[3].shape != (S, N, offset.shape[2]):
        raise ValueError("the continuous check's scratch does not fit the batch's shapes (make it with _scratch)")
    _batch_core(idx, traj, U, W, dt, model, nx, nu, targets, offset, sign, source, block, starts, ends, party, tol,
                ttol, t0, False, scratch, clear_o, tfirst_o, whofirst_o, whomin_o, vtime_o, fsub_o, cptr, clst)


_SCALARS = ("_first_newton", "_half_arc", "_pos", "_pos3", "_jerk", "_rel3", "_taylor", "_taylor_lower", "_start", "_start_holds", "_norm3", "_chord_lower", "_pair_accel_free", "_jump", "_rel", "_refine",
            "_first_time", "_motion", "_pair_curvature", "_pair_lookup", "_pair_store", "_chord_clear", "_chord_ends", "_finite", "_first_violations", "_batch_core", "_scratch",
            "_one", "_column")
#: small helpers inlined into their callers on the fast path
_INLINE = frozenset(("_half_arc", "_pos", "_pos3", "_jerk", "_rel3", "_taylor_lower", "_start", "_start_holds", "_norm3", "_chord_lower", "_pair_accel_free", "_jump", "_rel",
                     "_pair_curvature", "_pair_lookup", "_pair_store", "_chord_clear", "_chord_ends", "_motion", "_finite", "_first_violations", "_column"))
#: the functions that allocate (the one-copy entry point, a new scratch): compiled with numba's reference counts;
#: every other one allocates nothing and sees only arrays its caller owns for the whole call, so it is
#: compiled without them (each array passed to an inlined helper, unpacked from the scratch or viewed
#: otherwise costs two atomic updates: about a fifth of the check's time on the paper's periods)
_ALLOCATING = frozenset(("_scratch", "_one", "_period_loop"))
_FAST = None


def _digest() -> str:
    """A digest of the sources the compiled functions come from: their names carry it, so a change to any
    of them compiles anew (numba's disk cache checks only the file of the function it caches)."""
    h = hashlib.sha1()
    for name in ("_ct_loops.py", "_ct_core.py", "_ct_scalar.py", "_ct_search.py", "_ct_taylor.py"):
        try:
            h.update(Path(__file__).with_name(name).read_bytes())
        except OSError:  # pragma: no cover - sources not on disk
            h.update(name.encode())
    return h.hexdigest()[:12]


def _fast():
    """The numba-compiled fast path (compiled on first use, cached on disk): the functions compiled from the
    same code objects as the reference path's, in a namespace where they call each other's compiled versions."""
    global _FAST
    if _FAST is None:
        if not HAVE_NUMBA:  # pragma: no cover
            raise ImportError("backend='numba' needs numba: pip install numba (or use backend='numpy')")
        ns = dict(globals())
        tag = _digest()
        for name in (*_SCALARS, "_period_loop", "_batch_loop", "_pairs_loop"):
            fn = globals()[name]
            f = types.FunctionType(fn.__code__, ns, f"{name}_{tag}")
            f.__qualname__ = f"{name}_{tag}"
            ns[name] = _jit(f, inline=name in _INLINE, nrt=name in _ALLOCATING)
        _FAST = ns["_period_loop"]
        _FAST_BATCH.append(ns["_batch_loop"])
        _FAST_BATCH.append(ns["_pairs_loop"])
    return _FAST


_FAST_BATCH: list = []
