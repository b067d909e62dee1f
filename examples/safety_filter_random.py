"""Uniformly random actions through the safety filter on the paper scenario.

Run: python examples/safety_filter_random.py
Writes safety_filter_random.gif (needs imageio) with the proposed (red) and
applied (dark green) actions and the filter's plans drawn on every frame.
"""

from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.rendering import save_video
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array", max_steps=50))
observations, infos = env.reset(seed=0)
frames, violations = [env.render()], 0
while env.agents:
    actions = {a: env.action_space(a).sample() for a in env.agents}
    observations, rewards, terminations, truncations, infos = env.step(actions)
    violations += sum(len(infos[a]["violations"]) for a in infos)
    frames.append(env.render())
stats = env.episode_stats()
print(f"violations: {violations}; interventions: {stats['intervention_rate']:.0%} of agent-steps; "
      f"fallbacks: {stats['fallbacks']}; filter time per agent: median {stats['filter_median_ms']:.2f} ms")
save_video(frames, "safety_filter_random.gif", fps=10)
env.close()
