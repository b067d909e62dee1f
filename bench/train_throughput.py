"""Training throughput: env steps per second during PPO, without and with the safety filter.

Prints, for the paper scenario (3 agents):

* ``bare env``: ``navigation_v0`` stepped in a loop with fixed actions (no RL);
* ``vec env``: the ``MultiAgentVecEnv`` + VecMonitor + VecNormalize stack with
  random actions (what PPO's rollout costs without the network);
* ``PPO``: ``model.learn`` wall time, rollouts *and* updates, with the default
  hyperparameters of :mod:`dnmpc_gym.training.train`;
* the same with ``SafetyFilterWrapper`` in the loop, when it exists.

One *env step* advances every agent of one env copy by ``h``; SB3 counts one
*timestep* per agent, so ``timesteps/s = N x env steps/s``. Timings are
wall-clock on whatever machine runs this (never pass/fail). torch uses one
thread.

Usage::

    python bench/train_throughput.py                 # ~1 min
    python bench/train_throughput.py --timesteps 60000 --n-envs 4 --filter-timesteps 3000
"""

from __future__ import annotations

import argparse
import tempfile
import time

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


def vec_env(steps: int, n_envs: int, safety_filter: bool, subprocess: bool | None) -> float:
    from dnmpc_gym.training.train import TrainConfig, make_vec_env

    cfg = TrainConfig(n_envs=n_envs, safety_filter=safety_filter, subprocess=subprocess, progress_bar=False)
    venv, _, n_agents = make_vec_env(cfg)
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


def ppo(timesteps: int, n_envs: int, safety_filter: bool, subprocess: bool | None) -> tuple[float, float]:
    from dnmpc_gym.training.train import TrainConfig, train

    with tempfile.TemporaryDirectory() as out:
        cfg = TrainConfig(timesteps=timesteps, n_envs=n_envs, safety_filter=safety_filter, subprocess=subprocess,
                          out=out, progress_bar=False, checkpoint_freq=10**9)
        rec = train(cfg)
    seg = rec["segments"][-1]
    ts = seg["end_timesteps"] - seg["start_timesteps"]
    return ts / seg["wall_time_s"], ts / rec["n_agents"] / seg["wall_time_s"]


def main() -> None:
    import torch

    from dnmpc_gym.training.train import has_safety_filter

    torch.set_num_threads(1)
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--timesteps", type=int, default=61_440, help="PPO timesteps without the filter")
    p.add_argument("--filter-timesteps", type=int, default=3_072, help="PPO timesteps with the filter")
    p.add_argument("--n-envs", type=int, default=4)
    p.add_argument("--subprocess", action=argparse.BooleanOptionalAction, default=None,
                   help="env copies in worker processes (default: only with the filter)")
    args = p.parse_args()
    N = 3
    print(f"paper scenario, {N} agents, n_envs={args.n_envs} ({args.n_envs * N} slots), torch threads=1")
    print(f"{'configuration':<40} {'env steps/s':>12} {'timesteps/s':>12}")
    r = bare_env(3000)
    print(f"{'bare env (no RL)':<40} {r:>12.0f} {r * N:>12.0f}")
    r = vec_env(6000, args.n_envs, False, args.subprocess)
    print(f"{'vec env stack, random actions':<40} {r:>12.0f} {r * N:>12.0f}")
    ts, es = ppo(args.timesteps, args.n_envs, False, args.subprocess)
    print(f"{'PPO learn (rollouts + updates)':<40} {es:>12.0f} {ts:>12.0f}")
    if has_safety_filter():
        r = vec_env(max(args.filter_timesteps // N, 60), args.n_envs, True, args.subprocess)
        print(f"{'vec env stack + safety filter':<40} {r:>12.1f} {r * N:>12.1f}")
        ts, es = ppo(args.filter_timesteps, args.n_envs, True, args.subprocess)
        print(f"{'PPO learn + safety filter':<40} {es:>12.1f} {ts:>12.1f}")
    else:
        print("safety filter: dnmpc_gym.envs.wrappers.SafetyFilterWrapper not available, skipped")


if __name__ == "__main__":
    main()
