"""Sampled paths and the clearance checks of the guidance's schedules.

A path timed at its speed (:class:`_TimedPath`), many straight ones sampled at once
(:func:`_sample_untimed`), the norms computed with the floating-point operations of
``np.linalg.norm`` (:func:`_norm`, :func:`_pair_norms`), the schedules' gap check (:func:`_clear`:
coarse samples, window boxes, the rest sample by sample) and the hash grids that find the pairs
of agents whose paths can meet (:func:`_close_pairs`, :func:`_close_pairs_strided`). Moved out of
:mod:`~dnmpc_gym.controllers.guidance` unchanged (which still exports these names), so the
schedules in :mod:`~dnmpc_gym.controllers.group_schedule` and
:mod:`~dnmpc_gym.controllers.formation_first` share them without an import loop.
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym.controllers._group_kernel import longest_step_sq, mark_cell_pairs, sample_segments


def _sq_norm(diff: np.ndarray) -> np.ndarray:
    """The squares of ``diff``'s last axis summed in order (the sum inside ``np.linalg.norm``)."""
    sq = diff[..., 0] * diff[..., 0]
    for k in range(1, diff.shape[-1]):
        sq += diff[..., k] * diff[..., k]
    return sq


def _norm(diff: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(diff, axis=-1)`` for a short last axis, the same floating-point
    operations (squares summed in order, then the root) without a reduction over it."""
    return np.sqrt(_sq_norm(diff))


def _pair_norms(P: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``_norm(P[:, a] - P[:, b])`` ``(T, E)`` (C-contiguous) for points ``P`` ``(T, M, n)`` and index
    pairs ``a, b`` ``(E,)``, each unordered pair computed once: a pair listed both ways (a symmetric
    neighbour mask) has differences that are each other's negatives exactly, so the same norms.
    Gathered per agent from ``P`` laid out ``(M, T, n)`` (whole rows, no strided gathers): the
    same numbers."""
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    _, first, inv = np.unique(lo * (int(max(hi.max(initial=0), 0)) + 1) + hi, return_index=True, return_inverse=True)
    Q = np.ascontiguousarray(P.transpose(1, 0, 2))  # (M, T, n)
    if len(first) == len(a):
        return np.ascontiguousarray(_norm(Q[a] - Q[b]).T)
    return np.ascontiguousarray(_norm(Q[a[first]] - Q[b[first]]).T)[:, inv.reshape(-1)]


def _min_norm(diff: np.ndarray, axis: int) -> np.ndarray:
    """``_norm(diff).min(axis)`` with one root per result: the correctly rounded root is
    monotone, so the root of the least square is the least root (the same numbers)."""
    return np.sqrt(_sq_norm(diff).min(axis=axis))


#: every how many samples the schedule's coarse gap check looks first
_STRIDE = 10
#: others in the first block of the schedule's coarse check (rows that fail a block skip the rest;
#: each next block twice as large)
_BLOCK = 4
#: coarse samples per window of the schedule's box test (others far from a candidate in every window are dropped)
_WINDOW = 4
#: most agents whose close pairs are marked in an (N, N) table (more: sorted pair codes, O(pairs) memory)
_PAIR_MATRIX = 2048
#: every how many samples the group schedule hashes its close pairs (:func:`_close_pairs_strided`)
_CLOSE_STRIDE = 10
#: time cell (samples) of the schedule's second pair list (pairs that meet at nearly one time)
_NEAR_LAG = 20
#: mark the hash grid's pairs with the compiled loop (:func:`~dnmpc_gym.controllers._group_kernel.mark_cell_pairs`);
#: ``False``: the loop over the cell offsets in numpy (the reference, the same pairs)
_COMPILED_PAIRS = True
#: sample the two-vertex paths and find the longest step with the compiled loops
#: (:mod:`~dnmpc_gym.controllers._group_kernel`); ``False``: numpy's (the reference, the same numbers)
_COMPILED_SAMPLES = True


def _window_boxes(coarse: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """The least and largest coordinates of ``coarse`` samples per window of ``_WINDOW`` samples along
    ``axis`` (the box test of :func:`_clear`)."""
    starts = np.arange(0, coarse.shape[axis], _WINDOW)
    return np.minimum.reduceat(coarse, starts, axis=axis), np.maximum.reduceat(coarse, starts, axis=axis)


def _clear(cand: np.ndarray, others: list[np.ndarray], coarse: np.ndarray, need: np.ndarray,
           step: np.ndarray, rows_of=None, drop_far: bool = False,
           boxes: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Whether ``min_t ||cand[d, t] - others[j][t]|| >= need[j]`` for every j, per row d of
    ``cand`` ``(D, T, n)``; ``others[j]`` ``(T, n)``, ``coarse`` their samples
    ``0, _STRIDE, 2 _STRIDE, ...`` stacked ``(J, T', n)``. With ``rows_of`` (a function of
    row indices returning those rows of the full candidates), ``cand`` holds only the coarse
    samples ``(D, T', n)`` and full rows are made for the fine check alone.

    Coarse first: those samples are a subset (a gap below ``need`` there fails), and the
    distance to j moves at most ``step[j]`` metres per sample (the two speeds times the
    sample time), so every sample is within ``(_STRIDE - 1) step`` of the coarse gap (a
    coarse gap that large passes). Only the rest is checked sample by sample. With ``drop_far``,
    the others that a box test shows far from every row at every coarse sample are left out
    first (the same result: every row passes them); ``boxes``: the others' window boxes
    ``_window_boxes(coarse, 1)`` if the caller keeps them (computed here otherwise).
    """
    cc = cand[:, ::_STRIDE] if rows_of is None else cand  # (D, T', n)
    if drop_far and len(coarse) > 2 * _BLOCK:
        # Drop the others that stay far from every row at every coarse sample: their coarse gap
        # is at least need + (_STRIDE - 1) step, so every row passes them without a fine check.
        # Bounded from below per window of _WINDOW coarse samples by the distance between the
        # boxes of the rows' and that other's samples (O((D + J) T') work, no pairs).
        starts = np.arange(0, cc.shape[1], _WINDOW)
        lo_c = np.minimum.reduceat(cc.min(axis=0), starts, axis=0)  # (W, n)
        hi_c = np.maximum.reduceat(cc.max(axis=0), starts, axis=0)
        lo_j, hi_j = _window_boxes(coarse, 1) if boxes is None else boxes  # (J, W, n)
        apart = np.maximum(np.maximum(lo_j - hi_c[None], lo_c[None] - hi_j), 0.0)
        box = np.sqrt((apart * apart).sum(axis=2)).min(axis=1)  # (J,) m, at most every coarse gap
        far = need + (_STRIDE - 1) * step
        keep = np.flatnonzero(box <= far * (1 + 1e-9) + 1e-9)
        if len(keep) < len(coarse):
            others = [others[j] for j in keep.tolist()]
            coarse, need, step = coarse[keep], need[keep], step[keep]
    # coarse gaps ``(D, J)`` in blocks of the others, rows that already failed skipped (their
    # gaps stay inf: unused, the row is false). The others in the order of the first row's
    # coarse gap less need (smallest first: those most likely to fail the neighbouring rows
    # too, so the rows fail in the first blocks). The result does not depend on the order: a
    # row is true iff every gap passes, and the gaps are the same numbers in any order.
    J = len(coarse)
    if J > _BLOCK and len(cc) > 1:
        perm = np.argsort(_min_norm(cc[0][None] - coarse, axis=1) - need, kind="stable")
        coarse_p, need_p = coarse[perm], need[perm]
    else:
        perm, coarse_p, need_p = None, coarse, need
    gap = np.full((len(cc), J), np.inf)
    rows = np.ones(len(cc), dtype=bool)
    b0, size = 0, _BLOCK
    while b0 < J:  # blocks of _BLOCK others, then twice as many each time (rows that pass stay few calls)
        alive = np.flatnonzero(rows)
        if not len(alive):
            break
        g = _min_norm(cc[alive][:, None] - coarse_p[None, b0 : b0 + size], axis=2)
        gap[alive, b0 : b0 + size] = g
        rows[alive] &= (g >= need_p[None, b0 : b0 + size]).all(axis=1)
        b0, size = b0 + size, 2 * size
    if perm is not None:  # back to the others' order
        gap_p, gap = gap, np.empty_like(gap)
        gap[:, perm] = gap_p
    ok = gap >= need[None]
    unsure = ok & (gap - (_STRIDE - 1) * step[None] < need[None]) & rows[:, None]
    for j in np.flatnonzero(unsure.any(axis=0)):
        d = np.flatnonzero(unsure[:, j] & rows)
        if len(d):
            full = cand[d] if rows_of is None else rows_of(d)
            rows[d] &= _min_norm(full - others[j][None], axis=1) >= need[j]
    return rows


def _close_pairs(paths: list[np.ndarray] | np.ndarray, reach: float, lag: int | None = None) -> list[list[int]]:
    """Per agent i, the agents j (increasing) some point of whose sampled path ``(T, n)`` is
    within ``reach`` metres of some point of i's, and with ``lag`` only of points at most
    ``lag`` samples apart in time. A superset: points in cells that are not adjacent in a grid
    of cell size ``reach`` (and ``lag`` samples in time) are farther apart. O(N T log) with a
    sorted hash grid, no Python loop over cells. ``paths``: a list of ``(T, n)`` arrays or one
    ``(N, T, n)`` array (the same pairs).

    With ``lag`` the largest start delay in samples, the pairs left out cannot come within
    ``reach`` of each other at one time for any delays: agents that follow each other along
    one lane, far apart in time, are not paired."""
    if not len(paths):
        return []
    N = len(paths)
    if isinstance(paths, np.ndarray) or all(p.shape == paths[0].shape for p in paths):
        # every path at once: the same cells, bounds and keys as path by path (integers, exact)
        P = np.asarray(paths)
        cells3 = np.floor(P / reach).astype(np.int64)  # (N, T, n)
        if lag is not None:
            tc = (np.arange(P.shape[1]) // max(int(lag), 1)).astype(np.int64)
            cells3 = np.concatenate([cells3, np.broadcast_to(tc[None, :, None], (N, P.shape[1], 1))], axis=2)
        dim = cells3.shape[2]
        lo = cells3.reshape(-1, dim).min(axis=0) - 1
        extent = cells3.reshape(-1, dim).max(axis=0) - lo + 2
        strides = np.cumprod(np.concatenate([[1], extent[:-1]]))
        key = ((cells3 - lo) @ strides).reshape(-1)
        agent = np.repeat(np.arange(N), P.shape[1])
    else:
        cells = [np.floor(p / reach).astype(np.int64) for p in paths]
        if lag is not None:
            tc = (np.arange(len(paths[0])) // max(int(lag), 1)).astype(np.int64)[:, None]
            cells = [np.hstack([c, tc]) for c in cells]  # time as one more (integer) coordinate
        dim = cells[0].shape[1]
        lo = np.min([c.min(axis=0) for c in cells], axis=0) - 1
        extent = np.max([c.max(axis=0) for c in cells], axis=0) - lo + 2
        strides = np.cumprod(np.concatenate([[1], extent[:-1]]))  # a cell's integer key: sum (c - lo) * stride
        key = np.concatenate([(c - lo) @ strides for c in cells])
        agent = np.repeat(np.arange(N), [len(c) for c in cells])
    offsets = np.stack(np.meshgrid(*[[-1, 0, 1]] * dim, indexing="ij"), -1).reshape(-1, dim) @ strides
    # every (cell, agent) once, sorted by cell
    both = np.unique(key * N + agent)
    key, agent = both // N, both % N
    half = offsets[offsets >= 0]  # half the offsets: the other half mirrors them
    if N <= _PAIR_MATRIX and _COMPILED_PAIRS:
        # up to _PAIR_MATRIX agents the pairs are marked in an (N, N) table, by one compiled loop
        mark = np.zeros((N, N), dtype=bool)
        mark_cell_pairs(key, agent, half.astype(np.int64), mark)
        np.fill_diagonal(mark, False)
        return [np.flatnonzero(row).tolist() for row in mark]
    pairs = []
    mark = np.zeros((N, N), dtype=bool) if N <= _PAIR_MATRIX else None
    for off in half.tolist():
        q = key + off
        left, right = np.searchsorted(key, q, "left"), np.searchsorted(key, q, "right")
        count = right - left
        has = count > 0
        if not has.any():
            continue
        src = np.repeat(agent[has], count[has])
        start = np.repeat(left[has] - np.concatenate([[0], np.cumsum(count[has])[:-1]]), count[has])
        dst = agent[start + np.arange(len(src))]
        if mark is not None:
            mark[src, dst] = True
            mark[dst, src] = True
        else:
            pairs += [src * N + dst, dst * N + src]
    if mark is not None:
        np.fill_diagonal(mark, False)
        return [np.flatnonzero(row).tolist() for row in mark]
    flat = np.unique(np.concatenate(pairs)) if pairs else np.zeros(0, np.int64)
    src, dst = flat // N, flat % N
    keep = src != dst
    src, dst = src[keep], dst[keep]
    bounds = np.searchsorted(src, np.arange(N + 1))
    return [dst[bounds[i] : bounds[i + 1]].tolist() for i in range(N)]


def _close_pairs_strided(paths: list[np.ndarray], reach: float, lag: int, stride: int = _CLOSE_STRIDE
                         ) -> list[list[int]]:
    """A superset of the pairs of :func:`_close_pairs` ``(paths, reach, lag)`` that come within
    ``reach`` metres at points at most ``lag`` samples apart, from every ``stride``-th sample
    alone (``stride`` times fewer points to hash). A sample ``t`` is within ``(stride - 1) l_i``
    of the kept sample ``stride floor(t / stride)`` (``l_i`` the longest step between two
    samples of path i), and two samples at most ``lag`` apart keep samples at most
    ``ceil((lag + stride - 1) / stride)`` kept samples apart: so pairs within ``reach`` are
    within ``reach + (stride - 1) (l_i + l_j)`` at kept samples that close in time. Every pair
    it adds stays farther than ``reach`` at every time: a schedule's clearance check passes it
    (the same schedule, less hashing)."""
    if not len(paths) or stride <= 1 or len(paths[0]) <= stride:
        return _close_pairs(paths, reach, lag)
    kept, wider, kept_lag = _strided_reach(paths, reach, lag, stride)
    return _close_pairs(kept, wider, lag=kept_lag)


def _strided_reach(paths: list[np.ndarray] | np.ndarray, reach: float, lag: int, stride: int
                   ) -> tuple[np.ndarray, float, int]:
    """:func:`_close_pairs_strided`'s kept samples (every ``stride``-th, ``(N, T', n)``), reach (m) and lag
    (kept samples). ``paths``: a list of ``(T, n)`` arrays or one ``(N, T, n)`` array."""
    P = paths if isinstance(paths, np.ndarray) else np.stack(paths)  # (N, T, n)
    if _COMPILED_SAMPLES and P.dtype == np.float64 and P.shape[1] > 1:
        # the root of the largest square: the correctly rounded root is monotone (the same number)
        longest = float(np.sqrt(longest_step_sq(np.ascontiguousarray(P))))
    else:
        longest = float(_norm(np.diff(P, axis=1)).max(initial=0.0))  # m per sample, every path
    wider = (reach + 2 * (stride - 1) * longest) * (1 + 1e-9) + 1e-9
    return P[:, ::stride], wider, -(-(int(lag) + stride - 1) // stride)


class _TimedPath:
    """A polyline with a time at every vertex (seconds); held at its ends."""

    def __init__(self, times: np.ndarray, points: np.ndarray) -> None:
        self.times = np.asarray(times, float)
        self.points = np.asarray(points, float)

    @classmethod
    def at_speed(cls, waypoints: np.ndarray, speed: float, delay: float) -> _TimedPath:
        seg = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        return cls(delay + np.concatenate([[0.0], np.cumsum(seg)]) / speed, waypoints)

    @property
    def delay(self) -> float:
        return float(self.times[0])

    @property
    def arrival(self) -> float:
        return float(self.times[-1])

    def position(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, float)
        if len(self.times) < 2:
            return np.broadcast_to(self.points[0], (*t.shape, self.points.shape[1])).copy()
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        dt = np.maximum(self.times[k + 1] - self.times[k], 1e-12)
        w = np.clip((t - self.times[k]) / dt, 0.0, 1.0)[..., None]
        return self.points[k] * (1.0 - w) + self.points[k + 1] * w

    def tangent(self, t: np.ndarray) -> np.ndarray:
        if len(self.times) < 2:
            return np.zeros((*np.shape(t), self.points.shape[1]))
        k = np.clip(np.searchsorted(self.times, np.asarray(t, float), side="right") - 1, 0, len(self.times) - 2)
        d = self.points[k + 1] - self.points[k]
        return d / np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)


def _paths_at_speed(waypoints: list[np.ndarray], speeds: np.ndarray, delays) -> list[_TimedPath]:
    """``[_TimedPath.at_speed(w, s, d) for w, s, d in zip(waypoints, speeds, delays)]``, the two-vertex
    paths (straight segments, most of a swarm's) timed all at once with the same floating-point
    operations (the segment's length ``sqrt(d_0^2 + d_1^2 + ...)``, then ``d + [0, length] / s``),
    so the same numbers; each path keeps its waypoint array as its points, as ``at_speed`` does."""
    out: list[_TimedPath | None] = [None] * len(waypoints)
    two = [i for i, w in enumerate(waypoints) if len(w) == 2 and w.ndim == 2 and w.dtype == np.float64]
    if len(two) > 1:
        W = np.stack([waypoints[i] for i in two])  # (M, 2, n)
        sp = np.asarray(speeds, dtype=float)[two]
        dl = np.broadcast_to(np.asarray(delays, dtype=float), (len(waypoints),))[two]
        seg = _norm(W[:, 1] - W[:, 0])  # = np.linalg.norm(np.diff(w, axis=0), axis=1)[0] per path
        times = dl[:, None] + np.stack([np.zeros(len(two)), seg], axis=1) / sp[:, None]  # (M, 2)
        for m, i in enumerate(two):
            out[i] = _TimedPath(times[m].copy(), waypoints[i])
    for i, (w, s, d) in enumerate(zip(waypoints, speeds, np.broadcast_to(delays, (len(waypoints),)), strict=True)):
        if out[i] is None:
            out[i] = _TimedPath.at_speed(w, s, d)
    return out


def _sample_untimed(paths: list[_TimedPath], times: np.ndarray) -> np.ndarray:
    """``np.stack([p.position(times) for p in paths])`` ``(N, T, n)``, the two-vertex paths (straight
    segments, most of a swarm's) all at once: the same floating-point operations as
    :meth:`_TimedPath.position` (segment 0, ``w = clip((t - t_0) / max(t_1 - t_0, 1e-12), 0, 1)``,
    ``p_0 (1 - w) + p_1 w``), so the same numbers."""
    times = np.asarray(times, float)
    n = paths[0].points.shape[1]
    out = np.empty((len(paths), len(times), n))
    two = np.array([len(p.times) == 2 for p in paths], dtype=bool)
    if two.any():
        k = np.flatnonzero(two)
        t01 = np.array([paths[i].times for i in k.tolist()])  # (M, 2)
        p01 = np.array([paths[i].points for i in k.tolist()])  # (M, 2, n)
        dt = np.maximum(t01[:, 1] - t01[:, 0], 1e-12)
        if _COMPILED_SAMPLES and p01.dtype == np.float64:  # element by element, the same operations
            sample_segments(t01, p01, dt, times, k.astype(np.intp), out)
        else:
            w = np.clip((times[None, :] - t01[:, :1]) / dt[:, None], 0.0, 1.0)[..., None]  # (M, T, 1)
            out[k] = p01[:, None, 0] * (1.0 - w) + p01[:, None, 1] * w
    for i in np.flatnonzero(~two).tolist():
        out[i] = paths[i].position(times)
    return out
