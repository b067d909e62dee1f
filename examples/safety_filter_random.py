"""Uniformly random actions through the safety filter on the paper scenario.

Run: python examples/safety_filter_random.py
Writes safety_filter_random.gif (needs imageio) with the proposed (red) and
applied (dark green) actions and the filter's plans drawn on every frame.
"""

from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.rendering import save_video
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
from dnmpc_gym.rollout import rollout


def random_actions(observations, env):
    return {a: env.action_space(a).sample() for a in env.agents}


env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array", max_steps=50))
episode = rollout(env, random_actions, seed=0)  # a plain function (observations, env) is a policy
stats = env.episode_stats()
print(f"violations: {sum(episode.violations.values())}; interventions: {stats['intervention_rate']:.0%} of "
      f"agent-steps; fallbacks: {stats['fallbacks']}; filter time per agent: median "
      f"{stats['filter_median_ms']:.2f} ms")
save_video(episode.frames, "safety_filter_random.gif", fps=10)
env.close()
