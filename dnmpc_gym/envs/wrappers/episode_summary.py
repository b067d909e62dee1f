"""``EpisodeSummary``: per-episode success and violation flags in the infos of an episode's last step.

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import EpisodeSummary

    env = EpisodeSummary(navigation_v0.parallel_env(scenario="paper"))
    env.reset(seed=0)
    while env.agents:
        *_, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
    print(infos["agent_0"]["episode_summary"])  # {"success": 0.0, "violated": 1.0, ...}
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.wrappers import BaseParallelWrapper

from dnmpc_gym.envs.infos import violated_specs
from dnmpc_gym.envs.wrappers.shaped_reward import SPECS

__all__ = ["EpisodeSummary"]


class EpisodeSummary(BaseParallelWrapper):
    """Adds per-episode flags to every agent's infos on the episode's last step.

    ``infos[agent]["episode_summary"] = {"success", "violated", "violated_<spec>",
    "interventions", "length"}``: team success, whether any spec was violated
    by any agent (and per spec), the fraction of agent-steps the safety
    filter changed the action, and the episode length in steps. SB3's
    ``VecMonitor(info_keywords=...)`` records them through
    :class:`dnmpc_gym.training.callbacks.InfoStatsCallback`.
    """

    def reset(self, seed: int | None = None, options: dict | None = None):
        self._violated: dict[str, bool] = {}
        self._interventions = 0
        self._agent_steps = 0
        self._length = 0
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict[str, Any]):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        self._length += 1
        for info in infos.values():
            for spec in violated_specs(info):
                self._violated[spec] = True
            sf = info.get("safety_filter")
            self._agent_steps += 1
            self._interventions += int(bool(sf and sf.get("intervened")))
        if any(terms.values()) or any(truncs.values()):
            summary = {
                "success": float(any(bool(i.get("success")) for i in infos.values())),
                "violated": float(bool(self._violated)),
                "interventions": self._interventions / max(self._agent_steps, 1),
                "length": self._length,
            }
            for spec in SPECS:
                summary[f"violated_{spec}"] = float(self._violated.get(spec, False))
            for info in infos.values():
                info["episode_summary"] = dict(summary)
        return obs, rewards, terms, truncs, infos
