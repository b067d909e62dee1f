"""The guidance roadmap's search in the plane, compiled (numba).

:func:`roadmap_search_2d` is :func:`~dnmpc_gym.controllers.roadmap._roadmap_search` for planar
points as one compiled loop: the same pops (the first least key, as ``np.argmin``), the same edge
lengths (the two squares added, the root, from the lower index), the same pruning of edges that
cannot improve or cannot beat the bound, each surviving edge checked against the same obstacles (those
whose gap from the popped point is below the longest surviving edge plus 1e-9) with the planar
``_segment_clear``'s operations; so the same distances and predecessors to the last bit.
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym._jit import njit_cached

__all__ = ["roadmap_search_2d"]


@njit_cached
def roadmap_search_2d(pts, centres, radii, source, target, a_star, bound, dist, pred):  # pragma: no cover - compiled
    """Fill ``dist`` (inf) and ``pred`` (-1), both ``(n,)``, as ``_roadmap_search`` returns them."""
    n = pts.shape[0]
    L = centres.shape[0]
    done = np.zeros(n, dtype=np.bool_)
    dist[source] = 0.0
    to_target = np.empty(n)
    for v in range(n):
        e0 = pts[v, 0] - pts[target, 0]
        e1 = pts[v, 1] - pts[target, 1]
        to_target[v] = np.sqrt(e0 * e0 + e1 * e1)
    cand = np.empty(n, dtype=np.intp)
    length = np.empty(n)
    gap = np.empty(L)
    near = np.empty(L, dtype=np.intp)
    for _ in range(n):
        u = -1
        best = np.inf
        for v in range(n):
            if done[v]:
                continue
            key = dist[v] + to_target[v] if a_star else dist[v] + 0.0
            if u < 0 or key < best:
                u = v
                best = key
        if u < 0 or not np.isfinite(dist[u]):
            break
        done[u] = True
        if u == target:
            break
        limit = min(bound, dist[target])
        finite = np.isfinite(limit)
        count = 0
        longest = -np.inf
        for v in range(n):
            if done[v]:
                continue
            lo = min(v, u)
            hi = max(v, u)
            e0 = pts[lo, 0] - pts[hi, 0]
            e1 = pts[lo, 1] - pts[hi, 1]
            ln = np.sqrt(e0 * e0 + e1 * e1)
            if not dist[u] + ln < dist[v]:
                continue
            if finite and not dist[u] + ln + to_target[v] <= limit * (1 + 1e-12):
                continue
            cand[count] = v
            length[count] = ln
            count += 1
            if ln > longest:
                longest = ln
        if count == 0:
            continue
        m = 0
        if L > 0:
            for ob in range(L):
                e0 = centres[ob, 0] - pts[u, 0]
                e1 = centres[ob, 1] - pts[u, 1]
                gap[ob] = np.sqrt(e0 * e0 + e1 * e1) - radii[ob]
                if gap[ob] < longest + 1e-9:
                    near[m] = ob
                    m += 1
        for q in range(count):
            v = cand[q]
            lo = min(v, u)
            hi = max(v, u)
            a0 = pts[lo, 0]
            a1 = pts[lo, 1]
            d0 = pts[hi, 0] - a0
            d1 = pts[hi, 1] - a1
            dd = max(d0 * d0 + d1 * d1, 1e-12)
            clear = True
            for j in range(m):
                ob = near[j]
                dot = (centres[ob, 0] - a0) * d0 + (centres[ob, 1] - a1) * d1
                t = dot / dd
                if t < 0.0:
                    t = 0.0
                elif t > 1.0:
                    t = 1.0
                g0 = a0 + t * d0 - centres[ob, 0]
                g1 = a1 + t * d1 - centres[ob, 1]
                if not np.sqrt(g0 * g0 + g1 * g1) > radii[ob]:
                    clear = False
                    break
            if clear:
                dist[v] = dist[u] + length[q]
                pred[v] = u
