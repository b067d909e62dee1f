"""The formation's way round an obstacle: the whole formation moved sideways, not one agent at a time.

The guidance's formation mode (:mod:`~dnmpc_gym.controllers.guidance`) moves every agent's
reference with the formation's centroid. Where the centroid's path cannot clear an obstacle by
the whole formation (an obstacle next to the goal formation, or in a notch of it), some agents'
references cross the obstacle. Sending each of them round the obstacle on its own shortest way,
in the same time, sends neighbours round two sides (their link breaks: 3.3 m against d = 2.5 m
on random(10, 3, seed=5353)) and makes the ones on one side cross the others' references
(0.05 m apart: the DNMPC then squeezes the agents against the obstacle and each other, and falls
into the recovery problem and into deadlocks).

:func:`shift_round_obstacles` instead translates the *whole formation* at each reference sample
by the shortest vector that takes every agent's reference out of every obstacle's band (the
vector nearest the previous sample's, so the formation does not jump from one side to the
other), ramps the shift in and out over ``ramp`` samples, and slows the schedule where the
shifted references would move faster than the formation speed. A translation keeps every
pairwise distance of the formation, so the references keep the agents apart and their links
within range exactly as the blended formation does.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.controllers import path_checks
from dnmpc_gym.controllers._shift_kernel import inside_bands_flags, run_shifts, shifted_and_moved

__all__ = ["shift_round_obstacles", "inside_bands", "points_tree"]

#: the compiled paths (:mod:`~dnmpc_gym.controllers._shift_kernel`): the plane's runs of the shift, the
#: band flags below 8 dimensions, the shifted references' steps; False: the numpy code (the
#: reference the tests compare them with, and the code for the other cases)
COMPILED = True


def _sq_norm(x: np.ndarray) -> np.ndarray:
    """The sum of ``x * x`` along the last axis as ``np.linalg.norm(x, axis=-1)`` adds it, bit for
    bit: in order for fewer than 8 components (:func:`~dnmpc_gym.controllers.path_checks._sq_norm`,
    no reduction over a short axis), numpy's own (pairwise) reduction for more (``x`` real)."""
    if x.dtype.kind != "f":  # as norm: integers (and booleans) as floats
        x = x.astype(float)
    return path_checks._sq_norm(x) if x.shape[-1] < 8 else np.add.reduce(x * x, axis=-1)


def _norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of a float array, bit for bit, without its checks."""
    return np.sqrt(_sq_norm(x))


def _directions(n: int, count: int) -> np.ndarray:
    """``(count, n)`` unit vectors spread over the circle (n = 2) or the sphere (n = 3)."""
    if n == 2:
        ang = np.linspace(0.0, 2 * np.pi, count, endpoint=False)
        return np.stack([np.cos(ang), np.sin(ang)], axis=1)
    k = np.arange(count) + 0.5
    phi = np.arccos(1 - 2 * k / count)
    theta = np.pi * (1 + 5**0.5) * k
    return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)


def _inside(pts: np.ndarray, centres: np.ndarray, band: np.ndarray) -> np.ndarray:
    """``pts`` ``(..., N, n)``: True where agent i's point is inside some obstacle's band ``band[i]`` ``(N, L)``."""
    d = _norm(pts[..., None, :] - centres)  # (..., N, L)
    return (d < band).any(axis=-1)


def points_tree(pts: np.ndarray) -> cKDTree:
    """A k-d tree of every point of ``pts`` ``(N, K, n)`` (row ``i K + k``), built for few queries
    (sliding midpoint, leaves of 64 points: a third of the default build time on the formation's
    200 x 1,000 reference points)."""
    return cKDTree(pts.reshape(-1, pts.shape[-1]), leafsize=64, balanced_tree=False, compact_nodes=False)


def inside_bands(pts: np.ndarray, centres: np.ndarray, band: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """``pts`` ``(N, K, n)``: ``(N, K)`` True where agent i's point k is inside some obstacle's band
    ``band[i]`` ``(N, L)`` (``|p - c_l| < band[i, l]``), the numbers of :func:`_inside` on
    ``pts.transpose(1, 0, 2)``, transposed: a k-d tree of the points gives each obstacle the points
    within its largest band (memory and time ``O(N K + pairs)``, not ``O(N K L)``), and those
    pairs get the same norm and comparison. ``tree``: :func:`points_tree` of ``pts`` if the
    caller has one (made here otherwise). Below 8 dimensions (the norm's squares summed in order)
    compiled instead (:func:`~dnmpc_gym.controllers._shift_kernel.inside_bands_flags`: a box of
    each sample's points instead of the tree, the same norm and comparison on every pair it
    leaves; ``tree`` unused)."""
    N, K, n = pts.shape
    out = np.zeros((N, K), dtype=bool)
    L = len(centres)
    if L == 0 or N * K == 0:
        return out
    if COMPILED and n < 8 and pts.dtype == np.float64:
        inside_bands_flags(np.ascontiguousarray(pts), np.ascontiguousarray(centres, dtype=float),
                           np.ascontiguousarray(band, dtype=float), out)
        return out
    flat = pts.reshape(N * K, n)
    reach = band.max(axis=0)  # (L,) the largest band of each obstacle
    tree = points_tree(pts) if tree is None else tree
    hits = tree.query_ball_point(centres, reach * (1 + 1e-9) + 1e-9)  # a superset of the pairs
    counts = np.array([len(h) for h in hits])
    if not counts.sum():
        return out
    q = np.concatenate([np.asarray(h, dtype=np.intp) for h in hits])
    ol = np.repeat(np.arange(L), counts)
    d = _norm(flat[q] - centres[ol])
    inside = d < band[q // K, ol]
    out.reshape(-1)[q[inside]] = True
    return out


def _shortest_clear(P: np.ndarray, centres: np.ndarray, band: np.ndarray, dirs: np.ndarray,
                    longest: float, rel_all: np.ndarray | None = None, dist: np.ndarray | None = None) -> np.ndarray:
    """Per direction ``dirs[d]``, the shortest shift ``m >= 0`` (m, at most ``longest``, else inf)
    that takes every point ``P`` ``(N, n)`` out of every band (``|P_i + m d - c_l| >= band[i, l]``).
    A band holds the shifts in an open interval of m (the roots of a quadratic); the answer is 0
    or the upper end of some interval, the least such that no interval holds it. Only the pairs
    nearer than ``band + longest`` (and 1e-6 m) can hold a shift up to ``longest`` (the others'
    intervals start beyond it), so only theirs are computed. ``rel_all`` ``(N, L, n)``: ``P_i - c_l``
    and ``dist`` ``(N, L)``: their lengths (``sqrt`` of the ``einsum`` of the squares) if the caller
    has them for a run of samples (computed here otherwise)."""
    if rel_all is None:
        rel_all = P[:, None, :] - centres[None]  # (N, L, n)
    if dist is None:
        dist = np.sqrt(np.einsum("nld,nld->nl", rel_all, rel_all))
    ai, ol = np.nonzero(dist < band + (longest + 1e-6))
    out = np.full(len(dirs), np.inf)
    if not len(ai):
        out[:] = 0.0
        return out
    rel = rel_all[ai, ol]  # (I, n)
    b = np.einsum("id,kd->ki", rel, dirs)  # (D, I): d . (P - c)
    c = np.einsum("id,id->i", rel, rel) - band[ai, ol] ** 2  # (I,)
    disc = b * b - c[None]
    hit = disc > 0
    root = np.sqrt(np.where(hit, disc, 0.0))
    lo = np.where(hit, -b - root, np.inf)  # (D, I): shifts inside for lo < m < hi
    hi = np.where(hit, -b + root, -np.inf)
    # per direction the candidates 0 and hi + 1e-9 of the intervals that reach the positive shifts,
    # up to ``longest`` (a shift beyond it is no answer; inf marks none), sorted
    keep = hi > 0
    cand = np.concatenate([np.zeros((len(dirs), 1)), np.where(keep, np.maximum(hi, 0.0) + 1e-9, np.inf)], axis=1)
    cand = np.sort(np.where(cand <= longest, cand, np.inf), axis=1)  # (D, C)
    # a candidate m is inside an interval iff the largest hi of the intervals with lo < m exceeds m:
    # the intervals by lo, the running largest hi, and per candidate how many lo are below it (the
    # candidates merged with the lo, a tie counting the lo as not below)
    lo_k = np.where(keep, lo, np.inf)
    by_lo = np.argsort(lo_k, axis=1, kind="stable")
    lo_s = np.take_along_axis(lo_k, by_lo, axis=1)
    hi_max = np.maximum.accumulate(np.take_along_axis(np.where(keep, hi, -np.inf), by_lo, axis=1), axis=1)
    C = cand.shape[1]
    merged = np.argsort(np.concatenate([cand, lo_s], axis=1), axis=1, kind="stable")
    pos = np.empty_like(merged)
    np.put_along_axis(pos, merged, np.arange(merged.shape[1])[None], axis=1)
    below = pos[:, :C] - np.arange(C)[None]  # (D, C): the lo below each candidate
    inside = (below > 0) & (np.take_along_axis(hi_max, np.maximum(below - 1, 0), axis=1) > cand)
    free = ~inside & np.isfinite(cand)
    first = np.argmax(free, axis=1)
    found = free[np.arange(len(dirs)), first]
    out[found] = cand[np.arange(len(dirs)), first][found]
    return out


def shift_round_obstacles(
    times: np.ndarray,
    pts: np.ndarray,
    centres: np.ndarray,
    band: np.ndarray,
    keep_out: np.ndarray,
    speed: float,
    max_shift: float | None = None,
    ramp: int = 10,
    directions: int = 48,
    smooth: float = 3.0,
    inside: np.ndarray | None = None,
    tree: cKDTree | None = None,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The formation's references translated round the obstacles.

    Args:
        times: ``(K,)`` reference times (s), increasing.
        pts: ``(N, K, n)`` every agent's reference positions (m) at ``times``.
        centres: ``(L, n)`` obstacle centres (m).
        band: ``(N, L)`` the distance (m) agent i's reference keeps from obstacle l's centre.
        keep_out: ``(N, L)`` the distance the shifted references must keep at the least (the
            agents' obstacle bounds ``r_i + r_O + eps``: checked on every segment).
        speed: the formation speed (m/s); the schedule is slowed where a shifted reference
            would move faster.
        max_shift: the longest shift tried (m); default twice the largest band.
        ramp: samples over which a shift is taken up before and let go after a run of samples
            that need it.
        directions: directions of shift tried.
        smooth: weight of the change of the shift between samples against its length (the
            shifts are chosen by dynamic programming over each run).
        inside: ``inside_bands(pts, centres, band)`` ``(N, K)`` if the caller has it (computed here otherwise).
        tree: :func:`points_tree` of ``pts`` if the caller has one (for :func:`inside_bands`).

    Returns:
        ``(times, pts)`` of the shifted references (the first and last samples unshifted),
        or ``None`` when some sample needs a shift longer than ``max_shift``, when the first or
        last sample is inside a band (a start or goal formation next to an obstacle: the caller
        keeps its own way round), or when a shifted segment comes within ``keep_out``.
    """
    times = np.asarray(times, float)
    pts = np.asarray(pts, float)
    N, K, n = pts.shape
    if len(centres) == 0 or n not in (2, 3):
        return times, pts
    per_sample = pts.transpose(1, 0, 2)  # (K, N, n)
    need = (inside_bands(pts, centres, band, tree) if inside is None else inside).any(axis=0)  # (K,)
    if not need.any():
        return times, pts
    if need[0] or need[-1]:
        return None
    dirs = _directions(n, directions)
    longest = 2.0 * float(np.max(band)) if max_shift is None else float(max_shift)
    centroid = per_sample.mean(axis=1)  # (K, n)
    # the samples whose shift is chosen: those that need one and ``ramp`` on either side (to take
    # the shift up and let it go); the first and last samples stay where they are
    grown = need.copy()
    for j in range(1, ramp + 1):
        grown[:-j] |= need[j:]
        grown[j:] |= need[:-j]
    grown[0] = grown[-1] = False
    near_any = inside_bands(pts, centres, band + longest, tree).any(axis=1)  # (N,)
    Pn_all, bn, kn = per_sample[:, near_any], band[near_any], keep_out[near_any]  # only these can meet one

    def segments_clear(a: np.ndarray, b: np.ndarray, near: np.ndarray) -> np.ndarray:
        """``a`` ``(A, N', n)``, ``b`` ``(B, N', n)``: ``(A, B)`` whether every agent's segment from
        a to b keeps its ``keep_out`` from every obstacle. Every point of agent i's segments (from
        ``P_prev + a shift`` to ``P + a shift``) is within ``|P_prev_i - P_i| + shift`` of ``P_i``
        (no shift longer than ``shift``): only the agents and obstacles of the pairs nearer than
        that plus ``keep_out`` (``near`` ``(N', L)``) are checked (the others keep clear with that
        margin)."""
        ai, ol = np.flatnonzero(near.any(axis=1)), np.flatnonzero(near.any(axis=0))
        if not len(ai):
            return np.ones((len(a), len(b)), dtype=bool)
        a, b, cen, kk_n = a[:, ai], b[:, ai], centres[ol], kn[np.ix_(ai, ol)]
        d = b[None] - a[:, None]  # (A, B, N'', n)
        dd = np.maximum(np.einsum("abkd,abkd->abk", d, d), 1e-12)
        rel = cen[None, None, None] - a[:, None, :, None]  # (A, 1, N'', L', n)
        tt = np.clip(np.einsum("abkld,abkd->abkl", np.broadcast_to(rel, (*d.shape[:3], *rel.shape[3:])), d)
                     / dd[..., None], 0.0, 1.0)
        closest = a[:, None, :, None] + tt[..., None] * d[:, :, :, None]
        return (_norm(closest - cen) >= kk_n).all(axis=(2, 3))

    V = np.zeros((K, n))
    k = 0
    zero = np.zeros((1, n))
    while k < K:  # each run of samples whose shift is chosen, from and back to no shift
        if not grown[k]:
            k += 1
            continue
        a = k
        while grown[k]:
            k += 1
        # the run's samples a - 1 .. k: each agent's offsets from each obstacle and their lengths
        # (the same numbers, per sample, as computed one sample at a time)
        if COMPILED and n == 2:  # the run compiled (see _shift_kernel.run_shifts): the same numbers
            back_mask = np.zeros((k - a, len(dirs)), dtype=bool)
            for kk in range(a, k):
                travel = centroid[min(kk + 1, K - 1)] - centroid[max(kk - 1, 0)]
                if np.linalg.norm(travel) > 1e-9:
                    back_mask[kk - a] = dirs @ travel < -1e-9
            V_run = np.zeros((k - a + 1, n))
            if not run_shifts(np.ascontiguousarray(Pn_all[a - 1:k + 1]), np.ascontiguousarray(centres, dtype=float),
                              np.ascontiguousarray(bn), np.ascontiguousarray(kn, dtype=float), dirs, longest,
                              back_mask, np.ascontiguousarray(need[a:k]), int(ramp), float(smooth), V_run):
                return None
            V[a:k + 1] = V_run
            continue
        rel_run = Pn_all[a - 1:k + 1, :, None, :] - centres  # (k - a + 2, N', L, n)
        dist_run = _norm(rel_run)  # (k - a + 2, N', L): |P_i - c_l| for the segment and band checks
        step_run = _norm(Pn_all[a:k + 1] - Pn_all[a - 1:k])  # (k - a + 1, N'): |P_i - P_prev_i|
        ein_run = np.sqrt(np.einsum("knld,knld->knl", rel_run[1:-1], rel_run[1:-1]))  # for _shortest_clear
        # per sample and direction the shortest clear shift, sideways or ahead, never back along the
        # formation's way (a shift back that grows while the formation goes on holds it behind the
        # obstacle, then jumps to one side)
        mags = np.empty((k - a, len(dirs)))
        for kk in range(a, k):
            mags[kk - a] = _shortest_clear(Pn_all[kk], centres, bn, dirs, longest, rel_run[kk - a + 1], ein_run[kk - a])
            travel = centroid[min(kk + 1, K - 1)] - centroid[max(kk - 1, 0)]
            if np.linalg.norm(travel) > 1e-9:
                mags[kk - a, dirs @ travel < -1e-9] = np.inf
        needed = np.flatnonzero(need[a:k])
        options, back = [], []
        prev_opt, prev_cost, prev_len = zero, np.zeros(1), np.zeros(1)
        for kk in range(a, k + 1):
            P = Pn_all[kk]  # (N', n)
            dist = dist_run[kk - a + 1]  # (N', L)
            if kk == k:  # the sample after the run: no shift
                opt = zero
            else:
                m = mags[kk - a].copy()
                if not need[kk]:  # a sample of the ramp: toward the nearest sample's shift that needs one
                    near = needed[int(np.argmin(np.abs(needed - (kk - a))))]
                    w = max(0.0, 1.0 - abs(near - (kk - a)) / (ramp + 1))
                    m = np.maximum(m, w * mags[near])
                has = np.isfinite(m) & (m > 0)
                opt = dirs[has] * m[has, None]
                if not need[kk] and not (dist < bn).any():
                    opt = np.vstack([zero, opt])  # a sample of the ramp may stay where it is
                if not len(opt):
                    return None
            opt_len = _norm(opt)  # (O,)
            jump = _norm(opt[:, None] - prev_opt[None])  # (O, O_prev)
            shift = max(float(np.max(opt_len)), float(np.max(prev_len)))
            reach = step_run[kk - a] + shift + 1e-6  # (N',) m
            clear = segments_clear(P[None] - P + Pn_all[kk - 1] + prev_opt[:, None], P[None] + opt[:, None],
                                   dist < kn + reach[:, None]).T
            total = np.where(clear, prev_cost[None] + smooth * jump, np.inf)
            back.append(np.argmin(total, axis=1))
            prev_cost = opt_len + total.min(axis=1)
            prev_opt, prev_len = opt, opt_len
            options.append(opt)
        if not np.isfinite(prev_cost[0]):
            return None
        # the cheapest sequence of shifts (dynamic programming), from the unshifted sample after the run
        j = 0
        for kk in range(k, a - 1, -1):
            V[kk] = options[kk - a][j]
            j = int(back[kk - a][j])
    # no reference faster than the formation speed
    # (K-1,): the root of the largest square (the root is monotone: the largest root, bit for bit)
    if COMPILED and pts.dtype == np.float64:  # one compiled pass: the same numbers
        shifted = np.empty_like(pts, order="C")
        moved_sq = np.empty(K - 1)
        shifted_and_moved(np.ascontiguousarray(pts), V, shifted, moved_sq)
        moved = np.sqrt(moved_sq)
    else:
        shifted = pts + V[None]  # (N, K, n)
        moved = np.sqrt(np.max(_sq_norm(np.diff(shifted, axis=1)), axis=0))
    new_times = times[0] + np.concatenate([[0.0], np.cumsum(np.maximum(np.diff(times), moved / speed))])
    return new_times, shifted
