"""Graph colouring of the agents' constraint graph: parallel solves that keep the round robin's guarantee.

In the paper's round robin (Fig. 3) agent i solves after the agents before it
and plans against the plans they have just published. Agent i's FHOCP holds
rows only for the agents it sees (``R_i(t_k) U N_i``), and its solution depends
on no other agent's plan. So two agents that do not see each other (neither in
the other's sensing range, neither the other's neighbour) can solve in either
order, or at the same time, with the same result.

The *constraint graph* at t_k has an edge i - j when j is in i's problem or i
in j's. A proper colouring of it (no edge inside a colour) gives the scheme
``"colouring"`` of :class:`~dnmpc_gym.controllers.DNMPC`: colours in sequence,
the agents of one colour solved in parallel against the plans published by
the colours before. Its result is exactly the round robin's in the order
"colour 0, colour 1, ..." (agents of one colour in any order), so the
round robin's recursive-feasibility argument applies unchanged; only the
order of the round differs from the scenario's (it is recomputed every
sampling time from the measured positions).

:func:`greedy_colouring` is the largest-degree-first greedy colouring
(Welsh and Powell 1967): at most ``max degree + 1`` colours, O(E log E).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = ["constraint_edges", "greedy_colouring", "colour_classes", "is_proper"]


def constraint_edges(seen: Sequence[np.ndarray]) -> np.ndarray:
    """``(E, 2)`` undirected edges ``i < j`` with j in ``seen[i]`` or i in ``seen[j]``."""
    rows = [np.column_stack([np.full(len(s), i), s]) for i, s in enumerate(seen) if len(s)]
    if not rows:
        return np.zeros((0, 2), dtype=np.intp)
    e = np.vstack(rows).astype(np.intp)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0)


def greedy_colouring(n_agents: int, edges: np.ndarray) -> np.ndarray:
    """Colours ``(N,)`` (0, 1, ...) such that no edge joins two agents of one colour.

    Agents are coloured in order of decreasing degree (ties by index), each with
    the smallest colour none of its coloured neighbours has. Deterministic.
    """
    edges = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    if np.any(edges < 0) or np.any(edges >= n_agents):
        raise ValueError(f"edges must index agents 0..{n_agents - 1}, got {edges.min()}..{edges.max()}")
    adj: list[list[int]] = [[] for _ in range(n_agents)]
    for i, j in edges.tolist():
        if i != j:
            adj[i].append(j)
            adj[j].append(i)
    degree = np.array([len(a) for a in adj])
    order = np.lexsort((np.arange(n_agents), -degree))
    colour = np.full(n_agents, -1, dtype=np.intp)
    for i in order.tolist():
        used = {int(colour[j]) for j in adj[i]}
        c = 0
        while c in used:
            c += 1
        colour[i] = c
    return colour


def colour_classes(colour: np.ndarray) -> list[np.ndarray]:
    """The agents of each colour, in increasing index, colours in increasing order."""
    colour = np.asarray(colour)
    return [np.flatnonzero(colour == c) for c in range(int(colour.max()) + 1)] if colour.size else []


def is_proper(colour: np.ndarray, edges: np.ndarray) -> bool:
    """Whether no edge joins two agents of the same colour."""
    edges = np.asarray(edges, dtype=np.intp).reshape(-1, 2)
    return bool(np.all(colour[edges[:, 0]] != colour[edges[:, 1]]))
