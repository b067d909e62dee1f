"""The obstacle-free roadmap of the guidance: segment and point clearance against the obstacle balls, the
roadmap's search and :func:`shortest_path` (moved out of :mod:`dnmpc_gym.controllers.guidance`, which
re-exports every name)."""

from __future__ import annotations

import numpy as np

from dnmpc_gym.controllers._roadmap_kernel import roadmap_search_2d
from dnmpc_gym.controllers.formation_shift import _norm as _vector_norm

__all__ = ["shortest_path"]

#: the planar search compiled (:func:`~dnmpc_gym.controllers._roadmap_kernel.roadmap_search_2d`, the
#: same distances and predecessors); False: the numpy code (the tests' reference, and the code in 3-D)
COMPILED = True


def _segment_clear(a: np.ndarray, b: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """For segments a[k]->b[k] (K, n): True where every obstacle ball is avoided."""
    if len(radii) == 0:
        return np.ones(len(a), dtype=bool)
    d = b - a  # (K, n)
    dd = np.maximum(np.einsum("kn,kn->k", d, d), 1e-12)
    n = d.shape[1]
    if n > 2:  # numpy's einsum adds three or more products in its own order: its numbers
        rel = centres[None, :, :] - a[:, None, :]  # (K, L, n)
        t = np.clip(np.einsum("kln,kn->kl", rel, d) / dd[:, None], 0.0, 1.0)
        closest = a[:, None, :] + t[..., None] * d[:, None, :]
        dist = _vector_norm(closest - centres[None])  # np.linalg.norm(., axis=-1): the same operations
        return np.all(dist > radii[None, :], axis=1)
    # in the plane, per coordinate (K, L) arrays: the two products added as the einsum and the norm
    # add them (the same numbers, no (K, L, n) temporaries)
    dot = (centres[None, :, 0] - a[:, :1]) * d[:, :1]
    for j in range(1, n):
        dot += (centres[None, :, j] - a[:, j : j + 1]) * d[:, j : j + 1]
    t = np.clip(dot / dd[:, None], 0.0, 1.0)  # (K, L)
    sq = None
    for j in range(n):
        e = a[:, j : j + 1] + t * d[:, j : j + 1] - centres[None, :, j]
        sq = e * e if sq is None else sq + e * e
    return np.all(np.sqrt(sq) > radii[None, :], axis=1)


def _sphere_points(n_dim: int, count: int, rng: np.random.Generator) -> np.ndarray:
    if n_dim == 2:
        ang = np.linspace(0, 2 * np.pi, count, endpoint=False)
        return np.stack([np.cos(ang), np.sin(ang)], axis=1)
    if n_dim == 3:
        k = np.arange(count) + 0.5
        phi = np.arccos(1 - 2 * k / count)
        theta = np.pi * (1 + 5**0.5) * k
        return np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
    g = rng.standard_normal((count, n_dim))
    return g / np.linalg.norm(g, axis=1, keepdims=True)


#: upper bound on the elements of one temporary array (segments x obstacles) in the roadmap search
_CHUNK = 1 << 16


def _points_clear(pts: np.ndarray, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """``(K,)`` True where a point is outside every ball (in chunks: memory ``O(K + L)``)."""
    out = np.ones(len(pts), dtype=bool)
    if len(radii) == 0:
        return out
    step = max(1, _CHUNK // len(radii))
    for k in range(0, len(pts), step):
        d = _vector_norm(pts[k : k + step, None] - centres[None])
        out[k : k + step] = ~(d < radii[None]).any(axis=1)
    return out


def _roadmap_search(
    pts: np.ndarray, centres: np.ndarray, radii: np.ndarray, source: int, target: int,
    a_star: bool = False, bound: float = np.inf,
) -> tuple[np.ndarray, np.ndarray]:
    """Shortest paths from ``source`` on the visibility graph of ``pts`` (an edge where the
    straight segment avoids every ball), with edges checked lazily: only those that would
    improve a tentative distance, against the obstacles nearest the popped node first,
    dropping segments as soon as one blocks them. Memory ``O(n + L)`` plus bounded chunks
    (the dense graph was ``O(n^2 L)``: 537 GiB at 500 obstacles). Stops when ``target`` is
    settled and skips every edge after which even the straight line to the target exceeds
    ``bound`` or the target's tentative distance (it cannot lie on a shortest path).

    ``a_star`` pops by distance plus the straight line to the target (fewer pops, the same
    length); without it the pops are Dijkstra's, in the order of a dense Dijkstra on the
    same graph, with the same edge lengths, so the path is the dense search's.
    """
    n = len(pts)
    dist = np.full(n, np.inf)
    pred = np.full(n, -1)
    if COMPILED and pts.ndim == 2 and pts.shape[1] == 2 and pts.dtype == np.float64 and n:
        roadmap_search_2d(np.ascontiguousarray(pts), np.ascontiguousarray(centres, dtype=float).reshape(-1, 2),
                          np.ascontiguousarray(radii, dtype=float), int(source), int(target), bool(a_star),
                          float(bound), dist, pred)
        return dist, pred
    done = np.zeros(n, dtype=bool)
    dist[source] = 0.0
    to_target = _vector_norm(pts - pts[target])  # straight-line lower bound to the target
    key_offset = to_target if a_star else np.zeros(n)
    for _ in range(n):
        u = int(np.argmin(np.where(done, np.inf, dist + key_offset)))
        if not np.isfinite(dist[u]):
            break
        done[u] = True
        if u == target:
            break
        cand = np.flatnonzero(~done)
        lo, hi = np.minimum(cand, u), np.maximum(cand, u)
        length = _vector_norm(pts[lo] - pts[hi])  # as the dense graph: from the lower index
        better = dist[u] + length < dist[cand]
        limit = min(bound, dist[target])
        if np.isfinite(limit):  # no path through v can beat it
            better &= dist[u] + length + to_target[cand] <= limit * (1 + 1e-12)
        cand, lo, hi, length = cand[better], lo[better], hi[better], length[better]
        if len(cand) and len(radii):
            gap = _vector_norm(centres - pts[u]) - radii  # obstacles nearest u block most
            order = np.argsort(gap)
            order = order[gap[order] < length.max() + 1e-9]  # farther than every segment is long: cannot block
            clear = np.ones(len(cand), dtype=bool)
            step = max(1, _CHUNK // max(len(cand), 1))
            for k in range(0, len(order), step):
                alive = np.flatnonzero(clear)
                if not len(alive):
                    break
                block = order[k : k + step]
                clear[alive] = _segment_clear(pts[lo[alive]], pts[hi[alive]], centres[block], radii[block])
            cand, length = cand[clear], length[clear]
        dist[cand] = dist[u] + length
        pred[cand] = u
    return dist, pred


def shortest_path(
    start: np.ndarray,
    goal: np.ndarray,
    obstacle_centres: np.ndarray,
    obstacle_radii: np.ndarray,
    workspace_centre: np.ndarray,
    workspace_radius: float,
    clearance: float,
    samples_per_obstacle: int = 24,
    rng: np.random.Generator | None = None,
) -> np.ndarray:
    """Waypoints ``(K, n)`` of a short collision-free polyline from ``start`` to ``goal``.

    ``obstacle_radii`` are the already inflated radii (``r_i + r_O``, the
    agent's obstacle bounds) and ``workspace_radius`` the already deflated one
    (``r_D - r_i``); the path keeps ``clearance / 2`` more from obstacles than
    the roadmap points' ``clearance``. Falls back to the straight segment when
    no roadmap path exists. Memory grows linearly with the number of obstacles
    (about 24 roadmap points each; see :func:`_roadmap_search`).
    """
    rng = rng or np.random.default_rng(0)
    start = np.asarray(start, float)
    goal = np.asarray(goal, float)
    n_dim = start.size
    centres = np.asarray(obstacle_centres, float).reshape(-1, n_dim)
    radii = np.asarray(obstacle_radii, float)
    if _segment_clear(start[None], goal[None], centres, radii + clearance / 2)[0]:
        return np.stack([start, goal])
    dirs = _sphere_points(n_dim, samples_per_obstacle, rng)
    # every obstacle's ring at once: per point c + dirs * (r + clearance) / cos(pi / samples)
    rings = centres[:, None, :] + dirs[None] * (radii + clearance)[:, None, None] / np.cos(np.pi / samples_per_obstacle)
    pts = np.concatenate([start[None], goal[None], rings.reshape(-1, n_dim)])
    inside_ws = np.linalg.norm(pts - workspace_centre, axis=1) < workspace_radius - clearance / 2
    ok = inside_ws & _points_clear(pts, centres, radii + clearance / 2)
    ok[:2] = True
    pts = pts[ok]
    # Segments must stay inside the workspace ball: it is convex, so the endpoints suffice.
    inflated = radii + clearance / 2
    # A* finds the shortest length fast; Dijkstra within that length then picks the path the
    # dense search would (the same among equally short ones).
    length = _roadmap_search(pts, centres, inflated, 0, 1, a_star=True)[0][1]
    if not np.isfinite(length):
        return np.stack([start, goal])
    dist, pred = _roadmap_search(pts, centres, inflated, 0, 1, bound=length)
    path = [1]
    while path[-1] != 0:
        path.append(pred[path[-1]])
    return pts[path[::-1]]
