"""PettingZoo environments: ``from dnmpc_gym.envs import navigation_v0``."""

from dnmpc_gym.envs import navigation_v0

__all__ = ["navigation_v0"]
