"""The envs a training run learns on: one env copy with the training wrappers, and the copies as one SB3 VecEnv.

:func:`make_env` (a per-copy PettingZoo env, the filter in the loop if asked),
:func:`make_engine_vec_env` (the batched engine) and :func:`make_vec_env` (either, or the mixed
shapes of :mod:`dnmpc_gym.training.presets`, monitored and normalised), used by
:func:`dnmpc_gym.training.train.train`.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.training.train_config import TrainConfig

__all__ = ["has_safety_filter", "make_engine_vec_env", "make_env", "make_vec_env", "prior_spec"]


def _safety_filter_wrapper():
    try:
        from dnmpc_gym.envs.wrappers import SafetyFilterWrapper  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - depends on the filter landing
        raise RuntimeError(
            "--safety-filter needs dnmpc_gym.envs.wrappers.SafetyFilterWrapper, which is not "
            "available in this checkout"
        ) from exc
    return SafetyFilterWrapper


def has_safety_filter() -> bool:
    """Whether ``SafetyFilterWrapper`` can be imported (it is built in parallel)."""
    try:
        _safety_filter_wrapper()
    except RuntimeError:
        return False
    return True


def make_env(config: TrainConfig | dict[str, Any], training: bool = True) -> Any:
    """One env copy with the training wrappers (see :mod:`dnmpc_gym.envs.wrappers`).

    With ``training=False`` the reward is the env's own (no ``TrainingReward``),
    used by evaluation; actions are still scaled to ``[-1, 1]``.
    """
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import EpisodeSummary, ScaleActions, TrainingReward

    cfg = config if isinstance(config, dict) else config.to_dict()
    env_kwargs = dict(cfg.get("env_kwargs") or {})
    if cfg["scenario"] == "random":
        env_kwargs.setdefault("random_kwargs", dict(cfg.get("random_kwargs") or {}))
    env = navigation_v0.parallel_env(scenario=cfg["scenario"], **env_kwargs)
    if cfg.get("safety_filter"):
        env = _safety_filter_wrapper()(env, **dict(cfg.get("filter_config") or {}))
    if training:
        env = TrainingReward(env, kind=cfg.get("reward", "shaped"), **dict(cfg.get("reward_kwargs") or {}))
    env = EpisodeSummary(env)
    return ScaleActions(env, limit=cfg.get("action_limit"))


class _EnvFactory:
    """Picklable ``make_env`` closure (for subprocess workers)."""

    def __init__(self, cfg: dict[str, Any]) -> None:
        self.cfg = cfg

    def __call__(self) -> Any:
        return make_env(self.cfg)


def make_engine_vec_env(config: TrainConfig | dict[str, Any], training: bool = True) -> Any:
    """``n_envs`` copies in one ``navigation_v0.vector_env`` as an SB3 VecEnv with the training reward."""
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers.shaped_reward import RewardConfig
    from dnmpc_gym.training.engine_vec_env import EngineVecEnv

    cfg = config if isinstance(config, dict) else config.to_dict()
    env_kwargs = dict(cfg.get("env_kwargs") or {})
    if cfg["scenario"] == "random":
        env_kwargs.setdefault("random_kwargs", dict(cfg.get("random_kwargs") or {}))
    venv = navigation_v0.vector_env(num_envs=int(cfg["n_envs"]), scenario=cfg["scenario"], **env_kwargs)
    reward = (RewardConfig(kind=cfg.get("reward", "shaped"), **dict(cfg.get("reward_kwargs") or {}))
              if training else None)
    return EngineVecEnv(venv, action_limit=cfg.get("action_limit"), reward=reward)


def make_vec_env(config: TrainConfig) -> tuple[Any, Any, int]:
    """``config.n_envs`` copies as one SB3 VecEnv (monitored, optionally normalised).

    Returns ``(vec_env, monitor_env, n_agents)``; ``vec_env`` is the
    ``VecNormalize`` (or the monitor when ``normalize`` is off).
    """
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from dnmpc_gym.training.vec_env import MultiAgentVecEnv

    use_engine = config.engine if config.engine is not None else not config.safety_filter
    if config.shapes or config.time_feature:
        from dnmpc_gym.training.presets import make_mixed_vec_env

        venv = make_mixed_vec_env(config.to_dict(), _EnvFactory, make_engine_vec_env)
        if config.prior is not None:
            from dnmpc_gym.training.residual import ResidualVecEnv, make_prior

            high = _action_high(venv.venvs[0], config.action_limit)
            prior = make_prior(venv.padding, prior_spec(config.to_dict()))
            venv = ResidualVecEnv(venv, prior, high, timeout_penalty=config.timeout_penalty)
    elif use_engine:
        if config.safety_filter:
            raise ValueError("engine=True cannot run the safety filter (it runs per copy); use engine=False")
        venv = make_engine_vec_env(config.to_dict())
    else:
        subprocess = config.subprocess if config.subprocess is not None else config.safety_filter
        venv = MultiAgentVecEnv([_EnvFactory(config.to_dict()) for _ in range(config.n_envs)],
                                subprocess=bool(subprocess) and config.n_envs > 1)
    n_agents = venv.n_agents
    monitor = VecMonitor(venv)
    gamma = float(config.resolved_hyperparams().get("gamma", 0.99))
    if config.normalize:
        return VecNormalize(monitor, norm_obs=True, norm_reward=True, clip_obs=10.0, gamma=gamma), monitor, n_agents
    return monitor, monitor, n_agents


def _action_high(sub: Any, action_limit: float | None) -> np.ndarray:
    """The env-unit scale of a sub-VecEnv's ``[-1, 1]`` actions: the engine's ``high``, or for the per-copy
    stack (the filter in the loop) ``min(u~, action_limit)`` of its first copy (what ``ScaleActions`` applies)."""
    if hasattr(sub, "high"):
        return np.asarray(sub.high, dtype=float)
    from dnmpc_gym.envs.actions import action_box

    env = sub._runners[0].env
    return action_box(env, env.unwrapped.possible_agents[0], action_limit)


def prior_spec(cfg: dict[str, Any]) -> dict[str, Any]:
    """A run's ``prior`` with its ``action_limit`` (the prior saturates where the policy's box does)."""
    spec = dict(cfg.get("prior") or {})
    if cfg.get("action_limit") is not None:
        spec.setdefault("action_limit", float(cfg["action_limit"]))
    return spec
