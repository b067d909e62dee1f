"""What the observations read of the sub-step check, where the continuous check decides the specs.

With the continuous check (:mod:`dnmpc_gym.envs.continuous`), every copy whose period has finite states,
inputs and disturbances gets its clearances, first violating sub-steps, other parties and violation
times from that check, which overwrites the sub-step check's
(:func:`~dnmpc_gym.envs._accel.period_check_into`). Of the sub-step check such a copy then needs only
what the observations and the finish read: the period's finiteness (true: every state is finite), the
distances at the last sub-step and the last positions. :func:`last_substep_into` computes those two
with the sub-step check's own arithmetic (the same numbers bit for bit); :func:`continuous_finite` is
the continuous check's own test of which copies it decides (the same comparisons).
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym._jit import njit_free

__all__ = ["continuous_finite", "last_substep_into"]


@njit_free
def continuous_finite(traj, U, W, j):  # pragma: no cover - jitted
    """Whether every state ``traj[j]``, input ``U[j]`` and disturbance ``W[j]`` of copy row ``j`` is finite:
    the copies the continuous check decides (``x - x`` is NaN otherwise, as in its own test)."""
    for s in range(traj.shape[1]):
        for q in range(traj.shape[2]):
            v = traj[j, s, q]
            if not v - v == 0.0:
                return False
    for q in range(U.shape[1]):
        v = U[j, q]
        if not v - v == 0.0:
            return False
    for s in range(W.shape[1]):
        for q in range(W.shape[2]):
            v = W[j, s, q]
            if not v - v == 0.0:
                return False
    return True


@njit_free
def last_substep_into(traj, j, cidx, targets, D_last, P):  # pragma: no cover - jitted
    """The last positions ``P`` ``(n, N)`` (coordinate-major) and the distances at the last sub-step
    ``D_last`` ``(N, N + L1)`` (to every agent, then to the fixed targets ``targets`` ``(L1, n)``) of copy
    row ``j`` of ``traj`` ``(J, S + 1, sum n_x)``: what :func:`~dnmpc_gym.envs._accel.period_check_into`
    leaves there, by the same operations in the same order."""
    S = traj.shape[1] - 1
    n = cidx.shape[0]
    N = cidx.shape[1]
    L1 = targets.shape[0]
    for k in range(n):
        for i in range(N):
            P[k, i] = traj[j, S, cidx[k, i]]
    for i in range(N):
        x0 = P[0, i]
        for t in range(N):
            d = x0 - P[0, t]
            D_last[i, t] = d * d
        for k in range(1, n):
            xk = P[k, i]
            for t in range(N):
                d = xk - P[k, t]
                D_last[i, t] = D_last[i, t] + d * d
        for o in range(L1):
            d = x0 - targets[o, 0]
            acc = d * d
            for k in range(1, n):
                d = P[k, i] - targets[o, k]
                acc = acc + d * d
            D_last[i, N + o] = acc
        for t in range(N + L1):
            D_last[i, t] = np.sqrt(D_last[i, t])
