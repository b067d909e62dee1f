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
        self._zero_proj = np.zeros((eng.B, N), dtype=bool)

    def __getstate__(self) -> dict:
        return self.__dict__.copy()

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.engine.fresh_streams()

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
        return eng.geo.observations.copy(), self._infos(self._zero_proj, U, np.zeros(eng.B, bool))

    def step(self, actions: Any):
        eng = self.engine
        U, projected = self._actions.from_array(actions, eng.B)
        res = eng.step(U)
        B, N = eng.B, eng.N
        infos = self._infos(projected, U.reshape(B, N, -1), res["numerical_error"])
        term = np.repeat(res["terminated"][:, None], N, axis=1)
        trunc = np.repeat(res["truncated"][:, None], N, axis=1)
        done = res["reset"]
        if done.size:
            fin = res["final"]
            final_obs = np.zeros(eng.geo.observations.shape, np.float32)
            final_obs[done] = fin["observations"]
            mask = np.zeros(B, bool)
            mask[done] = True
            final_info = {k: np.zeros(v.shape, v.dtype) for k, v in infos.items()}
            for k, v in self._infos_from(fin, done, projected[done], U.reshape(B, N, -1)[done],
                                         res["numerical_error"][done], res["success"][done]).items():
                final_info[k][done] = v
            infos["final_obs"] = final_obs
            infos["_final_obs"] = mask
            infos["final_info"] = final_info
            infos["_final_info"] = mask.copy()
            # the reset copies' infos describe the new episode's start
            start = self._infos_from(eng.snapshot(done), done, np.zeros((done.size, N), bool),
                                     np.zeros((done.size, N, self._m)), np.zeros(done.size, bool))
            for k, v in start.items():
                infos[k][done] = v
        return eng.geo.observations.copy(), res["rewards"].copy(), term, trunc, infos

    def _infos(self, projected: np.ndarray, applied: np.ndarray, numerical: np.ndarray) -> dict[str, Any]:
        eng = self.engine
        snap = {k: getattr(eng.geo, k) for k in ("clearance", "violation_time", "position_error",
                                                  "heading_error", "mpc_cost")}
        snap["time"] = eng.t
        return self._infos_from(snap, np.arange(eng.B), projected, applied, numerical)

    def _infos_from(self, g: dict[str, np.ndarray], idx: np.ndarray, projected, applied, numerical,
                    success: np.ndarray | None = None) -> dict[str, Any]:
        """Infos ``(J, N, ...)`` of the copies ``idx`` from geometry rows ``g`` (all per agent)."""
        N = self.engine.N
        clear = np.swapaxes(g["clearance"], 1, 2).copy()  # (J, N, 4)
        pe = g["position_error"].copy()
        arrived = pe <= self.engine.params.goal_tolerance[idx][:, None]
        violated = clear <= 0.0
        if success is None:
            success = arrived.all(axis=1)
        return {
            "time": np.repeat(np.asarray(g["time"], float)[:, None], N, axis=1),
            "position_error": pe,
            "heading_error": g["heading_error"].copy(),
            "arrived": arrived,
            "success": np.repeat(np.asarray(success, bool)[:, None], N, axis=1),
            "clearance": clear,
            "violated": violated,
            "violation_time": np.swapaxes(g["violation_time"], 1, 2).copy(),
            "cost": violated.any(axis=2).astype(float),
            "mpc_cost": g["mpc_cost"].copy(),
            "action_projected": np.asarray(projected, bool).copy(),
            "applied_action": np.asarray(applied, float).copy(),
            "numerical_error": np.repeat(np.asarray(numerical, bool)[:, None], N, axis=1),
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
