"""The deterministic action of an SB3 actor-critic without ``predict``'s per-call overhead.

``model.predict(obs, deterministic=True)`` for PPO/A2C with a Gaussian policy on a
``Box`` is ``clip(action_net(mlp_extractor.forward_actor(extract_features(obs))), low, high)``
after switching the policy to eval mode, converting and checking the observation and
building the distribution object; for the 3-6 agents of one team that bookkeeping is
about half of the 1-1.5 ms a call costs. The safety filter's policy forecast calls the policy
K - 1 = 5 extra times per step, so it added up. :class:`FastActor` runs the same torch
modules on the same float32 tensor (the same operations, so the same numbers: tested with
``np.array_equal`` against ``predict``) and falls back to ``predict`` for anything else
(SAC, squashed or state-dependent-noise policies, images, dict observations, sampled actions).
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["FastActor"]


def _fast_path(policy: Any) -> bool:
    from gymnasium import spaces
    from stable_baselines3.common.distributions import DiagGaussianDistribution
    from stable_baselines3.common.policies import ActorCriticPolicy
    from stable_baselines3.common.preprocessing import is_image_space
    from stable_baselines3.common.torch_layers import FlattenExtractor

    return (isinstance(policy, ActorCriticPolicy) and isinstance(policy.action_dist, DiagGaussianDistribution)
            and isinstance(policy.action_space, spaces.Box) and isinstance(policy.observation_space, spaces.Box)
            and not policy.squash_output and not is_image_space(policy.observation_space)
            and isinstance(policy.pi_features_extractor, FlattenExtractor))


class FastActor:
    """``predict(obs, deterministic)`` of an SB3 model or policy, with the fast path of the module docstring.

    Args:
        model: an SB3 algorithm (``.policy``) or an SB3 policy (e.g. ``model.policy`` during training).
    """

    def __init__(self, model: Any) -> None:
        self.model = model
        policy = getattr(model, "policy", model)
        self._policy = policy if _fast_path(policy) else None
        if self._policy is not None:
            self._low = np.asarray(policy.action_space.low)
            self._high = np.asarray(policy.action_space.high)
            self._shape = policy.observation_space.shape

    def predict(self, observation: np.ndarray, deterministic: bool = True) -> tuple[np.ndarray, None]:
        """The model's actions for a batch ``(M, *obs_shape)`` of observations (``predict``'s first output)."""
        pol = self._policy
        obs = np.asarray(observation)
        if pol is None or not deterministic or obs.ndim != len(self._shape) + 1 or obs.shape[1:] != self._shape:
            return self.model.predict(observation, deterministic=deterministic)
        import torch

        if pol.training:  # what predict does first (no dropout or batch norm in these networks, but the same state)
            pol.set_training_mode(False)
        with torch.no_grad():
            x = torch.as_tensor(obs, device=pol.device).float()
            latent = pol.mlp_extractor.forward_actor(pol.pi_features_extractor(x))
            mean = pol.action_net(latent).cpu().numpy().reshape((-1, *pol.action_space.shape))
        return np.clip(mean, self._low, self._high), None
