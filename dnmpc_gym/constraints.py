"""The paper's safety specifications, written once (paper Problem 1, set Z_i).

Every part of the project uses this module:

* the environment checks the *untightened* specs (``margin=0``) on the true
  system at every integration sub-step (:meth:`ConstraintSet.clearances`);
* the DNMPC puts the *tightened* set (``margin = eps + c(s)``) into each
  agent's FHOCP as squared-distance rows (:func:`row`);
* the safety filter is the same FHOCP with another cost;
* evaluation reports the same clearances.

Each of the four safety specs is a distance between the agent's position and a
point (another agent, an obstacle centre, the workspace centre) compared with a
bound:

=============  ==========  ====================================  =========
spec           sense       bound (metres)                        against
=============  ==========  ====================================  =========
``agents``     keep out    r_i + r_j + margin                    every j != i
``neighbours`` keep in     d_i - margin                          j in N_i
``obstacles``  keep out    r_i + r_O + margin                    every obstacle
``boundary``   keep in     r_D - r_i - margin                    workspace centre
=============  ==========  ====================================  =========

The signed *clearance* ``sign * (distance - bound)`` (``sign = +1`` keep out,
``-1`` keep in) is positive when the spec holds, in metres. The paper's specs
are strict inequalities, so a clearance ``<= 0`` is a violation. The CasADi
rows use the same bound squared, ``sign * (||p - q||^2 - bound^2) >= 0``, which
has the sign of the clearance and no square root.

The controller's collision rows cover the agents in range, ``R_i(t_k) = {j :
||x_i - x_j|| < d_i}`` (paper Sec. III); the environment checks every pair.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    from dnmpc_gym.scenario import Scenario

__all__ = ["Spec", "SAFETY_SPECS", "SIGN", "ConstraintSet", "row", "clearance_from_distance"]


class Spec(str, Enum):
    """The four safety specifications (paper Problem 1, items 2-5)."""

    AGENTS = "agents"
    NEIGHBOURS = "neighbours"
    OBSTACLES = "obstacles"
    BOUNDARY = "boundary"

    def __str__(self) -> str:  # "agents", not "Spec.AGENTS", in messages and JSON
        return self.value


SAFETY_SPECS: tuple[Spec, ...] = (Spec.AGENTS, Spec.NEIGHBOURS, Spec.OBSTACLES, Spec.BOUNDARY)

#: +1 for keep-out specs (distance must exceed the bound), -1 for keep-in specs.
SIGN: dict[Spec, int] = {Spec.AGENTS: 1, Spec.NEIGHBOURS: -1, Spec.OBSTACLES: 1, Spec.BOUNDARY: -1}


def clearance_from_distance(spec: Spec, distance: Any, bound: Any) -> Any:
    """Signed clearance in metres: positive when ``spec`` holds."""
    return SIGN[spec] * (distance - bound)


def row(spec: Spec, delta: Any, bound: Any) -> Any:
    """Squared-distance constraint row ``sign * (||delta||^2 - bound^2)``, to be kept ``>= 0``.

    ``delta`` is the position difference ``p_i - q`` (CasADi column or numpy
    array with the coordinates on the last axis). No square root, so the row is
    smooth everywhere, including at ``delta = 0``.
    """
    if isinstance(delta, np.ndarray):
        sq = np.sum(delta * delta, axis=-1)
    else:
        import casadi as ca

        sq = ca.sumsqr(delta)
    return SIGN[spec] * (sq - bound * bound)


@dataclass(frozen=True)
class SpecViolation:
    """One violated spec for one agent (for infos and error messages)."""

    agent: str
    spec: Spec
    other: str | None
    clearance: float


class ConstraintSet:
    """The geometric data of a scenario's specs, as arrays, with numeric checks.

    Args:
        scenario: the :class:`~dnmpc_gym.scenario.Scenario`.

    Attributes (N agents, L obstacles, n position dimensions):
        radii: ``(N,)`` r_i, metres.
        sensing_ranges: ``(N,)`` d_i, metres.
        neighbour_mask: ``(N, N)`` bool, ``[i, j]`` true when j is in N_i.
        obstacle_centres: ``(L, n)``; obstacle_radii: ``(L,)``.
        workspace_centre: ``(n,)``; workspace_radius: float.
    """

    def __init__(self, scenario: Scenario) -> None:
        self.agent_names: tuple[str, ...] = scenario.agent_names
        self.radii = np.array([a.radius for a in scenario.agents], dtype=float)
        self.sensing_ranges = np.array([a.sensing_range for a in scenario.agents], dtype=float)
        n = len(self.radii)
        index = {name: k for k, name in enumerate(self.agent_names)}
        mask = np.zeros((n, n), dtype=bool)
        for name, neigh in scenario.neighbour_sets.items():
            for other in neigh:
                mask[index[name], index[other]] = True
        self.neighbour_mask = mask
        dim = scenario.position_dim
        self.obstacle_centres = np.array(
            [o.centre for o in scenario.obstacles], dtype=float
        ).reshape(-1, dim)
        self.obstacle_radii = np.array([o.radius for o in scenario.obstacles], dtype=float)
        self.workspace_centre = np.asarray(scenario.workspace.centre, dtype=float)
        self.workspace_radius = float(scenario.workspace.radius)
        self.obstacle_names: tuple[str, ...] = tuple(
            f"obstacle_{k}" for k in range(len(self.obstacle_radii))
        )

    # -- bounds -----------------------------------------------------------
    def bounds(self, margin: float | np.ndarray = 0.0) -> dict[Spec, np.ndarray]:
        """Distance bounds of each spec, metres, with ``margin`` added on the safe side.

        Returns ``agents``: ``(N, N)``, ``neighbours``: ``(N,)`` (for j in N_i),
        ``obstacles``: ``(N, L)``, ``boundary``: ``(N,)``. ``margin`` may be an
        array, whose axes then lead: a tightening per prediction step of shape
        ``(K,)`` gives ``agents`` ``(K, N, N)``, ``neighbours`` ``(K, N)`` and
        so on (a ``(K, 1)`` margin gives ``(K, 1, N, N)``).
        """
        m = np.asarray(margin, dtype=float)
        r = self.radii
        return {
            Spec.AGENTS: (r[:, None] + r[None, :]) + m[..., None, None],
            Spec.NEIGHBOURS: self.sensing_ranges - m[..., None],
            Spec.OBSTACLES: (r[:, None] + self.obstacle_radii[None, :]) + m[..., None, None],
            Spec.BOUNDARY: (self.workspace_radius - r) - m[..., None],
        }

    # -- distances --------------------------------------------------------
    def distances(self, positions: np.ndarray) -> dict[str, np.ndarray]:
        """Distances for positions of shape ``(..., N, n)``: pairs ``(..., N, N)``,
        obstacles ``(..., N, L)``, workspace centre ``(..., N)``, metres."""
        p = np.asarray(positions, dtype=float)
        diff = p[..., :, None, :] - p[..., None, :, :]
        pair = np.sqrt(np.einsum("...ijk,...ijk->...ij", diff, diff))
        od = p[..., :, None, :] - self.obstacle_centres
        obst = np.sqrt(np.einsum("...ijk,...ijk->...ij", od, od))
        bd = p - self.workspace_centre
        bnd = np.sqrt(np.einsum("...ik,...ik->...i", bd, bd))
        return {"pairs": pair, "obstacles": obst, "boundary": bnd}

    def in_range(self, positions: np.ndarray) -> np.ndarray:
        """``(N, N)`` bool: ``[i, j]`` true when j is in R_i (closer than d_i), i != j."""
        pair = self.distances(positions)["pairs"]
        out = pair < self.sensing_ranges[:, None]
        np.fill_diagonal(out, False)
        return out

    def clearances(
        self, positions: np.ndarray, margin: float = 0.0
    ) -> dict[Spec, tuple[np.ndarray, np.ndarray]]:
        """Smallest signed clearance per agent and spec, with the index of the other party.

        Args:
            positions: ``(..., N, n)`` (e.g. ``(S, N, n)`` for S sub-steps).
            margin: added to every bound on the safe side (0 for the true specs).

        Returns:
            ``{spec: (clearance, other)}`` with ``clearance`` of shape ``(..., N)``
            in metres (``+inf`` where the spec has nothing to check, e.g. no
            obstacles) and ``other`` the index of the closest agent or obstacle
            (``-1`` for the boundary or where there is nothing).
        """
        d = self.distances(positions)
        b = self.bounds(margin)
        n = len(self.radii)
        out: dict[Spec, tuple[np.ndarray, np.ndarray]] = {}
        eye = np.eye(n, dtype=bool)

        agents = clearance_from_distance(Spec.AGENTS, d["pairs"], b[Spec.AGENTS])
        agents = np.where(eye, np.inf, agents)
        out[Spec.AGENTS] = _min_with_arg(agents)

        neigh = clearance_from_distance(Spec.NEIGHBOURS, d["pairs"], b[Spec.NEIGHBOURS][..., :, None])
        neigh = np.where(self.neighbour_mask, neigh, np.inf)
        out[Spec.NEIGHBOURS] = _min_with_arg(neigh)

        obst = clearance_from_distance(Spec.OBSTACLES, d["obstacles"], b[Spec.OBSTACLES])
        out[Spec.OBSTACLES] = _min_with_arg(obst)

        bnd = clearance_from_distance(Spec.BOUNDARY, d["boundary"], b[Spec.BOUNDARY])
        out[Spec.BOUNDARY] = (bnd, np.full(bnd.shape, -1, dtype=int))
        return out

    def violations(self, positions: np.ndarray, margin: float = 0.0) -> list[SpecViolation]:
        """Every violated spec at one configuration ``(N, n)``, worst first."""
        found: list[SpecViolation] = []
        for spec, (c, other) in self.clearances(positions, margin).items():
            for i in np.flatnonzero(c <= 0.0):
                found.append(
                    SpecViolation(self.agent_names[i], spec, self.other_name(spec, int(other[i])), float(c[i]))
                )
        return sorted(found, key=lambda v: v.clearance)

    def other_name(self, spec: Spec, index: int) -> str | None:
        """Name of the other party of a clearance (an agent, an obstacle or ``None``)."""
        if index < 0:
            return None
        if spec in (Spec.AGENTS, Spec.NEIGHBOURS):
            return self.agent_names[index]
        if spec is Spec.OBSTACLES:
            return self.obstacle_names[index]
        return None


def _min_with_arg(values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Min over the last axis and its argmin (``-1`` where the axis is empty)."""
    if values.shape[-1] == 0:
        shape = values.shape[:-1]
        return np.full(shape, np.inf), np.full(shape, -1, dtype=int)
    arg = np.argmin(values, axis=-1)
    val = np.take_along_axis(values, arg[..., None], axis=-1)[..., 0]
    arg = np.where(np.isfinite(val), arg, -1)
    return val, arg


@dataclass(frozen=True)
class ClearanceLayout:
    """The flat clearance layout of a constraint set: every (agent, constraint) pair as one column.

    Built by :meth:`ConstraintSet.layout`. With N agents, L obstacles and
    ``T = N + L + 1`` distance *targets* (the other agents, the obstacle
    centres, the workspace centre), each agent has ``M = 2N + L + 1``
    constraint columns, in :data:`SAFETY_SPECS` order: N agent-agent, N
    connectivity (j in N_i), L obstacle, 1 boundary. The clearance of column
    ``c`` for agent ``i`` at distance ``D[i, source[c]]`` (metres) is
    ``sign[c] * D[i, source[c]] + offset[i, c]``; ``offset`` is ``+inf`` where
    nothing is checked (``i = j``, ``j`` not in ``N_i``). ``sign * D + (-sign *
    bound)`` equals ``sign * (D - bound)`` exactly for ``sign = +-1``, so the
    numbers agree with :meth:`ConstraintSet.clearances` up to the rounding of
    the distance itself.

    Attributes:
        offset: ``(N, M)`` float, ``-sign * bound`` (``+inf``: nothing to check).
        sign: ``(M,)`` float, +1 keep out, -1 keep in.
        source: ``(M,)`` int, the distance target each column reads.
        starts, ends: ``(4,)`` int, the column range of each spec.
        party: ``(M,)`` int, the other party of each column (agent or obstacle
            index, -1 for the boundary).
        targets: ``(L + 1, n)`` the fixed targets (obstacle centres, then the
            workspace centre).
        margin: the margin added to every bound on the safe side (metres).
    """

    offset: np.ndarray
    sign: np.ndarray
    source: np.ndarray
    starts: np.ndarray
    ends: np.ndarray
    party: np.ndarray
    targets: np.ndarray
    margin: float

    @property
    def n_agents(self) -> int:
        return int(self.offset.shape[0])

    @property
    def n_obstacles(self) -> int:
        return int(self.targets.shape[0]) - 1

    def block(self, spec: Spec) -> slice:
        """The columns of ``spec``."""
        k = SAFETY_SPECS.index(Spec(spec))
        return slice(int(self.starts[k]), int(self.ends[k]))


def _layout(cs: ConstraintSet, margin: float = 0.0) -> ClearanceLayout:
    N = len(cs.radii)
    L = len(cs.obstacle_radii)
    n = cs.workspace_centre.size
    b = cs.bounds(margin)
    off_a = -SIGN[Spec.AGENTS] * b[Spec.AGENTS]
    np.fill_diagonal(off_a, np.inf)
    off_n = np.broadcast_to(-SIGN[Spec.NEIGHBOURS] * b[Spec.NEIGHBOURS][:, None], (N, N)).copy()
    off_n[~cs.neighbour_mask] = np.inf
    off_o = -SIGN[Spec.OBSTACLES] * b[Spec.OBSTACLES].reshape(N, L)
    off_b = -SIGN[Spec.BOUNDARY] * b[Spec.BOUNDARY][:, None]
    sizes = [N, N, L, 1]
    signs = [SIGN[s] for s in SAFETY_SPECS]
    ends = np.cumsum(sizes).astype(np.int64)
    return ClearanceLayout(
        offset=np.ascontiguousarray(np.concatenate([off_a, off_n, off_o, off_b], axis=1), dtype=float),
        sign=np.concatenate([np.full(k, float(s)) for k, s in zip(sizes, signs, strict=True)]),
        source=np.concatenate([np.arange(N), np.arange(N), N + np.arange(L), [N + L]]).astype(np.int64),
        starts=(ends - np.array(sizes)).astype(np.int64),
        ends=ends,
        party=np.concatenate([np.arange(N), np.arange(N), np.arange(L), [-1]]).astype(np.int64),
        targets=np.ascontiguousarray(
            np.concatenate([cs.obstacle_centres.reshape(L, n), cs.workspace_centre.reshape(1, n)], axis=0),
            dtype=float,
        ),
        margin=float(margin),
    )


def _constraint_set_layout(self: ConstraintSet, margin: float = 0.0) -> ClearanceLayout:
    """The flat clearance layout (:class:`ClearanceLayout`) with ``margin`` added on the safe side."""
    return _layout(self, margin)


ConstraintSet.layout = _constraint_set_layout  # type: ignore[attr-defined]
__all__ += ["ClearanceLayout"]
