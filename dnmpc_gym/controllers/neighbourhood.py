"""Who each agent sees at a sampling time, in O(neighbours) per agent (a k-d tree).

The DNMPC's information pattern (paper Assumption 4) is local: agent i's FHOCP
holds rows for the agents in its sensing range ``R_i(t_k) = {j : ||x_i - x_j||
< d_i}`` and its fixed neighbours ``N_i``; every other agent is *unseen* (the
unseen-agent guard of :mod:`dnmpc_gym.controllers.dnmpc` then bounds the
displacement). :class:`Neighbourhood` answers both questions for one
configuration with one :class:`scipy.spatial.cKDTree` built per sampling time
(O(N log N)) and one ball query per agent (O(log N + neighbours)), instead of
the N distances per agent of an all-pairs pass.

scipy is a core dependency of dnmpc-gym (it is a dependency of nearly every
scientific Python stack, and the k-d tree is the one the field uses).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["Neighbourhood", "neighbour_lists"]


def neighbour_lists(neighbour_mask: np.ndarray) -> list[np.ndarray]:
    """``N_i`` as index arrays from the ``(N, N)`` boolean neighbour mask (row i: N_i)."""
    return [np.flatnonzero(row) for row in np.asarray(neighbour_mask, dtype=bool)]


class Neighbourhood:
    """The agents each agent sees at one configuration.

    Args:
        positions: ``(N, n)`` positions, metres.
        sensing_ranges: ``(N,)`` d_i, metres.
        neighbours: per agent, the indices of N_i (see :func:`neighbour_lists`).

    ``seen(i)`` is ``R_i U N_i`` without i, sorted neighbours first, then by
    distance (ties by index): the order in which the FHOCP's slots are filled.
    ``n_unseen(i)`` is the number of other agents not in ``seen(i)``.
    """

    def __init__(self, positions: np.ndarray, sensing_ranges: np.ndarray, neighbours: list[np.ndarray]) -> None:
        self.positions = p = np.asarray(positions, dtype=float)
        self.sensing_ranges = d = np.asarray(sensing_ranges, dtype=float)
        self.neighbours = neighbours
        self.n_agents = len(p)
        self._tree = cKDTree(p)
        # ball queries are closed (<= r); R_i is open (< d_i): filtered in seen()
        self._balls = self._tree.query_ball_point(p, r=d, return_sorted=False)
        self._seen: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}

    def seen(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(indices, distances (m), is_neighbour)`` of the agents agent i sees, in slot order."""
        hit = self._seen.get(i)
        if hit is not None:
            return hit
        p = self.positions
        ball = np.asarray(self._balls[i], dtype=np.intp)
        dist = np.sqrt(np.sum((p[ball] - p[i]) ** 2, axis=1))
        in_range = ball[(dist < self.sensing_ranges[i]) & (ball != i)]
        cand = np.union1d(in_range, self.neighbours[i])  # sorted, unique
        dist = np.sqrt(np.sum((p[cand] - p[i]) ** 2, axis=1))
        neigh = np.isin(cand, self.neighbours[i])
        order = np.lexsort((cand, dist, ~neigh))  # neighbours first, then nearest, then index
        out = (cand[order], dist[order], neigh[order])
        self._seen[i] = out
        return out

    def n_unseen(self, i: int) -> int:
        """How many other agents agent i does not see."""
        return self.n_agents - 1 - len(self.seen(i)[0])

    def seen_by(self, i: int) -> np.ndarray:
        """The agents that see agent i (i in their range, or i one of their neighbours), increasing."""
        hit = self.__dict__.setdefault("_seen_by", {}).get(i)
        if hit is not None:
            return hit
        if "_reverse" not in self.__dict__:
            rev: list[list[int]] = [[] for _ in range(self.n_agents)]
            for j, nbrs in enumerate(self.neighbours):
                for k in np.asarray(nbrs).tolist():
                    rev[k].append(j)
            self._reverse = [np.array(r, dtype=np.intp) for r in rev]
            self._d_max = float(self.sensing_ranges.max()) if self.n_agents else 0.0
        p = self.positions
        ball = np.asarray(self._tree.query_ball_point(p[i], r=self._d_max), dtype=np.intp)
        dist = np.sqrt(np.sum((p[ball] - p[i]) ** 2, axis=1))
        see = ball[(dist < self.sensing_ranges[ball]) & (ball != i)]
        out = self._seen_by[i] = np.union1d(see, self._reverse[i])
        return out

    def n_unseen_by(self, i: int) -> int:
        """How many other agents do not see agent i."""
        return self.n_agents - 1 - len(self.seen_by(i))

    def pairs_within(self, r: float) -> np.ndarray:
        """``(E, 2)`` index pairs ``i < j`` closer than or at ``r`` metres."""
        return self._tree.query_pairs(r, output_type="ndarray")


def packing_bound(radii: np.ndarray, sensing_ranges: np.ndarray, dim: int) -> np.ndarray:
    """Per agent i, the most other agents that can be within its sensing range at once.

    The agents are disjoint balls (the specs keep ``||x_i - x_j|| > r_i + r_j``), so
    the others' balls, of radius at least ``r`` (the smallest other radius), lie in
    ``B(x_i, d_i + r)`` and outside agent i's own ball: at most
    ``((d_i + r)^n - r_i^n) / r^n`` of them (a volume bound), and at most N - 1.
    """
    radii = np.asarray(radii, dtype=float)
    d = np.asarray(sensing_ranges, dtype=float)
    n_agents = len(radii)
    order = np.sort(radii)
    # smallest radius among the others: the overall smallest unless i is it (then the second)
    r_other = np.where(radii == order[0], order[min(1, n_agents - 1)], order[0])
    bound = np.floor(((d + r_other) ** dim - radii**dim) / r_other**dim).astype(int)
    return np.minimum(bound, n_agents - 1)
