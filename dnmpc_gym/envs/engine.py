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

from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.disturbances import PaperSinusoid, UniformBall, ZeroDisturbance, make_disturbance
from dnmpc_gym.envs import _accel, _fused, _pcg
from dnmpc_gym.envs._draws import draw_period, draw_substep, sinusoid_kernel
from dnmpc_gym.envs._integrate import TeamLayout, rk4_numpy, rk4_state_kernel
from dnmpc_gym.envs._params import (
    CopyParams,
    StepGeometry,
    scenario_params,
    shape_key,
    terminate_set,
)
from dnmpc_gym.envs._reference import finish_numpy, post_numpy
from dnmpc_gym.envs._streams import CopyStreams
from dnmpc_gym.envs.continuous import BatchChecker, ContinuousTimeUnavailable
from dnmpc_gym.envs.observations import ObservationLayout
from dnmpc_gym.scenario import Scenario

__all__ = ["Engine", "StepGeometry", "terminate_set"]

_F8 = np.dtype(np.float64)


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
        self.streams = CopyStreams(B)
        self._ball_bufs: tuple[np.ndarray, np.ndarray] | None = None
        # preallocated outputs
        self.traj = np.zeros((B, S + 1, nxt))
        self.W = np.zeros((B, S, nxt))
        self.U = np.zeros((B, self.nut))
        self._ushape = self.U.shape
        W_obs = self.obs_layout.width
        nxmax = self.obs_layout.xidx.shape[1]
        per_agent = np.zeros((4, B, N))  # position_error, heading_error, cost, mpc_cost: rows C-contiguous
        self.geo = StepGeometry(
            clearance=np.full((B, 4, N), np.inf), first_substep=np.full((B, 4, N), -1, np.int64),
            other=np.full((B, 4, N), -1, np.int64), violation_time=np.full((B, 4, N), np.inf),
            observations=np.zeros((B, N, W_obs), np.float32), errors=np.zeros((B, N, nxmax)),
            position_error=per_agent[0], heading_error=per_agent[1], mpc_cost=per_agent[3],
            finite=np.ones(B, bool), trajectory=self.traj, disturbances=self.W, inputs=self.U, dt=self.dt,
            cost=per_agent[2], per_agent=per_agent, spec_rows=np.zeros((B, 2, N, 4)),
            spec_violated=np.zeros((B, N, 4), bool),
        )
        self._F = np.zeros((B, N))
        self._t0 = np.zeros(B)
        #: the finish kernel's sub-step violation times when the continuous check decides them
        self._vt_sub = np.full((B, 4, N), np.inf)
        flags = np.zeros((3, B), bool)  # numerical_error, terminated, truncated: one array, rows C-contiguous
        agent_flags = np.zeros((2, B, N), bool)  # violated, arrived
        self._out = {"rewards": np.zeros((B, N)), "violated": agent_flags[0], "arrived": agent_flags[1],
                     "success": np.zeros(B, bool), "numerical_error": flags[0], "terminated": flags[1],
                     "truncated": flags[2], "flags": flags, "agent_flags": agent_flags}
        self._reset_template = _fused.reset_template(self, scenario_factory is None)  # see _fused._reset
        self.disturbance.bind(scenario)
        self._bind()

    # -- back-end ------------------------------------------------------------
    def _bind(self) -> None:
        """The back-end's step functions: ``_advance`` (inputs, draws, RK4), ``_geometry`` (checks,
        observations, finish) and ``_reset_rows``; :meth:`step` calls them without a branch."""
        numba = self.accelerator == "numba"
        self._ball_fn = None  # (built on first use: _ball_draw)
        self._post = _accel.post_kernel if numba else post_numpy
        self._finish = _accel.finish_kernel if numba else finish_numpy
        self._sinusoid = sinusoid_kernel if numba else None
        self._args()
        self._geometry, self._reset_rows = self._geometry_calls, self._reset_calls
        if numba:
            self._state = _fused.state_for(self)
            st = self._state
            self._k_adv = _fused.entry(_fused.advance_kernel, st, self.U, 0)
            self._k_rk4 = _fused.entry(rk4_state_kernel(self.team), st, 0, 0)
            self._k_geo = _fused.entry(_fused.geometry_kernel, st, True)
            self._k_reset = _fused.entry(_fused.reset_kernel, st, self._all)
            k_rk4 = self._k_rk4
            self._rk4 = lambda traj, U, W, dt, s_from, s_to: k_rk4(st, s_from, s_to)  # sub-step by sub-step
            self._advance, self._reset_rows = self._advance_fused, self._reset_fused
            if self._continuous is None or not self._continuous.padded:
                self._geometry = self._geometry_fused
        else:
            team = self.team

            def rk4(traj, U, W, dt, s_from, s_to):
                rk4_numpy(team, traj, U, W, dt, s_from, s_to)

            self._rk4 = rk4
            self._advance = self._advance_calls

    #: the copies' generators (brought up to date with the compiled draws); assigning replaces them
    rngs = property(lambda self: self.streams.generators(), lambda self, value: self.streams.replace(value))

    def _ball_draw(self) -> bool:
        """The "ball" draws of every copy in one compiled loop (numba back-end); False if not applicable."""
        if (self.accelerator != "numba" or type(self.disturbance) is not UniformBall or not self.homogeneous
                or not (self.streams.all_hot or self.streams.heat())):
            return False
        if self._ball_fn is None:
            self._ball_fn = _pcg.ball_period_fn(self.streams.st, self.params.w_tilde, *self._ball_buffers(), self.W)
        self._ball_fn()
        return True

    def _ball_buffers(self) -> tuple[np.ndarray, np.ndarray]:
        if self._ball_bufs is None:  # the normals (B, S, N, d) and uniforms (B, S, N)
            self._ball_bufs = (np.empty((self.B, self.S, self.N, self.nxt // self.N)), np.empty((self.B, self.S, self.N)))
        return self._ball_bufs

    _UNPICKLED = ("_post", "_rk4", "_finish", "_sinusoid", "_post_args", "_finish_args", "_finish_args_cont", "_state",
                  "_k_adv", "_k_rk4", "_k_geo", "_k_reset", "_advance", "_geometry", "_reset_rows", "_ball_fn")

    def __getstate__(self) -> dict:
        return {k: v for k, v in self.__dict__.items() if k not in self._UNPICKLED}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind()

    def fresh_streams(self) -> None:
        """Independent generators for every copy (a copied engine calls this: copies must not share draws)."""
        self.streams.fresh()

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
        #: what the compiled advance kernel draws itself (the rest is drawn here before it)
        if self.state_dependent:
            self._draw_kind = _fused.DRAW_GIVEN
        elif type(d) is ZeroDisturbance:
            self._draw_kind = _fused.DRAW_ZERO
        elif type(d) is PaperSinusoid and self.homogeneous:
            self._draw_kind = _fused.DRAW_SINUSOID
        elif type(d) is UniformBall and self.homogeneous and self.nxt // self.N <= 2:
            self._draw_kind = _fused.DRAW_BALL
        else:
            self._draw_kind = _fused.DRAW_GIVEN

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
        self._reset_template[0][:] = False  # the copies' parameters may differ from now on

    def reset(self, idx: np.ndarray | None = None, seeds: list[int] | None = None) -> None:
        """Reset the copies ``idx`` (default all), reseeding copy ``idx[j]`` with ``seeds[j]`` if given."""
        idx = self._all if idx is None else np.ascontiguousarray(idx, dtype=np.int64)
        if seeds is not None or self.factory is not None:
            for j, b in enumerate(idx.tolist()):
                if seeds is not None:
                    self.streams.seed(b, seeds[j])
                if self.factory is not None:
                    self.set_scenario(b, self.factory(seed=int(self.streams.generator(b).integers(2**31 - 1))))
        self._reset_rows(idx)

    def _reset_fused(self, idx: np.ndarray) -> None:
        self._k_reset(self._state, idx)

    def _reset_calls(self, idx: np.ndarray) -> None:
        start = self.params.start[idx]
        self.t[idx] = 0.0
        self.steps[idx] = 0
        self.episode_violations[idx] = 0
        # S = 1: the check of the start state alone
        self._post(idx, np.stack([start, start], axis=1), np.zeros((idx.size, self.nut)), *self._post_args)
        g = self.geo
        # a start that violates a spec (validation forbids it) does so at time 0
        g.violation_time[idx] = np.where(g.first_substep[idx] > 0, 0.0, np.inf)
        g.mpc_cost[idx] = 0.0
        self._info_rows(idx)
        o = self._out
        o["violated"][idx] = g.spec_violated[idx].any(axis=2)
        g.cost[idx] = o["violated"][idx]
        o["arrived"][idx] = g.position_error[idx] <= self.params.goal_tolerance[idx, None]

    def _info_rows(self, idx: np.ndarray) -> None:
        """The infos' blocks of the copies ``idx`` (clearances and times per agent; see StepGeometry)."""
        g = self.geo
        g.spec_rows[idx, 0] = np.swapaxes(g.clearance[idx], 1, 2)
        g.spec_rows[idx, 1] = np.swapaxes(g.violation_time[idx], 1, 2)
        g.spec_violated[idx] = g.spec_rows[idx, 0] <= 0.0

    # -- step ------------------------------------------------------------------
    def _draw(self) -> None:
        """Draw the disturbances of the period into ``W`` here (what the compiled kernel does not draw)."""
        pt = self.params
        xo = self.team.xo
        if self._rng_free:
            draw_period(self.disturbance, self.streams.raw, self.t, self._offsets_t, self.X, pt.w_tilde, xo, self.names,
                        self.homogeneous, self.W, self._sinusoid)
        elif not self._ball_draw():
            draw_period(self.disturbance, self.rngs, self.t, self._offsets_t, self.X, pt.w_tilde, xo, self.names,
                        self.homogeneous, self.W, self._sinusoid)

    def _substeps(self) -> None:
        """A state-dependent disturbance: drawn at every sub-step's start state, between the RK4 sub-steps."""
        pt = self.params
        xo = self.team.xo
        traj = self.traj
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

    def _advance_calls(self, U: np.ndarray) -> None:
        self._t0[...] = self.t
        self.U[...] = U
        self.traj[:, 0] = self.X
        if self.state_dependent:
            self._substeps()
            return
        self._draw()
        self._rk4(self.traj, self.U, self.W, self.dt, 0, self.S)

    def _advance_fused(self, U: np.ndarray) -> None:
        if type(U) is not np.ndarray or U.dtype is not _F8 or not U.flags.c_contiguous:  # the kernel's exact type
            U = np.ascontiguousarray(U, dtype=np.float64)
        if U.shape != self._ushape:
            raise ValueError(f"inputs have shape {U.shape}, expected {self._ushape} (copies, sum of input sizes)")
        kind = self._draw_kind
        if kind == _fused.DRAW_BALL and not (self.streams.all_hot or self.streams.heat()):
            kind = _fused.DRAW_GIVEN
        if kind == _fused.DRAW_GIVEN and not self.state_dependent:
            self._draw()
        st = self._state
        self._k_adv(st, U, kind)
        if self.state_dependent:
            self._substeps()
        else:
            self._k_rk4(st, 0, self.S)

    def _geometry_fused(self) -> None:
        self._k_geo(self._state, self._continuous is not None)

    def _geometry_calls(self) -> None:
        self._post(self._all, self.traj, self.U, *self._post_args)
        cont = self._continuous
        if cont is not None:  # the continuous period replaces the sub-step check's answers
            g, pt = self.geo, self.params
            vt = g.violation_time
            vt.fill(np.nan)  # rows the check leaves (copies with a non-finite entry) stay nan
            cont.check(self._all, self.traj, self.U, self.W, self.dt, self._t0, pt.offset, pt.targets, g.clearance,
                       g.other, vt, g.first_substep)
            # the finish kernel writes sub-step end times into a scratch array; the skipped copies take them
            self._finish(self._t0, self.h, self.dt, self.violation_penalty, self._terminating,
                         *self._finish_args_cont)
            if not g.finite.all():  # (a finite period has finite states, inputs and disturbances: all checked)
                np.copyto(vt, self._vt_sub, where=np.isnan(vt))
        else:
            self._finish(self._t0, self.h, self.dt, self.violation_penalty, self._terminating, *self._finish_args)
        self._info_rows(self._all)
        self.geo.cost[...] = self._out["violated"]

    def step(self, U: np.ndarray) -> dict[str, np.ndarray]:
        """Advance every copy one period with the flat inputs ``U`` ``(B, sum m)`` (validated, projected).

        Returns ``{"rewards" (B, N), "terminated" (B,), "truncated" (B,), "success" (B,), "numerical_error"
        (B,), "violated" (B, N), "arrived" (B, N), "flags" (3, B)}`` (``flags``: the numerical error, terminated
        and truncated rows in one array; the engine's output buffers: overwritten by the next step, copy to
        keep); the geometry is in :attr:`geo` (a :class:`StepGeometry`). With ``autoreset``, ``"final"`` holds
        :meth:`snapshot` of the copies that ended and ``"reset"`` their indices (their rows of :attr:`geo`
        then describe the new episode's start).
        """
        self.period(U)
        out = self._out
        if self.autoreset:
            out = dict(out)
            done = np.flatnonzero(out["terminated"] | out["truncated"])
            out["reset"] = done
            if done.size:
                out["final"] = self.snapshot(done)
                self.reset(done)
        return out

    def period(self, U: np.ndarray) -> None:
        """:meth:`step` without its auto-reset and return: the period's draws, RK4, checks and outputs."""
        self._advance(U)
        self._geometry()

    @property
    def compiled_step(self) -> bool:
        """Whether :meth:`period` runs as compiled calls on one state (numba, no padded continuous check)."""
        return self.accelerator == "numba" and self._geometry == self._geometry_fused

    final_keys = ("clearance", "first_substep", "other", "violation_time", "observations", "position_error",
                  "heading_error", "mpc_cost", "errors", "spec_rows", "spec_violated")  # kept by autoreset

    def snapshot(self, idx: np.ndarray, keys: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
        """Copies of the geometry rows ``idx`` (``keys``, default :attr:`final_keys`: what :meth:`step` keeps of the
        copies that ended; a view may need fewer), ``per_agent`` ``(4, J, N)``, ``time``, ``state``, ``arrived``,
        ``success``."""
        g, idx = self.geo, np.asarray(idx, dtype=np.int64)  # (integer indexing copies)
        return {k: getattr(g, k)[idx] for k in (self.final_keys if keys is None else keys)} | {
            "time": self.t[idx], "state": self.X[idx], "per_agent": g.per_agent[:, idx],
            "arrived": self._out["arrived"][idx], "success": self._out["success"][idx]}

    def memory_bytes(self) -> int:
        """Bytes held in the engine's arrays (state, parameters, buffers, outputs)."""
        arrays = [self.X, self.t, self.steps, self.episode_violations, self.traj, self.W, self.U, self._F]
        blocks = {}
        for a in arrays + [v for v in vars(self.geo).values() if isinstance(v, np.ndarray)]:
            while a.base is not None:  # a row of a block: count the block once
                a = a.base
            blocks[id(a)] = a.nbytes
        return sum(blocks.values()) + self.params.nbytes()
