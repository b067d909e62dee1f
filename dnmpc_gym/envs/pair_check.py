"""The agent-agent collision check of one control period in O(N log N + close pairs).

The environment checks, at every integration sub-step, the clearance
``||p_i - p_j|| - (r_i + r_j + margin)`` of every pair (the ``agents`` spec of
:mod:`dnmpc_gym.constraints`). All pairs cost O(S N^2); but a pair can only
be the closest one of agent i if it comes near, and the sub-step positions of
one period lie in a small ball per agent. :func:`swept_agent_clearances`
bounds each agent's positions over the period by a ball (centre ``c_i``,
radius ``s_i``), takes an upper bound ``U_i`` on agent i's smallest clearance
(with its nearest agent at the first sub-step, a k-d tree query), and computes
the exact distances only for the agents ``j`` whose balls can come close
enough to beat it: ``||c_i - c_j|| - s_i - s_j <= U_i + r_i + r_max + margin``
(a ball query over the centres). Every other agent keeps a larger clearance at
every sub-step, so it is neither agent i's smallest clearance nor a violation: the result equals the all-pairs
one (:func:`all_pairs_agent_clearances`, from
:meth:`~dnmpc_gym.constraints.ConstraintSet.clearances`), ties included.

A standalone function of positions (scipy's ``cKDTree``); the env's engine uses its own compiled broad
phase over the whole continuous period (:mod:`dnmpc_gym.envs._pairs`: a uniform grid per period, whose
candidate pairs its spec check, observations and continuous-time check iterate).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.constraints import ConstraintSet, Spec

__all__ = ["swept_agent_clearances", "all_pairs_agent_clearances"]


def swept_agent_clearances(
    positions: np.ndarray, radii: np.ndarray, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each agent's smallest agent-agent clearance over a period's sub-steps.

    Args:
        positions: ``(S, N, n)`` positions at the S sub-steps, metres.
        radii: ``(N,)`` r_i, metres.
        margin: added to every bound ``r_i + r_j`` (0 for the paper's spec).

    Returns:
        ``clearance (N,)`` (metres, ``<= 0`` is a collision), ``other (N,)`` the
        agent it is with, ``step (N,)`` the sub-step where it is smallest; the
        smallest clearance wins, then the earliest sub-step, then the lowest index.
    """
    P = np.asarray(positions, dtype=float)
    S, N, _ = P.shape
    r = np.asarray(radii, dtype=float)
    lo, hi = P.min(axis=0), P.max(axis=0)
    centre = 0.5 * (lo + hi)
    sweep = np.sqrt(np.max(np.sum((P - centre) ** 2, axis=-1), axis=0))  # (N,) ball radius
    # an upper bound on agent i's smallest clearance: its nearest agent at the first sub-step;
    # agent j can only do better if it comes within upper_i + r_i + r_j + margin <= reach_i
    d0, k0 = cKDTree(P[0]).query(P[0], k=2)
    reach = d0[:, 1] - r[k0[:, 1]] + r.max()
    tree = cKDTree(centre)
    balls = tree.query_ball_point(centre, r=reach + sweep + sweep.max() + 1e-9)
    ii = np.repeat(np.arange(N), [len(b) for b in balls])
    jj = np.concatenate([np.asarray(b, dtype=np.intp) for b in balls]) if N else np.zeros(0, np.intp)
    keep = ii != jj
    ii, jj = ii[keep], jj[keep]
    diff = P[:, ii] - P[:, jj]  # (S, E, n)
    dist = np.sqrt(np.einsum("sek,sek->se", diff, diff))
    clear = dist - ((r[ii] + r[jj]) + margin)  # (S, E)
    s_idx = np.argmin(clear, axis=0)  # earliest sub-step of each pair's minimum
    c_min = clear[s_idx, np.arange(len(ii))]
    # per agent: smallest clearance, then earliest sub-step, then lowest index
    order = np.lexsort((jj, s_idx, c_min, ii))
    first = np.ones(len(order), dtype=bool)
    first[1:] = ii[order][1:] != ii[order][:-1]
    sel = order[first]
    out_c = np.full(N, np.inf)
    out_o = np.full(N, -1, dtype=np.intp)
    out_s = np.zeros(N, dtype=np.intp)
    out_c[ii[sel]] = c_min[sel]
    out_o[ii[sel]] = jj[sel]
    out_s[ii[sel]] = s_idx[sel]
    return out_c, out_o, out_s


def all_pairs_agent_clearances(
    constraints: ConstraintSet, positions: np.ndarray, margin: float = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The O(S N^2) reference: :meth:`ConstraintSet.clearances` at every sub-step, reduced
    over the sub-steps in the same order as :func:`swept_agent_clearances`."""
    c, other = constraints.clearances(np.asarray(positions, dtype=float), margin)[Spec.AGENTS]  # (S, N)
    step = np.argmin(c, axis=0)
    cols = np.arange(c.shape[1])
    return c[step, cols], other[step, cols], step
