"""The batched engine: B copies of one team, advanced together, arrays in and arrays out.

:class:`Engine` holds the state of B copies x N agents of one scenario
(``scenario_factory`` may give each copy its own scenario per episode, with
the same models, N and L): flat states ``(B, sum n_x)``, times, step counts,
one ``numpy.random.Generator`` per copy. :meth:`Engine.step` takes the
validated flat inputs ``(B, sum m)`` and, for every copy:

1. draws the period's disturbances from the copy's own generator
   (:mod:`dnmpc_gym.envs._draws`; a state-dependent model per sub-step);
2. integrates RK4 sub-steps (:mod:`dnmpc_gym.envs._integrate`, compiled from
   each model's single ``rhs``);
3. checks the four specs at every sub-step from the flat clearance layout
   (:meth:`dnmpc_gym.constraints.ConstraintSet.layout`), builds the
   observations, goal errors and running cost (one kernel,
   :mod:`dnmpc_gym.envs._accel`, or its numpy reference
   :mod:`dnmpc_gym.envs._reference`: same interface, bit-identical), then
   decides the specs over the continuous period
   (:mod:`dnmpc_gym.envs.continuous`: the minimum clearance between the
   sub-steps to 1e-6 m, the time of the first violation to 1e-9 s; same two
   back-ends, bit-identical). A team with a model that has no closed-form
   sub-step motion keeps the sub-step check (``continuous_time`` is then
   ``False``);
4. rewards ``-F_i h`` minus ``violation_penalty`` per agent with a violated
   spec; terminations (``terminate_on``, success when every agent is within
   the goal tolerance, a non-finite state: ``numerical_error``), truncation
   at ``max_steps``;
5. with ``autoreset=True``, resets the copies that ended (same step).

Seeding: ``reset(seed=s)`` seeds copy b with ``s + b``
(``numpy.random.default_rng(s + b)``); copy b then draws exactly what a
single ``parallel_env`` reset with seed ``s + b`` draws. Unseeded engines get
independent streams from a fresh ``SeedSequence``; the env views call
:meth:`Engine.fresh_streams` when they are unpickled or deep-copied, so copies
draw independently unless seeded. With the numba back-end the ``"ball"``
draws run on the copies' raw PCG64 states (:mod:`dnmpc_gym.envs._pcg`);
:attr:`Engine.rngs` brings the ``Generator`` objects up to date on access.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from dnmpc_gym.constraints import SAFETY_SPECS, Spec
from dnmpc_gym.disturbances import PaperSinusoid, UniformBall, ZeroDisturbance, make_disturbance
from dnmpc_gym.envs import _accel, _pcg
from dnmpc_gym.envs._draws import draw_period, draw_substep
from dnmpc_gym.envs._integrate import TeamLayout, rk4_numba, rk4_numpy
from dnmpc_gym.envs._params import CopyParams, StepGeometry, scenario_params, shape_key
from dnmpc_gym.envs._reference import finish_numpy, post_numpy
from dnmpc_gym.envs.continuous import BatchChecker, ContinuousTimeUnavailable
from dnmpc_gym.envs.observations import ObservationLayout
from dnmpc_gym.scenario import Scenario

__all__ = ["Engine", "StepGeometry", "terminate_set"]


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


class Engine:
    """B copies of one team (see the module docstring).

    Args:
        scenario: the scenario of every copy (and the template when
            ``scenario_factory`` is given).
        num_envs: B >= 1.
        substeps: RK4 sub-steps per control period (specs checked at each).
        disturbance: as ``parallel_env`` (default: the scenario's).
        terminate_on, violation_penalty, max_steps: as ``parallel_env``.
        accelerator: ``"numba"`` (default) or ``"numpy"`` (the reference).
        scenario_factory: ``factory(seed=...) -> Scenario`` (picklable); if given, each copy draws
            ``seed = rng.integers(2**31 - 1)`` from its generator at every
            reset and uses that scenario for the episode.
        autoreset: reset copies that ended within :meth:`step`.
    """

    def __init__(self, scenario: Scenario, num_envs: int = 1, substeps: int = 10, disturbance: Any = None,
                 terminate_on: Any = "any", violation_penalty: float = 100.0, max_steps: int | None = None,
                 accelerator: str | None = None, scenario_factory: Callable[[int], Scenario] | None = None,
                 autoreset: bool = False) -> None:
        if int(num_envs) != num_envs or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.B = B = int(num_envs)
        self.S = S = int(substeps)
        self.accelerator = _accel.resolve_accelerator(accelerator)
        self.scenario = scenario
        self.scenarios: list[Scenario] = [scenario] * B
        self.factory = scenario_factory
        self.autoreset = bool(autoreset)
        self._shape = shape_key(scenario)
        self._max_steps_arg = max_steps
        self.disturbance = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
        self.state_dependent = bool(getattr(self.disturbance, "state_dependent", True))
        self.terminate_on = terminate_set(terminate_on)
        self._terminating = np.array([s in self.terminate_on for s in SAFETY_SPECS])
        self.violation_penalty = float(violation_penalty)
        if not (np.isfinite(self.violation_penalty) and self.violation_penalty >= 0):
            raise ValueError(f"violation_penalty must be a finite reward >= 0, got {violation_penalty!r}")
        self.h = float(scenario.sampling_time)
        self.dt = self.h / S
        self.names = tuple(scenario.agent_names)
        self.N = N = scenario.n_agents
        self.team = TeamLayout(scenario.dynamics)
        self.homogeneous = len(self.team.models) == 1
        self.obs_layout = ObservationLayout(scenario)
        self.nxt = nxt = int(self.team.xo[-1])
        self.nut = int(self.team.uo[-1])
        lay = scenario.constraint_set().layout()
        try:
            self._continuous: BatchChecker | None = BatchChecker(
                scenario.dynamics, lay, self.team.xo, self.team.uo, self.accelerator, scenario.agent_names)
        except ContinuousTimeUnavailable:
            self._continuous = None
        #: the specs are decided over the continuous period (False: at the sub-steps only, for a
        #: team with a model without closed-form sub-step motion).
        self.continuous_time = self._continuous is not None
        n = scenario.position_dim
        cidx = (self.team.xo[:-1][:, None] + np.arange(n)).T.copy()
        self._team_args = (cidx, lay.sign, lay.source, lay.starts, lay.ends, lay.party)
        self.params = CopyParams(scenario_params(scenario, max_steps), B)
        self._offsets_t = np.arange(S) * self.dt
        # state
        self.X = np.tile(self.params.start[0], (B, 1))
        self.t = np.zeros(B)
        self.steps = np.zeros(B, dtype=np.int64)
        self.episode_violations = np.zeros((B, 4), dtype=np.int64)
        self._rngs = [np.random.default_rng(s) for s in np.random.SeedSequence().spawn(B)]
        #: compiled "ball" draws: the copies' PCG64 states (authoritative where ``_hot``)
        self._st = np.zeros((B, 4), np.uint64)
        self._hot = np.zeros(B, bool)
        self._ball_bufs: tuple[np.ndarray, np.ndarray] | None = None
        # preallocated outputs
        self.traj = np.zeros((B, S + 1, nxt))
        self.W = np.zeros((B, S, nxt))
        self.U = np.zeros((B, self.nut))
        W_obs = self.obs_layout.width
        nxmax = self.obs_layout.xidx.shape[1]
        self.geo = StepGeometry(
            clearance=np.full((B, 4, N), np.inf), first_substep=np.full((B, 4, N), -1, np.int64),
            other=np.full((B, 4, N), -1, np.int64), violation_time=np.full((B, 4, N), np.inf),
            observations=np.zeros((B, N, W_obs), np.float32), errors=np.zeros((B, N, nxmax)),
            position_error=np.zeros((B, N)), heading_error=np.zeros((B, N)), mpc_cost=np.zeros((B, N)),
            finite=np.ones(B, bool), trajectory=self.traj, disturbances=self.W, inputs=self.U, dt=self.dt,
        )
        self._F = np.zeros((B, N))
        self._t0 = np.zeros(B)
        #: the finish kernel's sub-step violation times when the continuous check decides them
        self._vt_sub = np.full((B, 4, N), np.inf)
        self._U0 = np.zeros((B, self.nut))
        self._start_cache: np.ndarray | None = None
        self._out = {"rewards": np.zeros((B, N)), "violated": np.zeros((B, N), bool),
                     "arrived": np.zeros((B, N), bool), "success": np.zeros(B, bool),
                     "numerical_error": np.zeros(B, bool), "terminated": np.zeros(B, bool),
                     "truncated": np.zeros(B, bool)}
        self.disturbance.bind(scenario)
        self._bind()

    # -- back-end ------------------------------------------------------------
    def _bind(self) -> None:
        numba = self.accelerator == "numba"
        self._post = _accel.post_kernel if numba else post_numpy
        self._finish = _accel.finish_kernel if numba else finish_numpy
        self._sinusoid = _accel.sinusoid_kernel if numba else None
        self._args()
        if numba:
            self._rk4 = rk4_numba(self.team)
        else:
            team = self.team

            def rk4(traj, U, W, dt, s_from, s_to):
                rk4_numpy(team, traj, U, W, dt, s_from, s_to)

            self._rk4 = rk4

    @property
    def rngs(self) -> list[np.random.Generator]:
        """The copies' generators (brought up to date with the compiled draws)."""
        self._cool(np.flatnonzero(self._hot))
        return self._rngs

    @rngs.setter
    def rngs(self, value: list[np.random.Generator]) -> None:
        self._rngs = list(value)
        self._hot[...] = False

    def _cool(self, idx: np.ndarray) -> None:
        if idx.size:
            _pcg.store_states(self._rngs, idx, self._st)
            self._hot[idx] = False

    def _ball_draw(self) -> bool:
        """The "ball" draws of every copy in one compiled loop (numba back-end); False if not applicable."""
        if self.accelerator != "numba" or type(self.disturbance) is not UniformBall or not self.homogeneous:
            return False
        cold = np.flatnonzero(~self._hot)
        if cold.size:
            if not all(_pcg.usable(self._rngs[b]) for b in cold.tolist()):
                return False
            _pcg.load_states(self._rngs, cold, self._st)
            self._hot[cold] = True
        if self._ball_bufs is None:
            d = self.nxt // self.N
            self._ball_bufs = (np.empty((self.B, self.S, self.N, d)), np.empty((self.B, self.S, self.N)))
        _pcg.ball_period(self._st, self.params.w_tilde, *self._ball_bufs, self.W)
        return True

    def __getstate__(self) -> dict:
        self._cool(np.flatnonzero(self._hot))
        state = self.__dict__.copy()
        for k in ("_post", "_rk4", "_finish", "_sinusoid", "_post_args", "_finish_args", "_finish_args_cont"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def fresh_streams(self) -> None:
        """Independent generators for every copy (a copied engine calls this: copies must not share draws)."""
        self.rngs = [np.random.default_rng(s) for s in np.random.SeedSequence().spawn(self.B)]
        self._hot[...] = False

    # -- the geometry kernel -----------------------------------------------------
    def _args(self) -> None:
        """The kernels' fixed arguments (the arrays are updated in place, so the tuples stay valid)."""
        g = self.geo
        pt = self.params
        self._post_args = (*self._team_args, *self.obs_layout.kernel_args, *pt.kernel_args(), self.X, g.clearance,
                           g.first_substep, g.other, g.observations, g.errors, g.position_error, g.heading_error,
                           self._F, g.finite)
        o = self._out
        self._finish_args = (pt.goal_tolerance, pt.max_steps, self._F, g.clearance, g.first_substep, g.finite,
                             g.position_error, g.observations, self.steps, self.t, self.episode_violations,
                             g.violation_time, g.mpc_cost, o["rewards"], o["violated"], o["arrived"], o["success"],
                             o["numerical_error"], o["terminated"], o["truncated"])
        self._all = np.arange(self.B)
        # with the continuous check, the finish kernel writes its sub-step times into a scratch array
        self._finish_args_cont = tuple(self._vt_sub if a is g.violation_time else a for a in self._finish_args)
        d = self.disturbance
        #: draws that use no RNG, evaluated for all copies at once (no generator bookkeeping)
        self._rng_free = type(d) is ZeroDisturbance or (type(d) is PaperSinusoid and self.homogeneous)

    def _run_post(self, idx: np.ndarray, traj: np.ndarray, U: np.ndarray) -> None:
        self._post(idx, traj, U, *self._post_args)

    # -- reset -----------------------------------------------------------------
    def set_scenario(self, b: int, scenario: Scenario) -> None:
        """Use ``scenario`` for copy ``b`` (same models, N, L and h as the engine's)."""
        if shape_key(scenario) != self._shape or scenario.n_agents != self.N:
            raise ValueError(
                f"copy {b}: the scenario's team (models, N = {scenario.n_agents}, L = {len(scenario.obstacles)}, "
                f"h = {scenario.sampling_time}) differs from the engine's (N = {self.N}, "
                f"L = {self.obs_layout.n_obstacles}, h = {self.h}); one engine holds one team shape"
            )
        self.params.set(b, scenario_params(scenario, self._max_steps_arg))
        self.scenarios[b] = scenario
        self._start_cache = None

    def reset(self, idx: np.ndarray | None = None, seeds: list[int] | None = None) -> None:
        """Reset the copies ``idx`` (default all), reseeding copy ``idx[j]`` with ``seeds[j]`` if given."""
        idx = self._all if idx is None else np.asarray(idx, dtype=np.int64)
        for j, b in enumerate(idx.tolist() if seeds is not None or self.factory is not None else ()):
            if seeds is not None:
                self._rngs[b] = np.random.default_rng(seeds[j])
                self._hot[b] = False
            if self.factory is not None:
                if self._hot[b]:
                    self._cool(np.array([b]))
                self.set_scenario(b, self.factory(seed=int(self._rngs[b].integers(2**31 - 1))))
        g = self.geo
        if idx.size == self.B:
            traj = self._start_traj()
            self.t[...] = 0.0
            self.steps[...] = 0
            self.episode_violations[...] = 0
            self._post(idx, traj, self._U0, *self._post_args)  # S = 1: the check of the start state alone
            g.violation_time[...] = np.inf
            g.mpc_cost[...] = 0.0
            if (g.first_substep > 0).any():  # a start that violates a spec (validation forbids it)
                g.violation_time[...] = np.where(g.first_substep > 0, 0.0, np.inf)
            return
        else:
            traj = self._start_traj()[idx]
            self.t[idx] = 0.0
            self.steps[idx] = 0
            self.episode_violations[idx] = 0
            U0 = self._U0[: idx.size]
        self._post(idx, traj, U0, *self._post_args)  # S = 1: the check of the start state alone
        g = self.geo
        g.violation_time[idx] = np.inf
        if (g.first_substep[idx] > 0).any():  # a start that violates a spec (validation forbids it)
            g.violation_time[idx] = np.where(g.first_substep[idx] > 0, 0.0, np.inf)
        g.mpc_cost[idx] = 0.0

    def _start_traj(self) -> np.ndarray:
        """``(B, 2, sum n_x)``: every copy's start state twice (a period of one sub-step that stays put)."""
        if self._start_cache is None:
            start = self.params.start
            self._start_cache = np.stack([start, start], axis=1)
        return self._start_cache

    # -- step ------------------------------------------------------------------
    def integrate(self, U: np.ndarray) -> None:
        """Draw the disturbances and integrate every copy over one period from ``self.X`` with inputs ``U``."""
        self.U[...] = U
        traj = self.traj
        traj[:, 0] = self.X
        pt = self.params
        xo = self.team.xo
        if not self.state_dependent:
            if self._rng_free:
                draw_period(self.disturbance, self._rngs, self.t, self._offsets_t, self.X, pt.w_tilde, xo, self.names,
                            self.homogeneous, self.W, self._sinusoid)
            elif not self._ball_draw():
                draw_period(self.disturbance, self.rngs, self.t, self._offsets_t, self.X, pt.w_tilde, xo, self.names,
                            self.homogeneous, self.W, self._sinusoid)
            self._rk4(traj, self.U, self.W, self.dt, 0, self.S)
            return
        per_copy = getattr(self.disturbance, "needs_scenario", False) and self.factory is not None
        for s in range(self.S):
            if per_copy:  # a geometry-dependent model, copies with their own scenarios
                for b in range(self.B):
                    self.disturbance.bind(self.scenarios[b])
                    draw_substep(self.disturbance, self.rngs[b : b + 1], self.t[b : b + 1] + s * self.dt,
                                 traj[b : b + 1, s], pt.w_tilde[b : b + 1], xo, self.names, self.homogeneous,
                                 self.W[b : b + 1, s])
            else:
                draw_substep(self.disturbance, self.rngs, self.t + s * self.dt, traj[:, s], pt.w_tilde, xo,
                             self.names, self.homogeneous, self.W[:, s])
            self._rk4(traj, self.U, self.W, self.dt, s, s + 1)

    def step(self, U: np.ndarray) -> dict[str, np.ndarray]:
        """Advance every copy one period with the flat inputs ``U`` ``(B, sum m)`` (validated, projected).

        Returns ``{"rewards" (B, N), "terminated" (B,), "truncated" (B,),
        "success" (B,), "numerical_error" (B,), "violated" (B, N), "arrived" (B, N)}`` (the
        engine's output buffers: overwritten by the next step, copy to keep); the
        geometry is in :attr:`geo` (a :class:`StepGeometry`). With
        ``autoreset``, ``"final"`` holds a copy of the geometry of the copies
        that ended and ``"reset"`` their indices (their rows of :attr:`geo`
        then describe the new episode's start).
        """
        t0 = self._t0
        t0[...] = self.t
        self.integrate(U)
        self._post(self._all, self.traj, self.U, *self._post_args)
        cont = self._continuous
        out = dict(self._out)
        if cont is not None:  # the continuous period replaces the sub-step check's answers
            g, pt = self.geo, self.params
            vt = g.violation_time
            vt.fill(np.nan)  # rows the check leaves (copies with a non-finite entry) stay nan
            cont.check(self._all, self.traj, self.U, self.W, self.dt, t0, pt.offset, pt.targets, g.clearance,
                       g.other, vt, g.first_substep)
            # the finish kernel writes sub-step end times into a scratch array; the skipped copies take them
            self._finish(t0, self.h, self.dt, self.violation_penalty, self._terminating, *self._finish_args_cont)
            if not g.finite.all():  # (a finite period has finite states, inputs and disturbances: all checked)
                np.copyto(vt, self._vt_sub, where=np.isnan(vt))
        else:
            self._finish(t0, self.h, self.dt, self.violation_penalty, self._terminating, *self._finish_args)
        if self.autoreset:
            done = np.flatnonzero(out["terminated"] | out["truncated"])
            out["reset"] = done
            if done.size:
                out["final"] = self.snapshot(done)
                self.reset(done)
        return out

    def snapshot(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Copies of the geometry rows ``idx`` (for final observations and infos)."""
        g = self.geo
        return {k: getattr(g, k)[idx].copy() for k in (
            "clearance", "first_substep", "other", "violation_time", "observations", "position_error",
            "heading_error", "mpc_cost", "errors")} | {"time": self.t[idx].copy(), "state": self.X[idx].copy()}

    def memory_bytes(self) -> int:
        """Bytes held in the engine's arrays (state, parameters, buffers, outputs)."""
        arrays = [self.X, self.t, self.steps, self.episode_violations, self.traj, self.W, self.U, self._F]
        arrays += [v for v in vars(self.geo).values() if isinstance(v, np.ndarray)]
        seen: set[int] = set()
        total = 0
        for a in arrays:
            if id(a) not in seen:
                seen.add(id(a))
                total += a.nbytes
        return total + self.params.nbytes()
