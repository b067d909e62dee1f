"""An SB3 ``VecEnv`` on the batched engine (``navigation_v0.vector_env``), one slot per agent.

Parameter sharing as in :class:`~dnmpc_gym.training.vec_env.MultiAgentVecEnv`
(same conventions, so training code and saved models carry over): with ``B``
copies of a team of ``N`` agents the ``VecEnv`` has ``B * N`` slots and **agent
k of copy b is slot ``b * N + k``**. One ``step`` advances all ``B`` copies in
one engine call instead of a Python loop over copies.

What each slot sees, matching the per-copy training stack
(``TrainingReward`` -> ``EpisodeSummary`` -> ``ScaleActions``):

* actions in ``[-1, 1]^m`` (clipped), sent to the engine as ``a * high`` with
  ``high = min(u~, action_limit)`` per component (env units, as
  :class:`~dnmpc_gym.envs.wrappers.ScaleActions`);
* observations ``(B * N, obs_dim)`` float32, the engine's;
* rewards ``(B * N,)`` float32: the env's reward, or the training reward of a
  :class:`~dnmpc_gym.envs.wrappers.shaped_reward.RewardConfig` (progress on the
  geodesic or Euclidean distance to the goal; positions read from the
  observation's own position ``x_i - x_D``, float32);
* ``dones`` ``(B * N,)``: a copy ends for all its agents at once; its slots
  then carry ``infos[i]["terminal_observation"]`` (the engine's final
  observation), ``infos[i]["TimeLimit.truncated"] = truncated and not
  terminated`` and ``infos[i]["episode_summary"]`` (success, violated,
  violated_<spec>, interventions (0 here: no filter), length, mpc_cost: the
  team's ``sum F h`` over the episode from the engine's ``infos["mpc_cost"]``), and the returned
  observation is the first of the copy's next episode (the engine resets it in
  the same step). Other slots' infos are empty dicts (cheap at B * N = 10^4).

Seeding: ``seed(s)`` makes the next ``reset()`` reset copy ``b`` with
``s + b`` (the engine's convention, and the old VecEnv's); later auto-resets
continue each copy's own stream. ``get_attr``/``set_attr``/``env_method``
address the one vector env behind every slot (one result per requested slot).

The safety filter runs per copy (``SafetyFilterWrapper``), so filtered
training keeps the per-copy :class:`~dnmpc_gym.training.vec_env.MultiAgentVecEnv`.

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.training.engine_vec_env import EngineVecEnv
    venv = EngineVecEnv(navigation_v0.vector_env(num_envs=64, scenario="paper"), action_limit=4.0)
    venv.seed(0)
    obs = venv.reset()                      # (64 * 3, obs_dim) float32
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

from dnmpc_gym.envs.wrappers.shaped_reward import SPECS, RewardConfig
from dnmpc_gym.geodesic import GeodesicField

__all__ = ["EngineVecEnv"]

#: the engine's info keys the reward and the episode summaries read
_STEP_KEYS = ("violated", "success", "mpc_cost", "arrived", "position_error", "clearance")


class EngineVecEnv(VecEnv):
    """SB3 ``VecEnv`` over ``navigation_v0.vector_env``: ``B * N`` slots (see the module docstring).

    Args:
        vector_env: a ``navigation_v0.vector_env(num_envs=B, ...)`` in env action units
            (``normalize_actions=False``).
        action_limit: cap (env units) of the policy's action box, ``None`` for ``u~``.
        reward: a :class:`RewardConfig` for the training reward, ``None`` for the env's reward.
    """

    def __init__(self, vector_env: Any, action_limit: float | None = None,
                 reward: RewardConfig | None = None) -> None:
        self.venv = vector_env
        self.n_copies = int(vector_env.num_envs)
        self.n_agents = int(vector_env.num_agents)
        self.agents = list(vector_env.possible_agents)
        act = vector_env.single_action_space
        high = np.asarray(act.high, dtype=np.float64)
        if np.any(np.asarray(act.low) != -high):
            raise ValueError(f"EngineVecEnv needs a symmetric action box; got {act}")
        self.high = high if action_limit is None else np.minimum(high, float(action_limit))
        self.action_limit = action_limit
        self.reward_config = reward
        space = gymnasium.spaces.Box(-1.0, 1.0, shape=act.shape, dtype=np.float32)
        self.render_mode = None
        super().__init__(self.n_copies * self.n_agents, vector_env.single_observation_space, space)
        self.metadata = {**dict(getattr(vector_env, "metadata", {})), **self.metadata}
        self._seed: int | None = None
        self._actions: np.ndarray | None = None
        self._fields: list[Any] = [None] * self.n_copies
        self._episode_scenarios: list[Any] = [vector_env.scenario] * self.n_copies
        self._field_scenarios: list[Any] = [None] * self.n_copies
        B, N = self.n_copies, self.n_agents
        self._d_prev = np.zeros((B, N))
        self._length = np.zeros(B, dtype=np.int64)
        self._violated = np.zeros((B, len(SPECS)), dtype=bool)
        self._mpc_cost = np.zeros(B)  # team sum F h of each copy's running episode
        self._n = int(vector_env.scenario.position_dim)
        self._max_steps = self._copy_max_steps()

    # -- helpers -------------------------------------------------------------------
    def slot(self, copy: int, agent: int) -> int:
        """The slot of agent index ``agent`` in copy ``copy``: ``copy * N + agent``."""
        return copy * self.n_agents + agent

    def _copy_max_steps(self) -> np.ndarray:
        eng = getattr(self.venv, "engine", None)
        ms = getattr(getattr(eng, "params", None), "max_steps", None)
        if ms is None:
            ms = getattr(self.venv, "max_steps", 0)
        return np.broadcast_to(np.asarray(ms, dtype=np.int64), (self.n_copies,)).copy()

    def _scenario_of(self, b: int) -> Any:
        eng = getattr(self.venv, "engine", None)
        scenarios = getattr(eng, "scenarios", None)
        return scenarios[b] if scenarios is not None else self.venv.scenario

    def _distances(self, obs: np.ndarray, infos: dict[str, Any], copies: np.ndarray | None = None) -> np.ndarray:
        """Distance to the goal ``(B', N)`` (m) under the reward's metric, for ``copies`` (all if None),
        in each copy's scenario of the episode that produced ``obs`` (``self._episode_scenarios``)."""
        cfg = self.reward_config
        idx = np.arange(self.n_copies) if copies is None else copies
        if cfg.progress_metric == "euclidean":
            return np.asarray(infos["position_error"], dtype=float)
        out = np.empty(obs.shape[:2])
        groups: dict[int, list[int]] = {}
        for row, b in enumerate(idx.tolist()):
            sc = self._episode_scenarios[b]
            if self._fields[b] is None or self._field_scenarios[b] is not sc:
                shared = next((f for f, s in zip(self._fields, self._field_scenarios, strict=True)
                               if s is sc and f is not None), None)
                self._fields[b] = shared if shared is not None else GeodesicField(sc)
                self._field_scenarios[b] = sc
            groups.setdefault(id(self._fields[b]), []).append(row)
        for rows in groups.values():  # one vectorised lookup per distinct scenario
            sc = self._episode_scenarios[int(idx[rows[0]])]
            P = obs[rows, :, : self._n].astype(float) + np.asarray(sc.workspace.centre, dtype=float)
            out[rows] = self._fields[int(idx[rows[0]])].distances(P)
        return out

    # -- VecEnv API -------------------------------------------------------------------
    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Copy ``b`` is reset with ``seed + b`` at the next :meth:`reset`."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, 2**31 - 1))
        self._seed = int(seed)
        return [self._seed + b for b in range(self.n_copies)]

    def reset(self) -> VecEnvObs:
        obs, infos = self.venv.reset(seed=self._seed)
        self._seed = None
        self._reset_seeds()
        self._reset_options()
        self._length[:] = 0
        self._violated[:] = False
        self._mpc_cost[:] = 0.0
        self._episode_scenarios = [self._scenario_of(b) for b in range(self.n_copies)]
        if self.reward_config is not None and self.reward_config.kind == "shaped":
            self._d_prev = self._distances(obs, infos)
        self.reset_infos = [{} for _ in range(self.num_envs)]
        return obs.reshape(self.num_envs, -1)

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        want = (self.num_envs, *self.action_space.shape)
        if actions.shape != want:
            raise ValueError(f"expected {self.num_envs} actions (copies x agents) of shape {want}, "
                             f"got shape {actions.shape}")
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_wait() without step_async()"
        B, N = self.n_copies, self.n_agents
        a = np.clip(np.asarray(self._actions, dtype=np.float64).reshape(B, N, -1), -1.0, 1.0)
        self._actions = None
        obs, rewards, terms, truncs, infos = self.venv.step(a * self.high)
        term = np.asarray(terms, dtype=bool)
        trunc = np.asarray(truncs, dtype=bool)
        done_copy = term.any(axis=1) | trunc.any(axis=1)
        ended = np.flatnonzero(done_copy)
        final_info = infos.get("final_info") if ended.size else None
        final_obs = infos.get("final_obs") if ended.size else None
        # the infos of the step just taken: the final infos for the copies that ended
        step_info = {k: np.array(infos[k]) for k in _STEP_KEYS}
        if ended.size:
            for k in _STEP_KEYS:
                step_info[k][ended] = np.asarray(final_info[k])[ended]
        step_obs = obs.copy() if ended.size else obs
        if ended.size:
            step_obs[ended] = final_obs[ended]
        self._length += 1
        self._violated |= np.asarray(step_info["violated"], dtype=bool).any(axis=1)
        self._mpc_cost += np.asarray(step_info["mpc_cost"], dtype=float).sum(axis=1)
        rew = np.asarray(rewards, dtype=np.float64)
        cfg = self.reward_config
        if cfg is not None:
            shaped = cfg.kind == "shaped"
            d = self._distances(step_obs, step_info) if shaped else np.zeros((B, N))
            violated = np.asarray(step_info["violated"], dtype=bool).any(axis=2)
            success = np.asarray(step_info["success"], dtype=bool).reshape(B, -1).any(axis=1)
            rew = cfg(self._d_prev, d, np.asarray(step_info["mpc_cost"], float), step_info["arrived"], success,
                      violated, np.zeros((B, N)), self._max_steps - self._length, step_info["clearance"])
            if shaped:
                self._d_prev = d
                if ended.size:  # the next episode's distances start the next progress term
                    for b in ended.tolist():
                        self._episode_scenarios[b] = self._scenario_of(b)
                    start = {k: np.asarray(infos[k])[ended] for k in _STEP_KEYS}
                    self._d_prev[ended] = self._distances(obs[ended], start, copies=ended)
        out_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        if ended.size:
            success = np.asarray(step_info["success"], dtype=bool).reshape(B, -1).any(axis=1)
            for b in ended.tolist():
                summary = {"success": float(success[b]), "violated": float(self._violated[b].any()),
                           "interventions": 0.0, "length": int(self._length[b]),
                           "mpc_cost": float(self._mpc_cost[b])}
                for k, s in enumerate(SPECS):
                    summary[f"violated_{s}"] = float(self._violated[b, k])
                for k in range(N):
                    out_infos[b * N + k] = {
                        "terminal_observation": final_obs[b, k],
                        "TimeLimit.truncated": bool(trunc[b, k]) and not bool(term[b, k]),
                        "episode_summary": dict(summary),
                    }
                    self.reset_infos[b * N + k] = {}
            self._length[ended] = 0
            self._violated[ended] = False
            self._mpc_cost[ended] = 0.0
        dones = np.repeat(done_copy, N)
        return obs.reshape(self.num_envs, -1), rew.reshape(-1).astype(np.float32), dones, out_infos

    def close(self) -> None:
        self.venv.close()

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the vector env, once per requested slot."""
        value = getattr(self, attr_name) if attr_name == "render_mode" else getattr(self.venv, attr_name)
        return [value] * len(self._get_indices(indices))

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute on the vector env (shared by every slot)."""
        setattr(self.venv, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call a method of the vector env once; its result repeated per requested slot."""
        result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
        return [result] * len(self._get_indices(indices))

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """The engine is never wrapped in Gymnasium wrappers."""
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        """The vector env does not render (use ``parallel_env(render_mode="rgb_array")``)."""
        return [None] * self.num_envs
