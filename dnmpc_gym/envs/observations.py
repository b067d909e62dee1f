"""The observation layout of ``navigation_v0``: sizes, bounds, and the kernel arguments, in one object.

A float32 vector per agent, local to it. With ``n`` the position dimension,
``K = N - 1`` slots for the other agents, ``L`` obstacles, ``r_D`` the
workspace radius, ``d_i`` the agent's sensing range:

====================  ======  ==========================================  ===========================
part                  size    content                                     bounds
====================  ======  ==========================================  ===========================
own position          n       ``x_i - x_D`` (metres)                      ``+-r_D``
own heading           2 a     ``cos`` of each angle (a angles), then      ``[-1, 1]``
                              their ``sin``
other own state       s       remaining non-position, non-angle parts     ``+-(4 r_D + 10)``
goal error            n_x     ``x_i - x_i,des`` (angles wrapped)          position ``+-2 r_D``,
                                                                          angles ``[-pi, pi]``
other agents          K(n+2)  per slot, nearest first (ties by index):    ``+-min(d_i, 2 r_D)``,
                              ``x_j - x_i``, ``1`` if j in N_i, ``1`` if  flags ``[0, 1]``
                              present (zeros: j out of range ``d_i``)
neighbour distances   K       for j in N_i (zero padded):                 ``[min(0, d_i - 2 r_D), d_i]``
                              ``d_i - ||x_i - x_j||``
obstacles             L(n+1)  ``x_O - x_i`` and ``||x_i - x_O|| - r_i      ``+-R_O`` and
                              - r_O``                                     ``[-(r_i + max(r_D, r_O)), R_O]``
boundary              1       ``r_D - r_i - ||x_i - x_D||``               ``[-r_i, r_D - r_i]``
====================  ======  ==========================================  ===========================

with ``R_O = r_D + max(r_D, max_O ||x_O - x_D||)`` (``2 r_D`` when every
obstacle centre is in the workspace). The bounds hold while every agent is
in the workspace (the boundary spec ends the episode otherwise); with
terminations off an agent may leave it, and then its values are **clipped**
to the bounds (the observation always lies in its space).
"""

from __future__ import annotations

import gymnasium
import numpy as np

from dnmpc_gym.scenario import Scenario

__all__ = ["ObservationLayout"]


class ObservationLayout:
    """Sizes, bounds and the team-level kernel arguments of the observations of one team.

    Attributes:
        widths: ``(N,)`` observation size per agent; ``width`` the largest.
        low, high: ``(N, width)`` float64 bounds (zero beyond an agent's width).
        kernel_args: the team-level index arrays of the post kernel
            (``xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, low, high``).
    """

    def __init__(self, scenario: Scenario) -> None:
        sc = scenario
        dyn = sc.dynamics
        N = sc.n_agents
        L = len(sc.obstacles)
        n = sc.position_dim
        K = N - 1
        self.n_agents, self.n_obstacles, self.position_dim = N, L, n
        xo = np.concatenate([[0], np.cumsum([d.state_dim for d in dyn])]).astype(np.int64)
        uo = np.concatenate([[0], np.cumsum([d.input_dim for d in dyn])]).astype(np.int64)
        nxmax = max(d.state_dim for d in dyn)
        mmax = max(d.input_dim for d in dyn)
        amax = max(len(d.angle_indices) for d in dyn)
        rest = [[k for k in range(n, d.state_dim) if k not in d.angle_indices] for d in dyn]
        rmax = max(len(r) for r in rest)
        self.xidx = np.zeros((N, nxmax), np.int64)
        self.uidx = np.zeros((N, mmax), np.int64)
        self.angf = np.zeros((N, max(amax, 1)), np.int64)[:, :amax].copy()
        self.angl = np.zeros_like(self.angf)
        self.restf = np.zeros((N, rmax), np.int64)
        for i, d in enumerate(dyn):
            self.xidx[i, : d.state_dim] = xo[i] + np.arange(d.state_dim)
            self.uidx[i, : d.input_dim] = uo[i] + np.arange(d.input_dim)
            a = list(d.angle_indices)
            self.angf[i, : len(a)] = xo[i] + np.array(a, dtype=np.int64)
            self.angl[i, : len(a)] = a
            self.restf[i, : len(rest[i])] = xo[i] + np.array(rest[i], dtype=np.int64)
        self.nxs = np.array([d.state_dim for d in dyn], np.int64)
        self.ms = np.array([d.input_dim for d in dyn], np.int64)
        self.nas = np.array([len(d.angle_indices) for d in dyn], np.int64)
        self.nrs = np.array([len(r) for r in rest], np.int64)
        self.common_width = K * (n + 2) + K + L * (n + 1) + 1
        self.widths = n + 2 * self.nas + self.nrs + self.nxs + self.common_width
        self.width = int(self.widths.max())
        self.low, self.high = self._bounds(sc)
        self.kernel_args = (
            self.xidx, self.nxs, self.angf, self.angl, self.nas, self.restf, self.nrs, int(n),
            self.uidx, self.ms, self.low, self.high,
        )

    def _bounds(self, sc: Scenario) -> tuple[np.ndarray, np.ndarray]:
        N, L, n = self.n_agents, self.n_obstacles, self.position_dim
        rD = float(sc.workspace.radius)
        centre = np.asarray(sc.workspace.centre, float)
        far = max([rD] + [float(np.linalg.norm(np.asarray(o.centre, float) - centre)) for o in sc.obstacles])
        R_O = rD + far
        rO_max = max([0.0] + [float(o.radius) for o in sc.obstacles])
        big = 4.0 * rD + 10.0
        lo = np.zeros((N, self.width))
        hi = np.zeros((N, self.width))
        for i, a in enumerate(sc.agents):
            d = a.dynamics
            r, ds = float(a.radius), float(a.sensing_range)
            parts: list[tuple[float, float, int]] = [(-rD, rD, n)]
            parts += [(-1.0, 1.0, 2 * len(d.angle_indices))]
            parts += [(-big, big, int(self.nrs[i]))]
            for k in range(d.state_dim):
                if k < n:
                    parts.append((-2 * rD, 2 * rD, 1))
                elif k in d.angle_indices:
                    parts.append((-np.pi, np.pi, 1))
                else:
                    parts.append((-big, big, 1))
            rel = min(ds, 2 * rD)
            parts += [(-rel, rel, n), (0.0, 1.0, 2)] * (N - 1)
            parts += [(min(0.0, ds - 2 * rD), ds, N - 1)]
            parts += [(-R_O, R_O, n), (-(r + max(rD, rO_max)), R_O, 1)] * L
            parts += [(-r, rD - r, 1)]
            col = 0
            for low, high, size in parts:
                lo[i, col : col + size] = low
                hi[i, col : col + size] = high
                col += size
            assert col == self.widths[i]
        return lo, hi

    def space(self, i: int) -> gymnasium.spaces.Box:
        """The observation space of agent ``i`` (float32 Box with the bounds above)."""
        w = int(self.widths[i])
        return gymnasium.spaces.Box(
            self.low[i, :w].astype(np.float32), self.high[i, :w].astype(np.float32), dtype=np.float32
        )
