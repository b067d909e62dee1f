"""The PettingZoo parallel env ``navigation_v0``: the B = 1 view of :class:`~dnmpc_gym.envs.engine.Engine`.

See :mod:`dnmpc_gym.envs.navigation_v0` for the documentation of the
environment (actions, observations, rewards, terminations, infos).
"""

from __future__ import annotations

import functools
import numbers
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

from dnmpc_gym.constraints import SAFETY_SPECS, Spec
from dnmpc_gym.envs.actions import ActionChecker
from dnmpc_gym.envs.engine import Engine
from dnmpc_gym.envs.infos import CopyView, violation_list
from dnmpc_gym.scenario import Scenario
from dnmpc_gym.scenarios import make_scenario

__all__ = ["NavigationEnv", "check_seed", "make_spaces", "other_names"]

_SPEC_NAMES: tuple[str, ...] = tuple(s.value for s in SAFETY_SPECS)


def check_seed(seed: Any) -> int | None:
    """``seed`` as a Python int (numpy integers accepted), or ``None``; raises before anything changes."""
    if seed is None:
        return None
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise TypeError(f"seed must be None or a non-negative integer, got {seed!r} ({type(seed).__name__})")
    if int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {int(seed)}")
    return int(seed)


def other_names(scenario: Scenario) -> list[list[str | None]]:
    """Per spec, the other party's name by index (index -1, the last entry, is ``None``)."""
    cs = scenario.constraint_set()
    N, L = scenario.n_agents, len(scenario.obstacles)
    return [
        [cs.other_name(spec, j) for j in range(N if spec in (Spec.AGENTS, Spec.NEIGHBOURS) else L)] + [None]
        if spec is not Spec.BOUNDARY else [None]
        for spec in SAFETY_SPECS
    ]


def make_spaces(engine: Engine, normalize: bool) -> tuple[dict, dict]:
    """Observation and action spaces per agent (float32 Boxes)."""
    sc = engine.scenario
    obs = {a: engine.obs_layout.space(i) for i, a in enumerate(engine.names)}
    act = {}
    for a in sc.agents:
        m = a.dynamics.input_dim
        ub = np.full(m, 1.0 if normalize else a.input_bound, dtype=np.float32)
        act[a.name] = gymnasium.spaces.Box(-ub, ub, dtype=np.float32)
    return obs, act


class NavigationEnv(ParallelEnv):
    """The ``navigation_v0`` parallel environment (see :mod:`dnmpc_gym.envs.navigation_v0`)."""

    metadata = {
        "name": "navigation_v0",
        "render_modes": ["rgb_array", "human"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(self, scenario: Scenario | str = "paper", render_mode: str | None = None,
                 max_steps: int | None = None, substeps: int = 10, disturbance: Any = None,
                 terminate_on: Any = "any", violation_penalty: float = 100.0,
                 random_kwargs: dict[str, Any] | None = None, max_cycles: int | None = None,
                 accelerator: str | None = None, normalize_actions: bool = False) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if max_steps is not None and max_cycles is not None and max_steps != max_cycles:
            raise ValueError(f"max_steps={max_steps} and max_cycles={max_cycles} disagree")
        steps_arg = max_steps if max_steps is not None else max_cycles
        if steps_arg is not None and (int(steps_arg) != steps_arg or steps_arg < 1):
            raise ValueError(f"max_steps must be a positive integer, got {steps_arg!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.render_mode = render_mode
        self._random = isinstance(scenario, str) and scenario == "random"
        self._random_kwargs = dict(random_kwargs or {})
        self._factory = None
        if self._random:
            from dnmpc_gym.scenarios import random as random_scenario

            self._factory = functools.partial(random_scenario, **self._random_kwargs)
            scenario = self._factory(seed=0)
        self._engine_kwargs = dict(substeps=int(substeps), disturbance=disturbance, terminate_on=terminate_on,
                                   violation_penalty=float(violation_penalty), max_steps=steps_arg,
                                   accelerator=accelerator)
        self.substeps = int(substeps)
        self.disturbance_arg = disturbance
        self.normalize_actions = bool(normalize_actions)
        self.render_overlays: dict[str, Any] = {}
        self._renderer = None
        self._obs_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._act_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._template = make_scenario(scenario)
        self._new_engine(self._template)
        self.terminate_on = self.engine.terminate_on
        self.violation_penalty = self.engine.violation_penalty
        self.accelerator = self.engine.accelerator
        self.agents: list[str] = []
        self._new_trail()
        self._last_actions: dict[str, np.ndarray] | None = {}
        self._last_us: tuple[np.ndarray, ...] = ()
        self._pending: bool | dict = False

    # -- scenario-dependent set-up ---------------------------------------------
    def _new_engine(self, scenario: Scenario, use_factory: bool = True) -> None:
        old = getattr(self, "engine", None)
        factory = self._factory if use_factory else None
        self.engine = Engine(scenario, 1, scenario_factory=factory, **self._engine_kwargs)
        if old is not None:
            self.engine.rngs = old.rngs
        self._set_scenario(scenario)

    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.constraints = scenario.constraint_set()
        self.h = float(scenario.sampling_time)
        self.max_steps = int(self.engine.params.max_steps[0])
        self.possible_agents = list(scenario.agent_names)
        self._names = tuple(self.possible_agents)
        self._others = other_names(scenario)
        obs, act = make_spaces(self.engine, self.normalize_actions)
        for new, old in ((obs, self._obs_spaces), (act, self._act_spaces)):
            for a, sp in new.items():
                if old.get(a) == sp:
                    new[a] = old[a]  # keep equal (seeded) space objects
        self._obs_spaces, self._act_spaces = obs, act
        self.observation_spaces, self.action_spaces = obs, act
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (self.engine.nxt + 1,), dtype=np.float64)
        self._actions = ActionChecker(self._names, [d.input_dim for d in scenario.dynamics],
                                      np.array([a.input_bound for a in scenario.agents]), self.normalize_actions)
        self._widths = self.engine.obs_layout.widths.tolist()
        self._same_width = len(set(self._widths)) == 1
        self._u_split = self.engine.team.uo[1:-1]
        self._m_list = [d.input_dim for d in scenario.dynamics]
        self._homogeneous = self._actions.homogeneous
        self._pidx = self.engine._team_args[0].T
        self._not_projected = [False] * len(self._names)  # the reset infos' flags (read only)
        self._zero_shape = (len(self._names), self._m_list[0])
        self._flat_u = (1, self.engine.nut)
        self._sim = None
        self._bind_views()

    #: attributes that are views of the engine's arrays (left out of pickles, rebuilt by _bind_views)
    _VIEWS = ("_view", "_rows", "_by_agent", "_same", "_x0", "_obs0", "_flags0", "_agent_flags0", "_arrived0",
              "_rewards0")

    def _bind_views(self) -> None:
        """Views of the engine's copy 0 (the same memory; rebuilt for a new or unpickled engine)."""
        eng = self.engine
        o = eng._out
        self._view = CopyView(self._names, eng.geo, 0)
        self._rows = self._view.rows  # a: (a[0], ..., a[N - 1]), the rows of a fresh array
        self._by_agent, self._same = self._view.by_agent, self._view.same  # {name_i: v[i]}, {name_i: x}
        self._x0 = eng.X[0]
        self._obs0 = eng.geo.observations[0]
        self._flags0 = o["flags"][:, 0]  # numerical_error, terminated, truncated
        self._agent_flags0 = o["agent_flags"][:, 0]  # violated, arrived (2, N)
        self._arrived0 = o["arrived"][0]
        self._rewards0 = o["rewards"][0]
        if getattr(self, "_trail", None) is None or self._trail.shape[1] != eng.nxt:
            self._trail = np.empty((min(self.max_steps + 1, 256), eng.nxt))
            self._trail_len = 0

    @property
    def last_violations(self) -> dict[str, list[dict[str, Any]]]:
        """The violations of the last step: ``{agent: [{"spec", "other", "clearance", "time"}, ...]}``
        (SAFETY_SPECS order; the other party at the first violation, the smallest clearance
        over the period in metres, the time of the first violation in seconds); only
        agents with a violation appear. Built on first access."""
        if self._pending is False:
            return {}
        if self._pending is True:
            g = self.engine.geo
            self._pending = violation_list(self._names, g.clearance[0], g.other[0], g.violation_time[0],
                                           self._others)
        return self._pending

    @property
    def episode_violations(self) -> dict[str, int]:
        """Violating agent-steps per spec over the current episode (``SAFETY_SPECS`` names)."""
        return dict(zip(_SPEC_NAMES, self.engine.episode_violations[0].tolist(), strict=True))

    @property
    def trails(self) -> list[np.ndarray]:
        """Positions ``(N, n)`` at every control sample of the episode (metres; fresh arrays)."""
        return [x[self._pidx] for x in self._trail[: self._trail_len]]

    def _new_trail(self) -> None:
        """The trail of a new episode: its start state in row 0 of the buffer (the ``(samples, n_x)``
        buffer is kept between episodes, rows ``0 .. _trail_len - 1`` are the episode's; doubled when full)."""
        self._trail[0] = self._x0
        self._trail_len = 1

    @property
    def last_actions(self) -> dict[str, np.ndarray]:
        """The inputs applied at the last step per agent (after scaling and projection; ``{}`` after a reset)."""
        if self._last_actions is None:
            self._last_actions = self._by_agent(self._last_us)
        return self._last_actions

    @last_actions.setter
    def last_actions(self, value: dict[str, np.ndarray]) -> None:
        self._last_actions = value

    @property
    def sim(self):
        """A :class:`~dnmpc_gym.envs.simulator.Simulator` of the current scenario (state layout helpers)."""
        if self._sim is None:
            from dnmpc_gym.envs.simulator import Simulator

            self._sim = Simulator(self.scenario, self.substeps, self.disturbance_arg)
        return self._sim

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_renderer"] = None  # a matplotlib figure: rebuilt on demand
        state["_sim"] = None
        for k in self._VIEWS:  # views of the engine's arrays: a copy would hold copies of them
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_views()
        self.engine.fresh_streams()  # a copy draws its own disturbances and scenarios unless seeded

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._act_spaces[agent]

    # -- state -------------------------------------------------------------------
    @property
    def x(self) -> np.ndarray:
        """The flat state (all agents, angles wrapped)."""
        return self.engine.X[0]

    @property
    def t(self) -> float:
        """Time since the episode start, s."""
        return float(self.engine.t[0])

    @property
    def steps(self) -> int:
        return int(self.engine.steps[0])

    def positions(self) -> np.ndarray:
        """Current positions ``(N, n)``, metres."""
        return self.x[self._pidx]

    def agent_states(self) -> list[np.ndarray]:
        """Current state of every agent (copies), in ``possible_agents`` order."""
        xo = self.engine.team.xo
        return [self.x[xo[i] : xo[i + 1]].copy() for i in range(len(self._names))]

    def state(self) -> np.ndarray:
        return np.concatenate([self.x, [self.t]])

    # -- gym API -----------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            seed = check_seed(seed)
        if options and "scenario" in options:
            self._new_engine(make_scenario(options["scenario"]), use_factory=False)  # this episode's scenario
        elif self._random and self.engine.factory is None:
            self._new_engine(self._template)
        eng = self.engine
        eng.reset(seeds=None if seed is None else [seed])
        if eng.scenarios[0] is not self.scenario:
            self._set_scenario(eng.scenarios[0])
        if seed is not None:
            for k, a in enumerate(self.possible_agents):
                self._act_spaces[a].seed(seed + 1 + k)
                self._obs_spaces[a].seed(seed + 1001 + k)
        self.agents = list(self.possible_agents)
        self._trail[0] = self._x0  # (the trail of a new episode, as _new_trail)
        self._trail_len = 1
        self._last_actions = {}
        self._pending = False
        if self._homogeneous:
            zeros = self._rows(np.zeros(self._zero_shape))
        else:
            zeros = [np.zeros(m) for m in self._m_list]
        infos = self._view.infos(0.0, self._arrived0.tolist(), self._not_projected, zeros, False)
        obs = self._by_agent(self._rows(self._obs0.copy())) if self._same_width else self._obs()
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def _obs(self) -> dict[str, np.ndarray]:
        """The observations per agent: rows of a copy (``step`` and ``reset`` inline the equal-width case)."""
        o = self._obs0.copy()
        if self._same_width:
            return self._by_agent(self._rows(o))  # rows of the copy (equal lengths)
        return {a: o[i, :w] for i, (a, w) in enumerate(zip(self._names, self._widths, strict=True))}

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        u, projected = self._actions.rows_from_dict(actions, self.agents)  # (N, m), or flat if m differs
        eng = self.engine
        eng.step(u.reshape(self._flat_u))  # its outputs: the engine's arrays, read through the views of copy 0
        us = self._rows(u) if self._homogeneous else np.split(u, self._u_split)
        numerical, terminated, truncated = self._flags0.tolist()
        viol, arrived = self._agent_flags0.tolist()
        infos = self._view.infos(eng.t.item(), arrived, projected, us, numerical)
        by_agent = self._by_agent
        rewards = by_agent(self._rewards0.tolist())
        self._pending = True in viol
        n = self._trail_len
        if n == len(self._trail):
            self._trail = np.concatenate([self._trail, np.empty_like(self._trail)])
        self._trail[n] = self._x0
        self._trail_len = n + 1
        self._last_us = us
        self._last_actions = None  # built on first access
        terminations = self._same(terminated)
        truncations = terminations.copy() if truncated is terminated else self._same(truncated)
        if terminated or truncated:
            self.agents = []
        obs = by_agent(self._rows(self._obs0.copy())) if self._same_width else self._obs()
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    # -- rendering -----------------------------------------------------------------
    def render(self):
        """``rgb_array``: an ``(H, W, 3)`` uint8 frame; ``human``: draws in a window if
        matplotlib's backend is interactive (else nothing) and returns ``None``."""
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from dnmpc_gym.envs.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.scenario, human=self.render_mode == "human", fps=self.metadata["render_fps"])
        frame = self._renderer.draw(self, overlays=self.render_overlays)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
