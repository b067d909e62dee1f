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

When the actor is SB3's own ``MlpExtractor`` with a ``Sequential`` of ``Linear`` layers and
``Tanh`` / ``ReLU`` activations (every shipped preset) and no module has hooks, the layers'
``forward`` bodies are called directly (``torch.nn.functional.linear(x, weight, bias)``,
``torch.tanh``, ``torch.relu``: exactly what ``Linear.forward``, ``Tanh.forward`` and
``ReLU.forward`` call, on the same tensors, so the same kernels and numbers), without
``nn.Module.__call__``'s hook bookkeeping per layer (about half of what is left per call for a
team). The weights are read from the modules at every call, so a model being trained is
followed.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["FastActor"]

#: torch's process-wide module hooks: if any is set, the modules are called as modules
_GLOBAL_HOOKS = ("_global_forward_hooks", "_global_forward_pre_hooks")


def _direct_layers(policy: Any) -> tuple[list[tuple[str, Any]], list[Any]] | None:
    """The actor's layers as ``(kind, module)`` for the direct calls of the module docstring and every
    module whose ``__call__`` they skip, or None."""
    from stable_baselines3.common.torch_layers import MlpExtractor
    from torch import nn
    from torch.nn.modules import module as torch_module

    ext = policy.mlp_extractor
    if type(ext).forward_actor is not MlpExtractor.forward_actor or type(ext.policy_net) is not nn.Sequential:
        return None
    flatten = policy.pi_features_extractor.flatten
    if type(flatten) is not nn.Flatten or (flatten.start_dim, flatten.end_dim) != (1, -1):
        return None
    if any(getattr(torch_module, g, None) for g in _GLOBAL_HOOKS):
        return None
    layers: list[tuple[str, Any]] = []
    for m in [*ext.policy_net, policy.action_net]:
        if type(m) is nn.Linear:
            kind = "linear"
        elif type(m) is nn.Tanh:
            kind = "tanh"
        elif type(m) is nn.ReLU and not m.inplace:
            kind = "relu"
        else:
            return None
        layers.append((kind, m))
    modules = [ext, ext.policy_net, policy.pi_features_extractor, flatten, *[m for _, m in layers]]
    if any(m._forward_hooks or m._forward_pre_hooks for m in modules):
        return None
    return layers, modules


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
            direct = _direct_layers(policy)
            self._layers, self._skipped = direct if direct is not None else (None, [])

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
            layers = self._layers if self._layers is not None and not self._hooked() else None
            if layers is None:
                latent = pol.mlp_extractor.forward_actor(pol.pi_features_extractor(x))
                mean = pol.action_net(latent)
            else:  # the same calls as the modules' forward (see the module docstring)
                mean = torch.flatten(x, 1)
                linear = torch.nn.functional.linear
                for kind, m in layers:
                    if kind == "linear":
                        mean = linear(mean, m.weight, m.bias)
                    elif kind == "tanh":
                        mean = torch.tanh(mean)
                    else:
                        mean = torch.relu(mean)
            mean = mean.cpu().numpy().reshape((-1, *pol.action_space.shape))
        return np.clip(mean, self._low, self._high), None

    def _hooked(self) -> bool:
        """Whether a hook was registered since construction (then the modules are called as modules)."""
        from torch.nn.modules import module as torch_module

        return any(m._forward_hooks or m._forward_pre_hooks for m in self._skipped) or any(
            getattr(torch_module, g, None) for g in _GLOBAL_HOOKS)
