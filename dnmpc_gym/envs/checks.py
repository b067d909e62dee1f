"""Vectorised check of the safety specs over the sub-steps of one control period.

:class:`PeriodChecker` evaluates, for positions of shape ``(S, N, n)`` (S
sub-steps), the same signed clearances as
:meth:`dnmpc_gym.constraints.ConstraintSet.clearances` — it takes its bounds
from :meth:`ConstraintSet.bounds` and its signs from
:data:`dnmpc_gym.constraints.SIGN`, so the specs are still written once — but
in a handful of numpy calls for all specs together, because the environment
runs it at every step:

* one distance computation from every agent to every *target* (the other
  agents, the obstacle centres, the workspace centre), ``(S, N, N + L + 1)``;
* one affine map to the clearance of every (agent, constraint) pair,
  ``C = sign * D + offset`` of shape ``(S, N, M)`` with ``M = 2N + L + 1``
  columns: N agent-agent, N connectivity (j in N_i), L obstacle, 1 boundary.
  Pairs that have nothing to check (i = j, j not in N_i) get ``+inf``.

``sign * D + (-sign * bound)`` equals ``sign * (D - bound)`` exactly in IEEE
arithmetic for ``sign = +-1``, so the numbers agree with
:meth:`ConstraintSet.clearances` up to the rounding of the distance itself.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.constraints import SAFETY_SPECS, SIGN, ConstraintSet, Spec

__all__ = ["PeriodChecker"]

_SPEC_VALUES: tuple[str, ...] = tuple(s.value for s in SAFETY_SPECS)


class PeriodChecker:
    """Clearances of every spec at every sub-step, for one scenario's constraint set.

    Args:
        constraints: the scenario's :class:`~dnmpc_gym.constraints.ConstraintSet`.
        margin: added to every bound on the safe side (0: the paper's specs).

    Distances are computed squared and coordinate-major (long inner loops);
    the minimum over the sub-steps of a keep-out clearance is taken on the
    smallest squared distance and that of a keep-in clearance on the largest
    (the square root and the affine map are monotone), so only ``(N, T)``
    square roots are needed on the fast path. The full ``(S, N, M)``
    clearance array is only built when something is violated.
    """

    def __init__(self, constraints: ConstraintSet, margin: float = 0.0) -> None:
        cs = constraints
        self.constraints = cs
        N = len(cs.radii)
        L = len(cs.obstacle_radii)
        n = cs.workspace_centre.size
        self.N, self.L, self.n = N, L, n
        T = N + L + 1
        self.T = T
        b = cs.bounds(margin)
        inf = np.inf
        off_a = -SIGN[Spec.AGENTS] * b[Spec.AGENTS]
        np.fill_diagonal(off_a, inf)
        off_n = np.broadcast_to(-SIGN[Spec.NEIGHBOURS] * b[Spec.NEIGHBOURS][:, None], (N, N)).copy()
        off_n[~cs.neighbour_mask] = inf
        off_o = -SIGN[Spec.OBSTACLES] * b[Spec.OBSTACLES].reshape(N, L)
        off_b = -SIGN[Spec.BOUNDARY] * b[Spec.BOUNDARY][:, None]
        #: ``(N, M)`` offsets: clearance = sign * distance + offset (+inf: nothing to check).
        self.offset = np.concatenate([off_a, off_n, off_o, off_b], axis=1)
        #: ``(M,)`` +1 keep-out, -1 keep-in.
        self.sign = np.concatenate(
            [
                np.full(N, SIGN[Spec.AGENTS], float),
                np.full(N, SIGN[Spec.NEIGHBOURS], float),
                np.full(L, SIGN[Spec.OBSTACLES], float),
                [float(SIGN[Spec.BOUNDARY])],
            ]
        )
        #: column of the distance matrix (targets) each constraint column reads.
        self.source = np.concatenate([np.arange(N), np.arange(N), N + np.arange(L), [N + L]]).astype(int)
        #: column ranges of the four specs, in SAFETY_SPECS order.
        self.blocks: dict[Spec, slice] = {
            Spec.AGENTS: slice(0, N),
            Spec.NEIGHBOURS: slice(N, 2 * N),
            Spec.OBSTACLES: slice(2 * N, 2 * N + L),
            Spec.BOUNDARY: slice(2 * N + L, 2 * N + L + 1),
        }
        self._starts = np.array([self.blocks[s].start for s in SAFETY_SPECS])
        #: index of the other party of each column (agent, obstacle, -1 for the boundary).
        self.party = np.concatenate([np.arange(N), np.arange(N), np.arange(L), [-1]]).astype(int)
        # Where the period minimum of each column comes from in [min_s D, max_s D]: keep-out
        # columns take the smallest distance, keep-in columns the largest.
        self._minmax_source = np.where(self.sign > 0, self.source, T + self.source)
        # Targets, coordinate-major ``(n, T)``: agents (filled per call), obstacles, workspace centre.
        self._fixed = np.concatenate(
            [cs.obstacle_centres.reshape(L, n), cs.workspace_centre.reshape(1, n)], axis=0
        ).T.copy()  # (n, L + 1)
        self._buf: dict[int, np.ndarray] = {}
        # other-party names per spec, indexed by party (index -1, the last entry, is None).
        self._other_names = [
            [cs.other_name(spec, j) for j in range(N if spec in (Spec.AGENTS, Spec.NEIGHBOURS) else L)] + [None]
            if spec is not Spec.BOUNDARY
            else [None]
            for spec in SAFETY_SPECS
        ]

    # -- evaluation -------------------------------------------------------
    def _targets(self, S: int) -> np.ndarray:
        buf = self._buf.get(S)
        if buf is None:
            buf = np.zeros((self.n, S, self.T))
            buf[:, :, self.N :] = self._fixed[:, None, :]
            self._buf[S] = buf
        return buf

    def squared_distances(self, coords: np.ndarray) -> np.ndarray:
        """``(S, N, T)`` squared distances from coordinate-major positions ``(n, S, N)``."""
        n, S, N = coords.shape
        tg = self._targets(S)
        tg[:, :, :N] = coords
        d = coords[:, :, :, None] - tg[:, :, None, :]
        d *= d
        return d[0] + d[1] if n == 2 else d.sum(axis=0)

    def distances(self, positions: np.ndarray) -> np.ndarray:
        """``(S, N, T)`` distances from each agent to each target (the other
        agents, the obstacle centres, the workspace centre), metres, for
        positions ``(S, N, n)``."""
        return np.sqrt(self.squared_distances(np.moveaxis(np.asarray(positions, dtype=float), -1, 0)))

    def to_clearances(self, D: np.ndarray) -> np.ndarray:
        """Clearances ``(..., N, M)`` from distances ``(..., N, T)``."""
        return D[..., self.source] * self.sign + self.offset

    def clearances(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(C, D)``: clearances ``(S, N, M)`` and distances ``(S, N, T)`` for positions ``(S, N, n)``."""
        D = self.distances(positions)
        return self.to_clearances(D), D

    def period(self, coords: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The fast path for one period, coordinate-major positions ``(n, S, N)``.

        Returns ``(clear, C_min, D_last, D2)``: per-spec minimum clearances
        over the period ``(4, N)`` (SAFETY_SPECS order, ``+inf`` where a spec
        has nothing to check), per-column minima ``(N, M)``, the distances at
        the last sub-step ``(N, T)`` and the squared distances ``(S, N, T)``
        (for :meth:`violations`).
        """
        D2 = self.squared_distances(coords)
        ext = np.sqrt(np.concatenate([D2.min(axis=0), D2.max(axis=0), D2[-1]], axis=1))  # (N, 3T)
        C_min = ext[:, self._minmax_source] * self.sign + self.offset
        return self.per_spec(C_min), C_min, ext[:, 2 * self.T :], D2

    def per_spec(self, C_min: np.ndarray) -> np.ndarray:
        """Reduce per-column clearances ``(N, M)`` to ``(4, N)`` per spec (SAFETY_SPECS order)."""
        clear = np.minimum.reduceat(C_min, self._starts, axis=1).T
        if self.L == 0:  # reduceat returns the next block's first column for an empty block
            clear = clear.copy()
            clear[2] = np.inf
        return clear

    def others(self, C_min: np.ndarray) -> np.ndarray:
        """``(4, N)`` index of the other party of each per-spec minimum (-1: none or boundary)."""
        N = self.N
        other = np.full((4, N), -1, dtype=int)
        for k, spec in enumerate(SAFETY_SPECS):
            blk = C_min[:, self.blocks[spec]]
            if blk.shape[1] == 0:
                continue
            arg = blk.argmin(axis=1)
            val = blk[np.arange(N), arg]
            other[k] = np.where(np.isfinite(val), self.party[self.blocks[spec].start + arg], -1)
        return other

    def first_violations(self, D2: np.ndarray, clear: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sub-step and other party of each violated spec.

        Args:
            D2: the period's squared distances ``(S, N, T)`` (:meth:`period`).
            clear: ``(4, N)`` per-spec minimum clearances over the period.

        Returns ``(s_first, party)``, both ``(4, N)`` int: the first sub-step
        at which the spec's clearance is ``<= 0`` and the other party (agent
        or obstacle index, ``-1`` for the boundary) with the smallest
        clearance at that sub-step; ``-1`` where the spec holds.
        """
        N = self.N
        C = self.to_clearances(np.sqrt(D2))
        s_first = np.full((4, N), -1, dtype=np.int64)
        party = np.full((4, N), -1, dtype=np.int64)
        rows = np.arange(N)
        bad_spec = clear <= 0.0
        for k, spec in enumerate(SAFETY_SPECS):
            if not bad_spec[k].any():
                continue
            blk = self.blocks[spec]
            per_s = C[:, :, blk].min(axis=2)  # (S, N): the spec's clearance at each sub-step
            sf = np.argmax(per_s <= 0.0, axis=0)  # (N,)
            pt = self.party[blk.start + np.argmin(C[sf, rows, blk], axis=1)]
            s_first[k] = np.where(bad_spec[k], sf, -1)
            party[k] = np.where(bad_spec[k], pt, -1)
        return s_first, party

    def violations(
        self,
        clear: np.ndarray,
        s_first: np.ndarray,
        party: np.ndarray,
        t0: float,
        dt: float,
        agent_names: tuple[str, ...],
    ) -> tuple[dict[str, list[dict[str, Any]]], np.ndarray]:
        """The violations of a period whose sub-steps end at ``t0 + (s + 1) dt`` (s).

        Args:
            clear: ``(4, N)`` per-spec minimum clearances over the period.
            s_first, party: from :meth:`first_violations`.

        Returns ``({agent: [violation, ...]}, counts)`` where a violation is
        ``{"spec", "other", "clearance", "time"}`` (the other party at the
        first violating sub-step, the smallest clearance over the period in
        metres, the end time of the first violating sub-step in seconds) and
        ``counts`` (a list of 4 ints) the number of violating agents per spec. Only
        agents with a violation appear in the dict; their violations are in
        ``SAFETY_SPECS`` order.
        """
        cl = clear.tolist()
        sf = s_first.tolist()
        pt = party.tolist()
        names = self._other_names
        counts = [0, 0, 0, 0]
        out: dict[str, list[dict[str, Any]]] = {}
        for k in range(4):
            clk = cl[k]
            for i in range(self.N):
                c = clk[i]
                if c <= 0.0:
                    counts[k] += 1
                    v = {
                        "spec": _SPEC_VALUES[k],
                        "other": names[k][pt[k][i]],
                        "clearance": c,
                        "time": t0 + (sf[k][i] + 1) * dt,
                    }
                    vs = out.get(agent_names[i])
                    if vs is None:
                        out[agent_names[i]] = [v]
                    else:
                        vs.append(v)
        return out, counts
