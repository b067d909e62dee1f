"""Train an SB3 policy (PPO or SAC) on ``navigation_v0`` with parameter sharing.

Read in order: a :class:`TrainConfig` (:mod:`~dnmpc_gym.training.train_config`),
:func:`make_env` (one env copy with the training wrappers) and :func:`make_vec_env`
(copies -> one SB3 VecEnv with a slot per agent, monitored and normalised; both in
:mod:`~dnmpc_gym.training.train_envs`), :func:`build_model` (:mod:`~dnmpc_gym.training.models`),
and :func:`train` here, which optionally pre-trains the actor on DNMPC demonstrations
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

import json
import platform
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.training.models import _ACTIVATIONS as _ACTIVATIONS  # re-exported
from dnmpc_gym.training.models import (
    _actor_parameters,
    _algo_class,
    _load_warm_start,
    build_model,
    zero_residual,
)
from dnmpc_gym.training.models import _policy_kwargs as _policy_kwargs  # re-exported
from dnmpc_gym.training.normalization import (
    checkpoint_callback,
    freeze_observation_statistics,
    save_normalization,
)
from dnmpc_gym.training.run_files import copy_finished_twin, latest_checkpoint, load_config
from dnmpc_gym.training.train_config import DEFAULT_CRITIC_WARMUP, DEFAULT_HYPERPARAMS, TrainConfig
from dnmpc_gym.training.train_envs import _action_high as _action_high  # re-exported
from dnmpc_gym.training.train_envs import _EnvFactory as _EnvFactory  # re-exported
from dnmpc_gym.training.train_envs import (
    _safety_filter_wrapper as _safety_filter_wrapper,  # re-exported
)
from dnmpc_gym.training.train_envs import has_safety_filter as has_safety_filter  # re-exported
from dnmpc_gym.training.train_envs import make_engine_vec_env, make_env, make_vec_env, prior_spec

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


def warm_start_from(config: TrainConfig, twins: list[Path] | None = None) -> dict[str, Any]:
    """Train (unless finished) the ``warm_start`` preset with ``config.seed`` into ``out/warm_start``.

    ``twins``: run directories that may hold a finished run of that same training (e.g. the sweep's run of
    the warm-start preset with this seed); the first one is copied instead of training again
    (:func:`~dnmpc_gym.training.run_files.copy_finished_twin`; ``copied_now`` in the record).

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
    trained_now = copied_now = False
    if rec is None and twins and copy_finished_twin(base.to_dict(), twins) is not None:
        rec, copied_now = json.loads(path.read_text()), True
    if rec is None or rec.get("status") == "running":
        rec = train(base)
        trained_now = True
    elif rec.get("config") != json.loads(json.dumps(base.to_dict(), default=str)):
        raise FileExistsError(f"{out} holds a finished run of another config than preset {name!r} with seed "
                              f"{config.seed} ({rec.get('config')}); delete it or choose another --out")
    return {"preset": name, "out": str(out), "num_timesteps": int(rec["num_timesteps"]),
            "wall_time_s": time.time() - t0, "trained_now": trained_now,
            **({"copied_from": rec["copied_from"]} if copied_now else {})}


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


def train(config: TrainConfig, resume: bool = False, warm_start_twins: list[Path] | None = None) -> dict[str, Any]:
    """Train, checkpoint and save; returns the saved ``config.json`` content.

    ``warm_start_twins``: passed to :func:`warm_start_from` (runs of the warm-start preset to copy if finished).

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
    warm = warm_start_from(config, warm_start_twins) if config.warm_start and not resume else None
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
