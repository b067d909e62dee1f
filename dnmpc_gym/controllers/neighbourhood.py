"""Who each agent sees at a sampling time, in O(neighbours) per agent (a k-d tree).

The DNMPC's information pattern (paper Assumption 4) is local: agent i's FHOCP
holds rows for the agents in its sensing range ``R_i(t_k) = {j : ||x_i - x_j||
< d_i}`` and its fixed neighbours ``N_i``; every other agent is *unseen* (the
unseen-agent guard of :mod:`dnmpc_gym.controllers.dnmpc` then bounds the
displacement). :class:`Neighbourhood` answers both questions for one
configuration with one :class:`scipy.spatial.cKDTree` built per sampling time
(O(N log N)) and one ball query per agent (O(log N + neighbours)), instead of
the N distances per agent of an all-pairs pass.

The same locality holds for obstacles: over a horizon of ``T`` seconds an agent's
nominal position moves at most ``v T`` (``v`` its speed bound under the input bound), so
an obstacle farther than that plus the row's bound cannot bind.
:class:`ReachableObstacles` picks the obstacles whose rows may bind from an agent's
position, and :meth:`ReachableObstacles.bound` the most that can at any position (the
FHOCP's obstacle slot count, from the obstacles' density).

scipy is a core dependency of dnmpc-gym (it is a dependency of nearly every
scientific Python stack, and the k-d tree is the one the field uses).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.controllers.memo import BoundedMemo
from dnmpc_gym.dynamics import SingleIntegrator, Unicycle

__all__ = ["Neighbourhood", "neighbour_lists", "packing_bound", "ReachableObstacles", "position_speed_bound",
           "INPUT_ROW_SLACK"]

#: m^2/s^2: the slack on the input row ``u~^2 - |u|^2 >= 0`` a plan may have and still be taken
#: as inside the input ball by :func:`position_speed_bound` (the FHOCP accepts its iterates at
#: 1e-6, every check of a plan's rows at 1e-6 or less).
INPUT_ROW_SLACK = 1e-4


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


def position_speed_bound(dynamics, input_bound: float) -> float | None:
    """Bound (m/s) on the nominal position's speed ``|f_p(x, u)|`` over every state and every
    input with ``|u|^2 <= u~^2 + INPUT_ROW_SLACK``: ``sqrt(u~^2 + INPUT_ROW_SLACK)`` for the
    unicycle (``|(v cos theta, v sin theta)| = |v| <= |u|``) and the single integrator
    (``f_p = u``); ``None`` for a model this function does not know (no bound: every obstacle's
    rows stay in the FHOCP). An RK4 step's position increment is ``dt`` times a convex combination
    of four such rates, so the FHOCP's nominal points move at most this speed times their time, too."""
    if isinstance(dynamics, (Unicycle, SingleIntegrator)):
        return float(np.sqrt(float(input_bound) ** 2 + INPUT_ROW_SLACK))
    return None


#: the k-d trees of obstacle centres made by :class:`ReachableObstacles` (every agent of a scenario has
#: the same centres; a tree is never changed after it is made, so the agents share it)
_CENTRE_TREES = BoundedMemo(8)


def _centres_tree(centres: np.ndarray) -> cKDTree:
    """``cKDTree(centres)``, made once per array of centres (shape, dtype and bytes)."""
    return _CENTRE_TREES.get_or_make((centres.shape, centres.dtype.str, centres.tobytes()), lambda: cKDTree(centres))


class ReachableObstacles:
    """Which obstacles' rows can bind in an agent's FHOCP, from its position.

    Args:
        centres: ``(L, n)`` obstacle centres, metres.
        bounds: ``(L,)`` the agent's keep-out bounds ``beta_l = r_i + r_l + eps`` (m).
        margin: metres added to every bound: how far the FHOCP's row can reach beyond its
            bound over the horizon (:func:`~dnmpc_gym.controllers.row_selection.obstacle_reach_margin`:
            the nominal motion ``v T``, the own tube, the inter-sample terms).

    Obstacle l can bind only if the agent's position ``p`` has ``|p - o_l| <= rho_l = beta_l +
    margin`` (:meth:`select`); :meth:`bound` is the most obstacles any one position can have
    within reach, the slot count that never leaves a reachable obstacle out.
    """

    def __init__(self, centres: np.ndarray, bounds: np.ndarray, margin: float) -> None:
        self.centres = np.asarray(centres, dtype=float)
        self.reach = np.asarray(bounds, dtype=float) + float(margin)
        if self.centres.ndim != 2 or self.reach.shape != (len(self.centres),):
            raise ValueError(f"ReachableObstacles: centres must be (L, n) and bounds (L,), got "
                             f"{self.centres.shape} and {np.shape(bounds)}")
        if not np.all(np.isfinite(self.reach)) or np.any(self.reach < 0):
            raise ValueError(f"ReachableObstacles: the reach radii must be finite and >= 0, got "
                             f"bounds {np.asarray(bounds).tolist()} and margin {margin}")
        self._rho_max = float(self.reach.max()) if len(self.reach) else 0.0
        self._tree = _centres_tree(self.centres) if len(self.centres) else None

    def select(self, position: np.ndarray) -> np.ndarray:
        """The obstacles (increasing indices) within reach of ``position`` ``(n,)``: ``|p - o_l| <= rho_l``."""
        if self._tree is None:
            return np.zeros(0, dtype=np.intp)
        p = np.asarray(position, dtype=float)
        ball = np.asarray(self._tree.query_ball_point(p, r=self._rho_max), dtype=np.intp)
        if len(ball) == 0:
            return ball
        dist = np.sqrt(np.sum((self.centres[ball] - p) ** 2, axis=1))
        return np.sort(ball[dist <= self.reach[ball]])

    def bound(self, max_cells: int = 200_000) -> int:
        """The most obstacles within reach of any one point of the plane (or space).

        A grid of cubic cells of side ``s`` covers the box of the centres widened by the
        largest reach (a point outside it has no obstacle within reach). For a point x in the
        cell of centre g, ``|x - g| <= s sqrt(n) / 2 = e``, so every obstacle within ``rho_l``
        of x is within ``rho_l + e`` of g: the count at g with the radii widened by e is an
        upper bound over its cell, and the largest count over the cells one over the plane.
        ``s`` is an eighth of the largest reach (a coarser grid if that needs more than
        ``max_cells`` cells), so the bound overcounts only obstacles within ``e`` of a reach
        circle's edge."""
        L = len(self.centres)
        if L == 0:
            return 0
        n = self.centres.shape[1]
        rho = self._rho_max
        lo = self.centres.min(axis=0) - rho
        hi = self.centres.max(axis=0) + rho
        side = max(rho / 8.0, 1e-3)
        span = hi - lo
        while np.prod(np.ceil(span / side)) > max_cells:
            side *= 1.5
        counts = np.ceil(span / side).astype(int)
        axes = [lo[k] + side * (np.arange(counts[k]) + 0.5) for k in range(n)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, n)
        e = side * np.sqrt(n) / 2.0
        pairs = cKDTree(grid).sparse_distance_matrix(self._tree, rho + e, output_type="ndarray")
        hit = pairs["v"] <= self.reach[pairs["j"]] + e
        return int(np.bincount(pairs["i"][hit], minlength=len(grid)).max())
