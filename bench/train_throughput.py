"""Training throughput: env steps per second during PPO, the engine's VecEnv next to the per-copy stack.

Prints, for the paper scenario (3 agents), in one run:

* ``bare env``: ``navigation_v0.parallel_env`` stepped in a loop with fixed actions (no RL);
* ``vec env``: the training VecEnv + VecMonitor + VecNormalize with random
  actions (what PPO's rollout costs without the network), for the per-copy
  stack (``MultiAgentVecEnv`` over ``make_env`` copies, the old path) and for
  the engine (``EngineVecEnv`` over ``navigation_v0.vector_env``);
* ``PPO``: ``model.learn`` wall time, rollouts *and* updates, with the default
  hyperparameters of :mod:`dnmpc_gym.training.train` for both stacks, then the
  engine with more copies and a larger minibatch (``--batched-*``), and the same
  with 3 epochs instead of 10 (with 64 copies x 64 steps and minibatches of 4096 the
  configuration of the ``paper`` preset, :data:`dnmpc_gym.training.presets.BATCHED`):
  the update cost per sample (10 epochs of two 2 x 128 MLPs) bounds PPO, not the env;
* the per-copy stack with ``SafetyFilterWrapper`` in the loop (the engine has no filter).

One *env step* advances every agent of one env copy by ``h``; SB3 counts one
*timestep* per agent (``timesteps = N x env steps``). Rates are per wall second
and per CPU second of this process (torch with one thread, the in-process
rows are single-threaded, so CPU time is the robust figure on a shared
machine); ratios are CPU-time ratios against the per-copy stack in the same run. Wall-clock on whatever machine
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
            subprocess: bool | None = None) -> tuple[float, float]:
    """(env steps per wall second, env steps per CPU second of this process)."""
    from dnmpc_gym.training.train import TrainConfig, make_vec_env

    cfg = TrainConfig(n_envs=n_envs, safety_filter=safety_filter, subprocess=subprocess, progress_bar=False,
                      engine=engine)
    venv, _, _ = make_vec_env(cfg)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    while n < steps:
        venv.step(rng.uniform(-0.3, 0.3, size=(venv.num_envs, 2)).astype(np.float32))
        n += n_envs
    rate, cpu_rate = n / (time.perf_counter() - t0), n / (time.process_time() - c0)
    venv.close()
    return rate, cpu_rate


def ppo(timesteps: int, n_envs: int, engine: bool, safety_filter: bool = False, subprocess: bool | None = None,
        hyperparams: dict[str, Any] | None = None) -> tuple[float, float]:
    """(env steps per wall second, env steps per CPU second of this process) of ``model.learn``."""
    from dnmpc_gym.training.train import TrainConfig, train

    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(timesteps=timesteps, n_envs=n_envs, safety_filter=safety_filter, subprocess=subprocess,
                          out=out, progress_bar=False, checkpoint_freq=10**9, engine=engine,
                          hyperparams=dict(hyperparams or {}))
        c0 = time.process_time()
        rec = train(cfg)
        cpu = time.process_time() - c0
    seg = rec["segments"][-1]
    env_steps = (seg["end_timesteps"] - seg["start_timesteps"]) / rec["n_agents"]
    return env_steps / seg["wall_time_s"], env_steps / cpu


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
    print(f"{'configuration':<58} {'env steps/s':>12} {'per CPU s':>10} {'vs per-copy (CPU)':>18}")

    def row(label: str, rates: tuple[float, float], ref: tuple[float, float] | None = None) -> None:
        ratio = f"{rates[1] / ref[1]:>17.1f}x" if ref else f"{'':>18}"
        print(f"{label:<58} {rates[0]:>12.0f} {rates[1]:>10.0f} {ratio}")

    bare = bare_env(3000)
    print(f"{'bare parallel_env (no RL)':<58} {bare:>12.0f}")
    old = vec_env(6000, args.n_envs, engine=False)
    row(f"vec env, per-copy stack, n_envs={args.n_envs}, random actions", old)
    row(f"vec env, engine, n_envs={args.n_envs}, random actions", vec_env(6000, args.n_envs, engine=True), old)
    row(f"vec env, engine, n_envs={B}, random actions", vec_env(60 * B, B, engine=True), old)
    old_ppo = ppo(args.timesteps, args.n_envs, engine=False)
    row(f"PPO learn, per-copy stack, n_envs={args.n_envs}, defaults", old_ppo)
    row(f"PPO learn, engine, n_envs={args.n_envs}, defaults", ppo(args.timesteps, args.n_envs, engine=True), old_ppo)
    rates = ppo(max(args.timesteps, 2 * B * N * args.batched_n_steps), B, engine=True, hyperparams=batched)
    row(f"PPO learn, engine, n_envs={B}, n_steps={args.batched_n_steps}, batch {args.batched_batch_size}, "
        f"{args.batched_n_epochs} ep", rates, old_ppo)
    few = {**batched, "n_epochs": 3}
    rates = ppo(max(args.timesteps, 2 * B * N * args.batched_n_steps), B, engine=True, hyperparams=few)
    preset = " (paper preset)" if (B, args.batched_n_steps, args.batched_batch_size) == (64, 64, 4096) else ""
    row(f"PPO learn, engine, n_envs={B}, n_steps={args.batched_n_steps}, batch {args.batched_batch_size}, 3 ep"
        f"{preset}", rates, old_ppo)
    print(f"(the 1,479 env steps/s of the issue: the per-copy stack at the defaults on a quiet machine; "
          f"'3 ep' = {rates[1] / 1479:.1f}x that per CPU second)")
    if not args.no_filter:  # worker processes: wall time only
        r, _ = vec_env(max(args.filter_timesteps // N, 60), args.n_envs, engine=False, safety_filter=True)
        print(f"{'vec env, per-copy stack + safety filter':<58} {r:>12.1f}")
        r, _ = ppo(args.filter_timesteps, args.n_envs, engine=False, safety_filter=True)
        print(f"{'PPO learn, per-copy stack + safety filter':<58} {r:>12.1f}")


if __name__ == "__main__":
    main()
