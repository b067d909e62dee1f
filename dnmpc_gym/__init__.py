"""dnmpc-gym: safe multi-agent navigation with a decentralized robust NMPC reference.

Quick start::

    from dnmpc_gym.envs import navigation_v0
    env = navigation_v0.parallel_env(scenario="paper")
    obs, infos = env.reset(seed=0)
"""

from dnmpc_gym import scenarios
from dnmpc_gym.constraints import SAFETY_SPECS, ConstraintSet, Spec
from dnmpc_gym.dynamics import Dynamics, SingleIntegrator, Unicycle
from dnmpc_gym.scenario import AgentSpec, Obstacle, Scenario, ScenarioError, Workspace

__version__ = "0.1.0"

__all__ = [
    "AgentSpec",
    "ConstraintSet",
    "Dynamics",
    "Obstacle",
    "SAFETY_SPECS",
    "Scenario",
    "ScenarioError",
    "SingleIntegrator",
    "Spec",
    "Unicycle",
    "Workspace",
    "scenarios",
    "__version__",
]
