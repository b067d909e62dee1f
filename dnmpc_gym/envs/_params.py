"""Per-copy parameter arrays of the engine (one scenario's geometry, goals, weights) and the step geometry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dnmpc_gym.constraints import SAFETY_SPECS, Spec
from dnmpc_gym.scenario import Scenario

__all__ = ["CopyParams", "StepGeometry", "scenario_params", "shape_key", "terminate_set"]


def terminate_set(terminate_on: Any) -> frozenset[Spec]:
    """The specs whose violation ends an episode (``"any"``, ``"none"``/``None`` or spec names)."""
    if terminate_on is None or terminate_on == "none":
        return frozenset()
    if terminate_on == "any":
        return frozenset(SAFETY_SPECS)
    if isinstance(terminate_on, (str, Spec)):
        terminate_on = [terminate_on]
    try:
        return frozenset(Spec(s) for s in terminate_on)
    except ValueError as exc:
        raise ValueError(
            f"terminate_on must be 'any', 'none', None or a subset of {[s.value for s in SAFETY_SPECS]}, "
            f"got {terminate_on!r}"
        ) from exc


def shape_key(sc: Scenario) -> tuple:
    """What must agree between the scenarios of one engine: models, obstacle count, h, goal tolerance."""
    return (
        tuple(repr(sorted(d.to_dict().items())) for d in sc.dynamics),
        len(sc.obstacles),
        sc.position_dim,
        float(sc.sampling_time),
    )


class CopyParams:
    """``(B, ...)`` arrays, one row per copy: the scenario-dependent kernel arguments.

    ``offset (B, N, M)``, ``targets (B, L + 1, n)``, ``sensing (B, N)``,
    ``mask (B, N, N)``, ``nb_idx``/``nb_off``/``nvalid (B, N, N - 1)``,
    ``goals (B, N, max n_x)``, ``Wc (B, N, z, z)`` (``blockdiag(Q_i, R_i)``),
    ``start (B, sum n_x)``, ``w_tilde (B, N)``, ``goal_tolerance (B,)``,
    ``max_steps (B,)``, and for the broad phase (:mod:`dnmpc_gym.envs._pairs`)
    ``agent_offset_min (B, N)`` (``min_j`` of the agent-agent offsets
    ``-(r_i + r_j + margin)``, metres) and ``pair_reach (B,)`` (1.25 times the
    larger of the largest sensing range and the largest ``r_i + r_j +
    margin``, metres).
    """

    FIELDS = ("offset", "targets", "sensing", "mask", "nb_idx", "nb_off", "nvalid", "goals", "Wc",
              "start", "w_tilde", "goal_tolerance", "max_steps", "agent_offset_min", "pair_reach")

    def __init__(self, first: dict[str, np.ndarray], num_envs: int) -> None:
        for name in self.FIELDS:
            v = np.asarray(first[name])
            setattr(self, name, np.ascontiguousarray(np.broadcast_to(v, (num_envs, *v.shape))).copy())

    def set(self, b: int, values: dict[str, np.ndarray]) -> None:
        for name in self.FIELDS:
            getattr(self, name)[b] = values[name]

    def kernel_args(self) -> tuple:
        return (self.offset, self.targets, self.sensing, self.mask, self.nb_idx, self.nb_off, self.nvalid,
                self.goals, self.Wc)

    def nbytes(self) -> int:
        return sum(getattr(self, n).nbytes for n in self.FIELDS)


def scenario_params(sc: Scenario, max_steps: int | None) -> dict[str, np.ndarray]:
    """The per-copy arrays of one scenario (see :class:`CopyParams`)."""
    cs = sc.constraint_set()
    lay = cs.layout()
    N = sc.n_agents
    K = N - 1
    names = list(sc.agent_names)
    nidx = np.zeros((N, K), dtype=np.int64)
    nvalid = np.zeros((N, K), dtype=bool)
    for i, a in enumerate(sc.agent_names):
        neigh = [names.index(j) for j in sc.neighbour_sets[a]]
        nidx[i, : len(neigh)] = neigh
        nvalid[i, : len(neigh)] = True
    rows = np.arange(N)[:, None]
    omin = lay.offset[:, lay.block(Spec.AGENTS)].min(axis=1)  # +inf only for N = 1
    nb_start = lay.block(Spec.NEIGHBOURS).start
    nb_off = np.where(nvalid, lay.offset[rows, nb_start + nidx], 0.0)
    dyn = sc.dynamics
    nxmax = max(d.state_dim for d in dyn)
    zmax = max(d.state_dim + d.input_dim for d in dyn)
    goals = np.zeros((N, nxmax))
    Wc = np.zeros((N, zmax, zmax))
    for i, a in enumerate(sc.agents):
        nx, m = a.dynamics.state_dim, a.dynamics.input_dim
        goals[i, :nx] = a.goal
        Wc[i, :nx, :nx] = a.Q
        Wc[i, nx : nx + m, nx : nx + m] = a.R
    return {
        "offset": lay.offset,
        "targets": lay.targets,
        "sensing": cs.sensing_ranges,
        "mask": cs.neighbour_mask,
        "nb_idx": nidx,
        "nb_off": nb_off,
        "nvalid": nvalid.astype(float),
        "goals": goals,
        "Wc": Wc,
        "start": np.concatenate([np.asarray(a.start, float) for a in sc.agents]),
        "w_tilde": np.array([a.disturbance_bound for a in sc.agents], dtype=float),
        "goal_tolerance": np.float64(sc.goal_tolerance),
        "max_steps": np.int64(max_steps or round(sc.duration / sc.sampling_time)),
        "agent_offset_min": omin,
        "pair_reach": np.float64(1.25 * max(float(np.max(cs.sensing_ranges)), float(np.max(-omin)))),
    }


@dataclass
class StepGeometry:
    """What one engine step computed for every copy (arrays with a leading copy axis B).

    Attributes:
        clearance: ``(B, 4, N)`` smallest clearance over the period per spec
            (SAFETY_SPECS order, metres, ``+inf`` where nothing is checked).
        first_substep: ``(B, 4, N)`` first violating sub-step (1..S, -1: none).
        other: ``(B, 4, N)`` other party at that sub-step (agent/obstacle index, -1).
        violation_time: ``(B, 4, N)`` end time of the first violating sub-step
            (s), ``inf`` where the spec holds.
        observations: ``(B, N, width)`` float32.
        errors: ``(B, N, max n_x)`` goal errors at the end state (angles wrapped).
        position_error, heading_error: ``(B, N)`` metres / radians.
        mpc_cost: ``(B, N)`` ``F_i h`` at the period's start with the applied input.
        cost: ``(B, N)`` 1.0 where a spec was violated during the step (at a reset: at the start).
        finite: ``(B,)`` every state of the period finite.
        trajectory: ``(B, S + 1, sum n_x)`` the states at the sub-step boundaries
            (row 0 the period's start); disturbances ``(B, S, sum n_x)``;
            inputs ``(B, sum m)`` (held); dt the sub-step (s).
        per_agent: ``(4, B, N)`` the rows ``position_error, heading_error, cost, mpc_cost`` (the
            same arrays) in one block, for the infos.
        spec_rows: ``(B, 2, N, 4)`` the clearances and violation times per agent (transposed
            copies), and ``spec_violated`` ``(B, N, 4)`` where the clearance is ``<= 0``: for the infos.
    """

    clearance: np.ndarray
    first_substep: np.ndarray
    other: np.ndarray
    violation_time: np.ndarray
    observations: np.ndarray
    errors: np.ndarray
    position_error: np.ndarray
    heading_error: np.ndarray
    mpc_cost: np.ndarray
    finite: np.ndarray
    trajectory: np.ndarray
    disturbances: np.ndarray
    inputs: np.ndarray
    dt: float
    cost: np.ndarray
    per_agent: np.ndarray
    spec_rows: np.ndarray
    spec_violated: np.ndarray
