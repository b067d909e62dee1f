"""``navigation_v0.vector_env``: B copies of one team in one batched env (Gymnasium vector conventions).

``reset(seed=None, options=None) -> (obs, infos)`` and ``step(actions) ->
(obs, rewards, terminations, truncations, infos)`` with ``actions`` of shape
``(B, N, m)``, observations ``(B, N, obs_dim)`` float32, rewards
``(B, N)`` float64, terminations/truncations ``(B, N)`` bool (every agent of a
copy ends together).

**Auto-reset: same step** (Gymnasium's ``AutoresetMode.SAME_STEP``, what
SB3's VecEnv does): a copy that ends is reset inside the same ``step``; the
returned observation and infos of that copy are those of the new episode,
``infos["final_obs"]`` ``(B, N, obs_dim)`` holds the last observation and
``infos["final_info"]`` the last infos (same keys, same shapes) of the copies
flagged in ``infos["_final_obs"]`` / ``infos["_final_info"]`` ``(B,)``
(rows of other copies are zeros). ``metadata["autoreset_mode"]`` says so.

**Infos**: a dict of arrays with leading ``(B, N)`` (per agent; per-copy
values such as ``time`` and ``success`` repeated over the agents), the keys of :mod:`dnmpc_gym.envs.infos` (``clearance`` ``(B, N, 4)``
...), at reset and at every step.

**Seeding**: ``reset(seed=s)`` seeds copy b with ``s + b``; copy b then equals
``parallel_env`` reset with seed ``s + b``, bit for bit, over whole
episodes and auto-resets (auto-resets continue each copy's own stream, as
``parallel_env.reset()`` without a seed does).

**Random scenarios**: ``scenario="random"`` draws a new scenario per copy
and episode from the copy's stream; every copy must keep one team shape
(models, N, L, h), so ``random_kwargs`` fixes ``n_agents``, ``n_obstacles``,
``dim`` and ``dynamics`` (their defaults if not given). The observation
bounds are those of the first scenario (equal for every random scenario of
the same kwargs). The team must use one dynamics model (parameter sharing:
one observation and action space for every agent).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium
import numpy as np

from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.envs import _vecstep
from dnmpc_gym.envs.actions import ActionChecker
from dnmpc_gym.envs.engine import Engine
from dnmpc_gym.envs.parallel import check_seed, make_spaces
from dnmpc_gym.scenarios import make_scenario

__all__ = ["NavigationVectorEnv"]


class NavigationVectorEnv:
    """B copies of ``navigation_v0`` stepped together (see the module docstring)."""

    metadata = {"name": "navigation_v0", "autoreset_mode": gymnasium.vector.AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int = 1, scenario: Any = "paper", max_steps: int | None = None,
                 substeps: int = 10, disturbance: Any = None, terminate_on: Any = "any",
                 violation_penalty: float = 100.0, random_kwargs: dict[str, Any] | None = None,
                 max_cycles: int | None = None, accelerator: str | None = None,
                 normalize_actions: bool = False, render_mode: str | None = None) -> None:
        if render_mode is not None:
            raise ValueError("vector_env does not render; use parallel_env(render_mode=...) for frames")
        if max_steps is not None and max_cycles is not None and max_steps != max_cycles:
            raise ValueError(f"max_steps={max_steps} and max_cycles={max_cycles} disagree")
        steps_arg = max_steps if max_steps is not None else max_cycles
        factory = None
        if isinstance(scenario, str) and scenario == "random":
            from dnmpc_gym.scenarios import random as random_scenario

            factory = functools.partial(random_scenario, **dict(random_kwargs or {}))
            scenario = factory(seed=0)
        sc = make_scenario(scenario)
        if len({repr(d.to_dict()) for d in sc.dynamics}) != 1:
            raise ValueError("vector_env needs one dynamics model for every agent (one observation/action space)")
        self.engine = Engine(sc, num_envs, substeps=substeps, disturbance=disturbance, terminate_on=terminate_on,
                             violation_penalty=violation_penalty, max_steps=steps_arg, accelerator=accelerator,
                             scenario_factory=factory, autoreset=True)
        eng = self.engine
        eng.final_keys = ("observations", "spec_rows", "spec_violated")  # what the final infos read
        self.num_envs = eng.B
        self.num_agents = eng.N
        self.possible_agents = list(eng.names)
        self.scenario = sc
        obs, act = make_spaces(eng, normalize_actions)
        self.single_observation_space = obs[eng.names[0]]
        self.single_action_space = act[eng.names[0]]
        N = eng.N
        so, sa = self.single_observation_space, self.single_action_space
        self.observation_space = gymnasium.spaces.Box(
            np.broadcast_to(so.low, (eng.B, N, *so.shape)), np.broadcast_to(so.high, (eng.B, N, *so.shape)),
            dtype=np.float32)
        self.action_space = gymnasium.spaces.Box(
            np.broadcast_to(sa.low, (eng.B, N, *sa.shape)), np.broadcast_to(sa.high, (eng.B, N, *sa.shape)),
            dtype=np.float32)
        self.state_dim = eng.nxt + 1
        self._actions = ActionChecker(eng.names, [d.input_dim for d in sc.dynamics],
                                      np.array([a.input_bound for a in sc.agents]), normalize_actions)
        self._m = sc.dynamics[0].input_dim
        self._bind()

    def _bind(self) -> None:
        """The compiled outputs (:mod:`dnmpc_gym.envs._vecstep`) where the engine steps in compiled calls;
        else (the numpy reference) :meth:`_step_reference`."""
        eng = self.engine
        self._fast = None
        if eng.compiled_step:
            self._layout = _vecstep.Layout(eng.B, eng.N, self._m, eng.obs_layout.width)
            lay = self._layout
            self._sizes = (lay.n64, lay.n64_all, lay.nb1, lay.nb1_all)
            self._fast = _vecstep.bind(eng, lay)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_fast", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.engine.fresh_streams()
        self._bind()

    # -- API -------------------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        seed = check_seed(seed)
        if options:
            raise ValueError(f"vector_env.reset takes no options, got {sorted(options)}")
        eng = self.engine
        eng.reset(seeds=None if seed is None else [seed + b for b in range(eng.B)])
        if seed is not None:
            self.action_space.seed(seed)
            self.observation_space.seed(seed + 1000)
        U = np.zeros((eng.B, eng.N, self._m))
        return eng.geo.observations.copy(), self._infos(np.zeros((eng.B, eng.N), bool), U, np.zeros(eng.B, bool))

    def step(self, actions: Any):
        eng = self.engine
        U, projected = self._actions.from_array(actions, eng.B)
        if self._fast is None:
            return self._step_reference(U, projected)
        if projected.dtype != np.bool_ or not projected.flags.c_contiguous:  # the kernel's exact type
            projected = np.ascontiguousarray(projected, dtype=np.bool_)
        eng.period(U)
        outputs, main = self._fast
        st = eng._state
        if eng.factory is None:  # the kernel resets the copies that ended
            count, done, f, q, o = outputs(st, projected, 2, *self._sizes)
        else:  # each copy that ended draws its next scenario here, between the final rows and the step's
            count, done, f, q, o = outputs(st, projected, 1, *self._sizes)
            if count:
                eng.reset(done)
            main(st, projected, f, q, o, done)
        return self._layout.views(f, q, o, count > 0)

    def _step_reference(self, U: np.ndarray, projected: np.ndarray):
        """:meth:`step` on the engine's own outputs in numpy (the reference the compiled outputs equal)."""
        eng = self.engine
        res = eng.step(U)
        B, N = eng.B, eng.N
        applied = U.reshape(B, N, -1)
        numerical = res["numerical_error"]
        term = np.repeat(res["terminated"][:, None], N, axis=1)
        trunc = np.repeat(res["truncated"][:, None], N, axis=1)
        done = res["reset"]
        final = None
        if done.size:
            fin = res["final"]
            final_obs = fin["observations"] if done.size == B else np.zeros(eng.geo.observations.shape, np.float32)
            if done.size < B:
                final_obs[done] = fin["observations"]
            mask = np.zeros(B, bool)
            mask[done] = True
            rows = self._infos_from(fin, projected[done], applied[done], numerical[done], fin["success"])
            if done.size == B:
                final_info = rows
            else:
                final_info = {k: np.zeros((B, *v.shape[1:]), v.dtype) for k, v in rows.items()}
                for k, v in rows.items():
                    final_info[k][done] = v
            final = {"final_obs": final_obs, "_final_obs": mask, "final_info": final_info,
                     "_final_info": mask.copy()}
            # the reset copies' infos describe the new episode's start (the engine's rows do already)
            projected[done] = False  # (fresh arrays: the final rows above are copies)
            applied[done] = 0.0
            numerical = numerical.copy()
            numerical[done] = False
        infos = self._infos(projected, applied, numerical)
        if final is not None:
            infos.update(final)
        return eng.geo.observations.copy(), res["rewards"].copy(), term, trunc, infos

    def _infos(self, projected: np.ndarray, applied: np.ndarray, numerical: np.ndarray) -> dict[str, Any]:
        """Infos ``(B, N, ...)`` of every copy from the engine's rows (``projected`` is handed out as is)."""
        eng = self.engine
        g = eng.geo
        snap = {"time": eng.t, "per_agent": g.per_agent, "spec_rows": g.spec_rows, "spec_violated": g.spec_violated,
                "arrived": eng._out["arrived"]}
        return self._infos_from(snap, projected, applied, numerical)

    def _infos_from(self, g: dict[str, np.ndarray], projected: np.ndarray, applied: np.ndarray,
                    numerical: np.ndarray, success: np.ndarray | None = None) -> dict[str, Any]:
        """Infos ``(J, N, ...)`` from engine rows ``g`` (``Engine.snapshot`` keys); ``projected`` and
        ``applied`` are handed out as they are (fresh arrays)."""
        N = self.engine.N
        pe, he, cost, mpc = g["per_agent"]
        arrived = g["arrived"].copy()
        if success is None:
            success = arrived.all(axis=1)
        return {
            "time": np.repeat(g["time"][:, None], N, axis=1),
            "position_error": pe.copy(),
            "heading_error": he.copy(),
            "arrived": arrived,
            "success": np.repeat(success[:, None], N, axis=1),
            "clearance": g["spec_rows"][:, 0].copy(),
            "violated": g["spec_violated"].copy(),
            "violation_time": g["spec_rows"][:, 1].copy(),
            "cost": cost.copy(),
            "mpc_cost": mpc.copy(),
            "action_projected": projected,
            "applied_action": applied,
            "numerical_error": np.repeat(numerical[:, None], N, axis=1),
        }

    def state(self) -> np.ndarray:
        """``(B, state_dim)``: each copy's flat state (angles wrapped) followed by its time (s)."""
        eng = self.engine
        return np.concatenate([eng.X, eng.t[:, None]], axis=1)

    @property
    def episode_violations(self) -> dict[str, np.ndarray]:
        """Violating agent-steps per spec over each copy's current episode, ``(B,)`` each."""
        return {s.value: self.engine.episode_violations[:, k].copy() for k, s in enumerate(SAFETY_SPECS)}

    def close(self) -> None:
        pass
