"""The filter in the training loop forecasts the policy being trained (``TrainConfig.filter_forecast``).

At the start of every rollout :class:`ForecastHook` hands each env copy's
``SafetyFilterWrapper`` (``set_policy``) a :class:`TrainingForecast`: the
current actor's deterministic action (``policy.predict(obs, deterministic=True)``)
on observations normalised with a frozen copy of the ``VecNormalize``
statistics and padded as in training, scaled to env units with the run's
``action_limit``. The filter then checks the policy's own plan over the horizon
(:mod:`dnmpc_gym.controllers.policy_forecast`) instead of assuming it stops.
The sampled (exploring) action is what is proposed and filtered; the forecast
only supplies its tail. For a residual policy (``prior``) the forecast is the prior's action
plus the network's mean, composed as :class:`~dnmpc_gym.training.residual.ResidualVecEnv`
composes them. Copies must run in-process (``subprocess=False``), or
the actor is pickled to each worker at every rollout.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from dnmpc_gym.envs.actions import action_box, predict_in_box
from dnmpc_gym.training.fast_actor import FastActor
from dnmpc_gym.training.residual import residual_action

__all__ = ["TrainingForecast", "ForecastHook"]


class _FrozenObsNorm:
    """``VecNormalize.normalize_obs`` with statistics copied at one moment (never updated)."""

    def __init__(self, vecnorm: Any) -> None:
        self.mean = np.array(vecnorm.obs_rms.mean, dtype=np.float64)
        self.var = np.array(vecnorm.obs_rms.var, dtype=np.float64)
        self.clip, self.eps = float(vecnorm.clip_obs), float(vecnorm.epsilon)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        return np.clip((obs - self.mean) / np.sqrt(self.var + self.eps), -self.clip, self.clip).astype(np.float32)


class TrainingForecast:
    """A trained-so-far SB3 actor as ``fn(observations, env) -> {agent: action in env units}``.

    Args:
        policy: the SB3 policy (``model.policy``; answers ``predict(obs, deterministic=True)``).
        vecnorm: the training ``VecNormalize`` (its statistics are copied) or ``None``.
        action_limit: training's cap (env units) on the ``[-1, 1]`` actions.
        padding: the run's :class:`~dnmpc_gym.training.mixed_shapes.ObservationPadding`, if any.
    """

    def __init__(self, policy: Any, vecnorm: Any = None, action_limit: float | None = 4.0,
                 padding: Any = None, prior: Any = None) -> None:
        if prior is not None and padding is None:
            raise ValueError("a residual policy's forecast (prior given) needs the observation padding the prior reads")
        self.policy = policy
        self.actor = FastActor(policy)
        self.norm = _FrozenObsNorm(vecnorm) if vecnorm is not None else None
        self.action_limit = action_limit
        self.padding = padding
        self.prior = prior

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        if self.padding is not None:
            observations = self.padding.pad_dict(observations, env)
        agents = [a for a in env.unwrapped.possible_agents if a in observations]
        if self.prior is None:
            return predict_in_box(self.actor, observations, agents, env, self.action_limit, self.norm)
        # residual: clip(prior(obs) / high + network(normalised obs), -1, 1) high, as ResidualVecEnv composes it
        obs = np.stack([observations[a] for a in agents]).astype(np.float32)
        res, _ = self.actor.predict(self.norm.normalize_obs(obs) if self.norm is not None else obs, True)
        high = np.stack([action_box(env, a, self.action_limit) for a in agents])
        act = residual_action(self.prior, obs, np.clip(np.asarray(res, float), -1.0, 1.0), high)
        return {a: act[k] for k, a in enumerate(agents)}


class ForecastHook(BaseCallback):
    """Give every copy's filter the current policy at each rollout start (see the module docstring).

    Args:
        action_limit: training's ``action_limit``.
        padding: the run's observation padding, if any.
    """

    def __init__(self, action_limit: float | None = 4.0, padding: Any = None, verbose: int = 0,
                 prior: Any = None) -> None:
        super().__init__(verbose)
        self.action_limit, self.padding, self.prior = action_limit, padding, prior
        self.pushes = 0

    def _push(self) -> None:
        from stable_baselines3.common.vec_env import VecNormalize

        env = self.model.get_env()
        vecnorm = env if isinstance(env, VecNormalize) else None
        policy = self.model.policy
        in_process = not getattr(env.unwrapped if hasattr(env, "unwrapped") else env, "subprocess", False)
        fc = TrainingForecast(policy if in_process else copy.deepcopy(policy), vecnorm, self.action_limit,
                              self.padding, self.prior)
        env.env_method("set_policy", fc)
        self.pushes += 1

    def _on_training_start(self) -> None:
        self._push()

    def _on_rollout_start(self) -> None:
        self._push()

    def _on_step(self) -> bool:
        return True
