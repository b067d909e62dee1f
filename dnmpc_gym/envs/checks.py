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

from dnmpc_gym.constraints import SAFETY_SPECS, ConstraintSet, Spec

__all__ = ["PeriodChecker", "period_check"]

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
        lay = cs.layout(margin)
        self.layout = lay
        N = lay.n_agents
        L = lay.n_obstacles
        n = cs.workspace_centre.size
        self.N, self.L, self.n = N, L, n
        T = N + L + 1
        self.T = T
        #: ``(N, M)`` offsets: clearance = sign * distance + offset (+inf: nothing to check).
        self.offset = lay.offset
        #: ``(M,)`` +1 keep-out, -1 keep-in.
        self.sign = lay.sign
        #: column of the distance matrix (targets) each constraint column reads.
        self.source = lay.source
        #: column ranges of the four specs, in SAFETY_SPECS order.
        self.blocks: dict[Spec, slice] = {spec: lay.block(spec) for spec in SAFETY_SPECS}
        self._starts = lay.starts
        #: index of the other party of each column (agent, obstacle, -1 for the boundary).
        self.party = lay.party
        # Where the period minimum of each column comes from in [min_s D, max_s D]: keep-out
        # columns take the smallest distance, keep-in columns the largest.
        self._minmax_source = np.where(self.sign > 0, self.source, T + self.source)
        # Targets, coordinate-major ``(n, T)``: agents (filled per call), obstacles, workspace centre.
        self._fixed = lay.targets.T.copy()  # (n, L + 1)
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


def period_check(
    traj: np.ndarray, cidx: np.ndarray, targets: np.ndarray, offset: np.ndarray, sign: np.ndarray,
    source: np.ndarray, starts: np.ndarray, ends: np.ndarray, party: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool, np.ndarray, np.ndarray]:
    """The per-copy spec check over one period (numpy reference of :func:`dnmpc_gym.envs._accel.period_check`).

    Args:
        traj: ``(S + 1, sum n_x)`` flat states at the sub-step boundaries; row
            0 is the period's start (checked by the previous period), rows
            1..S are checked.
        cidx: ``(n, N)`` flat index of coordinate k of agent i.
        targets, offset, sign, source, starts, ends, party: the
            :class:`~dnmpc_gym.constraints.ClearanceLayout` of the copy.

    Returns ``(clear, s_first, who, finite, D_last, P)``: per-spec minimum
    clearance over the sub-steps ``(4, N)`` (metres, ``+inf`` where nothing
    is checked), the first violating sub-step (1-based, the breach is at
    ``t0 + s dt``; -1 where the spec holds) and the other party there
    ``(4, N)``, whether every state is finite, the distances at the last
    sub-step ``(N, T)`` and the last positions ``(n, N)``.
    """
    coords = traj[1:, cidx].transpose(1, 0, 2)  # (n, S, N)
    n, S, N = coords.shape
    T = N + targets.shape[0]
    tg = np.empty((n, S, T))
    tg[:, :, :N] = coords
    tg[:, :, N:] = targets.T[:, None, :]
    d = coords[:, :, :, None] - tg[:, :, None, :]
    d *= d
    D2 = d[0] + d[1] if n == 2 else (d[0] if n == 1 else np.add.reduce(d, axis=0))
    if n > 2:  # the kernel's order: ((d0 + d1) + d2) + ...
        D2 = d[0] + d[1]
        for k in range(2, n):
            D2 = D2 + d[k]
    ext = np.sqrt(np.concatenate([D2.min(axis=0), D2.max(axis=0)], axis=1))  # (N, 2T)
    col = np.where(sign > 0, source, T + source)
    C_min = ext[:, col] * sign + offset
    clear = np.full((4, N), np.inf)
    for b in range(4):
        if ends[b] > starts[b]:
            clear[b] = C_min[:, starts[b] : ends[b]].min(axis=1)
    clear[np.isnan(clear)] = np.nan  # (one NaN, positive, whatever the payload of the NaN that came in)
    s_first = np.full((4, N), -1, dtype=np.int64)
    who = np.full((4, N), -1, dtype=np.int64)
    bad = clear <= 0.0
    if bad.any():
        C = np.sqrt(D2)[:, :, source] * sign + offset  # (S, N, M)
        rows = np.arange(N)
        for b in range(4):
            if not bad[b].any():
                continue
            blk = C[:, :, starts[b] : ends[b]]
            per_s = blk.min(axis=2)
            sf = np.argmax(per_s <= 0.0, axis=0)
            pt = party[starts[b] + np.argmin(blk[sf, rows], axis=1)]
            s_first[b] = np.where(bad[b], sf + 1, -1)
            who[b] = np.where(bad[b], pt, -1)
    finite = bool(np.isfinite(traj[1:]).all())
    return clear, s_first, who, finite, np.sqrt(D2[-1]), coords[:, -1, :]
