"""Training throughput: env steps per second during PPO, the engine's VecEnv next to the per-copy stack.

Prints, for the paper scenario (3 agents), in one run:

* ``bare env``: ``navigation_v0.parallel_env`` stepped in a loop with fixed actions (no RL);
* ``vec env``: the training VecEnv + VecMonitor + VecNormalize with random
  actions (what PPO's rollout costs without the network), for the per-copy
  stack (``MultiAgentVecEnv`` over ``make_env`` copies, the old path) and for
  the engine (``EngineVecEnv`` over ``navigation_v0.vector_env``);
* ``PPO``: ``model.learn`` wall time, rollouts *and* updates, with the default
  hyperparameters of :mod:`dnmpc_gym.training.train` for both stacks, then the
  engine with more copies and a larger minibatch (``--batched-*``; the update
  cost per sample, 10 epochs of a 2 x 128 MLP, bounds PPO at the defaults);
* the per-copy stack with ``SafetyFilterWrapper`` in the loop (the engine has no filter).

One *env step* advances every agent of one env copy by ``h``; SB3 counts one
*timestep* per agent, so ``timesteps/s = N x env steps/s``. Ratios are against
the per-copy stack measured in the same run. Wall-clock on whatever machine
runs this (never pass/fail); torch uses one thread.

Usage::

    python bench/train_throughput.py                 # ~2 min
    python bench/train_throughput.py --timesteps 30720 --batched-n-envs 64 --no-filter
"""

from __future__ import annotations

import argparse
import tempfile
import time
from typing import Any

import numpy as np


def bare_env(steps: int) -> float:
    from dnmpc_gym.envs import navigation_v0

    env = navigation_v0.parallel_env(scenario="paper", terminate_on="none")
    env.reset(seed=0)
    act = {a: np.array([1.0, 0.0]) for a in env.possible_agents}
    t0 = time.perf_counter()
    n = 0
    while n < steps:
        env.step(act)
        n += 1
        if not env.agents:
            env.reset()
    return n / (time.perf_counter() - t0)


def vec_env(steps: int, n_envs: int, engine: bool, safety_filter: bool = False,
            subprocess: bool | None = None) -> float:
    from dnmpc_gym.training.train import TrainConfig, make_vec_env

    cfg = TrainConfig(n_envs=n_envs, safety_filter=safety_filter, subprocess=subprocess, progress_bar=False,
                      engine=engine)
    venv, _, _ = make_vec_env(cfg)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    t0 = time.perf_counter()
    n = 0
    while n < steps:
        venv.step(rng.uniform(-0.3, 0.3, size=(venv.num_envs, 2)).astype(np.float32))
        n += n_envs
    rate = n / (time.perf_counter() - t0)
    venv.close()
    return rate


def ppo(timesteps: int, n_envs: int, engine: bool, safety_filter: bool = False, subprocess: bool | None = None,
        hyperparams: dict[str, Any] | None = None) -> tuple[float, float]:
    from dnmpc_gym.training.train import TrainConfig, train

    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(timesteps=timesteps, n_envs=n_envs, safety_filter=safety_filter, subprocess=subprocess,
                          out=out, progress_bar=False, checkpoint_freq=10**9, engine=engine,
                          hyperparams=dict(hyperparams or {}))
        rec = train(cfg)
    seg = rec["segments"][-1]
    ts = seg["end_timesteps"] - seg["start_timesteps"]
    return ts / seg["wall_time_s"], ts / rec["n_agents"] / seg["wall_time_s"]


def main() -> None:
    import torch

    torch.set_num_threads(1)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timesteps", type=int, default=61_440, help="PPO timesteps per configuration without the filter")
    p.add_argument("--filter-timesteps", type=int, default=3_072, help="PPO timesteps with the filter")
    p.add_argument("--n-envs", type=int, default=4, help="copies at the default hyperparameters")
    p.add_argument("--batched-n-envs", type=int, default=64, help="engine copies in the batched configuration")
    p.add_argument("--batched-n-steps", type=int, default=64, help="rollout steps per slot, batched configuration")
    p.add_argument("--batched-batch-size", type=int, default=4096, help="minibatch, batched configuration")
    p.add_argument("--batched-n-epochs", type=int, default=10, help="epochs per update, batched configuration")
    p.add_argument("--no-filter", action="store_true", help="skip the safety-filter rows")
    args = p.parse_args()
    N = 3
    B = args.batched_n_envs
    batched = {"n_steps": args.batched_n_steps, "batch_size": args.batched_batch_size,
               "n_epochs": args.batched_n_epochs}
    print(f"paper scenario, {N} agents, torch threads=1; default PPO: n_envs={args.n_envs} "
          f"({args.n_envs * N} slots), n_steps=256, batch 512, 10 epochs")
    print(f"{'configuration':<58} {'env steps/s':>12} {'timesteps/s':>12} {'vs per-copy':>12}")

    def row(label: str, env_steps: float, ref: float | None = None) -> None:
        ratio = f"{env_steps / ref:>11.1f}x" if ref else f"{'':>12}"
        print(f"{label:<58} {env_steps:>12.0f} {env_steps * N:>12.0f} {ratio}")

    row("bare parallel_env (no RL)", bare_env(3000))
    old = vec_env(6000, args.n_envs, engine=False)
    row(f"vec env, per-copy stack, n_envs={args.n_envs}, random actions", old)
    row(f"vec env, engine, n_envs={args.n_envs}, random actions", vec_env(6000, args.n_envs, engine=True), old)
    row(f"vec env, engine, n_envs={B}, random actions", vec_env(60 * B, B, engine=True), old)
    _, old_ppo = ppo(args.timesteps, args.n_envs, engine=False)
    row(f"PPO learn, per-copy stack, n_envs={args.n_envs}, defaults", old_ppo)
    _, es = ppo(args.timesteps, args.n_envs, engine=True)
    row(f"PPO learn, engine, n_envs={args.n_envs}, defaults", es, old_ppo)
    _, es = ppo(max(args.timesteps, 2 * B * N * args.batched_n_steps), B, engine=True, hyperparams=batched)
    row(f"PPO learn, engine, n_envs={B}, n_steps={args.batched_n_steps}, batch {args.batched_batch_size}, "
        f"{args.batched_n_epochs} ep", es, old_ppo)
    if not args.no_filter:
        r = vec_env(max(args.filter_timesteps // N, 60), args.n_envs, engine=False, safety_filter=True)
        print(f"{'vec env, per-copy stack + safety filter':<58} {r:>12.1f} {r * N:>12.1f}")
        ts, es = ppo(args.filter_timesteps, args.n_envs, engine=False, safety_filter=True)
        print(f"{'PPO learn, per-copy stack + safety filter':<58} {es:>12.1f} {ts:>12.1f}")


if __name__ == "__main__":
    main()
