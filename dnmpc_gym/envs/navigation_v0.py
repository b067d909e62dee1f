"""``navigation_v0``: safe multi-agent navigation as a PettingZoo parallel environment.

Usage::

    from dnmpc_gym.envs import navigation_v0
    env = navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

The true system (paper Sec. III) is integrated with RK4 at ``substeps`` per
control period ``h``; the four safety specs (agent-agent, connectivity to N_i,
obstacles, workspace boundary, untightened) are checked at every sub-step
through :mod:`dnmpc_gym.constraints`, so nothing slips between samples.

**Actions.** ``Box(-u~, u~, (m,))`` per agent (``[v, omega]`` for the
unicycle, a velocity for the single integrator). The paper's input set is the
ball ``||u|| <= u~``: an action outside it is projected radially onto it and
``infos[agent]["action_projected"]`` is ``True``. A NaN/inf action, a wrong
shape or an action for an agent that is not alive raises ``ValueError``
naming the agent; a live agent without an action raises ``ValueError``.

**Observations.** A float32 vector per agent, local to it (its own state, the
agents within its sensing range, the obstacles known a priori). With ``n`` the
position dimension, ``K = N - 1`` slots for other agents, ``L`` obstacles:

====================  ======  ================================================
part                  size    content
====================  ======  ================================================
own position          n       ``x_i - x_D`` (metres)
own heading           2 a     ``cos, sin`` of each angle component (a angles)
other own state       s       remaining non-position, non-angle components
goal error            n_x     ``x_i - x_i,des`` (angles wrapped to [-pi, pi))
other agents          K(n+2)  per slot, nearest first: relative position
                              ``x_j - x_i``, ``1`` if j is in N_i, ``1`` if
                              present (zeros when the slot is empty: j out of
                              range)
neighbour distances   K       for j in N_i (in N_i order, zero padded):
                              ``d_i - ||x_i - x_j||`` (connectivity slack)
obstacles             L(n+1)  relative centre ``x_O - x_i`` and clearance
                              ``||x_i - x_O|| - r_i - r_O``
boundary              1       ``r_D - r_i - ||x_i - x_D||``
====================  ======  ================================================

Values are clipped to the observation bounds (``+-4 r_D`` for lengths), which
only matters when terminations are off and an agent has left the workspace.

**State.** ``state()`` is the flat float64 vector of all agents' states
(angles wrapped), in ``possible_agents`` order, followed by the time in
seconds; controllers read it (``DNMPC.act(env.state(), t)``).

**Reward.** Minus the MPC running cost over the period, ``-F_i(e_i, u_i) h``
with ``F = e'Q e + u'R u`` evaluated at the start of the period with the
applied (projected) input, so an episode's return is minus the DNMPC's
closed-loop cost; minus ``violation_penalty`` for each agent involved in a
violated spec during the step.

**Terminations.** By default (``terminate_on="any"``) a violated spec ends the
episode for all agents; ``terminate_on`` may be a set of spec names, or
``None``/``"none"`` to only report violations. Every agent within
``scenario.goal_tolerance`` metres of its goal position is success and ends
the episode. ``max_steps`` (default ``duration / h``, 100 for the paper)
truncates.

**Infos** per agent: ``violations`` (list of ``{"spec", "other", "clearance",
"time"}`` with the sub-step time of the first breach), ``clearance`` (the
smallest signed clearance over the period per spec, metres), ``position_error``
(m), ``heading_error`` (rad, for models with angles), ``time`` (s),
``action_projected``, ``applied_action``, ``cost`` (1.0 if any spec was
violated during the step, else 0.0, as in safety-gymnasium), ``arrived``,
``success`` (every agent arrived).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec

from dnmpc_gym.constraints import SAFETY_SPECS, Spec
from dnmpc_gym.envs.simulator import Simulator
from dnmpc_gym.scenario import Scenario
from dnmpc_gym.scenarios import make_scenario

__all__ = ["env", "parallel_env", "raw_env", "NavigationEnv"]


def _terminate_set(terminate_on: Any) -> frozenset[Spec]:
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


class NavigationEnv(ParallelEnv):
    """The ``navigation_v0`` parallel environment (see the module docstring).

    Args:
        scenario: ``"paper"``, ``"random"`` (a new random scenario at every
            ``reset(seed=...)``, from :func:`dnmpc_gym.scenarios.random` with
            ``random_kwargs``), a path to a scenario JSON, or a :class:`Scenario`.
        render_mode: ``None``, ``"rgb_array"`` or ``"human"``.
        max_steps: control periods before truncation (default
            ``round(duration / h)``). ``max_cycles`` is accepted as an alias
            (PettingZoo's name).
        substeps: RK4 sub-steps per control period (default 10; specs are
            checked at each).
        disturbance: ``"paper"``, ``"ball"``, ``"zero"``, a callable
            ``w(x_i, t, agent)`` or a :class:`~dnmpc_gym.disturbances.Disturbance`;
            default the scenario's.
        terminate_on: which violated specs end the episode (see module doc).
        violation_penalty: reward subtracted per violated step, per agent.
        random_kwargs: keyword arguments for the random generator.
    """

    metadata = {
        "name": "navigation_v0",
        "render_modes": ["rgb_array", "human"],
        "is_parallelizable": True,
        "render_fps": 10,
    }

    def __init__(
        self,
        scenario: Scenario | str = "paper",
        render_mode: str | None = None,
        max_steps: int | None = None,
        substeps: int = 10,
        disturbance: Any = None,
        terminate_on: Any = "any",
        violation_penalty: float = 100.0,
        random_kwargs: dict[str, Any] | None = None,
        max_cycles: int | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if max_steps is not None and max_cycles is not None and max_steps != max_cycles:
            raise ValueError(f"max_steps={max_steps} and max_cycles={max_cycles} disagree")
        self.render_mode = render_mode
        self._random = scenario == "random"
        self._random_kwargs = dict(random_kwargs or {})
        if self._random:
            from dnmpc_gym.scenarios import random as random_scenario

            self._make_random = functools.partial(random_scenario, **self._random_kwargs)
            scenario = self._make_random(seed=0)
        self._max_steps_arg = max_steps if max_steps is not None else max_cycles
        if self._max_steps_arg is not None and (int(self._max_steps_arg) != self._max_steps_arg or self._max_steps_arg < 1):
            raise ValueError(f"max_steps must be a positive integer, got {self._max_steps_arg!r}")
        self.substeps = substeps
        self.disturbance_arg = disturbance
        self.terminate_on = _terminate_set(terminate_on)
        self.violation_penalty = float(violation_penalty)
        self._renderer = None
        self._set_scenario(make_scenario(scenario))
        self._np_random = np.random.default_rng()
        self.agents: list[str] = []
        self._built = False

    # -- scenario-dependent set-up ---------------------------------------
    def _set_scenario(self, scenario: Scenario) -> None:
        old = getattr(self, "scenario", None)
        self.scenario = scenario
        self.constraints = scenario.constraint_set()
        self.sim = Simulator(scenario, self.substeps, self.disturbance_arg)
        self.h = scenario.sampling_time
        self.max_steps = int(self._max_steps_arg or round(scenario.duration / self.h))
        self.possible_agents = list(scenario.agent_names)
        if old is None or len(old.agents) != len(scenario.agents) or old.position_dim != scenario.position_dim \
                or len(old.obstacles) != len(scenario.obstacles) or old.dynamics != scenario.dynamics:
            self._build_spaces()
        self._precompute()

    def _build_spaces(self) -> None:
        sc = self.scenario
        n, N, L = sc.position_dim, sc.n_agents, len(sc.obstacles)
        big = 4.0 * float(sc.workspace.radius) + 10.0
        self._obs_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._act_spaces: dict[str, gymnasium.spaces.Box] = {}
        for a in sc.agents:
            dyn = a.dynamics
            n_ang = len(dyn.angle_indices)
            n_other = dyn.state_dim - n - n_ang
            size = n + 2 * n_ang + n_other + dyn.state_dim + (N - 1) * (n + 2) + (N - 1) + L * (n + 1) + 1
            self._obs_spaces[a.name] = gymnasium.spaces.Box(-big, big, (size,), dtype=np.float32)
            ub = np.full(dyn.input_dim, a.input_bound, dtype=np.float32)
            self._act_spaces[a.name] = gymnasium.spaces.Box(-ub, ub, dtype=np.float32)
        nxt = int(sum(a.dynamics.state_dim for a in sc.agents))
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (nxt + 1,), dtype=np.float64)
        self._obs_bound = big

    def _precompute(self) -> None:
        sc = self.scenario
        self._goals = [a.goal.copy() for a in sc.agents]
        self._Q = [np.asarray(a.Q) for a in sc.agents]
        self._R = [np.asarray(a.R) for a in sc.agents]
        self._u_bound = np.array([a.input_bound for a in sc.agents])
        self._neigh_idx = [
            [self.possible_agents.index(j) for j in sc.neighbour_sets[a.name]] for a in sc.agents
        ]

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._act_spaces[agent]

    # -- gym API ----------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
            for k, a in enumerate(self.possible_agents):
                self._act_spaces[a].seed(seed + 1 + k)
                self._obs_spaces[a].seed(seed + 1001 + k)
        options = options or {}
        if "scenario" in options:
            self._set_scenario(make_scenario(options["scenario"]))
        elif self._random:
            self._set_scenario(self._make_random(seed=int(self._np_random.integers(2**31 - 1))))
        self.agents = list(self.possible_agents)
        self.t = 0.0
        self.steps = 0
        self.x = self.sim.flat([self.scenario.dynamics[i].wrap(a.start) for i, a in enumerate(self.scenario.agents)])
        self.trails = [self.positions().copy()]
        self.last_actions: dict[str, np.ndarray] = {}
        self.episode_violations: dict[str, int] = {s.value: 0 for s in SAFETY_SPECS}
        clear = self.constraints.clearances(self.positions())
        infos = {a: self._base_info(i, clear) for i, a in enumerate(self.agents)}
        if self.render_mode == "human":
            self.render()
        return self._observations(), infos

    def positions(self) -> np.ndarray:
        """Current positions ``(N, n)``, metres."""
        return self.sim.positions_of(self.x)

    def agent_states(self) -> list[np.ndarray]:
        return self.sim.split(self.x)

    def state(self) -> np.ndarray:
        return np.concatenate([self.x, [self.t]])

    def _check_actions(self, actions: dict[str, Any]) -> tuple[np.ndarray, dict[str, bool]]:
        extra = sorted(set(actions) - set(self.agents))
        if extra:
            raise ValueError(f"actions given for agents that are not alive: {extra}; alive: {self.agents}")
        missing = [a for a in self.agents if a not in actions]
        if missing:
            raise ValueError(f"no action for alive agents {missing}")
        flat = []
        projected = {}
        for i, a in enumerate(self.possible_agents):
            m = self.scenario.dynamics[i].input_dim
            u = np.asarray(actions[a], dtype=float)
            if u.shape != (m,):
                raise ValueError(f"action for {a} has shape {u.shape}, expected ({m},)")
            if not np.all(np.isfinite(u)):
                raise ValueError(f"action for {a} is not finite: {u.tolist()}")
            norm = float(np.linalg.norm(u))
            bound = self._u_bound[i]
            projected[a] = norm > bound * (1 + 1e-9)
            if projected[a]:
                u = u * (bound / norm)
            flat.append(u)
        return np.concatenate(flat), projected

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        u, projected = self._check_actions(actions)
        states0 = self.agent_states()
        us = [u[self.sim.uoffsets[i] : self.sim.uoffsets[i + 1]] for i in range(len(states0))]
        x_next, traj, _ = self.sim.step(self.x, u, self.t, self._np_random)
        positions = self.sim.positions_of(traj)  # (S, N, n)
        clear_sub = self.constraints.clearances(positions)
        t0 = self.t
        self.x = self._wrap_flat(x_next)
        self.steps += 1
        self.t = self.steps * self.h
        self.trails.append(self.positions().copy())

        names = self.possible_agents
        violated_any = False
        term_spec = False
        violations: dict[str, list[dict[str, Any]]] = {a: [] for a in names}
        step_clear: dict[Spec, tuple[np.ndarray, np.ndarray]] = {}
        for spec, (c, other) in clear_sub.items():
            worst_s = np.argmin(c, axis=0)  # (N,)
            idx = np.arange(len(names))
            step_clear[spec] = (c[worst_s, idx], other[worst_s, idx])
            bad = c <= 0.0
            if bad.any():
                for i in np.flatnonzero(bad.any(axis=0)):
                    s_first = int(np.argmax(bad[:, i]))
                    violations[names[i]].append(
                        {
                            "spec": spec.value,
                            "other": self.constraints.other_name(spec, int(other[s_first, i])),
                            "clearance": float(c[:, i].min()),
                            "time": t0 + (s_first + 1) * self.sim.dt,
                        }
                    )
                    violated_any = True
                    if spec in self.terminate_on:
                        term_spec = True
                self.episode_violations[spec.value] += int(bad.any(axis=0).sum())

        rewards = {}
        for i, a in enumerate(names):
            e = self.scenario.dynamics[i].state_error(states0[i], self._goals[i])
            F = float(e @ self._Q[i] @ e + us[i] @ self._R[i] @ us[i])
            rewards[a] = -F * self.h - (self.violation_penalty if violations[a] else 0.0)

        infos = {a: self._base_info(i, step_clear) for i, a in enumerate(names)}
        success = all(inf["arrived"] for inf in infos.values())
        for i, a in enumerate(names):
            infos[a].update(
                violations=violations[a],
                action_projected=bool(projected[a]),
                applied_action=us[i].copy(),
                cost=1.0 if violations[a] else 0.0,
                success=success,
            )
        self.last_actions = {a: us[i].copy() for i, a in enumerate(names)}
        terminated = term_spec or success
        truncated = (not terminated) and self.steps >= self.max_steps
        terminations = {a: terminated for a in names}
        truncations = {a: truncated for a in names}
        obs = self._observations()
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _wrap_flat(self, flat: np.ndarray) -> np.ndarray:
        parts = self.sim.split(flat)
        return np.concatenate([self.scenario.dynamics[i].wrap(p) for i, p in enumerate(parts)])

    def _base_info(self, i: int, clear: dict[Spec, tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
        dyn = self.scenario.dynamics[i]
        x = self.x[self.sim.offsets[i] : self.sim.offsets[i + 1]]
        e = dyn.state_error(x, self._goals[i])
        pos_err = float(np.linalg.norm(e[: dyn.position_dim]))
        info: dict[str, Any] = {
            "time": self.t,
            "position_error": pos_err,
            "arrived": pos_err <= self.scenario.goal_tolerance,
            "clearance": {spec.value: float(c[i]) for spec, (c, _) in clear.items()},
            "violations": [],
            "cost": 0.0,
            "action_projected": False,
        }
        if dyn.angle_indices:
            info["heading_error"] = float(np.abs(e[list(dyn.angle_indices)]).max())
        return info

    def _observations(self) -> dict[str, np.ndarray]:
        sc = self.scenario
        cs = self.constraints
        P = self.positions()
        N = len(P)
        dist = cs.distances(P)
        pair = dist["pairs"]
        obs_out = {}
        for i, a in enumerate(self.possible_agents):
            dyn = sc.dynamics[i]
            x = self.x[self.sim.offsets[i] : self.sim.offsets[i + 1]]
            ang = list(dyn.angle_indices)
            other_idx = [k for k in range(dyn.position_dim, dyn.state_dim) if k not in ang]
            own = [P[i] - cs.workspace_centre, np.cos(x[ang]), np.sin(x[ang]), x[other_idx],
                   dyn.state_error(x, self._goals[i])]
            order = [j for j in np.argsort(pair[i]) if j != i]
            slots = np.zeros((N - 1, dyn.position_dim + 2))
            k = 0
            for j in order:
                if pair[i, j] < cs.sensing_ranges[i]:
                    slots[k, : dyn.position_dim] = P[j] - P[i]
                    slots[k, -2] = float(cs.neighbour_mask[i, j])
                    slots[k, -1] = 1.0
                    k += 1
            neigh = np.zeros(N - 1)
            for k, j in enumerate(self._neigh_idx[i]):
                neigh[k] = cs.sensing_ranges[i] - pair[i, j]
            obst = np.concatenate(
                [cs.obstacle_centres - P[i], (dist["obstacles"][i] - cs.radii[i] - cs.obstacle_radii)[:, None]],
                axis=1,
            ).reshape(-1)
            bnd = [cs.workspace_radius - cs.radii[i] - dist["boundary"][i]]
            vec = np.concatenate([*own, slots.reshape(-1), neigh, obst, bnd])
            obs_out[a] = np.clip(vec, -self._obs_bound, self._obs_bound).astype(np.float32)
        return obs_out

    # -- rendering --------------------------------------------------------
    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from dnmpc_gym.envs.rendering import Renderer

        if self._renderer is None:
            self._renderer = Renderer(self.scenario, human=self.render_mode == "human")
        frame = self._renderer.draw(self)
        return frame if self.render_mode == "rgb_array" else None

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def parallel_env(**kwargs: Any) -> NavigationEnv:
    """The parallel environment; keyword arguments as :class:`NavigationEnv`."""
    return NavigationEnv(**kwargs)


def raw_env(**kwargs: Any):
    """The AEC version without extra wrappers (PettingZoo's converter)."""
    return parallel_to_aec(NavigationEnv(**kwargs))


def env(**kwargs: Any):
    """The AEC version (``parallel_to_aec``, order enforcing)."""
    return raw_env(**kwargs)
