"""``ScaleActions``: the policy acts in ``[-1, 1]^m``, the env receives actions in its own units.

For RL libraries whose defaults assume a unit box (SB3's Gaussian policies and
``check_env``, RLlib's action distributions). Unlike the env's own
``normalize_actions`` option (the unit box mapped onto the whole input ball
``||u|| <= u~``), the box here is capped per component at ``limit`` (env units),
so exploration stays survivable where ``u~`` is large (the paper's ``u~ = 15``
moves an agent 1.5 m per step while its clearances are 0.2 m).

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import ScaleActions

    env = ScaleActions(navigation_v0.parallel_env(scenario="paper"), limit=4.0)
    env.action_space("agent_0")  # Box(-1, 1, (2,)); a = [1, 0] drives at 4 m/s
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

__all__ = ["ScaleActions"]


class ScaleActions(BaseParallelWrapper):
    """The policy acts in ``[-1, 1]^m``; the env receives ``a * high`` per agent.

    ``high = min(u~, limit)`` per component: the wrapped env's action-space
    bound (``u~``, 15 for the paper), optionally capped at ``limit`` (env
    units, e.g. m/s and rad/s for the unicycle). The paper's ``u~ = 15`` lets
    an agent move 1.5 m per step while its clearances are 0.2 m, so a policy
    exploring the full input box violates a spec in one or two steps; capping
    the policy's own action set at a few m/s makes exploration survivable (the
    env's bound is unchanged). Actions outside ``[-1, 1]`` are clipped first
    (SB3 already clips PPO actions).

    Usage::

        env = ScaleActions(navigation_v0.parallel_env(scenario="paper"), limit=4.0)
        env.action_space("agent_0")  # Box(-1, 1, (2,)); a = [1, 0] drives at 4 m/s
    """

    def __init__(self, env: Any, limit: float | None = None) -> None:
        super().__init__(env)
        self.limit = None if limit is None else float(limit)
        self._high = {}
        for a in env.possible_agents:
            high = np.asarray(env.action_space(a).high, dtype=np.float64)
            self._high[a] = high if limit is None else np.minimum(high, float(limit))
        self._spaces = {
            a: gymnasium.spaces.Box(-1.0, 1.0, shape=env.action_space(a).shape, dtype=np.float32)
            for a in env.possible_agents
        }

    def action_space(self, agent: str) -> gymnasium.spaces.Box:
        return self._spaces[agent]

    def high(self, agent: str) -> np.ndarray:
        """Env action for the scaled action ``[1, ..., 1]`` (env units)."""
        return self._high[agent].copy()

    def to_env(self, agent: str, action: Any) -> np.ndarray:
        """Scaled action ``[-1, 1]^m`` -> env action (raw units)."""
        return np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0) * self._high[agent]

    def from_env(self, agent: str, action: Any) -> np.ndarray:
        """Env action (raw units) -> scaled action, clipped to ``[-1, 1]^m``."""
        return np.clip(np.asarray(action, dtype=np.float64) / self._high[agent], -1.0, 1.0).astype(np.float32)

    def step(self, actions: dict[str, Any]):
        return self.env.step({a: self.to_env(a, u) for a, u in actions.items()})
