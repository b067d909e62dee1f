"""Thin wrappers of the navigation env, one concern each."""

from dnmpc_gym.envs.wrappers.safety_filter import SafetyFilterWrapper

__all__ = ["SafetyFilterWrapper"]
