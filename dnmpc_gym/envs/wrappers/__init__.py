"""Thin wrappers of the navigation env, one concern each (PettingZoo parallel wrappers).

* :class:`SafetyFilterWrapper` — every action projected by the safety filter;
* :class:`ScaleActions` — the policy acts in ``[-1, 1]^m``, capped at ``limit`` env units (RL libraries);
* :class:`TrainingReward` — the reward an RL learner sees (dense shaping or the MPC cost);
* :class:`EpisodeSummary` — per-episode success / violation flags on the last step's infos.
"""

from dnmpc_gym.envs.wrappers.action_scaling import ScaleActions
from dnmpc_gym.envs.wrappers.episode_summary import EpisodeSummary
from dnmpc_gym.envs.wrappers.safety_filter import SafetyFilterWrapper
from dnmpc_gym.envs.wrappers.shaped_reward import REWARD_KINDS, TrainingReward, correction_norm

__all__ = ["SafetyFilterWrapper", "ScaleActions", "EpisodeSummary", "TrainingReward", "correction_norm",
           "REWARD_KINDS"]
