"""The scenario model: agents, goals, obstacles, workspace and neighbour sets.

A :class:`Scenario` is validated when it is built.  Every failure raises
:class:`ScenarioError` (a ``ValueError``) whose message names the agents or
obstacles and the numbers, e.g. ``"agent_0 and agent_1 start 0.80 m apart,
not more than r_0 + r_1 = 1.00 m (Def. 1, agent-agent collision)"``.

Checks (paper references in brackets):

* every number finite, radii / sensing ranges / input bounds positive,
  disturbance bounds non-negative, cost matrices symmetric positive definite;
* the start configuration is collision-free [Def. 1]: agent-agent,
  agent-obstacle, and inside the workspace;
* the goal configuration is feasible [Def. 4]: collision-free and every
  neighbour pair within the sensing range;
* every agent has at least one neighbour [Assumption 3], and explicitly given
  neighbours are in range at t = 0 (otherwise connectivity fails at once);
* Assumption 2: ``d_i > r_i + r_j`` for every pair is *required* (an agent must
  see another before they can touch, since collision constraints only cover
  agents in range); ``d_i > r_i + r_O`` only *warns*, because obstacles are
  known to every agent a priori (paper Sec. III).
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.constraints import ConstraintSet, Spec, clearance_from_distance
from dnmpc_gym.disturbances import make_disturbance
from dnmpc_gym.dynamics import Dynamics, make_dynamics

__all__ = ["AgentSpec", "Obstacle", "Workspace", "Scenario", "ScenarioError"]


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


@dataclass(frozen=True, eq=False)
class AgentSpec:
    """One agent.

    Args:
        name: PettingZoo agent id, e.g. ``"agent_0"``.
        start: initial state x_i(0) (length ``dynamics.state_dim``; metres, radians).
        goal: desired state x_i,des.
        radius: r_i, metres.
        sensing_range: d_i, metres.
        input_bound: u~_i, bound on the Euclidean norm of the input.
        disturbance_bound: w~_i, bound on ``||w_i||`` assumed by the controller.
        dynamics: a :class:`~dnmpc_gym.dynamics.Dynamics` or its name.
        Q, R, P: running-state, running-input and terminal cost weights
            (``F = e'Qe + u'Ru``, ``V = e'Pe``); scalars or diagonals allowed.
    """

    name: str
    start: Any
    goal: Any
    radius: float = 0.5
    sensing_range: float = 2.0
    input_bound: float = 15.0
    disturbance_bound: float = 0.0
    dynamics: Any = "unicycle"
    Q: Any = None
    R: Any = None
    P: Any = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        dyn = make_dynamics(self.dynamics)
        set_(self, "dynamics", dyn)
        nx, nu = dyn.state_dim, dyn.input_dim
        set_(self, "start", _vec(self.start, f"{self.name} start", nx))
        set_(self, "goal", _vec(self.goal, f"{self.name} goal", nx))
        set_(self, "radius", _positive(self.radius, f"{self.name} radius r_i"))
        set_(self, "sensing_range", _positive(self.sensing_range, f"{self.name} sensing range d_i"))
        set_(self, "input_bound", _positive(self.input_bound, f"{self.name} input bound u~_i"))
        set_(
            self,
            "disturbance_bound",
            _positive(self.disturbance_bound, f"{self.name} disturbance bound w~_i", allow_zero=True),
        )
        set_(self, "Q", _spd(1.0 if self.Q is None else self.Q, nx, f"{self.name} Q"))
        set_(self, "R", _spd(0.01 if self.R is None else self.R, nu, f"{self.name} R"))
        set_(self, "P", _spd(1.0 if self.P is None else self.P, nx, f"{self.name} P"))

    @property
    def position(self) -> np.ndarray:
        return self.start[: self.dynamics.position_dim]

    @property
    def goal_position(self) -> np.ndarray:
        return self.goal[: self.dynamics.position_dim]

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "start": self.start.tolist(),
            "goal": self.goal.tolist(),
            "radius": self.radius,
            "sensing_range": self.sensing_range,
            "input_bound": self.input_bound,
            "disturbance_bound": self.disturbance_bound,
            "dynamics": self.dynamics.to_dict(),
            "Q": np.asarray(self.Q).tolist(),
            "R": np.asarray(self.R).tolist(),
            "P": np.asarray(self.P).tolist(),
        }


@dataclass(frozen=True, eq=False)
class Obstacle:
    """A static ball obstacle B(centre, radius), metres."""

    centre: Any
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec(self.centre, "obstacle centre"))
        object.__setattr__(self, "radius", _positive(self.radius, "obstacle radius r_O"))

    def to_dict(self) -> dict[str, Any]:
        return {"centre": self.centre.tolist(), "radius": self.radius}


@dataclass(frozen=True, eq=False)
class Workspace:
    """The workspace ball B(x_D, r_D), metres."""

    centre: Any
    radius: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "centre", _vec(self.centre, "workspace centre"))
        object.__setattr__(self, "radius", _positive(self.radius, "workspace radius r_D"))

    def to_dict(self) -> dict[str, Any]:
        return {"centre": self.centre.tolist(), "radius": self.radius}


@dataclass(frozen=True, eq=False)
class Scenario:
    """A validated multi-agent navigation task (paper Sec. III).

    Args:
        agents: the agents, in the order of the round-robin.
        obstacles: static ball obstacles (may be empty).
        workspace: the workspace ball.
        margin: the constraint margin eps > 0 of the set Z_i, metres.
        neighbours: ``{agent: [agents]}``, the fixed sets N_i. ``None`` takes
            the paper's default N_i = R_i(0), the agents within d_i at t = 0.
        sampling_time: the control period h, seconds.
        duration: the episode length, seconds (the paper runs 10 s).
        goal_tolerance: an agent within this distance (metres) of its goal
            position counts as arrived.
        disturbance: the default disturbance model name for the environment
            (``"paper"``, ``"ball"``, ``"zero"``).
        name: a label for results and figures.
        metadata: free-form extra data kept in the JSON file.
    """

    agents: Sequence[AgentSpec]
    obstacles: Sequence[Obstacle] = ()
    workspace: Workspace | None = None
    margin: float = 0.01
    neighbours: Mapping[str, Sequence[str]] | None = None
    sampling_time: float = 0.1
    duration: float = 10.0
    goal_tolerance: float = 0.1
    disturbance: str = "zero"
    name: str = "custom"
    metadata: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        agents = tuple(a if isinstance(a, AgentSpec) else AgentSpec(**a) for a in self.agents)
        set_(self, "agents", agents)
        set_(
            self,
            "obstacles",
            tuple(o if isinstance(o, Obstacle) else Obstacle(**o) for o in self.obstacles),
        )
        if self.workspace is None:
            raise ScenarioError("a scenario needs a workspace ball (Workspace(centre, radius))")
        if not isinstance(self.workspace, Workspace):
            set_(self, "workspace", Workspace(**self.workspace))
        set_(self, "margin", _positive(self.margin, "margin eps"))
        set_(self, "sampling_time", _positive(self.sampling_time, "sampling time h"))
        set_(self, "duration", _positive(self.duration, "duration"))
        set_(self, "goal_tolerance", _positive(self.goal_tolerance, "goal tolerance"))
        set_(self, "metadata", dict(self.metadata))
        self._validate_disturbance()
        self._validate_shapes()
        set_(self, "neighbours", self._resolve_neighbours(self.neighbours))
        self._validate_geometry()

    # -- derived ----------------------------------------------------------
    @property
    def n_agents(self) -> int:
        return len(self.agents)

    @property
    def agent_names(self) -> tuple[str, ...]:
        return tuple(a.name for a in self.agents)

    @property
    def position_dim(self) -> int:
        return self.agents[0].dynamics.position_dim

    @property
    def neighbour_sets(self) -> dict[str, tuple[str, ...]]:
        """N_i for every agent (resolved, tuples of names)."""
        return dict(self.neighbours)  # type: ignore[arg-type]

    def agent(self, name: str) -> AgentSpec:
        for a in self.agents:
            if a.name == name:
                return a
        raise KeyError(f"no agent {name!r} in scenario {self.name!r}; agents: {list(self.agent_names)}")

    def start_positions(self) -> np.ndarray:
        return np.array([a.position for a in self.agents])

    def goal_positions(self) -> np.ndarray:
        return np.array([a.goal_position for a in self.agents])

    def constraint_set(self) -> ConstraintSet:
        """The :class:`~dnmpc_gym.constraints.ConstraintSet` of this scenario (built once, cached)."""
        cs = self.__dict__.get("_constraint_set")
        if cs is None:
            names = self.agent_names
            index = {name: k for k, name in enumerate(names)}
            mask = np.zeros((self.n_agents, self.n_agents), dtype=bool)
            for name, neigh in self.neighbour_sets.items():
                for other in neigh:
                    mask[index[name], index[other]] = True
            cs = ConstraintSet(
                radii=[a.radius for a in self.agents],
                sensing_ranges=[a.sensing_range for a in self.agents],
                neighbour_mask=mask,
                obstacle_centres=np.array([o.centre for o in self.obstacles], dtype=float).reshape(
                    -1, self.position_dim
                ),
                obstacle_radii=[o.radius for o in self.obstacles],
                workspace_centre=self.workspace.centre,
                workspace_radius=self.workspace.radius,
                agent_names=names,
            )
            object.__setattr__(self, "_constraint_set", cs)
        return cs

    def replace(self, **changes: Any) -> Scenario:
        """A copy with some fields changed (validated again)."""
        data = {
            "agents": self.agents,
            "obstacles": self.obstacles,
            "workspace": self.workspace,
            "margin": self.margin,
            "neighbours": self.neighbours if "agents" not in changes else None,
            "sampling_time": self.sampling_time,
            "duration": self.duration,
            "goal_tolerance": self.goal_tolerance,
            "disturbance": self.disturbance,
            "name": self.name,
            "metadata": self.metadata,
        }
        data.update(changes)
        return Scenario(**data)

    # -- validation -------------------------------------------------------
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

    # -- serialisation ----------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "agents": [a.to_dict() for a in self.agents],
            "obstacles": [o.to_dict() for o in self.obstacles],
            "workspace": self.workspace.to_dict(),
            "margin": self.margin,
            "neighbours": {k: list(v) for k, v in self.neighbours.items()},  # type: ignore[union-attr]
            "sampling_time": self.sampling_time,
            "duration": self.duration,
            "goal_tolerance": self.goal_tolerance,
            "disturbance": self.disturbance,
            "metadata": dict(self.metadata),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Scenario:
        """A scenario from :meth:`to_dict`'s layout.

        Raises:
            ScenarioError: not a mapping, a required key missing (``agents``,
                ``workspace``; per agent ``name``, ``start``, ``goal``; per
                obstacle ``centre``, ``radius``), an unknown key, or any check of
                the scenario failing. The message names the entry and the key.
        """
        if not isinstance(data, Mapping):
            raise ScenarioError(f"a scenario must be a JSON object (mapping), got {type(data).__name__}")
        data = dict(data)
        _keys(data, "scenario", {"agents", "workspace"}, _SCENARIO_KEYS)
        agents = data["agents"]
        if isinstance(agents, (str, bytes, Mapping)) or not isinstance(agents, Sequence):
            raise ScenarioError(f"scenario 'agents' must be a list of agent objects, got {type(agents).__name__}")
        parsed = []
        for k, a in enumerate(agents):
            what = f"agents[{k}]" + (f" ({a.get('name')!r})" if isinstance(a, Mapping) and "name" in a else "")
            _keys(a, what, {"name", "start", "goal"}, _AGENT_KEYS)
            parsed.append(_build(AgentSpec, a, what))
        data["agents"] = parsed
        obstacles = data.get("obstacles", [])
        if isinstance(obstacles, (str, bytes, Mapping)) or not isinstance(obstacles, Sequence):
            raise ScenarioError(f"scenario 'obstacles' must be a list, got {type(obstacles).__name__}")
        for k, o in enumerate(obstacles):
            _keys(o, f"obstacles[{k}]", {"centre", "radius"}, {"centre", "radius"})
        data["obstacles"] = [_build(Obstacle, o, f"obstacles[{k}]") for k, o in enumerate(obstacles)]
        _keys(data["workspace"], "workspace", {"centre", "radius"}, {"centre", "radius"})
        data["workspace"] = _build(Workspace, data["workspace"], "workspace")
        return _build(cls, data, "scenario")

    def save(self, path: str | Path) -> Path:
        """Write the scenario as JSON."""
        path = Path(path)
        path.write_text(json.dumps(self.to_dict(), indent=2))
        return path

    @classmethod
    def load(cls, path: str | Path) -> Scenario:
        """Read a scenario written by :meth:`save`.

        Raises:
            ScenarioError: the file is not JSON, is nested too deeply to parse, or
                does not describe a valid scenario (see :meth:`from_dict`).
        """
        text = Path(path).read_text()
        try:
            data = json.loads(text)
        except RecursionError as exc:
            raise ScenarioError(f"{path}: JSON nested too deeply to be a scenario") from exc
        except json.JSONDecodeError as exc:
            raise ScenarioError(f"{path}: not valid JSON: {exc}") from exc
        try:
            return cls.from_dict(data)
        except RecursionError as exc:
            raise ScenarioError(f"{path}: a value is nested too deeply") from exc

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Scenario) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(json.dumps(self.to_dict(), sort_keys=True))

    def __repr__(self) -> str:
        return (
            f"Scenario(name={self.name!r}, agents={self.n_agents}, obstacles={len(self.obstacles)}, "
            f"dim={self.position_dim}, h={self.sampling_time} s, duration={self.duration} s)"
        )

    @property
    def dynamics(self) -> tuple[Dynamics, ...]:
        return tuple(a.dynamics for a in self.agents)
