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
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.constraints import ConstraintSet
from dnmpc_gym.dynamics import Dynamics, make_dynamics
from dnmpc_gym.scenario_validation import (
    _AGENT_KEYS,
    _SCENARIO_KEYS,
    ScenarioError,
    ScenarioValidation,
    _build,
    _keys,
    _positive,
    _spd,
    _vec,
)
from dnmpc_gym.scenario_validation import _pairs_closer as _pairs_closer  # re-exported

__all__ = ["AgentSpec", "Obstacle", "Workspace", "Scenario", "ScenarioError"]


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
class Scenario(ScenarioValidation):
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
