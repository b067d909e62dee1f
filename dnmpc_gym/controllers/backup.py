"""Checked backup plans: the inputs an agent falls back to when its FHOCP gives nothing usable.

The last resort used to be an unchecked stop. For a kinematic model the stop
keeps the nominal state still, but the true state still drifts with the
disturbance: a unicycle cannot resist a push sideways to its heading, and
standing still lets the push carry it into an obstacle. Here the last resort
is a short list of candidate plans over the horizon, each checked against the
same tightened rows as the FHOCP (:meth:`AgentOCP.is_feasible`: the nominal
model integrated at the constraint points, every row tightened by the tube
``c(s)`` that covers the disturbance); the first candidate that passes is
applied. In order:

1. ``"stop"``: ``u = 0`` over the horizon (both kinematic models stand still);
   the least change for the agents that planned against this agent's plan.
2. ``"move_away"``: drive away from the constraints that are closest, at 25,
   50 and 100 % of ``u~``, along a few directions: the sum of the unit
   normals of the nearby constraints (weighted by the inverse squared
   clearance), the normal of the nearest one, and the sum turned by +-45
   degrees. A single integrator moves straight along the direction; a
   unicycle turns towards it (or towards its opposite, driving backwards,
   whichever needs less turning) at the rate that aligns it within one
   period, and drives at the chosen speed times the cosine of the remaining
   heading error (so it turns in place first when it faces sideways).

When no candidate passes, the true state is (or is about to be) outside the
tightened set and the coordinator solves the recovery problem of
:mod:`dnmpc_gym.controllers.recovery` instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dnmpc_gym.dynamics import Dynamics, Unicycle

__all__ = ["Backup", "away_directions", "backup_candidates", "SPEED_FRACTIONS"]

#: speeds of the move-away candidates, as fractions of the input bound u~.
SPEED_FRACTIONS = (0.25, 0.5, 1.0)


@dataclass
class Backup:
    """A candidate backup plan: its name and inputs ``(K, m)``."""

    name: str
    inputs: np.ndarray


def _unit(v: np.ndarray) -> np.ndarray | None:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-12 else None


def away_directions(
    position: np.ndarray,
    normals: np.ndarray,
    clearances: np.ndarray,
) -> list[np.ndarray]:
    """Unit directions (position space) that increase the smallest clearances.

    Args:
        position: the agent's position ``(n,)`` (unused except for its size).
        normals: ``(C, n)`` unit vectors along which each constraint's clearance
            grows (away from an obstacle or another agent, towards the
            workspace centre or a neighbour).
        clearances: ``(C,)`` the constraints' clearances, metres (may be negative).
    """
    n = len(position)
    if len(clearances) == 0:
        return []
    order = np.argsort(clearances)
    weights = 1.0 / np.maximum(clearances, 1e-3) ** 2
    out: list[np.ndarray] = []
    combined = _unit(weights @ normals)
    if combined is not None:
        out.append(combined)
    out.append(normals[order[0]])
    if combined is not None and n == 2:
        for angle in (np.pi / 4, -np.pi / 4):
            c, s = np.cos(angle), np.sin(angle)
            out.append(np.array([[c, -s], [s, c]]) @ combined)
    for k in order[1:3]:
        out.append(normals[k])
    unique: list[np.ndarray] = []
    for d in out:
        if all(float(d @ e) < 1 - 1e-6 for e in unique):
            unique.append(d)
    return unique


def _unicycle_plan(dyn: Dynamics, x: np.ndarray, direction: np.ndarray, speed: float, bound: float,
                   K: int, h: float) -> np.ndarray:
    """Turn towards ``direction`` (or its opposite, backwards) and drive at up to ``speed``."""
    target = float(np.arctan2(direction[1], direction[0]))
    forward = np.cos(target - x[2]) >= 0.0
    sign = 1.0 if forward else -1.0
    if not forward:
        target += np.pi
    u = np.zeros((K, 2))
    xk = np.asarray(x, dtype=float).copy()
    for k in range(K):
        err = (target - xk[2] + np.pi) % (2 * np.pi) - np.pi
        omega = float(np.clip(err / h, -bound, bound))
        v = speed * max(np.cos(err), 0.0)
        v = min(v, float(np.sqrt(max(bound * bound - omega * omega, 0.0))))
        u[k] = (sign * v, omega)
        xk = _unicycle_step(xk, sign * v, omega, h)
    return u


def _unicycle_step(x: np.ndarray, v: float, omega: float, h: float) -> np.ndarray:
    """The unicycle's exact motion over ``h`` with constant ``(v, omega)`` (an arc, or a segment).
    Only used to schedule the candidate's next input: the candidate itself is checked with the
    FHOCP's own integration."""
    th = x[2]
    if abs(omega) > 1e-9:
        dx = v / omega * (np.sin(th + omega * h) - np.sin(th))
        dy = -v / omega * (np.cos(th + omega * h) - np.cos(th))
    else:
        dx, dy = v * h * np.cos(th), v * h * np.sin(th)
    return np.array([x[0] + dx, x[1] + dy, th + omega * h])


def backup_candidates(
    dyn: Dynamics,
    x: np.ndarray,
    input_bound: float,
    K: int,
    h: float,
    directions: list[np.ndarray],
) -> list[Backup]:
    """The candidate backup plans in the order they are tried (see the module docstring)."""
    m = dyn.input_dim
    out = [Backup("stop", np.zeros((K, m)))]
    for frac in SPEED_FRACTIONS:
        speed = frac * input_bound
        for d in directions:
            if isinstance(dyn, Unicycle):
                u = _unicycle_plan(dyn, x, d, speed, input_bound, K, h)
            elif m == dyn.position_dim:  # x' = u (single integrator)
                u = np.tile(speed * d, (K, 1))
            else:  # a model without a known move-away law: only the stop
                continue
            out.append(Backup("move_away", u))
    return out


def constraint_normals(
    position: np.ndarray,
    obstacle_centres: np.ndarray,
    obstacle_bounds: np.ndarray,
    workspace_centre: np.ndarray,
    boundary_bound: float,
    others: np.ndarray,
    keep_out: np.ndarray,
    keep_in: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals ``(C, n)`` along which each clearance grows, and the clearances ``(C,)`` (m).

    Args:
        position: the agent's position ``(n,)``.
        obstacle_centres, obstacle_bounds: ``(L, n)`` and ``(L,)``, keep-out distances.
        workspace_centre, boundary_bound: keep-in distance from the workspace centre.
        others: positions ``(S, n)`` of the other agents in the problem;
            ``keep_out`` ``(S,)`` their keep-out distances, ``keep_in`` ``(S,)``
            their keep-in distances (very large for non-neighbours).
    """
    p = np.asarray(position, dtype=float)
    normals, clear = [], []

    def add(delta: np.ndarray, dist_clear: float, outward: bool) -> None:
        u = _unit(delta)
        if u is None:  # on top of the point: any direction; take the first axis
            u = np.eye(len(p))[0]
        normals.append(u if outward else -u)
        clear.append(dist_clear)

    for c, b in zip(obstacle_centres, obstacle_bounds, strict=True):
        d = p - c
        add(d, float(np.linalg.norm(d) - b), True)
    d = p - workspace_centre
    add(d, float(boundary_bound - np.linalg.norm(d)), False)
    for q, bo, bi in zip(others, keep_out, keep_in, strict=True):
        d = p - q
        dist = float(np.linalg.norm(d))
        add(d, dist - float(bo), True)
        if bi < 1e3:  # parked (unused) slots have a huge keep-in bound
            add(d, float(bi) - dist, False)
    return np.array(normals).reshape(-1, len(p)), np.array(clear)
