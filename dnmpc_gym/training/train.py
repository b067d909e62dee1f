"""Train an SB3 policy (PPO or SAC) on ``navigation_v0`` with parameter sharing.

Read top to bottom: a :class:`TrainConfig`, :func:`make_env` (one env copy
with the training wrappers), :func:`make_vec_env` (copies -> one SB3 VecEnv
with a slot per agent, monitored and normalised), :func:`build_model`, and
:func:`train`, which optionally pre-trains the actor on DNMPC demonstrations
(:mod:`dnmpc_gym.training.bc`), then learns with a progress bar, TensorBoard
logs and periodic checkpoints, and saves beside the model everything needed
to reload it (``config.json``, ``vecnormalize.pkl``).

Output directory layout (``--out DIR``)::

    DIR/model.zip            the final SB3 model
    DIR/vecnormalize.pkl     observation / reward normalisation statistics
    DIR/config.json          the full TrainConfig, versions, timing, final stats
    DIR/episodes.csv         one row per training episode (learning curves)
    DIR/checkpoints/         model_<steps>_steps.zip + model_vecnormalize_<steps>_steps.pkl
    DIR/tb/                  TensorBoard logs (``tensorboard --logdir DIR/tb``)
    DIR/progress*.csv        SB3's logger in CSV (one file per run segment)

**Timesteps** are SB3 timesteps: one per agent per env step (a sample for the
shared policy). With N agents, ``timesteps / N`` env steps are simulated.

**Default hyperparameters** (:data:`DEFAULT_HYPERPARAMS`), chosen for this env
on a 2-core CPU and documented per key there: PPO with 4 env copies (12
slots for 3 agents), 256-step rollouts per slot (3072 samples per update),
minibatches of 512, 10 epochs, ``gamma = 0.99`` (a 10 s episode is 100
steps), GAE 0.95, two 128-unit tanh layers for actor and critic, initial
action std ``exp(-1) = 0.37`` of the policy's action box, which is capped at
4 (m/s, rad/s; ``action_limit``) instead of the paper's ``u~ = 15``. Observations and
rewards are normalised by ``VecNormalize`` (clip 10), saved beside the model.
"""

from __future__ import annotations

import dataclasses
import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.training.normalization import (
    checkpoint_callback,
    freeze_observation_statistics,
    restore_normalization,
    save_normalization,
)
from dnmpc_gym.training.run_files import latest_checkpoint, load_config

__all__ = [
    "TrainConfig",
    "DEFAULT_HYPERPARAMS",
    "make_env",
    "make_vec_env",
    "make_engine_vec_env",
    "build_model",
    "train",
    "load_config",
    "latest_checkpoint",
    "prior_spec",
    "zero_residual",
]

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

_ACTIVATIONS = {"tanh": "Tanh", "relu": "ReLU", "elu": "ELU"}


@dataclasses.dataclass
class TrainConfig:
    """Everything a training run depends on; saved as ``config.json``.

    Args:
        algo: ``"ppo"`` or ``"sac"``.
        scenario: ``"paper"`` or ``"random"`` (a new random scenario every
            episode, :func:`dnmpc_gym.scenarios.random` with ``random_kwargs``).
        timesteps: total SB3 timesteps (agent-steps), see module docstring;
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
            (:func:`warm_start_from`). The two runs must have the same observation width and network.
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


#: timesteps of critic-only learning after behaviour cloning (``bc_kwargs["critic_warmup"]``).
DEFAULT_CRITIC_WARMUP = 30_000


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


def warm_start_from(config: TrainConfig) -> dict[str, Any]:
    """Train (unless finished) the ``warm_start`` preset with ``config.seed`` into ``out/warm_start``.

    Returns its record: ``preset``, ``out``, ``num_timesteps``, ``wall_time_s`` (of this call: 0 for a
    finished run read back), ``trained_now``. A run there with another config is retrained only if
    unfinished; a finished one of another config raises ``FileExistsError`` naming both (never overwritten).
    """
    from dnmpc_gym.training.presets import preset_config

    name = str(config.warm_start).split(":", 1)[1]
    out = Path(config.out) / "warm_start"
    base = TrainConfig(**preset_config(name, seed=config.seed, out=str(out), progress_bar=False,
                                       torch_threads=config.torch_threads))
    t0 = time.time()
    path = out / "config.json"
    rec = json.loads(path.read_text()) if path.exists() and (out / "model.zip").exists() else None
    trained_now = False
    if rec is None or rec.get("status") == "running":
        rec = train(base)
        trained_now = True
    elif rec.get("config") != json.loads(json.dumps(base.to_dict(), default=str)):
        raise FileExistsError(f"{out} holds a finished run of another config than preset {name!r} with seed "
                              f"{config.seed} ({rec.get('config')}); delete it or choose another --out")
    return {"preset": name, "out": str(out), "num_timesteps": int(rec["num_timesteps"]),
            "wall_time_s": time.time() - t0, "trained_now": trained_now}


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


def _brief(d: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in d.items() if k != "demo_meta"}


def _versions() -> dict[str, str]:
    import gymnasium
    import pettingzoo
    import stable_baselines3
    import torch

    return {"python": platform.python_version(), "stable_baselines3": stable_baselines3.__version__,
            "torch": torch.__version__, "gymnasium": gymnasium.__version__,
            "pettingzoo": pettingzoo.__version__, "numpy": np.__version__}


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(data, indent=2, default=str))
    tmp.replace(path)


def train(config: TrainConfig, resume: bool = False) -> dict[str, Any]:
    """Train, checkpoint and save; returns the saved ``config.json`` content.

    With ``resume=True`` the newest checkpoint in ``out/checkpoints`` (or the
    final ``out/model.zip``) is loaded with its ``VecNormalize`` statistics
    and training continues until ``config.timesteps`` in total.
    """
    import torch
    from stable_baselines3.common.callbacks import CallbackList
    from stable_baselines3.common.logger import configure
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    from dnmpc_gym.training.callbacks import InfoStatsCallback, StopOnWallTime

    run_start = time.time()
    torch.set_num_threads(int(config.torch_threads))
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    warm = warm_start_from(config) if config.warm_start and not resume else None
    set_random_seed(config.seed)
    venv, monitor, n_agents = make_vec_env(config)
    record: dict[str, Any] = {"config": config.to_dict(), "hyperparams": config.resolved_hyperparams(),
                              "versions": _versions(), "command": sys.argv, "n_agents": n_agents,
                              "num_envs": venv.num_envs, "segments": []}
    padding = getattr(getattr(monitor, "venv", None), "padding", None)
    if padding is not None:
        record["obs_padding"] = padding.to_dict()
    prev = out / "config.json"
    if resume and prev.exists():
        old = json.loads(prev.read_text())
        record["segments"] = old.get("segments", [])
        if old.get("bc") is not None:
            record["bc"] = old["bc"]

    model = None
    start_steps = 0
    if resume:
        ckpt = latest_checkpoint(out)
        final = out / "model.zip"
        if final.exists() and (ckpt is None or final.stat().st_mtime >= ckpt[0].stat().st_mtime):
            ckpt = (final, out / "vecnormalize.pkl" if (out / "vecnormalize.pkl").exists() else None, -1)
        if ckpt is None:
            raise FileNotFoundError(f"--resume: no checkpoint in {out / 'checkpoints'} and no {final}")
        model_path, vn_path, _ = ckpt
        if config.normalize:
            if vn_path is None:
                raise FileNotFoundError(f"--resume: no VecNormalize statistics beside {model_path}")
            venv = VecNormalize.load(str(vn_path), monitor)
            venv.training = True
            venv.norm_reward = True
        model = _algo_class(config.algo).load(str(model_path), env=venv, device="cpu",
                                              tensorboard_log=str(out / "tb"))
        start_steps = int(model.num_timesteps)
        print(f"resuming from {model_path} at {start_steps} timesteps")
    else:
        model = build_model(config, venv, tensorboard_log=str(out / "tb"))
        if warm is not None:  # the warm start's policy, value function and observation statistics
            _load_warm_start(model, venv, warm)
            record["warm_start"] = warm
        elif config.prior is not None:  # the residual starts at exactly zero: the untrained policy is the prior
            zero_residual(model)
        if config.prior is not None:
            record["prior"] = prior_spec(config.to_dict())
        if config.init:
            from dnmpc_gym.training.bc import pretrain

            t0 = time.time()
            bc_kwargs = dict(config.bc_kwargs)
            warmup = int(bc_kwargs.pop("critic_warmup", DEFAULT_CRITIC_WARMUP))
            log_std = bc_kwargs.pop("log_std", None)
            freeze = bool(bc_kwargs.pop("freeze_normalization", True))
            record["bc"] = pretrain(model, config.init[3:], venv=venv if config.normalize else None,
                                    padding=record.get("obs_padding"), **bc_kwargs)
            if freeze and config.normalize:  # the clone's inputs must not drift under PPO (see the function)
                freeze_observation_statistics(venv)
            if log_std is not None and hasattr(model.policy, "log_std"):
                with torch.no_grad():
                    model.policy.log_std.fill_(float(log_std))
            record["bc"].update(wall_time_s=time.time() - t0, critic_warmup=warmup, log_std=log_std,
                                freeze_normalization=freeze and config.normalize)
            print(f"behaviour cloning: {_brief(record['bc'])}")

    segment = len(record["segments"])
    model.set_logger(configure(str(out / "tb" / f"{config.algo}_{segment}"), ["tensorboard", "csv"]))
    remaining = int(config.timesteps) - start_steps
    _write_json(out / "config.json", {**record, "status": "running"})
    callbacks = CallbackList([
        checkpoint_callback(save_freq=max(int(config.checkpoint_freq) // venv.num_envs, 1),
                           save_path=str(out / "checkpoints"), name_prefix="model",
                           save_vecnormalize=config.normalize),
        InfoStatsCallback(n_agents, csv_path=out / "episodes.csv"),
    ])
    if config.safety_filter and config.filter_forecast:
        from dnmpc_gym.training.filter_hook import ForecastHook

        # a residual policy's forecast is the prior's action plus the network's (as the ResidualVecEnv composes)
        callbacks.callbacks.append(ForecastHook(config.action_limit, padding,
                                                prior=getattr(monitor.venv, "prior", None)))
    stopper = None
    if config.max_minutes is not None:
        stopper = StopOnWallTime(60.0 * float(config.max_minutes), start=run_start)
        callbacks.callbacks.append(stopper)
    t0 = time.time()
    warmup = min(int(record.get("bc", {}).get("critic_warmup", 0)), remaining) if config.init and not resume else 0
    if config.prior is not None and not config.init and not resume:  # fit the critic to the prior first
        warmup = min(int(config.bc_kwargs.get("critic_warmup", DEFAULT_CRITIC_WARMUP)), remaining)
    if warmup > 0:
        # Critic warm-up after BC: learn with the actor frozen, so PPO's first
        # updates use a fitted value function instead of undoing the clone.
        frozen = _actor_parameters(model)
        for p in frozen:
            p.requires_grad_(False)
        model.learn(total_timesteps=warmup, callback=callbacks, progress_bar=config.progress_bar,
                    reset_num_timesteps=True, tb_log_name=f"{config.algo}_{segment}")
        for p in frozen:
            p.requires_grad_(True)
        remaining -= int(model.num_timesteps)
    if remaining > 0 and not (stopper is not None and stopper.stopped):
        model.learn(total_timesteps=remaining, callback=callbacks, progress_bar=config.progress_bar,
                    reset_num_timesteps=not (resume or warmup > 0), tb_log_name=f"{config.algo}_{segment}")
    wall = time.time() - t0
    model.save(str(out / "model.zip"))
    if config.normalize:
        venv.save(str(out / "vecnormalize.pkl"))  # for --resume (SB3's format, a pickle)
        save_normalization(venv, out / "vecnormalize.npz")  # for evaluation: data, no pickle
    venv.close()
    stats = _episode_stats(out / "episodes.csv")
    record["segments"].append({"start_timesteps": start_steps, "end_timesteps": int(model.num_timesteps),
                               "wall_time_s": wall,
                               "timesteps_per_s": (int(model.num_timesteps) - start_steps) / max(wall, 1e-9)})
    record.update(status="stopped at max_minutes" if stopper is not None and stopper.stopped else "done",
                  num_timesteps=int(model.num_timesteps),
                  wall_time_s=sum(s["wall_time_s"] for s in record["segments"]), final_stats=stats)
    if record.get("warm_start"):  # the whole recipe's wall time: the warm start's training included
        record["wall_time_s_with_warm_start"] = record["wall_time_s"] + float(record["warm_start"]["wall_time_s"])
    _write_json(out / "config.json", record)
    return record


def _episode_stats(path: Path, last: int = 100) -> dict[str, Any]:
    if not path.exists():
        return {}
    import csv

    with open(path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {"episodes": 0}
    tail = rows[-last:]

    def mean(key: str) -> float:
        return float(np.mean([float(r[key]) for r in tail]))

    return {"episodes": len(rows), f"last{len(tail)}_success_rate": mean("success"),
            f"last{len(tail)}_violation_rate": mean("violated"), f"last{len(tail)}_return": mean("return"),
            f"last{len(tail)}_mpc_cost": mean("mpc_cost")}
