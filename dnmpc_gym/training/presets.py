"""Training recipes by name: ``python -m dnmpc_gym.cli train --preset paper|random|random-filter``.

Each preset is a set of :class:`~dnmpc_gym.training.train.TrainConfig`
fields (explicit command-line options still override them) and a wall-time
budget of 10 minutes of training per seed on one core (``torch_threads=1``,
``max_minutes=10``, BC included):

``paper``
    The paper scenario; the disturbance is drawn per episode from the paper's
    sinusoid and the uniform ball (``"mix:paper,ball"``: the RESULTS.md recipe
    trained under one model and failed under the other); behaviour cloning
    from 60 DNMPC episodes under the same mixture with DART noise (recorded
    on the fly into ``<out>/demos.npz`` if missing; training seed ``s`` records
    its own, from reset seed ``1000 s``), the observation statistics frozen at
    the demos' (:func:`~dnmpc_gym.training.normalization.freeze_observation_statistics`:
    with running statistics PPO first destroyed the clone), critic warm-up, then
    PPO on the batched engine
    (:class:`~dnmpc_gym.training.engine_vec_env.EngineVecEnv`) in the batched
    configuration :data:`BATCHED` (64 copies, 64 steps, minibatch 4096, 3 epochs),
    the shaped reward with a clearance margin term (:data:`PAPER_MARGIN`: without it
    3 of 4 seeds violated in every episode under the worst-case disturbance, and
    the filter corrected most of their steps);
    a timestep budget (:data:`PAPER_TIMESTEPS`: the same model on any machine), with 8.5 minutes
    of BC + PPO as a guard, so that the demos' recording fits in the 10 minutes;
    no time feature (the demos record the env's own observations).
``random``
    Fresh random scenarios every episode, N = 3..6 agents and L = 1..4
    obstacles: one engine VecEnv per team shape (N, L), 4 copies each
    (:data:`RANDOM_BATCHED`), observations padded to N = 6, L = 4
    (:mod:`dnmpc_gym.training.mixed_shapes`) **in the agent's body frame with
    the obstacles nearest first** (``ego_frame``: random scenarios point in
    random directions), time feature on; disturbance per episode from
    :data:`WORST_CASE_MIX` (sinusoid, ball, and the worst-case models at the
    bound, bound to each copy's scenario by the engine). **Residual policy
    learning** (:mod:`dnmpc_gym.training.residual`): the action is the
    observation-only potential-field prior's (:data:`RANDOM_PRIOR`) plus the
    PPO network's, whose action layer starts at zero (the untrained policy *is*
    the prior), with a critic warm-up on the prior, a small initial action
    std (``log_std_init = -2``), learning rate 1e-4, success bonus and
    violation penalty 20, a time-out cost :data:`RANDOM_TIMEOUT_PENALTY` (a
    time-out is not free: without it PPO became timid), the action cap
    :data:`RANDOM_ACTION_LIMIT` and a small clearance-margin term
    (:data:`RANDOM_MARGIN`, penalty 0.05). No behaviour cloning; a **timestep
    budget** (:data:`RANDOM_TIMESTEPS`, the same model on any machine and backend),
    the 10 minutes only as a guard. Progress in the shaped reward is Euclidean, not geodesic: a fresh
    scenario per episode would build a new geodesic field at every reset
    (0.11 s each; measured: 0.62 s per step of the 72 slots with it, 0.029 s
    without). Results: RESULTS.md, section 0.6 (the prior alone is its own
    row: most of the success is the prior's).
``random-filter``
    The ``random`` recipe (residual PPO over the same prior, the same observations, reward and
    disturbance mixture) **continued with the safety filter in the training loop**: first the
    ``random`` preset itself with the same seed (``warm_start="preset:random"``, trained into
    ``<out>/warm_start`` unless finished there: its fixed :data:`RANDOM_TIMESTEPS`), then, from its
    policy, value function and observation statistics, one per-copy env per team shape (16 copies,
    72 agent slots, in-process) behind ``SafetyFilterWrapper``, the policy hook on (at every
    rollout the filter is handed the policy being trained, prior plus residual,
    :class:`~dnmpc_gym.training.filter_hook.TrainingForecast`, so it forecasts the policy's own
    tail) and a correction penalty :data:`RANDOM_FILTER_CORRECTION_PENALTY` per unit of
    ``||u_applied - u_proposed|| / u~``; a stall behind the filter ends in the time-out cost. A
    timestep budget (:data:`RANDOM_FILTER_TIMESTEPS`, critic warm-up
    :data:`RANDOM_FILTER_CRITIC_WARMUP`: the value function re-fitted to the filtered returns first)
    so that the model does not depend on the machine's load; the 10 minutes (the warm start
    included) stay as a guard. Results: RESULTS.md, section 0.6.4.
"""

from __future__ import annotations

import itertools
import json
from typing import Any

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.training.teams import random_team

__all__ = ["PRESETS", "PRESET_BUDGET_MINUTES", "SHAPES", "preset_config", "prepare_demos", "random_team",
           "WORST_CASE_MIX", "TRAIN_MIX", "make_mixed_vec_env"]

#: training seed s records its demos with reset seeds ``demos["seed"] + DEMO_SEED_STRIDE * s + e``.
DEMO_SEED_STRIDE = 1000
#: the wall-time budget of every preset (minutes of training per seed, BC included).
PRESET_BUDGET_MINUTES = 10.0
#: team shapes (N, L) of the random presets.
SHAPES: list[tuple[int, int]] = list(itertools.product(range(3, 7), range(1, 5)))
#: the training disturbance mixture of the paper preset (and its DNMPC demos).
TRAIN_MIX = "mix:paper,ball"
#: the training mixture of the random presets: the paper preset's plus the worst-case models.
WORST_CASE_MIX = "mix:paper,ball,worst_case,adversarial:toward_obstacles,adversarial:away_from_neighbours"

#: minutes of BC + PPO of the paper preset: with the demos' recording within PRESET_BUDGET_MINUTES (a guard:
#: the budget is :data:`PAPER_TIMESTEPS`).
PAPER_TRAIN_MINUTES = 8.5
#: the paper preset's timestep budget (SB3 timesteps, the 30 k critic warm-up's three rollouts included): 80 PPO
#: rollouts of 64 copies x 3 agents x 64 steps = 12,288 samples. A budget in timesteps, so that a seed trains the
#: same model on any machine and backend (as the random preset); RESULTS.md 0.4.1: all 5 seeds trained to
#: 0.97-2.74 M timesteps reached 100 % success under the ball and the sinusoid; 0.98 M takes 180-490 s at the
#: 2,000-5,500 timesteps per second measured on one core of the 2-core machine (loaded to quiet).
PAPER_TIMESTEPS = 80 * 12_288
#: the batched PPO configuration of the engine presets: 64 copies x 3 agents x 64 steps = 12,288 samples
#: per update, minibatches of 4096, 3 epochs (bench/train_throughput.py: ~9x the per-copy stack's env
#: steps per CPU second at the default 4 copies x 256 steps, batch 512, 10 epochs, which is update-bound).
BATCHED: dict[str, Any] = {"n_envs": 64, "hyperparams": {"n_steps": 64, "batch_size": 4096, "n_epochs": 3}}

#: the paper preset's clearance margins (m) per spec (agents, neighbours, obstacles, boundary) in the reward
#: (``RewardConfig.margin``, penalty 0.5 per spec at zero clearance): about the filter's tube at the end of
#: its 0.6 s horizon under the ball (``0.1 (e^0.6 - 1) = 0.08`` m per agent, twice between two agents).
PAPER_MARGIN = (0.3, 0.3, 0.15, 0.15)

#: minutes of BC + PPO of the random presets: the DNMPC demos on 60 random teams take 2-3.5 minutes.
RANDOM_TRAIN_MINUTES = 7.0
#: the batched configuration over the 16 team shapes: 4 copies per shape (64 copies, 288 agent slots)
#: x 64 steps = 18,432 samples per update, minibatches of 4096, 3 epochs.
RANDOM_BATCHED: dict[str, Any] = {"n_envs": 4, "hyperparams": {"n_steps": 64, "batch_size": 4096, "n_epochs": 3}}

#: the random preset's action cap (m/s, rad/s): 0.2 m per step, so that a clearance margin is seen in time.
RANDOM_ACTION_LIMIT = 2.0
#: the random preset's clearance margins (m) per spec (agents, neighbours, obstacles, boundary).
RANDOM_MARGIN = (0.5, 0.3, 0.5, 0.3)
#: the random preset's scripted prior (:class:`~dnmpc_gym.training.residual.PriorConfig` fields).
RANDOM_PRIOR: dict[str, Any] = {"name": "potential_field", "v_max": 1.5}
#: the random preset's time-out cost (training reward units, per agent): waiting out the clock is not free.
RANDOM_TIMEOUT_PENALTY = 10.0
#: the random preset's timestep budget (SB3 timesteps = agent-steps, the 30 k critic warm-up included): 20 PPO
#: rollouts of 18,432 samples. A budget in timesteps, not minutes, so that a seed trains the same model on any
#: machine and in any sweep backend (RESULTS.md 0.6.3: the wall time it takes); the 10 minutes stay as a guard.
RANDOM_TIMESTEPS = 20 * 18_432

#: the random-filter preset's correction penalty (training reward units per unit of ||u_applied - u_proposed|| / u~).
RANDOM_FILTER_CORRECTION_PENALTY = 0.5
#: the random-filter preset's timestep budget behind the filter, after the warm start on the ``random`` preset:
#: eight rollouts of one copy per team shape (72 agent slots x 64 steps = 4,608), the critic warm-up's included
#: (measured 110-240 timesteps per second behind the filter on one core at load average 3-5, 35 at load 11; with
#: the warm start's ~2 minutes and two env builds of ~1 minute each, ~8 minutes per seed at load 4-5).
RANDOM_FILTER_TIMESTEPS = 8 * 4_608
#: its critic warm-up (timesteps, the actor frozen): one rollout of 72 slots x 64 steps, the value function
#: re-fitted to the returns behind the filter.
RANDOM_FILTER_CRITIC_WARMUP = 4_608

_COMMON: dict[str, Any] = {"algo": "ppo", "timesteps": 50_000_000, "max_minutes": PRESET_BUDGET_MINUTES,
                           "torch_threads": 1, "time_feature": True}

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        **_COMMON, "scenario": "paper", "env_kwargs": {"disturbance": TRAIN_MIX},
        # a timestep budget (the same model on any machine); BC + PPO within the 10 minutes as a guard,
        # the demos' recording (60-105 s) included
        "timesteps": PAPER_TIMESTEPS, "max_minutes": PAPER_TRAIN_MINUTES,
        "time_feature": False,  # the BC demos carry the env's observations
        "init": "bc:{out}/demos.npz", "bc_kwargs": {"epochs": 50, "log_std": -2.5},
        "demos": {"episodes": 60, "action_noise": 0.1, "only_success": True, "seed": 0,
                  "env_kwargs": {"disturbance": TRAIN_MIX}},
        "reward_kwargs": {"margin": list(PAPER_MARGIN), "margin_penalty": 0.5},
        **BATCHED,
    },
    "random": {
        **_COMMON, "scenario": "random", "shapes": [list(s) for s in SHAPES], "ego_frame": True,
        "env_kwargs": {"disturbance": WORST_CASE_MIX},
        "prior": dict(RANDOM_PRIOR), "timeout_penalty": RANDOM_TIMEOUT_PENALTY,
        "action_limit": RANDOM_ACTION_LIMIT, "timesteps": RANDOM_TIMESTEPS,
        "reward_kwargs": {"progress_metric": "euclidean", "success_bonus": 20.0, "violation_penalty": 20.0,
                          "margin": list(RANDOM_MARGIN), "margin_penalty": 0.05},
        **RANDOM_BATCHED,
        "hyperparams": {**RANDOM_BATCHED["hyperparams"], "learning_rate": 1e-4,
                        "policy_kwargs": {"log_std_init": -2.0}},
    },
    # the residual recipe of "random" with the safety filter in the loop (see the module docstring)
    "random-filter": {
        **_COMMON, "scenario": "random", "shapes": [list(s) for s in SHAPES], "ego_frame": True,
        "env_kwargs": {"disturbance": WORST_CASE_MIX},
        "prior": dict(RANDOM_PRIOR), "timeout_penalty": RANDOM_TIMEOUT_PENALTY,
        "action_limit": RANDOM_ACTION_LIMIT,
        "reward_kwargs": {"progress_metric": "euclidean", "success_bonus": 20.0, "violation_penalty": 20.0,
                          "margin": list(RANDOM_MARGIN), "margin_penalty": 0.05,
                          "correction_penalty": RANDOM_FILTER_CORRECTION_PENALTY},
        "safety_filter": True, "filter_forecast": True, "engine": False, "subprocess": False,
        # continued from the random preset of the same seed (its weights and observation statistics)
        "warm_start": "preset:random",
        # a timestep budget (the same model on any machine), the 10 minutes only as a guard
        "timesteps": RANDOM_FILTER_TIMESTEPS, "n_envs": 1,
        "bc_kwargs": {"critic_warmup": RANDOM_FILTER_CRITIC_WARMUP},
        "hyperparams": {"n_steps": 64, "batch_size": 1152, "n_epochs": 3, "learning_rate": 1e-4,
                        "policy_kwargs": {"log_std_init": -2.0}},
    },
}


def preset_config(name: str, **overrides: Any) -> dict[str, Any]:
    """The :class:`TrainConfig` keyword arguments of preset ``name`` with ``overrides`` (``out`` filled in).

    ``None`` overrides are ignored; ``hyperparams`` are merged into the preset's; ``init="none"`` turns
    behaviour cloning off. The demos of training seed ``s`` use reset seeds from
    ``demos["seed"] + DEMO_SEED_STRIDE * s`` (independent demonstrations per seed).
    """
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; presets: {sorted(PRESETS)}")
    cfg = json.loads(json.dumps(PRESETS[name]))  # a deep copy
    hp = overrides.pop("hyperparams", None)
    cfg.update({k: v for k, v in overrides.items() if v is not None})
    if hp:  # merged into the preset's, key by key
        cfg["hyperparams"] = {**dict(cfg.get("hyperparams") or {}), **dict(hp)}
    if isinstance(cfg.get("demos"), dict):  # each training seed its own demonstrations (seed 0: episodes 0..)
        cfg["demos"]["seed"] = int(cfg["demos"].get("seed", 0)) + DEMO_SEED_STRIDE * int(cfg.get("seed", 0))
    if cfg.get("init") == "none":  # an explicit "no behaviour cloning"
        cfg["init"] = None
        cfg.pop("demos", None)
    cfg.setdefault("out", f"runs/{name}_seed{cfg.get('seed', 0)}")
    if isinstance(cfg.get("init"), str):
        cfg["init"] = cfg["init"].format(out=cfg["out"])
    cfg["preset"] = name
    return cfg


def prepare_demos(config: Any) -> dict[str, Any] | None:
    """Record the preset's DNMPC demonstrations into the ``bc:`` path of ``config.init`` if it is missing.

    Returns the demos' metadata (``None`` if there is no BC or the file exists: an existing file is
    used as it is, never overwritten).
    """
    from pathlib import Path

    init = getattr(config, "init", None)
    spec = getattr(config, "demos", None)
    if not init or not spec or Path(init[3:]).exists():
        return None
    from dnmpc_gym.training.bc import record_demos

    spec = dict(spec)
    if isinstance(spec.get("policy"), str):  # a policy by name (dnmpc_gym.training.policies.make_policy)
        from dnmpc_gym.training.policies import make_policy

        spec["policy"] = make_policy(spec["policy"], action_limit=config.action_limit)
    if getattr(config, "shapes", None):  # random teams: the padded observations the run's policy sees
        spec.setdefault("padding", observation_padding(config.to_dict()).to_dict())
    Path(init[3:]).parent.mkdir(parents=True, exist_ok=True)
    return record_demos(init[3:], scenario=config.scenario, action_limit=config.action_limit, **spec)


def observation_padding(cfg: dict[str, Any]) -> Any:
    """The :class:`~dnmpc_gym.training.mixed_shapes.ObservationPadding` of a run over team ``shapes``."""
    from dnmpc_gym.training.mixed_shapes import ObservationPadding

    shapes = [tuple(s) for s in cfg["shapes"]]
    random_kwargs = {k: v for k, v in dict(cfg.get("random_kwargs") or {}).items()
                     if k not in ("n_agents", "n_obstacles")}
    template = scenarios.random(shapes[0][0], shapes[0][1], seed=0, **random_kwargs)
    return ObservationPadding.for_scenario(template, max(s[0] for s in shapes), max(s[1] for s in shapes),
                                           bool(cfg.get("time_feature")), bool(cfg.get("ego_frame")))


def _time_of_engine(venv: Any):
    eng = venv.venv.engine
    N = venv.n_agents
    return lambda: np.repeat(eng.t, N)


def _time_of_copies(venv: Any):
    N = venv.n_agents
    return lambda: np.repeat(np.asarray([r.env.unwrapped.t for r in venv._runners], float), N)


def make_mixed_vec_env(cfg: dict[str, Any], env_factory: Any, engine_vec_env: Any, training: bool = True) -> Any:
    """The random presets' VecEnv: one sub-VecEnv per team shape, observations padded (see the module docstring).

    ``env_factory(cfg)`` (a picklable per-copy env maker) and ``engine_vec_env(cfg, training=...)`` are
    :mod:`dnmpc_gym.training.train`'s (passed in: no import back into ``train``).
    """
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers.shaped_reward import RewardConfig
    from dnmpc_gym.training.engine_vec_env import EngineVecEnv
    from dnmpc_gym.training.mixed_shapes import MixedShapeVecEnv, ObservationPadding
    from dnmpc_gym.training.vec_env import MultiAgentVecEnv

    env_kwargs = dict(cfg.get("env_kwargs") or {})
    random_kwargs = {k: v for k, v in dict(cfg.get("random_kwargs") or {}).items()
                     if k not in ("n_agents", "n_obstacles")}
    filtered = bool(cfg.get("safety_filter"))
    venvs, times, shapes = [], [], []
    if not cfg.get("shapes"):  # one scenario (the time feature alone)
        template = scenarios.make_scenario(cfg["scenario"]) if cfg["scenario"] != "random" else \
            scenarios.random(seed=0, **dict(cfg.get("random_kwargs") or {}))
        shapes = [(template.n_agents, len(template.obstacles))]
        if filtered:
            v = MultiAgentVecEnv([env_factory(cfg) for _ in range(int(cfg["n_envs"]))], subprocess=False)
            times.append(_time_of_copies(v))
        else:
            v = engine_vec_env(cfg, training=training)
            times.append(_time_of_engine(v))
        venvs.append(v)
    else:
        shapes = [tuple(s) for s in cfg["shapes"]]
        template = scenarios.random(shapes[0][0], shapes[0][1], seed=0, **random_kwargs)
        for N, L in shapes:
            rk = {**random_kwargs, "n_agents": N, "n_obstacles": L}
            if filtered:
                sub = {**cfg, "scenario": "random", "random_kwargs": rk}
                v = MultiAgentVecEnv([env_factory(sub) for _ in range(int(cfg["n_envs"]))], subprocess=False)
                times.append(_time_of_copies(v))
            else:
                vec = navigation_v0.vector_env(num_envs=int(cfg["n_envs"]), scenario="random", random_kwargs=rk,
                                               **env_kwargs)
                reward = (RewardConfig(kind=cfg.get("reward", "shaped"), **dict(cfg.get("reward_kwargs") or {}))
                          if training else None)
                v = EngineVecEnv(vec, action_limit=cfg.get("action_limit"), reward=reward)
                times.append(_time_of_engine(v))
            venvs.append(v)
    n_max = max(s[0] for s in shapes)
    l_max = max(s[1] for s in shapes)
    padding = ObservationPadding.for_scenario(template, n_max, l_max, bool(cfg.get("time_feature")),
                                              bool(cfg.get("ego_frame")))
    return MixedShapeVecEnv(venvs, shapes, padding, times, duration=float(template.duration))
