"""The SB3 model of a training run: built from its config, started at a zero residual or from a warm start.

Used by :func:`dnmpc_gym.training.train.train`; torch and SB3 are imported where they are needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dnmpc_gym.training.normalization import restore_normalization
from dnmpc_gym.training.train_config import TrainConfig

__all__ = ["build_model", "zero_residual"]

_ACTIVATIONS = {"tanh": "Tanh", "relu": "ReLU", "elu": "ELU"}


def _policy_kwargs(hp: dict[str, Any]) -> dict[str, Any]:
    import torch

    pk = dict(hp.get("policy_kwargs") or {})
    act = pk.get("activation_fn")
    if isinstance(act, str):
        pk["activation_fn"] = getattr(torch.nn, _ACTIVATIONS.get(act, act))
    return pk


def _algo_class(algo: str):
    from stable_baselines3 import PPO, SAC

    return {"ppo": PPO, "sac": SAC}[algo]


def build_model(config: TrainConfig, venv: Any, tensorboard_log: str | None = None) -> Any:
    """A fresh SB3 model for ``config`` on ``venv``."""
    hp = config.resolved_hyperparams()
    hp["policy_kwargs"] = _policy_kwargs(hp)
    return _algo_class(config.algo)("MlpPolicy", venv, seed=config.seed, device="cpu",
                                    tensorboard_log=tensorboard_log, verbose=0, **hp)

def zero_residual(model: Any) -> None:
    """Set the policy's action layer (weights and bias) to zero: the mean action is 0 for every observation."""
    import torch

    net = getattr(model.policy, "action_net", None)
    if net is None:
        raise ValueError(f"{type(model).__name__}'s policy has no action_net to start the residual at zero")
    with torch.no_grad():
        for p in net.parameters():
            p.zero_()


def _actor_parameters(model: Any) -> list:
    """The parameters that define the policy's actions (actor network, log-std)."""
    from dnmpc_gym.training.bc import actor_parameters as actor_params

    params = actor_params(model)
    if hasattr(model.policy, "log_std"):
        params.append(model.policy.log_std)
    return params

def _load_warm_start(model: Any, venv: Any, record: dict[str, Any]) -> None:
    """Start ``model`` from the warm start's weights and ``venv`` from its observation statistics."""
    out = Path(record["out"])
    model.set_parameters(str(out / "model.zip"), exact_match=True, device="cpu")
    stats = out / "vecnormalize.npz"
    if hasattr(venv, "obs_rms"):
        if not stats.exists():
            raise FileNotFoundError(f"warm start {out}: no observation statistics {stats}")
        try:
            restore_normalization(venv, stats)
        except ValueError as e:
            raise ValueError(f"warm start {out}: {e}") from None
