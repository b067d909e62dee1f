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
through :mod:`dnmpc_gym.constraints`, so nothing slips between samples
(with ``substeps=1`` only the samples are checked and a fast crossing between
them goes unnoticed; keep the default unless you want exactly that).

**Actions.** ``Box(-u~, u~, (m,))`` per agent (``[v, omega]`` for the
unicycle, a velocity for the single integrator). The paper's input set is the
ball ``||u|| <= u~``: an action outside it is projected radially onto it and
``infos[agent]["action_projected"]`` is ``True``. A NaN/inf action, a wrong
shape or an action for an agent that is not alive raises ``ValueError``
naming the agent; a live agent without an action raises ``ValueError``.
``infos[agent]["applied_action"]`` is the input actually applied.

**Observations.** A float32 vector per agent, local to it (its own state, the
agents within its sensing range, the obstacles known a priori). With ``n`` the
position dimension, ``K = N - 1`` slots for other agents, ``L`` obstacles:

====================  ======  ================================================
part                  size    content
====================  ======  ================================================
own position          n       ``x_i - x_D`` (metres)
own heading           2 a     ``cos`` of each angle component (a angles), then
                              their ``sin``
other own state       s       remaining non-position, non-angle components
goal error            n_x     ``x_i - x_i,des`` (angles wrapped to [-pi, pi))
other agents          K(n+2)  per slot, nearest first (ties by agent index):
                              relative position ``x_j - x_i``, ``1`` if j is
                              in N_i, ``1`` if present (zeros when the slot is
                              empty: j out of range ``d_i``)
neighbour distances   K       for j in N_i (in N_i order, zero padded):
                              ``d_i - ||x_i - x_j||`` (connectivity slack)
obstacles             L(n+1)  relative centre ``x_O - x_i`` and clearance
                              ``||x_i - x_O|| - r_i - r_O``
boundary              1       ``r_D - r_i - ||x_i - x_D||``
====================  ======  ================================================

Values are clipped to the observation bounds (``+-(4 r_D + 10)``), which
only matters when terminations are off and an agent has left the workspace.

**State.** ``state()`` is the flat float64 vector of all agents' states
(angles wrapped), in ``possible_agents`` order, followed by the time in
seconds; controllers read it (``DNMPC.act(env.state(), t)``).

**Reward.** Minus the MPC running cost over the period, ``-F_i(e_i, u_i) h``
with ``F = e'Q e + u'R u`` (the agent's ``Q``, ``R``; ``e`` with angles
wrapped) evaluated at the start of the period with the applied (projected)
input, so an episode's return is minus the DNMPC's closed-loop cost (rectangle
rule); minus ``violation_penalty`` (default 100) for each agent with a violated
spec during the step.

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
``success`` (every agent arrived). ``env.episode_violations`` counts the
violating agent-steps per spec over the episode.

**Rendering.** ``rgb_array`` and ``human`` with matplotlib, see
:mod:`dnmpc_gym.envs.rendering`; wrappers and controllers draw plans and
arrows on top by setting ``env.render_overlays``.

**Speed.** The dynamics are one CasADi function per period (called through
CasADi's buffer interface); the spec checks and the observations are numpy,
or numba kernels when numba is importable (``accelerator="auto"``, results
bit-identical to numpy). Figures and the command in ``BENCHMARKS.md``.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv
from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from dnmpc_gym.constraints import SAFETY_SPECS, Spec
from dnmpc_gym.envs import _accel
from dnmpc_gym.envs.checks import PeriodChecker
from dnmpc_gym.envs.simulator import Simulator
from dnmpc_gym.scenario import Scenario
from dnmpc_gym.scenarios import make_scenario

__all__ = ["env", "parallel_env", "raw_env", "NavigationEnv"]

_SPEC_NAMES: tuple[str, ...] = tuple(s.value for s in SAFETY_SPECS)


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


class _Group:
    """Agents sharing one dynamics model: index arrays and stacked constants."""

    def __init__(self, env: NavigationEnv, members: list[int]) -> None:
        sc = env.scenario
        sim = env.sim
        dyn = sc.dynamics[members[0]]
        self.dyn = dyn
        self.idx = np.array(members, dtype=int)
        self.xidx = np.array([sim.offsets[i] + np.arange(dyn.state_dim) for i in members], dtype=int)
        self.uidx = np.array([sim.uoffsets[i] + np.arange(dyn.input_dim) for i in members], dtype=int)
        self.ang = np.array(dyn.angle_indices, dtype=int)
        self.rest = np.array(
            [k for k in range(dyn.position_dim, dyn.state_dim) if k not in dyn.angle_indices], dtype=int
        )
        self.n = dyn.position_dim
        flat_ang = {int(k): q for q, k in enumerate(sim.angle_index)}
        #: ``(G, a)`` positions of the group's angle components in ``sim.angle_index``.
        self.ang_pos = np.array(
            [[flat_ang[int(sim.offsets[i]) + k] for k in dyn.angle_indices] for i in members], dtype=int
        ).reshape(len(members), len(dyn.angle_indices))
        self.goals = np.array([sc.agents[i].goal for i in members], dtype=float)
        self.Q = np.array([sc.agents[i].Q for i in members], dtype=float)
        self.R = np.array([sc.agents[i].R for i in members], dtype=float)
        nx, m = dyn.state_dim, dyn.input_dim
        self.W = np.zeros((len(members), nx + m, nx + m))
        self.W[:, :nx, :nx] = self.Q
        self.W[:, nx:, nx:] = self.R
        #: the common ``W`` when every member has the same weights (W is symmetric, so z W = (W z)').
        self.W_shared = self.W[0].copy() if np.all(self.W == self.W[0]) else None

    def cost(self, e: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The running cost ``F = e'Qe + u'Ru`` per agent, ``(G,)``, as ``z'Wz`` with
        ``z = [e, u]`` and ``W = blockdiag(Q, R)``."""
        z = np.concatenate([e, u], axis=1)
        if self.W_shared is not None:
            return np.add.reduce(z * (z @ self.W_shared), axis=1)
        return np.add.reduce(z * np.matmul(self.W, z[:, :, None])[:, :, 0], axis=1)

    def errors(self, x: np.ndarray) -> np.ndarray:
        """``x_i - x_i,des`` with angles wrapped, ``(G, n_x)``."""
        e = x[self.xidx] - self.goals
        if self.ang.size:
            e[:, self.ang] = (e[:, self.ang] + np.pi) % (2 * np.pi) - np.pi
        return e


class NavigationEnv(ParallelEnv):
    """The ``navigation_v0`` parallel environment (see the module docstring).

    Args:
        scenario: ``"paper"``, ``"random"`` (a new random scenario at every
            ``reset()``, from :func:`dnmpc_gym.scenarios.random` with
            ``random_kwargs`` and a seed drawn from the env's RNG), a path to a
            scenario JSON, or a :class:`Scenario`.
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
        accelerator: ``"auto"`` (default: numba kernels for the geometry if
            numba is importable, else numpy), ``"numba"`` or ``"numpy"``; both
            paths give identical results (see :mod:`dnmpc_gym.envs._accel`).
            The chosen path is in ``env.accelerator``.

    Attributes set for wrappers, controllers and the renderer:
        render_overlays: a dict drawn on top of every frame, see
            :meth:`dnmpc_gym.envs.rendering.Renderer.draw` (``{"plans": {agent:
            (K, n)}, "arrows": [(start, vec, colour, label)]}``).
        trails: positions ``(N, n)`` at every control sample of the episode.
        last_actions, last_violations: the applied actions and the violations
            of the last step, per agent.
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
        accelerator: str | None = None,
    ) -> None:
        super().__init__()
        self.accelerator = _accel.resolve_accelerator(accelerator)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if max_steps is not None and max_cycles is not None and max_steps != max_cycles:
            raise ValueError(f"max_steps={max_steps} and max_cycles={max_cycles} disagree")
        self.render_mode = render_mode
        self._random = isinstance(scenario, str) and scenario == "random"
        self._random_kwargs = dict(random_kwargs or {})
        if self._random:
            from dnmpc_gym.scenarios import random as random_scenario

            self._make_random = functools.partial(random_scenario, **self._random_kwargs)
            scenario = self._make_random(seed=0)
        self._max_steps_arg = max_steps if max_steps is not None else max_cycles
        if self._max_steps_arg is not None and (
            int(self._max_steps_arg) != self._max_steps_arg or self._max_steps_arg < 1
        ):
            raise ValueError(f"max_steps must be a positive integer, got {self._max_steps_arg!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.substeps = int(substeps)
        self.disturbance_arg = disturbance
        self.terminate_on = _terminate_set(terminate_on)
        self._terminating = tuple(spec in self.terminate_on for spec in SAFETY_SPECS)
        self.violation_penalty = float(violation_penalty)
        if not (np.isfinite(self.violation_penalty) and self.violation_penalty >= 0):
            raise ValueError(f"violation_penalty must be a finite reward >= 0, got {violation_penalty!r}")
        self.render_overlays: dict[str, Any] = {}
        self._renderer = None
        self._obs_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._act_spaces: dict[str, gymnasium.spaces.Box] = {}
        self._set_scenario(make_scenario(scenario))
        self._np_random = np.random.default_rng()
        self.agents: list[str] = []
        self.t = 0.0
        self.steps = 0
        self.x = self.sim.wrap_flat(self.sim.flat([a.start for a in self.scenario.agents]))
        self.trails: list[np.ndarray] = [self.positions().copy()]
        self.last_actions: dict[str, np.ndarray] = {}
        self.last_violations: dict[str, list[dict[str, Any]]] = {}

    # -- scenario-dependent set-up ---------------------------------------
    def _set_scenario(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.constraints = scenario.constraint_set()
        self.checker = PeriodChecker(self.constraints)
        self.sim = Simulator(scenario, self.substeps, self.disturbance_arg)
        self.h = scenario.sampling_time
        self.max_steps = int(self._max_steps_arg or round(scenario.duration / self.h))
        self.possible_agents = list(scenario.agent_names)
        self._build_spaces()
        self._precompute()

    def _build_spaces(self) -> None:
        """Observation and action spaces; existing space objects are kept when equal (and stay seeded)."""
        sc = self.scenario
        n, N, L = sc.position_dim, sc.n_agents, len(sc.obstacles)
        big = 4.0 * float(sc.workspace.radius) + 10.0
        obs_spaces: dict[str, gymnasium.spaces.Box] = {}
        act_spaces: dict[str, gymnasium.spaces.Box] = {}
        for a in sc.agents:
            dyn = a.dynamics
            n_ang = len(dyn.angle_indices)
            n_rest = dyn.state_dim - n - n_ang
            size = n + 2 * n_ang + n_rest + dyn.state_dim + (N - 1) * (n + 2) + (N - 1) + L * (n + 1) + 1
            obs = gymnasium.spaces.Box(-big, big, (size,), dtype=np.float32)
            ub = np.full(dyn.input_dim, a.input_bound, dtype=np.float32)
            act = gymnasium.spaces.Box(-ub, ub, dtype=np.float32)
            old_obs, old_act = self._obs_spaces.get(a.name), self._act_spaces.get(a.name)
            obs_spaces[a.name] = old_obs if old_obs == obs else obs
            act_spaces[a.name] = old_act if old_act == act else act
        self._obs_spaces, self._act_spaces = obs_spaces, act_spaces
        nxt = int(sum(a.dynamics.state_dim for a in sc.agents))
        self.state_space = gymnasium.spaces.Box(-np.inf, np.inf, (nxt + 1,), dtype=np.float64)
        self._obs_bound = big

    def _precompute(self) -> None:
        sc = self.scenario
        cs = self.constraints
        N = sc.n_agents
        self._names = tuple(self.possible_agents)
        self._alive_all = frozenset(self._names)
        self._u_bound = np.array([a.input_bound for a in sc.agents], dtype=float)
        self._u_bound_tol = self._u_bound * (1 + 1e-9)
        self._u_bound_tol_sq = self._u_bound_tol**2
        self._no_projection = [False] * N
        self._u_shapes = [(d.input_dim,) for d in sc.dynamics]
        self._u_split = self.sim.uoffsets[1:-1]
        self._u_homog = len(set(self._u_shapes)) == 1
        self._neigh_idx = [
            [self.possible_agents.index(j) for j in sc.neighbour_sets[a.name]] for a in sc.agents
        ]
        kinds: dict[str, list[int]] = {}
        for i, d in enumerate(sc.dynamics):
            kinds.setdefault(repr(d.to_dict()), []).append(i)
        self._groups = [_Group(self, m) for m in kinds.values()]
        # Observation helpers (the common, dynamics-independent part).
        K = N - 1
        nidx = np.zeros((N, K), dtype=int)
        nvalid = np.zeros((N, K), dtype=bool)
        for i, neigh in enumerate(self._neigh_idx):
            nidx[i, : len(neigh)] = neigh
            nvalid[i, : len(neigh)] = True
        chk = self.checker
        T = chk.T
        rows = np.arange(N)[:, None]
        self._rowsN = rows * N  # flat offsets of the rows of an (N, N) matrix
        self._diag_inf = np.where(np.eye(N, dtype=bool), np.inf, 0.0)
        self._nb_take = (rows * T + nidx).ravel()
        # Connectivity slack d_i - ||x_i - x_j|| = offset - distance (0 in empty slots).
        self._nb_off = np.where(nvalid, chk.offset[rows, chk.blocks[Spec.NEIGHBOURS].start + nidx], 0.0)
        self._nvalid_f = nvalid.astype(float)
        self._ob_off = chk.offset[:, chk.blocks[Spec.OBSTACLES]]  # -(r_i + r_O)
        self._bd_off = chk.offset[:, chk.blocks[Spec.BOUNDARY].start]  # r_D - r_i
        self._mask_flat = cs.neighbour_mask.ravel()
        self._sensing = cs.sensing_ranges[:, None]
        self._ws_centre = cs.workspace_centre
        self._obst_centres = cs.obstacle_centres
        self._single_group = len(self._groups) == 1
        # Arguments of the numba kernels (contiguous, fixed dtypes: one compiled signature).
        blk = [chk.blocks[sp] for sp in SAFETY_SPECS]
        self._k_period = (
            np.ascontiguousarray(self.sim.coord_index, dtype=np.int64),
            np.ascontiguousarray(chk._fixed, dtype=float),
            np.ascontiguousarray(chk.offset, dtype=float),
            np.ascontiguousarray(chk.sign, dtype=float),
            np.ascontiguousarray(chk.source, dtype=np.int64),
            np.array([b.start for b in blk], dtype=np.int64),
            np.array([b.stop for b in blk], dtype=np.int64),
            np.ascontiguousarray(chk.party, dtype=np.int64),
        )
        self._k_obs = (
            np.ascontiguousarray(cs.sensing_ranges, dtype=float),
            np.ascontiguousarray(cs.neighbour_mask, dtype=np.bool_),
            np.ascontiguousarray(nidx, dtype=np.int64),
            np.ascontiguousarray(self._nb_off, dtype=float),
            np.ascontiguousarray(self._nvalid_f, dtype=float),
            np.ascontiguousarray(cs.obstacle_centres.reshape(-1, chk.n), dtype=float),
            np.ascontiguousarray(self._ob_off, dtype=float),
            np.ascontiguousarray(self._bd_off, dtype=float),
        )
        self._numba = self.accelerator == "numba"
        self._fused = self._numba and self._single_group
        self._err_cache: tuple[np.ndarray, list[np.ndarray]] | None = None
        self._start = self.sim.flat([a.start for a in sc.agents]).astype(float)
        g0 = self._groups[0]
        self._obs_width = self._obs_spaces[self._names[0]].shape[0]
        self._k_own = (
            np.ascontiguousarray(self.sim.angle_index, dtype=np.int64),
            np.ascontiguousarray(g0.xidx, dtype=np.int64),
            np.ascontiguousarray(g0.goals, dtype=float),
            np.ascontiguousarray(g0.ang, dtype=np.int64),
            np.ascontiguousarray(g0.rest, dtype=np.int64),
            np.ascontiguousarray(cs.workspace_centre, dtype=float),
            float(self._obs_bound),
            int(g0.n),
        )
        self._k_out = (
            np.empty((4, N)),
            np.empty((4, N), dtype=np.int64),
            np.empty((4, N), dtype=np.int64),
            np.empty((chk.n, N)),
            np.empty(N),
            np.empty(N),
        )
        self._nbad = -1

    def __getstate__(self) -> dict:
        # The renderer (a matplotlib figure, FreeType fonts) is rebuilt on demand, not copied.
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state

    def observation_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._obs_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._act_spaces[agent]

    # -- gym API ----------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._np_random = np.random.default_rng(seed)
        options = options or {}
        if "scenario" in options:
            self._set_scenario(make_scenario(options["scenario"]))
        elif self._random:
            self._set_scenario(self._make_random(seed=int(self._np_random.integers(2**31 - 1))))
        if seed is not None:
            for k, a in enumerate(self.possible_agents):
                self._act_spaces[a].seed(seed + 1 + k)
                self._obs_spaces[a].seed(seed + 1001 + k)
        self.agents = list(self.possible_agents)
        self.t = 0.0
        self.steps = 0
        start = self._start.copy()
        clear, P, _, _, obs, errors = self._advance(start[None], start.copy())
        self.trails = [P.T.copy()]
        self.last_actions = {}
        self.last_violations = {}
        self.episode_violations: dict[str, int] = dict.fromkeys(_SPEC_NAMES, 0)
        zeros = [np.zeros(m) for (m,) in self._u_shapes]
        infos, _ = self._infos(errors, clear, {}, [False] * len(self._names), zeros)
        if self.render_mode == "human":
            self.render()
        return obs, infos

    def positions(self) -> np.ndarray:
        """Current positions ``(N, n)``, metres."""
        return self.sim.positions_of(self.x)

    def agent_states(self) -> list[np.ndarray]:
        """Current state of every agent (copies), in ``possible_agents`` order."""
        return self.sim.split(self.x)

    def state(self) -> np.ndarray:
        return np.concatenate([self.x, [self.t]])

    def _check_actions(self, actions: dict[str, Any]) -> tuple[np.ndarray, list[bool]]:
        """Validate the actions; returns the flat applied input and the projected flags."""
        if actions.keys() != self._alive_all:
            extra = sorted(set(actions) - set(self.agents))
            if extra:
                raise ValueError(f"actions given for agents that are not alive: {extra}; alive: {self.agents}")
            missing = [a for a in self.agents if a not in actions]
            if missing:
                raise ValueError(f"no action for alive agents {missing}")
        U = None
        if self._u_homog:
            try:
                U = np.array([actions[a] for a in self._names], dtype=float)
            except (TypeError, ValueError):
                U = None
            if U is not None and U.shape != (len(self._names), *self._u_shapes[0]):
                U = None
        if U is None:  # the slow path: find the faulty agent, or a heterogeneous team
            parts = []
            for a, shape in zip(self._names, self._u_shapes, strict=True):
                try:
                    u = np.asarray(actions[a], dtype=float)
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"action for {a} is not a numeric array: {actions[a]!r}") from exc
                if u.shape != shape:
                    raise ValueError(f"action for {a} has shape {u.shape}, expected {shape}")
                parts.append(u)
            if self._u_homog:
                U = np.array(parts)
        if U is not None:
            sq = np.add.reduce(U * U, axis=1)
            if not np.isfinite(sq).all():  # NaN/inf somewhere (or a finite action whose square overflows)
                finite = np.isfinite(U).all(axis=1)
                if not finite.all():
                    bad = int(np.flatnonzero(~finite)[0])
                    raise ValueError(f"action for {self._names[bad]} is not finite: {U[bad].tolist()}")
                norms = np.hypot.reduce(U, axis=1)  # no overflow
                proj = norms > self._u_bound_tol
                U[proj] *= (self._u_bound[proj] / norms[proj])[:, None]
                return U.reshape(-1), proj.tolist()
            proj = sq > self._u_bound_tol_sq
            if proj.any():
                U[proj] *= (self._u_bound[proj] / np.sqrt(sq[proj]))[:, None]
                return U.reshape(-1), proj.tolist()
            return U.reshape(-1), self._no_projection
        u = np.concatenate(parts)
        for a, p in zip(self._names, parts, strict=True):
            if not np.isfinite(p).all():
                raise ValueError(f"action for {a} is not finite: {p.tolist()}")
        norms = np.sqrt(np.add.reduceat(u * u, self.sim.uoffsets[:-1]))
        proj = norms > self._u_bound_tol
        if proj.any():
            u *= np.repeat(np.where(proj, self._u_bound / np.where(proj, norms, 1.0), 1.0), self.sim.nu)
        return u, proj.tolist()

    def step(self, actions: dict[str, Any]):
        if not self.agents:
            raise RuntimeError("step() called on a finished episode; call reset() first")
        u, projected = self._check_actions(actions)
        x0 = self.x
        t0 = self.t
        errs0 = self._errors_at(x0)  # before _advance replaces the cached errors
        x_next, traj, _ = self.sim.step(x0, u, t0, self._np_random)
        clear, P, s_first, party, obs, errors = self._advance(traj, x_next)
        self.steps += 1
        self.t = self.steps * self.h
        self.trails.append(P.T.copy())

        names = self._names
        violations: dict[str, list[dict[str, Any]]] = {}
        terminated = False
        if self._nbad > 0 or (self._nbad < 0 and clear.min() <= 0.0):
            if s_first is None:
                s_first, party = self.checker.first_violations(party, clear)
            violations, counts = self.checker.violations(clear, s_first, party, t0, self.sim.dt, names)
            ev = self.episode_violations
            for name, c, stop in zip(_SPEC_NAMES, counts, self._terminating, strict=True):
                if c:
                    ev[name] += c
                    terminated = terminated or stop

        # Reward: minus the running cost at the start of the period, times h.
        if self._single_group:
            g = self._groups[0]
            e = errs0[0]
            ug = u.reshape(len(names), -1)
            F = g.cost(e, ug)
            us = list(ug)
        else:
            F = np.empty(len(names))
            for g, e in zip(self._groups, errs0, strict=True):
                ug = u[g.uidx]
                F[g.idx] = g.cost(e, ug)
            us = np.split(u, self._u_split)
        rew = (F * -self.h).tolist()
        if violations:
            for i, a in enumerate(names):
                if a in violations:
                    rew[i] -= self.violation_penalty
        rewards = dict(zip(names, rew, strict=True))

        infos, success = self._infos(errors, clear, violations, projected, us)
        self.last_actions = dict(zip(names, us, strict=True))
        self.last_violations = violations
        terminated = terminated or success
        truncated = (not terminated) and self.steps >= self.max_steps
        terminations = dict.fromkeys(names, terminated)
        truncations = dict.fromkeys(names, truncated)
        if terminated or truncated:
            self.agents = []
        if self.render_mode == "human":
            self.render()
        return obs, rewards, terminations, truncations, infos

    def _advance(self, traj: np.ndarray, x_next: np.ndarray):
        """Move to the state ``x_next`` reached through the sub-step states ``traj`` ``(S, sum n_x)``.

        Wraps the angles of ``x_next`` (in place) and makes it ``self.x``,
        checks the specs at every sub-step and builds the observations.

        Returns ``(clear, P, s_first, party, obs, errors)``: the per-spec
        minimum clearances over the period ``(4, N)``, the coordinate-major
        positions at the last sub-step ``(n, N)``, the first violating
        sub-step and other party per spec ``(4, N)`` (numpy path: ``None`` and
        the squared distances, for :meth:`PeriodChecker.first_violations`),
        the observation dict and the goal errors per dynamics group.
        """
        ai = self.sim.angle_index
        # Heading features from the angles as integrated (numpy's cos/sin on both paths).
        cosv = np.cos(x_next[ai])
        sinv = np.sin(x_next[ai])
        if self._fused:
            N = len(self._names)
            out_obs = np.empty((N, self._obs_width), dtype=np.float32)
            out_e = np.empty((N, self._groups[0].xidx.shape[1]))
            self._nbad = _accel.fused_kernel(
                traj, x_next, cosv.reshape(N, -1), sinv.reshape(N, -1), *self._k_period, *self._k_obs,
                *self._k_own, *self._k_out, out_obs, out_e,
            )
            self.x = x_next
            errors = [out_e]
            self._err_cache = (x_next, errors)
            obs = dict(zip(self._names, out_obs, strict=True))
            return self._k_out[0], self._k_out[3], self._k_out[1], self._k_out[2], obs, errors
        self.x = self.sim.wrap_flat(x_next, inplace=True)
        self._nbad = -1  # unknown: step() checks clear itself
        if self._numba:
            clear, s_first, party, P, geo = _accel.step_kernel(traj, *self._k_period, *self._k_obs)
        else:
            coords = self.sim.coords_of(traj)  # (n, S, N)
            clear, _, geo, party = self.checker.period(coords)
            P = coords[:, -1, :]
            s_first = None
        obs, errors = self._observations(P, geo, cosv, sinv)
        return clear, P, s_first, party, obs, errors

    def _infos(
        self,
        errors: list[np.ndarray],
        clear: np.ndarray,
        violations: dict[str, list[dict[str, Any]]],
        projected: list[bool],
        applied: list[np.ndarray],
    ) -> tuple[dict[str, dict[str, Any]], bool]:
        if self._fused:
            pos_err = self._k_out[4]
            head_err = dict(enumerate(self._k_out[5].tolist())) if self._groups[0].ang.size else {}
        elif self._single_group:
            g = self._groups[0]
            e = errors[0]
            ep = e[:, : g.n]
            pos_err = np.sqrt(np.add.reduce(ep * ep, axis=1))
            head = np.maximum.reduce(np.abs(e[:, g.ang]), axis=1).tolist() if g.ang.size else None
            head_err = dict(enumerate(head)) if head is not None else {}
        else:
            pos_err = np.empty(len(self._names))
            head_err = {}
            for g, e in zip(self._groups, errors, strict=True):
                ep = e[:, : g.n]
                pos_err[g.idx] = np.sqrt(np.add.reduce(ep * ep, axis=1))
                if g.ang.size:
                    head = np.maximum.reduce(np.abs(e[:, g.ang]), axis=1)
                    head_err.update(zip(g.idx.tolist(), head.tolist(), strict=True))
        arrived = (pos_err <= self.scenario.goal_tolerance).tolist()
        success = all(arrived)
        pe = pos_err.tolist()
        cl = clear.T.tolist()
        t = self.t
        infos = {}
        empty: list[dict[str, Any]] = []
        for i, a in enumerate(self._names):
            v = violations.get(a, empty)
            c = cl[i]
            info = {
                "time": t,
                "position_error": pe[i],
                "arrived": arrived[i],
                "clearance": {"agents": c[0], "neighbours": c[1], "obstacles": c[2], "boundary": c[3]},
                "violations": v if v else [],
                "cost": 1.0 if v else 0.0,
                "action_projected": projected[i],
                "applied_action": applied[i],
                "success": success,
            }
            if i in head_err:
                info["heading_error"] = head_err[i]
            infos[a] = info
        return infos, success

    def _errors_at(self, x: np.ndarray) -> list[np.ndarray]:
        """Goal errors per dynamics group at the flat state ``x`` (cached for the current state)."""
        cached = self._err_cache
        if cached is not None and cached[0] is x:
            return cached[1]
        errors = [g.errors(x) for g in self._groups]
        self._err_cache = (x, errors)
        return errors

    def _observations(
        self, P: np.ndarray, geo: np.ndarray, cosv: np.ndarray, sinv: np.ndarray
    ) -> tuple[dict[str, np.ndarray], list[np.ndarray]]:
        """Observations (the numpy assembly; the fused numba kernel does the same).

        Args:
            P: coordinate-major positions ``(n, N)``.
            geo: numba path: the dynamics-independent part ``(N, C)``; numpy
                path: the distances at the last sub-step ``(N, T)``.
            cosv, sinv: cos and sin of the flat state's angle components.

        Returns the observation dict and the goal errors per dynamics group.
        """
        n, N = P.shape
        Pt = P.T  # (N, n)
        if self._numba:
            common = geo
        else:
            D_last = geo
            pair = D_last[:, :N] + self._diag_inf
            order = np.argsort(pair, axis=1, kind="stable")[:, : N - 1]  # nearest first, ties by index
            flat = self._rowsN + order
            present = pair.ravel().take(flat) < self._sensing
            rel = (P[:, order] - P[:, :, None]) * present  # (n, N, K)
            nflag = self._mask_flat.take(flat) & present
            slots = np.concatenate([rel.transpose(1, 2, 0), nflag[..., None], present[..., None]], axis=2)
            neigh = (self._nb_off - D_last.ravel().take(self._nb_take).reshape(N, -1)) * self._nvalid_f
            obst = np.concatenate(
                [self._obst_centres[None, :, :] - Pt[:, None, :], (D_last[:, N:-1] + self._ob_off)[..., None]],
                axis=2,
            )
            bnd = self._bd_off - D_last[:, -1]
            common = np.concatenate([slots.reshape(N, -1), neigh, obst.reshape(N, -1), bnd[:, None]], axis=1)
        x = self.x
        errors = self._errors_at(x)
        obs: dict[str, np.ndarray] = {}
        b = self._obs_bound
        for g, e in zip(self._groups, errors, strict=True):
            xg = x[g.xidx]
            if self._single_group:
                own = [Pt - self._ws_centre]
                cm = common
            else:
                own = [Pt[g.idx] - self._ws_centre]
                cm = common[g.idx]
            if g.ang.size:
                own += [cosv[g.ang_pos], sinv[g.ang_pos]]
            if g.rest.size:
                own.append(xg[:, g.rest])
            own.append(e)
            vec = np.concatenate([*own, cm], axis=1)
            np.clip(vec, -b, b, out=vec)
            vec = vec.astype(np.float32)
            if self._single_group:
                obs = dict(zip(self._names, vec, strict=True))
            else:
                for k, i in enumerate(g.idx.tolist()):
                    obs[self._names[i]] = vec[k]
        if not self._single_group:
            obs = {a: obs[a] for a in self._names}
        return obs, errors

    # -- rendering --------------------------------------------------------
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


def parallel_env(**kwargs: Any) -> NavigationEnv:
    """The parallel environment; keyword arguments as :class:`NavigationEnv`."""
    return NavigationEnv(**kwargs)


def raw_env(**kwargs: Any):
    """The AEC version without wrappers (PettingZoo's ``parallel_to_aec_wrapper``)."""
    return parallel_to_aec_wrapper(NavigationEnv(**kwargs))


def env(**kwargs: Any):
    """The AEC version, order enforcing (what ``pettingzoo.utils.conversions.parallel_to_aec`` gives)."""
    return OrderEnforcingWrapper(raw_env(**kwargs))
