"""A training run's settings: :class:`TrainConfig` (saved as ``config.json``) and the default hyperparameters.

How a run uses them is told in :mod:`dnmpc_gym.training.train`.
"""

from __future__ import annotations

import dataclasses
import json
from typing import Any

__all__ = ["DEFAULT_CRITIC_WARMUP", "DEFAULT_HYPERPARAMS", "TrainConfig"]

#: Default algorithm hyperparameters (SB3 keyword arguments); ``--hp`` overrides keys.
DEFAULT_HYPERPARAMS: dict[str, dict[str, Any]] = {
    "ppo": {
        "n_steps": 256,  # per slot; x 12 slots = 3072 samples per update
        "batch_size": 512,
        "n_epochs": 10,
        "learning_rate": 3e-4,
        "gamma": 0.99,  # horizon ~100 steps = one 10 s episode
        "gae_lambda": 0.95,
        "clip_range": 0.2,
        "ent_coef": 0.0,
        "vf_coef": 0.5,
        "max_grad_norm": 0.5,
        "policy_kwargs": {"net_arch": {"pi": [128, 128], "vf": [128, 128]}, "activation_fn": "tanh",
                          "log_std_init": -1.0},
    },
    "sac": {
        "learning_rate": 3e-4,
        "buffer_size": 300_000,
        "learning_starts": 5_000,
        "batch_size": 256,
        "tau": 0.005,
        "gamma": 0.99,
        "train_freq": 1,  # every vec step (12 samples with 4 copies x 3 agents)
        "gradient_steps": 2,  # 2 updates per 12 samples: CPU-bound compromise
        "ent_coef": "auto",
        "policy_kwargs": {"net_arch": [256, 256], "activation_fn": "relu"},
    },
}

#: timesteps of critic-only learning after behaviour cloning (``bc_kwargs["critic_warmup"]``).
DEFAULT_CRITIC_WARMUP = 30_000


@dataclasses.dataclass
class TrainConfig:
    """Everything a training run depends on; saved as ``config.json``.

    Args:
        algo: ``"ppo"`` or ``"sac"``.
        scenario: ``"paper"`` or ``"random"`` (a new random scenario every
            episode, :func:`dnmpc_gym.scenarios.random` with ``random_kwargs``).
        timesteps: total SB3 timesteps (agent-steps), see :mod:`dnmpc_gym.training.train`;
            0 with ``init`` saves the behaviour-cloned policy without RL.
        seed: seeds torch, numpy and env copy ``c`` with ``seed + c``.
        n_envs: env copies (each contributes one slot per agent).
        subprocess: run copies in worker processes (``None``: only with the filter;
            per-copy stack only).
        engine: step the copies in one batched engine call
            (:class:`~dnmpc_gym.training.engine_vec_env.EngineVecEnv` over
            ``navigation_v0.vector_env``); ``None``: the engine unless the safety
            filter is in the loop, which runs per copy
            (:class:`~dnmpc_gym.training.vec_env.MultiAgentVecEnv`). Both give the
            same slots, spaces, rewards and episode summaries.
        out: output directory.
        safety_filter: wrap each copy in ``SafetyFilterWrapper`` (filter in the loop).
        filter_config: keyword arguments for ``SafetyFilterWrapper``.
        reward: ``"shaped"`` or ``"mpc"``, see :class:`~dnmpc_gym.envs.wrappers.TrainingReward`.
        reward_kwargs: coefficients for ``TrainingReward`` (progress, mpc_coef,
            success_bonus, violation_penalty, correction_penalty).
        env_kwargs: keyword arguments for ``navigation_v0.parallel_env``.
        random_kwargs: keyword arguments for the random scenario generator.
        init: ``None`` or ``"bc:PATH"`` (behaviour cloning from demos first).
        bc_kwargs: options for :func:`dnmpc_gym.training.bc.pretrain`, plus
            ``critic_warmup`` (timesteps of RL with the actor frozen after BC,
            default :data:`DEFAULT_CRITIC_WARMUP`), ``log_std`` (reset the
            PPO action log-std after BC; default: keep the initial value) and
            ``freeze_normalization`` (default on: keep the observation
            statistics of the demos for the whole run, see
            :func:`~dnmpc_gym.training.normalization.freeze_observation_statistics`).
        hyperparams: overrides of :data:`DEFAULT_HYPERPARAMS`.
        action_limit: cap (env units) on the policy's action box, see
            :class:`~dnmpc_gym.envs.wrappers.ScaleActions`; ``None`` for
            the env's full ``u~`` box. 4.0 keeps the paper's agents below
            4 m/s (0.4 m per step) and leaves the random scenarios' 3.0 alone.
        normalize: ``VecNormalize`` observations and rewards.
        checkpoint_freq: checkpoint every this many timesteps.
        progress_bar: tqdm/rich progress bar.
        torch_threads: ``torch.set_num_threads`` (1 on a shared machine).
        max_minutes: wall-time budget for the whole run segment (BC included);
            training stops early and saves when it is used up.
        shapes: ``[[N, L], ...]``: train on random teams of these shapes at once
            (one sub-VecEnv per shape, observations padded to the largest;
            :mod:`dnmpc_gym.training.mixed_shapes`); ``None``: the one scenario.
        time_feature: append ``[t / T, sin 2t, cos 2t]`` to the observations.
        ego_frame: with ``shapes``: planar vectors of the observations in the agent's body frame,
            obstacles nearest first (:class:`~dnmpc_gym.training.mixed_shapes.ObservationPadding`).
        filter_forecast: with ``safety_filter``, the filter forecasts the policy
            being trained (:mod:`dnmpc_gym.training.filter_hook`).
        preset: the name of the recipe this config came from
            (:mod:`dnmpc_gym.training.presets`), for the record.
        demos: for a preset with BC: how to record the demos if the file is missing.
        prior: residual policy learning (needs ``shapes`` and ``ego_frame``): the
            :class:`~dnmpc_gym.training.residual.PotentialFieldPrior` configuration
            (``{"name": "potential_field", **PriorConfig fields}``); the policy's action is
            the prior's plus the network's (:class:`~dnmpc_gym.training.residual.ResidualVecEnv`),
            whose action layer starts at zero, so the untrained policy is the prior.
        timeout_penalty: with ``prior``, subtracted from each agent's training reward when an
            episode ends without success and without a violation.
        warm_start: ``None`` or ``"preset:NAME"``: first train preset ``NAME`` with this run's seed into
            ``out/warm_start`` (unless a finished run of the same config is there), then start this run
            from its policy and value weights (``model.zip``) and its observation statistics
            (``vecnormalize.npz``); the warm start's wall time counts in this run's ``wall_time_s``
            (:func:`~dnmpc_gym.training.train.warm_start_from`). The two runs must have the same observation width and network.
    """

    algo: str = "ppo"
    scenario: str = "paper"
    timesteps: int = 300_000
    seed: int = 0
    n_envs: int = 4
    subprocess: bool | None = None
    engine: bool | None = None
    out: str = "runs/ppo_paper"
    safety_filter: bool = False
    filter_config: dict[str, Any] = dataclasses.field(default_factory=dict)
    reward: str = "shaped"
    reward_kwargs: dict[str, float] = dataclasses.field(default_factory=dict)
    env_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    random_kwargs: dict[str, Any] = dataclasses.field(default_factory=lambda: {"n_agents": 3, "n_obstacles": 2})
    init: str | None = None
    bc_kwargs: dict[str, Any] = dataclasses.field(default_factory=dict)
    hyperparams: dict[str, Any] = dataclasses.field(default_factory=dict)
    action_limit: float | None = 4.0
    normalize: bool = True
    checkpoint_freq: int = 50_000
    progress_bar: bool = True
    torch_threads: int = 1
    max_minutes: float | None = None
    shapes: list[list[int]] | None = None
    time_feature: bool = False
    ego_frame: bool = False
    filter_forecast: bool = False
    preset: str | None = None
    demos: dict[str, Any] | None = None
    prior: dict[str, Any] | None = None
    timeout_penalty: float = 0.0
    warm_start: str | None = None

    def __post_init__(self) -> None:
        if self.prior is not None and not (self.shapes and self.ego_frame):
            raise ValueError(f"prior {self.prior!r} needs padded body-frame observations: set shapes and "
                             f"ego_frame (got shapes={self.shapes}, ego_frame={self.ego_frame})")
        if self.algo not in DEFAULT_HYPERPARAMS:
            raise ValueError(f"algo must be one of {sorted(DEFAULT_HYPERPARAMS)}, got {self.algo!r}")
        if self.scenario not in ("paper", "random") and not str(self.scenario).endswith(".json"):
            raise ValueError(f"scenario must be 'paper', 'random' or a .json path, got {self.scenario!r}")
        if self.n_envs <= 0 or self.timesteps < 0 or (self.timesteps == 0 and not self.init):
            raise ValueError(f"n_envs must be positive and timesteps positive (or 0 with --init: BC only), "
                             f"got {self.n_envs}, {self.timesteps}")
        if self.init is not None and not str(self.init).startswith("bc:"):
            raise ValueError(f"init must be 'bc:PATH', got {self.init!r}")
        if self.warm_start is not None:
            if not str(self.warm_start).startswith("preset:"):
                raise ValueError(f"warm_start must be 'preset:NAME', got {self.warm_start!r}")
            if self.init is not None:
                raise ValueError(f"warm_start {self.warm_start!r} and init {self.init!r} both set: choose one")

    def resolved_hyperparams(self) -> dict[str, Any]:
        """Defaults for ``algo`` updated with ``hyperparams`` (``policy_kwargs`` merged)."""
        hp = json.loads(json.dumps(DEFAULT_HYPERPARAMS[self.algo]))
        for key, value in self.hyperparams.items():
            if key == "policy_kwargs" and isinstance(value, dict):
                hp.setdefault("policy_kwargs", {}).update(value)
            else:
                hp[key] = value
        return hp

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
