"""RLlib's PPO on navigation_v0 with one policy shared by every agent (the second trainer).

Needs the ``dist`` extra (Ray RLlib) and torch::

    python examples/rllib_ppo.py --iterations 20            # local, both cores
    python examples/rllib_ppo.py --address auto             # on a running Ray cluster

RLlib's new API stack (Ray 2.x): the PettingZoo parallel env is wrapped in
``ray.rllib.env.wrappers.pettingzoo_env.ParallelPettingZooEnv`` (a
``MultiAgentEnv``), registered with ``ray.tune.register_env``, and every agent
maps to the one module ``"shared"`` (``multi_agent(policies={"shared"},
policy_mapping_fn=lambda agent_id, episode, **kw: "shared")``): parameter
sharing, as the SB3 trainer of ``dnmpc_gym.training`` does with one slot per
agent. ``ScaleActions`` gives RLlib the unit action box its default Gaussian
expects (actions capped at 4 m/s and 4 rad/s, as in ``dnmpc-gym train``) and
``TrainingReward`` the dense shaped reward. Prints the mean episode return per
iteration.
"""

from __future__ import annotations

import argparse
from typing import Any


def env_creator(config: dict[str, Any]) -> Any:
    """``navigation_v0.parallel_env(**config)`` (paper scenario by default) as RLlib's MultiAgentEnv."""
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import ScaleActions, TrainingReward

    kwargs = {"scenario": "paper", **dict(config or {})}
    return ParallelPettingZooEnv(ScaleActions(TrainingReward(navigation_v0.parallel_env(**kwargs)), limit=4.0))


def build_config(env_config: dict[str, Any] | None = None, train_batch_size: int = 4000,
                 minibatch_size: int = 500, epochs: int = 10, num_env_runners: int = 1) -> Any:
    """The ``PPOConfig`` (new API stack) with one shared module for every agent."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig
    from ray.tune.registry import register_env

    register_env("navigation_v0", env_creator)
    return (
        PPOConfig()
        .environment("navigation_v0", env_config=dict(env_config or {}))
        .framework("torch")
        .env_runners(num_env_runners=num_env_runners)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kw: "shared")
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=[128, 128], fcnet_activation="tanh"))
        .training(train_batch_size_per_learner=train_batch_size, minibatch_size=minibatch_size,
                  num_epochs=epochs, lr=3e-4, gamma=0.99, lambda_=0.95)
    )


def main(argv: list[str] | None = None) -> int:
    import ray

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=20)
    p.add_argument("--address", default=None, help="a running Ray cluster (default: a local one)")
    p.add_argument("--num-cpus", type=int, default=2)
    p.add_argument("--batch", type=int, default=4000, help="train batch size (agent steps)")
    args = p.parse_args(argv)
    if args.address:
        ray.init(address=args.address)
    else:
        ray.init(num_cpus=args.num_cpus, include_dashboard=False)
    algo = build_config(train_batch_size=args.batch, minibatch_size=min(500, args.batch)).build_algo()
    for it in range(args.iterations):
        res = algo.train()
        ret = res.get("env_runners", {}).get("episode_return_mean")
        print(f"iteration {it}: episode return mean {ret}, agent steps "
              f"{res.get('num_env_steps_sampled_lifetime')}")
    algo.stop()
    ray.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
