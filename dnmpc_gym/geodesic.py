"""Obstacle-aware distance to goal (geodesic on a grid) for reward shaping.

The straight-line distance to the goal has a local minimum in front of any
obstacle between an agent and its goal; a policy rewarded for reducing it
learns to wait there (the paper scenario's deadlock in front of the gap). The
geodesic distance -- the length of the shortest path that keeps the agent's
disc inside the workspace and out of every obstacle -- decreases along the way
round or through, so "progress" never points into a wall.

:class:`GeodesicField` computes it once per (scenario, agent radius, goal) with
Dijkstra on an 8-connected grid (``resolution`` metres, 0.1 by default, fine
enough to keep the paper's 0.48 m corridor open) and interpolates bilinearly.
Inside an obstacle the value continues as the nearest free cell's value plus
the distance to it, so the field is finite and continuous everywhere. Grid
paths over-estimate Euclidean lengths by at most ~8 % (8-connectivity); that
is irrelevant for shaping. Positions only (2-D workspaces); other dimensions
fall back to the Euclidean distance.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec, clearance_from_distance

__all__ = ["GeodesicField"]


class GeodesicField:
    """Geodesic distance to each agent's goal position for one scenario.

    Args:
        scenario: a :class:`~dnmpc_gym.scenario.Scenario`.
        resolution: grid spacing in metres.
        clearance: extra margin (m) added to the agents' radii when blocking cells.

    ``distance(i, p)`` is agent ``i``'s geodesic distance (m) from position
    ``p`` (shape ``(2,)``) to its goal.
    """

    def __init__(self, scenario: Any, resolution: float = 0.1, clearance: float = 0.0) -> None:
        from scipy import ndimage
        from scipy.sparse import coo_matrix
        from scipy.sparse.csgraph import dijkstra

        self.scenario = scenario
        self.dim = int(scenario.position_dim)
        self.res = float(resolution)
        self.fields: list[np.ndarray | None] = []
        if self.dim != 2:
            self.fields = [None] * scenario.n_agents
            return
        cs = scenario.constraint_set()
        ws_c = cs.workspace_centre
        ws_r = cs.workspace_radius
        self.origin = ws_c - ws_r
        n = int(np.ceil(2 * ws_r / self.res)) + 1
        self.shape = (n, n)
        xs = self.origin[0] + self.res * np.arange(n)
        ys = self.origin[1] + self.res * np.arange(n)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        cache: dict[tuple[tuple[float, ...], tuple[float, ...]], np.ndarray] = {}
        graphs: dict[tuple[float, ...], tuple[Any, np.ndarray]] = {}
        b = cs.bounds(clearance)  # the agent's static specs, tightened by the clearance
        for i, agent in enumerate(scenario.agents):
            obstacle_b, boundary_b = b[Spec.OBSTACLES][i], float(b[Spec.BOUNDARY][i])
            r = (boundary_b, *obstacle_b.tolist())
            goal = np.asarray(agent.goal, dtype=float)[:2]
            key = (r, tuple(np.round(goal, 6)))
            if key in cache:
                self.fields.append(cache[key])
                continue
            if r not in graphs:
                free = clearance_from_distance(Spec.BOUNDARY, np.hypot(X - ws_c[0], Y - ws_c[1]), boundary_b) > 0
                for oc, bound in zip(cs.obstacle_centres, obstacle_b, strict=True):
                    free &= clearance_from_distance(Spec.OBSTACLES, np.hypot(X - oc[0], Y - oc[1]), bound) > 0
                graphs[r] = (self._graph(free, coo_matrix), free)
            graph, free = graphs[r]
            gi = np.clip(np.round((goal - self.origin) / self.res).astype(int), 0, n - 1)
            if not free[gi[0], gi[1]]:  # goal cell blocked by discretisation: nearest free cell
                idx = np.argwhere(free)
                gi = idx[np.argmin(np.sum((idx - gi) ** 2, axis=1))]
            d = dijkstra(graph, indices=int(np.ravel_multi_index(tuple(gi), self.shape)))
            field = d.reshape(self.shape)
            # fill blocked / unreachable cells: nearest reachable value + distance to it
            ok = np.isfinite(field)
            edt, (ii, jj) = ndimage.distance_transform_edt(~ok, return_indices=True)
            field = np.where(ok, field, field[ii, jj] + edt * self.res)
            cache[key] = field
            self.fields.append(field)

    def _graph(self, free: np.ndarray, coo_matrix: Any) -> Any:
        """Sparse symmetric 8-connected graph over free cells, edge weights in metres."""
        n0, n1 = free.shape
        idx = np.arange(n0 * n1).reshape(free.shape)
        rows, cols, w = [], [], []
        for di, dj in ((1, 0), (0, 1), (1, 1), (1, -1)):
            if dj >= 0:
                sa = (slice(0, n0 - di), slice(0, n1 - dj))
                sb = (slice(di, n0), slice(dj, n1))
            else:
                sa = (slice(0, n0 - di), slice(-dj, n1))
                sb = (slice(di, n0), slice(0, n1 + dj))
            m = free[sa] & free[sb]
            rows.append(idx[sa][m])
            cols.append(idx[sb][m])
            w.append(np.full(int(m.sum()), self.res * np.hypot(di, dj)))
        r, c, ww = np.concatenate(rows), np.concatenate(cols), np.concatenate(w)
        N = n0 * n1
        return coo_matrix((np.concatenate([ww, ww]), (np.concatenate([r, c]), np.concatenate([c, r]))),
                          shape=(N, N)).tocsr()

    def distances(self, positions: np.ndarray) -> np.ndarray:
        """Every agent's geodesic distance (m) to its goal, positions ``(..., N, n)`` -> ``(..., N)``.

        The same bilinear interpolation as :meth:`distance`, vectorised over the leading axes.
        """
        P = np.asarray(positions, dtype=float)[..., : self.dim]
        out = np.empty(P.shape[:-1])
        for i, field in enumerate(self.fields):
            p = P[..., i, :]
            if field is None:
                goal = np.asarray(self.scenario.agents[i].goal, dtype=float)[: self.dim]
                out[..., i] = np.linalg.norm(p - goal, axis=-1)
                continue
            u = (p - self.origin) / self.res
            n0, n1 = self.shape
            u0 = np.clip(u, 0.0, [n0 - 1.000001, n1 - 1.000001])
            ij = u0.astype(int)
            f = u0 - ij
            i0, j0 = ij[..., 0], ij[..., 1]
            fx, fy = f[..., 0], f[..., 1]
            val = ((1 - fx) * (1 - fy) * field[i0, j0] + fx * (1 - fy) * field[i0 + 1, j0]
                   + (1 - fx) * fy * field[i0, j0 + 1] + fx * fy * field[i0 + 1, j0 + 1])
            out[..., i] = val + np.linalg.norm(u - u0, axis=-1) * self.res
        return out

    def distance(self, i: int, position: np.ndarray) -> float:
        """Agent ``i``'s geodesic distance to its goal from ``position`` (m)."""
        field = self.fields[i]
        p = np.asarray(position, dtype=float)[: self.dim]
        if field is None:
            goal = np.asarray(self.scenario.agents[i].goal, dtype=float)[: self.dim]
            return float(np.linalg.norm(p - goal))
        u = (p - self.origin) / self.res
        n0, n1 = self.shape
        u0 = np.clip(u, 0.0, [n0 - 1.000001, n1 - 1.000001])
        i0, j0 = int(u0[0]), int(u0[1])
        fx, fy = u0[0] - i0, u0[1] - j0
        f = field
        val = ((1 - fx) * (1 - fy) * f[i0, j0] + fx * (1 - fy) * f[i0 + 1, j0]
               + (1 - fx) * fy * f[i0, j0 + 1] + fx * fy * f[i0 + 1, j0 + 1])
        return float(val + np.linalg.norm(u - u0) * self.res)
