"""The checks of a scenario: its fields, its neighbour sets and its geometry (a part of :class:`~dnmpc_gym.scenario.Scenario`).

The field checks (finite numbers, positive radii and bounds, SPD cost matrices, the JSON keys)
and :class:`ScenarioValidation`, the checks of the whole scenario (Def. 1 at the starts and goals,
Def. 4, Assumptions 2 and 3) that :class:`~dnmpc_gym.scenario.Scenario` runs when it is built;
every failure raises :class:`ScenarioError`. The list of checks is in :mod:`dnmpc_gym.scenario`.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.constraints import Spec, clearance_from_distance
from dnmpc_gym.disturbances import make_disturbance

__all__ = ["ScenarioError", "ScenarioValidation"]


class ScenarioError(ValueError):
    """An infeasible or malformed scenario."""


_SCENARIO_KEYS = {"name", "agents", "obstacles", "workspace", "margin", "neighbours", "sampling_time", "duration",
                  "goal_tolerance", "disturbance", "metadata"}
_AGENT_KEYS = {"name", "start", "goal", "radius", "sensing_range", "input_bound", "disturbance_bound", "dynamics",
               "Q", "R", "P"}


def _keys(entry: Any, what: str, required: set[str], allowed: set[str]) -> None:
    """Check that ``entry`` is a mapping with the ``required`` keys and no key outside ``allowed``."""
    if not isinstance(entry, Mapping):
        raise ScenarioError(f"{what} must be a JSON object (mapping), got {type(entry).__name__}")
    missing = sorted(required - set(entry))
    if missing:
        raise ScenarioError(f"{what} is missing required key(s) {missing}; it has {sorted(map(str, entry))}")
    unknown = sorted(set(map(str, entry)) - allowed)
    if unknown:
        raise ScenarioError(f"{what} has unknown key(s) {unknown}; allowed: {sorted(allowed)}")


def _build(cls: type, entry: Mapping[str, Any], what: str) -> Any:
    """``cls(**entry)`` with malformed values reported as :class:`ScenarioError` naming ``what``."""
    try:
        return cls(**entry)
    except ScenarioError:
        raise
    except (TypeError, ValueError, AttributeError, KeyError) as exc:
        raise ScenarioError(f"{what}: {exc}") from exc


def _vec(value: Any, what: str, length: int | None = None) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if length is not None and arr.shape != (length,):
        raise ScenarioError(f"{what} must have length {length}, got shape {np.shape(value)}")
    if not np.all(np.isfinite(arr)):
        raise ScenarioError(f"{what} must be finite, got {arr.tolist()}")
    arr.setflags(write=False)
    return arr


def _positive(value: Any, what: str, allow_zero: bool = False) -> float:
    v = float(value)
    if not np.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        sign = "non-negative" if allow_zero else "positive"
        raise ScenarioError(f"{what} must be finite and {sign}, got {value!r}")
    return v


def _spd(value: Any, size: int, what: str) -> np.ndarray:
    mat = np.asarray(value, dtype=float)
    if mat.ndim == 0:
        mat = float(mat) * np.eye(size)
    elif mat.ndim == 1:
        mat = np.diag(mat)
    if mat.shape != (size, size):
        raise ScenarioError(f"{what} must be {size}x{size}, got shape {mat.shape}")
    if not np.all(np.isfinite(mat)):
        raise ScenarioError(f"{what} must be finite")
    if not np.allclose(mat, mat.T, atol=1e-12):
        raise ScenarioError(f"{what} must be symmetric")
    lam = float(np.linalg.eigvalsh(mat).min())
    if lam <= 0:
        raise ScenarioError(f"{what} must be positive definite, smallest eigenvalue {lam:.3g}")
    mat = mat.copy()
    mat.setflags(write=False)
    return mat


def _pairs_closer(
    pos: np.ndarray, radius: np.ndarray, reach: np.ndarray | None = None, strict: bool = True
) -> list[list[int]]:
    """Per agent i, the agents j != i (increasing) with ``||p_i - p_j|| < radius_i + reach_j``
    (``<=`` when not ``strict``; ``reach`` 0 by default), found with a k-d tree."""
    reach = np.zeros(len(pos)) if reach is None else reach
    tree = cKDTree(pos)
    balls = tree.query_ball_point(pos, r=radius + float(np.max(reach)))
    out = []
    for i, ball in enumerate(balls):
        ball = np.asarray(sorted(ball), dtype=np.intp)
        d = np.linalg.norm(pos[ball] - pos[i], axis=1)
        lim = radius[i] + reach[ball]
        keep = (d < lim) if strict else (d <= lim)
        out.append([int(j) for j in ball[keep] if j != i])
    return out


class ScenarioValidation:
    """The checks of the whole scenario, run by ``Scenario.__post_init__`` (a part of the scenario)."""

    def _validate_shapes(self) -> None:
        if len(self.agents) < 2:
            raise ScenarioError(f"a scenario needs N >= 2 agents, got {len(self.agents)}")
        names = [a.name for a in self.agents]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ScenarioError(f"agent names must be unique, repeated: {dup}")
        dims = {a.dynamics.position_dim for a in self.agents}
        if len(dims) != 1:
            raise ScenarioError(f"all agents must share one position dimension, got {sorted(dims)}")
        dim = dims.pop()
        if self.workspace.centre.shape != (dim,):
            raise ScenarioError(
                f"workspace centre has {self.workspace.centre.size} coordinates, agents move in R^{dim}"
            )
        for k, o in enumerate(self.obstacles):
            if o.centre.shape != (dim,):
                raise ScenarioError(f"obstacle_{k} centre has {o.centre.size} coordinates, agents move in R^{dim}")
        if not 0 < self.sampling_time < self.duration:
            raise ScenarioError(
                f"sampling time h = {self.sampling_time} s must be shorter than the duration {self.duration} s"
            )

    def _validate_disturbance(self) -> None:
        """The ``disturbance`` field must name a model :func:`make_disturbance` knows."""
        if not isinstance(self.disturbance, str):
            raise ScenarioError(
                f"disturbance must be a model name (e.g. 'paper', 'ball', 'zero'), got {self.disturbance!r}; "
                f"pass a Disturbance object to the env or the controller instead"
            )
        try:
            make_disturbance(self.disturbance)
        except (ValueError, TypeError) as exc:
            raise ScenarioError(f"scenario {self.name!r}: disturbance: {exc}") from exc

    def _resolve_neighbours(self, given: Mapping[str, Sequence[str]] | None) -> dict[str, tuple[str, ...]]:
        names = self.agent_names
        index = {name: k for k, name in enumerate(names)}
        pos = self.start_positions()
        out: dict[str, tuple[str, ...]] = {}
        if given is None:
            within = _pairs_closer(pos, np.array([a.sensing_range for a in self.agents]), strict=True)
            for i, a in enumerate(self.agents):
                out[a.name] = tuple(names[j] for j in within[i])
        else:
            unknown = sorted(set(given) - set(names))
            if unknown:
                raise ScenarioError(f"neighbour sets name unknown agents {unknown}; agents: {list(names)}")
            for i, a in enumerate(self.agents):
                raw = given.get(a.name, ())
                if isinstance(raw, (str, bytes)) or not isinstance(raw, Sequence):
                    raise ScenarioError(f"{a.name}'s neighbours must be a list of agent names, got {raw!r}")
                neigh = tuple(raw)
                repeated = sorted({o for o in neigh if neigh.count(o) > 1})
                if repeated:
                    raise ScenarioError(f"{a.name}'s neighbours name {repeated} more than once: {list(neigh)}")
                for other in neigh:
                    if other not in index:
                        raise ScenarioError(f"{a.name}'s neighbour {other!r} is not an agent; agents: {list(names)}")
                    if other == a.name:
                        raise ScenarioError(f"{a.name} cannot be its own neighbour")
                    j = index[other]
                    dist = float(np.linalg.norm(pos[i] - pos[j]))
                    if dist >= a.sensing_range:
                        raise ScenarioError(
                            f"{a.name} and its neighbour {other} start {dist:.2f} m apart, not less than "
                            f"{a.name}'s sensing range d = {a.sensing_range:.2f} m (connectivity fails at t = 0)"
                        )
                out[a.name] = neigh
        lonely = [n for n, s in out.items() if not s]
        if lonely:
            raise ScenarioError(
                f"{', '.join(lonely)} {'has' if len(lonely) == 1 else 'have'} no neighbour "
                f"(Assumption 3: every N_i must be non-empty; N_i = agents within d_i at t = 0)"
            )
        return out

    def _validate_geometry(self) -> None:
        """Def. 1 at the starts and goals, Def. 4 and Assumption 2, all from the constraint set's bounds.

        O(N log N): the agent pairs that can collide are found with a k-d tree, the neighbour
        pairs are listed; the error raised is the first one the loop "for i: boundary, agents
        j > i, obstacles" would meet."""
        cs = self.constraint_set()
        agents = self.agents
        b = cs.bounds(0.0)
        reach = 2.0 * float(cs.radii.max())  # r_i + r_j <= reach
        for which, pos in (("start", self.start_positions()), ("goal", self.goal_positions())):
            bd = np.linalg.norm(pos - cs.workspace_centre, axis=1)
            bnd = clearance_from_distance(Spec.BOUNDARY, bd, b[Spec.BOUNDARY])
            od = np.linalg.norm(pos[:, None, :] - cs.obstacle_centres[None], axis=-1)
            obst = clearance_from_distance(Spec.OBSTACLES, od, b[Spec.OBSTACLES])
            pi, pj = cKDTree(pos).query_pairs(reach, output_type="ndarray").reshape(-1, 2).T
            pd = np.linalg.norm(pos[pi] - pos[pj], axis=1)
            hit = clearance_from_distance(Spec.AGENTS, pd, b[Spec.AGENTS][pi, pj]) <= 0
            bad = (bnd <= 0) | (obst <= 0).any(axis=1)
            bad[pi[hit]] = True
            if not bad.any():
                continue
            i = int(np.argmax(bad))
            a = agents[i]
            if bnd[i] <= 0:
                raise ScenarioError(
                    f"{a.name}'s {which} is {bd[i]:.2f} m from the workspace centre, not less than "
                    f"r_D - r_i = {b[Spec.BOUNDARY][i]:.2f} m (Def. 1, boundary)"
                )
            mine = hit & (pi == i)
            if mine.any():
                k = int(np.argmin(np.where(mine, pj, len(agents))))
                j = int(pj[k])
                raise ScenarioError(
                    f"{a.name} and {agents[j].name} {which} {pd[k]:.2f} m apart, not more than "
                    f"r_i + r_j = {b[Spec.AGENTS][i, j]:.2f} m (Def. 1, agent-agent collision)"
                )
            k = int(np.argmax(obst[i] <= 0))
            raise ScenarioError(
                f"{a.name}'s {which} is {od[i, k]:.2f} m from {cs.obstacle_names[k]}, not more "
                f"than r_i + r_O = {b[Spec.OBSTACLES][i, k]:.2f} m (Def. 1, obstacle collision)"
            )
        # Def. 4 item 2: neighbours within range at the goals (the neighbour pairs only).
        goals = self.goal_positions()
        ni, nj = np.nonzero(cs.neighbour_mask)
        gd = np.linalg.norm(goals[ni] - goals[nj], axis=1)
        neigh = clearance_from_distance(Spec.NEIGHBOURS, gd, b[Spec.NEIGHBOURS][ni])
        for k in np.flatnonzero(neigh <= 0)[:1]:
            i, j = int(ni[k]), int(nj[k])
            raise ScenarioError(
                f"goals of {agents[i].name} and its neighbour {agents[j].name} are {gd[k]:.2f} m apart, "
                f"not less than d = {b[Spec.NEIGHBOURS][i]:.2f} m (Def. 4: infeasible desired configuration)"
            )
        # Assumption 2: the neighbour band of every pair and every obstacle is non-empty.
        band = b[Spec.NEIGHBOURS][:, None] - b[Spec.AGENTS]  # cs.band_width(i, j) for every pair
        np.fill_diagonal(band, np.inf)
        for i, j in zip(*np.nonzero(band <= 0), strict=True):
            a, other = agents[i], agents[j]
            raise ScenarioError(
                f"{a.name}'s sensing range d = {a.sensing_range:.2f} m is not more than "
                f"r_i + r_j = {b[Spec.AGENTS][i, j]:.2f} m with {other.name} (Assumption 2): "
                f"it could touch {other.name} before seeing it"
            )
        for i, a in enumerate(agents):
            for k in np.flatnonzero(b[Spec.NEIGHBOURS][i] <= b[Spec.OBSTACLES][i]):
                warnings.warn(
                    f"{a.name}'s sensing range d = {a.sensing_range:.2f} m is not more than "
                    f"r_i + r_O = {b[Spec.OBSTACLES][i, k]:.2f} m for {cs.obstacle_names[k]} (Assumption 2); "
                    f"accepted because obstacles are known to every agent a priori",
                    stacklevel=4,  # _validate_geometry < __post_init__ < __init__ < the caller
                )
