"""The formation's shift round obstacles (``formation_shift``) computed with fewer, batched array
operations gives the same numbers to the last bit as the code it replaced (kept below as the
reference, unchanged but for its names), on the calls a DNMPC build makes and on constructed ones."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import record_calls
from scipy.spatial import cKDTree

import dnmpc_gym.controllers.formation_shift as fs
import dnmpc_gym.controllers.guidance as guidance_module
from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers.dnmpc import DNMPC
from dnmpc_gym.controllers.formation_shift import _directions, points_tree, shift_round_obstacles

# ---- the reference: formation_shift as it was before the batched version ----


def _ref_inside(pts: np.ndarray, centres: np.ndarray, band: np.ndarray) -> np.ndarray:
    """``pts`` ``(..., N, n)``: True where agent i's point is inside some obstacle's band ``band[i]`` ``(N, L)``."""
    d = np.linalg.norm(pts[..., None, :] - centres, axis=-1)  # (..., N, L)
    return (d < band).any(axis=-1)


def _ref_inside_bands(pts: np.ndarray, centres: np.ndarray, band: np.ndarray, tree: cKDTree | None = None) -> np.ndarray:
    """``pts`` ``(N, K, n)``: ``(N, K)`` True where agent i's point k is inside some obstacle's band
    ``band[i]`` ``(N, L)`` (``|p - c_l| < band[i, l]``), the numbers of :func:`_inside` on
    ``pts.transpose(1, 0, 2)``, transposed: a k-d tree of the points gives each obstacle the points
    within its largest band (memory and time ``O(N K + pairs)``, not ``O(N K L)``), and those
    pairs get the same norm and comparison. ``tree``: :func:`points_tree` of ``pts`` if the
    caller has one (made here otherwise)."""
    N, K, n = pts.shape
    out = np.zeros((N, K), dtype=bool)
    L = len(centres)
    if L == 0 or N * K == 0:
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
    d = np.linalg.norm(flat[q] - centres[ol], axis=-1)
    inside = d < band[q // K, ol]
    out.reshape(-1)[q[inside]] = True
    return out


def _ref_shortest_clear(P: np.ndarray, centres: np.ndarray, band: np.ndarray, dirs: np.ndarray,
                    longest: float) -> np.ndarray:
    """Per direction ``dirs[d]``, the shortest shift ``m >= 0`` (m, at most ``longest``, else inf)
    that takes every point ``P`` ``(N, n)`` out of every band (``|P_i + m d - c_l| >= band[i, l]``).
    A band holds the shifts in an open interval of m (the roots of a quadratic); the answer is 0
    or the upper end of some interval, the least such that no interval holds it. Only the pairs
    nearer than ``band + longest`` (and 1e-6 m) can hold a shift up to ``longest`` (the others'
    intervals start beyond it), so only theirs are computed."""
    rel_all = P[:, None, :] - centres[None]  # (N, L, n)
    ai, ol = np.nonzero(np.sqrt(np.einsum("nld,nld->nl", rel_all, rel_all)) < band + (longest + 1e-6))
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


def _ref_shift_round_obstacles(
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
    tree = points_tree(pts) if tree is None else tree
    need = (_ref_inside_bands(pts, centres, band, tree) if inside is None else inside).any(axis=0)  # (K,)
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
    near_any = _ref_inside_bands(pts, centres, band + longest, tree).any(axis=1)  # (N,)
    Pn_all, bn, kn = per_sample[:, near_any], band[near_any], keep_out[near_any]  # only these can meet one

    def segments_clear(a: np.ndarray, b: np.ndarray, P: np.ndarray, P_prev: np.ndarray, shift: float) -> np.ndarray:
        """``a`` ``(A, N', n)``, ``b`` ``(B, N', n)``: ``(A, B)`` whether every agent's segment from
        a to b keeps its ``keep_out`` from every obstacle. Every point of agent i's segments is
        within ``|P_prev_i - P_i| + shift`` of ``P_i`` (``a = P_prev + a shift``, ``b = P + a
        shift``, no shift longer than ``shift``): only the agents and obstacles of the pairs
        nearer than that plus ``keep_out`` are checked (the others keep clear with that margin)."""
        reach = np.linalg.norm(P - P_prev, axis=-1) + shift + 1e-6  # (N',) m
        near = np.linalg.norm(P[:, None] - centres[None], axis=-1) < kn + reach[:, None]  # (N', L)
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
        return (np.linalg.norm(closest - cen, axis=-1) >= kk_n).all(axis=(2, 3))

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
        # per sample and direction the shortest clear shift, sideways or ahead, never back along the
        # formation's way (a shift back that grows while the formation goes on holds it behind the
        # obstacle, then jumps to one side)
        mags = np.empty((k - a, len(dirs)))
        for kk in range(a, k):
            mags[kk - a] = _ref_shortest_clear(Pn_all[kk], centres, bn, dirs, longest)
            travel = centroid[min(kk + 1, K - 1)] - centroid[max(kk - 1, 0)]
            if np.linalg.norm(travel) > 1e-9:
                mags[kk - a, dirs @ travel < -1e-9] = np.inf
        needed = np.flatnonzero(need[a:k])
        options, back = [], []
        prev_opt, prev_cost = zero, np.zeros(1)
        for kk in range(a, k + 1):
            P = Pn_all[kk]  # (N', n)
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
                if not need[kk] and not _ref_inside(P[None], centres, bn).any():
                    opt = np.vstack([zero, opt])  # a sample of the ramp may stay where it is
                if not len(opt):
                    return None
            jump = np.linalg.norm(opt[:, None] - prev_opt[None], axis=-1)  # (O, O_prev)
            shift = max(float(np.max(np.linalg.norm(opt, axis=1))), float(np.max(np.linalg.norm(prev_opt, axis=1))))
            reach = segments_clear(P[None] - Pn_all[kk] + Pn_all[kk - 1] + prev_opt[:, None], P[None] + opt[:, None],
                                   P, Pn_all[kk - 1], shift).T
            total = np.where(reach, prev_cost[None] + smooth * jump, np.inf)
            back.append(np.argmin(total, axis=1))
            prev_cost = np.linalg.norm(opt, axis=1) + total.min(axis=1)
            prev_opt = opt
            options.append(opt)
        if not np.isfinite(prev_cost[0]):
            return None
        # the cheapest sequence of shifts (dynamic programming), from the unshifted sample after the run
        j = 0
        for kk in range(k, a - 1, -1):
            V[kk] = options[kk - a][j]
            j = int(back[kk - a][j])
    shifted = pts + V[None]  # (N, K, n)
    # no reference faster than the formation speed
    moved = np.max(np.linalg.norm(np.diff(shifted, axis=1), axis=2), axis=0)  # (K-1,)
    new_times = times[0] + np.concatenate([[0.0], np.cumsum(np.maximum(np.diff(times), moved / speed))])
    return new_times, shifted


# ---- the comparisons ----


def _same(ref, new) -> bool:
    if ref is None or new is None:
        return ref is None and new is None
    return len(ref) == len(new) and all(np.array_equal(r, x) for r, x in zip(ref, new, strict=True))


def _calls(make, monkeypatch) -> list:
    """The ``shift_round_obstacles`` calls of the guidance's build of ``make()`` (inputs copied)."""
    return record_calls(guidance_module, "shift_round_obstacles", lambda: DNMPC(make()), monkeypatch)


def _check(args, kwargs) -> bool:
    """Whether the new and the reference give the same answer (returned: whether it shifted)."""
    ref = _ref_shift_round_obstacles(*args, **kwargs)
    new = shift_round_obstacles(*args, **kwargs)
    assert _same(ref, new), "the batched shift differs from the reference"
    if kwargs.get("inside") is not None:  # and with the tree passed, as the guidance does
        tree = points_tree(args[1])
        assert _same(ref, shift_round_obstacles(*args, **kwargs, tree=tree))
    return ref is not None and not np.array_equal(ref[1], args[1])


@pytest.mark.parametrize("make, shifts", [(lambda: swarms.obstacle_field(100, seed=0), True),
                                          (lambda: swarms.obstacle_field(100, seed=2), True),
                                          (lambda: scenarios.random(50, 3, seed=1), False),  # None: kept by each agent
                                          (lambda: scenarios.random(100, 3, seed=0), False)])
def test_the_builds_calls_give_the_references_numbers(make, shifts, monkeypatch):
    calls = _calls(make, monkeypatch)
    assert calls, "the build made no shift round obstacles (the case tests nothing)"
    rng = np.random.default_rng(0)
    shifted = 0
    for args, kwargs in calls:
        shifted += _check(args, kwargs)
        # constructed neighbours of the call: obstacles moved, bands scaled, 3-D lifted
        times, pts, centres, band, keep_out, speed = args
        for _ in range(3):
            scale = rng.uniform(0.8, 1.3)
            shifted += _check([times, pts, centres + rng.normal(0, 0.5, centres.shape), band * scale,
                               keep_out * scale, speed], {})
    assert shifted or not shifts, "no case was shifted (the comparison checks only the early returns)"


def test_constructed_3d_and_edge_cases_give_the_references_numbers():
    rng = np.random.default_rng(3)
    x = np.arange(-5.0, 5.0 + 1e-9, 0.1)
    times = x + 5.0
    shifted = 0
    for n in (2, 3):
        for _ in range(12):
            N = int(rng.integers(1, 7))
            offs = rng.normal(0, 0.8, (N, n))
            pts = np.zeros((N, len(x), n))
            pts[..., 0] = x
            pts += offs[:, None]
            L = int(rng.integers(1, 5))
            centres = rng.normal(0, 1.0, (L, n))
            centres[:, 0] = rng.uniform(-2, 2, L)
            band = rng.uniform(0.3, 1.2, (N, L))
            shifted += _check([times, pts, centres, band, 0.8 * band, 1.0], {"ramp": int(rng.integers(1, 12))})
    assert shifted


def test_the_norm_is_numpys_norm_bit_for_bit():
    rng = np.random.default_rng(4)
    for n in (1, 2, 3, 4, 7, 8, 9, 12):
        x = rng.normal(size=(40, 9, n)) * 10.0 ** rng.uniform(-150, 150, size=(40, 9, 1))
        x[rng.random(x.shape) < 0.1] = -0.0
        x[rng.random(x.shape) < 0.02] = 5e-324
        np.testing.assert_array_equal(fs._norm(x), np.linalg.norm(x, axis=-1))
        np.testing.assert_array_equal(fs._norm(x[:, 2]), np.linalg.norm(x[:, 2], axis=-1))


def test_a_broken_shift_is_caught(monkeypatch):
    """The comparison can fail: a shift one ulp off at one sample is told apart."""
    args, kwargs = _calls(lambda: swarms.obstacle_field(100, seed=0), monkeypatch)[0]
    # (in the plane the norms are compiled: see tests/test_swarm7_shift_kernel.py for the norm's
    # breakage) the compiled run (formation_shift's run_shifts): one shift 1e-12 m off (an ulp of
    # the shift is lost in the reference's position)
    real_run = fs.run_shifts

    def nudged(*a):
        ok = real_run(*a)
        a[-1][len(a[-1]) // 2] += 1e-12
        return ok

    monkeypatch.setattr(fs, "run_shifts", nudged)
    with pytest.raises(AssertionError):
        _check(args, kwargs)


assert cKDTree and _directions  # the reference's names


def _ref_segment_clear(a, b, centres, radii):
    """``guidance._segment_clear`` before the per-coordinate version: the distances it compares."""
    d = b - a
    dd = np.maximum(np.einsum("kn,kn->k", d, d), 1e-12)
    rel = centres[None, :, :] - a[:, None, :]
    t = np.clip(np.einsum("kln,kn->kl", rel, d) / dd[:, None], 0.0, 1.0)
    closest = a[:, None, :] + t[..., None] * d[:, None, :]
    return np.linalg.norm(closest - centres[None], axis=-1)  # (K, L)


@pytest.mark.parametrize("n", [1, 2, 3, 4])
def test_segment_clear_compares_the_references_distances(n):
    """Per segment, obstacle radii at the reference distance and one ulp below it: the new
    ``_segment_clear`` says blocked / clear exactly where the reference's distances do, which holds
    only if its distances are the reference's to the last bit."""
    rng = np.random.default_rng(n)
    for _ in range(60):
        K, L = int(rng.integers(1, 20)), int(rng.integers(1, 12))
        scale = 10.0 ** rng.uniform(-3, 3)
        a = rng.normal(size=(K, n)) * scale
        b = a + rng.normal(size=(K, n)) * scale * rng.choice([0.0, 1e-7, 1.0])
        a[rng.random(a.shape) < 0.1] = -0.0
        centres = rng.normal(size=(L, n)) * scale
        dist = _ref_segment_clear(a, b, centres, np.zeros(L))
        for k in range(K):
            ob = int(rng.integers(L))
            on = np.zeros(L)
            on[ob] = dist[k, ob]  # touching obstacle ob: not clear
            below = np.zeros(L)
            below[ob] = np.nextafter(dist[k, ob], -np.inf)  # one ulp smaller: clear
            assert not guidance_module._segment_clear(a[k:k + 1], b[k:k + 1], centres, on)[0]
            assert guidance_module._segment_clear(a[k:k + 1], b[k:k + 1], centres, below)[0] == (np.delete(dist[k], ob) > 0).all()
