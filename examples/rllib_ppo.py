"""PPO from RLlib on navigation_v0, one policy shared by every agent (needs the ``dist`` extra).

Run: python examples/rllib_ppo.py [--iterations 2]

The env goes to RLlib through its own PettingZoo adapter, ``ParallelPettingZooEnv``;
``ScaleActions`` gives RLlib the unit action box its default Gaussian expects
(actions capped at 4 m/s and 4 rad/s, as in ``dnmpc-gym train``), and
``TrainingReward`` the dense shaped reward. Prints the mean episode return and
length per training iteration.
"""

import argparse

import ray
from ray.rllib.algorithms.ppo import PPOConfig
from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
from ray.tune.registry import register_env

from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import ScaleActions, TrainingReward


def make_env(config: dict) -> ParallelPettingZooEnv:
    env = navigation_v0.parallel_env(scenario=config.get("scenario", "paper"), max_steps=config.get("max_steps"))
    return ParallelPettingZooEnv(ScaleActions(TrainingReward(env), limit=4.0))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--iterations", type=int, default=2)
    p.add_argument("--scenario", default="paper")
    args = p.parse_args()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    register_env("navigation_v0", make_env)
    config = (
        PPOConfig()
        .environment("navigation_v0", env_config={"scenario": args.scenario, "max_steps": 100})
        .env_runners(num_env_runners=0)
        .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kw: "shared")
        .training(train_batch_size_per_learner=1200, minibatch_size=300, num_epochs=2, lr=3e-4)
    )
    algo = config.build_algo()
    for i in range(args.iterations):
        res = algo.train()
        runners = res.get("env_runners", {})
        print(f"iteration {i}: episode return {runners.get('episode_return_mean')}, "
              f"length {runners.get('episode_len_mean')}")
    algo.stop()
    ray.shutdown()


if __name__ == "__main__":
    main()
