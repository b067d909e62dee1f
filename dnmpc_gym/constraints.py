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

Every bound of the package comes from :class:`ConstraintSet` (built from plain
arrays; ``scenario.constraint_set()`` gives a scenario's), and every margin or
tube is applied with :func:`tighten` (``bound + sign * margin``): scenario
validation, the FHOCP rows, the certificate, the guidance, the renderer and
the reports read it; none writes ``r_i + r_j`` by hand.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "Spec",
    "SAFETY_SPECS",
    "SIGN",
    "ConstraintSet",
    "row",
    "tighten",
    "clearance_from_distance",
    "distance_from_clearance",
]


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


def tighten(spec: Spec, bound: Any, margin: Any) -> Any:
    """``bound`` moved by ``margin`` metres to the safe side: ``bound + sign * margin``.

    Keep-out bounds grow, keep-in bounds shrink. Works on numbers, numpy
    arrays and CasADi expressions alike; every tube and margin of the package
    is applied through this one function.
    """
    return bound + margin if SIGN[spec] > 0 else bound - margin


def clearance_from_distance(spec: Spec, distance: Any, bound: Any) -> Any:
    """Signed clearance in metres: positive when ``spec`` holds."""
    return SIGN[spec] * (distance - bound)


def distance_from_clearance(spec: Spec, clearance: Any, bound: Any) -> Any:
    """The distance (metres) whose signed clearance against ``bound`` is ``clearance``."""
    return bound + SIGN[spec] * clearance


def row(spec: Spec, delta: Any, bound: Any) -> Any:
    """Squared-distance constraint row ``sign * (||delta||^2 - bound^2)``, to be kept ``>= 0``.

    ``delta`` is the position difference ``p_i - q`` (CasADi column or numpy
    array with the coordinates on the last axis). No square root, so the row is
    smooth everywhere, including at ``delta = 0``.
    """
    sq = np.sum(delta * delta, axis=-1) if isinstance(delta, np.ndarray) else ca.sumsqr(delta)
    return SIGN[spec] * (sq - bound * bound)


@dataclass(frozen=True)
class SpecViolation:
    """One violated spec for one agent (for infos and error messages)."""

    agent: str
    spec: Spec
    other: str | None
    clearance: float


def _array(value: Any, what: str, shape: tuple[int, ...] | None = None, dtype: Any = float) -> np.ndarray:
    arr = np.array(value, dtype=dtype)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"ConstraintSet {what} must have shape {shape}, got {arr.shape}")
    if dtype is float and not np.all(np.isfinite(arr)):
        raise ValueError(f"ConstraintSet {what} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


class ConstraintSet:
    """The geometric data of a scenario's specs, as arrays, and every bound derived from it.

    Built from plain arrays (no :class:`~dnmpc_gym.scenario.Scenario` needed);
    ``scenario.constraint_set()`` builds (and caches) the one of a scenario.

    Args (N agents, L obstacles, n position dimensions):
        radii: ``(N,)`` r_i, metres.
        sensing_ranges: ``(N,)`` d_i, metres.
        neighbour_mask: ``(N, N)`` bool, ``[i, j]`` true when j is in N_i.
        obstacle_centres: ``(L, n)``; obstacle_radii: ``(L,)`` r_O, metres.
        workspace_centre: ``(n,)``; workspace_radius: r_D, metres.
        agent_names: ``(N,)`` names for messages (default ``agent_0`` ...).
    """

    def __init__(
        self,
        radii: Any,
        sensing_ranges: Any,
        neighbour_mask: Any,
        obstacle_centres: Any,
        obstacle_radii: Any,
        workspace_centre: Any,
        workspace_radius: float,
        agent_names: Sequence[str] | None = None,
    ) -> None:
        self.radii = _array(radii, "radii").reshape(-1)
        n_agents = len(self.radii)
        self.sensing_ranges = _array(sensing_ranges, "sensing_ranges", (n_agents,))
        self.neighbour_mask = _array(neighbour_mask, "neighbour_mask", (n_agents, n_agents), dtype=bool)
        self.workspace_centre = _array(workspace_centre, "workspace_centre").reshape(-1)
        dim = len(self.workspace_centre)
        self.obstacle_radii = _array(obstacle_radii, "obstacle_radii").reshape(-1)
        self.obstacle_centres = _array(
            np.asarray(obstacle_centres, dtype=float).reshape(-1, dim), "obstacle_centres",
            (len(self.obstacle_radii), dim),
        )
        self.workspace_radius = float(workspace_radius)
        if not np.isfinite(self.workspace_radius):
            raise ValueError(f"ConstraintSet workspace_radius must be finite, got {workspace_radius!r}")
        names = tuple(agent_names) if agent_names is not None else tuple(f"agent_{k}" for k in range(n_agents))
        if len(names) != n_agents:
            raise ValueError(f"ConstraintSet got {len(names)} agent_names for {n_agents} radii")
        self.agent_names: tuple[str, ...] = names
        self.obstacle_names: tuple[str, ...] = tuple(f"obstacle_{k}" for k in range(len(self.obstacle_radii)))
        self._base = self.bounds(0.0)

    @property
    def n_agents(self) -> int:
        return len(self.radii)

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
            Spec.AGENTS: tighten(Spec.AGENTS, r[:, None] + r[None, :], m[..., None, None]),
            Spec.NEIGHBOURS: tighten(Spec.NEIGHBOURS, self.sensing_ranges, m[..., None]),
            Spec.OBSTACLES: tighten(Spec.OBSTACLES, r[:, None] + self.obstacle_radii[None, :], m[..., None, None]),
            Spec.BOUNDARY: tighten(Spec.BOUNDARY, self.workspace_radius - r, m[..., None]),
        }

    def agent_bounds(self, i: int, margin: float = 0.0) -> tuple[np.ndarray, float]:
        """Agent i's rows of :meth:`bounds` for the static specs: obstacles ``(L,)`` and the
        boundary (metres), with ``margin`` added on the safe side; the same numbers in O(L)."""
        r = self.radii[i]
        return (tighten(Spec.OBSTACLES, r + self.obstacle_radii, margin),
                float(tighten(Spec.BOUNDARY, self.workspace_radius - r, margin)))

    def pair_bounds(self, i: int, j: int, margin: Any = 0.0) -> tuple[Any, Any]:
        """Agent i's keep-out and keep-in bounds against agent j (metres), tightened by ``margin``.

        ``margin`` (a number or an array, e.g. one value per prediction point)
        is the whole tightening of the pair's row, for instance ``eps + c_i(s)
        + c_j(s)``. The keep-in bound is ``d_i - margin`` when j is in N_i,
        else ``inf`` (no connectivity row).
        """
        keep_out = tighten(Spec.AGENTS, self._base[Spec.AGENTS][i, j], margin)
        if self.neighbour_mask[i, j]:
            keep_in = tighten(Spec.NEIGHBOURS, self._base[Spec.NEIGHBOURS][i], margin)
        else:
            keep_in = np.full(np.shape(margin), np.inf) if np.ndim(margin) else np.inf
        return keep_out, keep_in

    def disc_bounds(self, radius: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Obstacle bounds ``(..., L)`` and boundary bound ``(...)`` for a disc of ``radius`` metres.

        The static specs of any body (an agent with its margin, a formation's
        centroid with its extent): ``r_O + radius`` and ``r_D - radius``.
        """
        rad = np.asarray(radius, dtype=float)
        return (tighten(Spec.OBSTACLES, self.obstacle_radii, rad[..., None]),
                tighten(Spec.BOUNDARY, self.workspace_radius, rad))

    def band_width(self, i: int, j: int) -> float:
        """``d_i - (r_i + r_j)``, metres: the room of agent i's neighbour band for j before tightening
        (Assumption 2 asks it to be positive for every pair)."""
        return float(self._base[Spec.NEIGHBOURS][i] - self._base[Spec.AGENTS][i, j])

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
