"""PettingZoo parallel-env wrappers used for training (one concern each).

The training stack, innermost first::

    navigation_v0.parallel_env(...)          # true system, -F h reward, specs
    SafetyFilterWrapper(env, ...)            # optional: project actions (raw units)
    TrainingReward(env, kind="shaped", ...)  # the reward the learner sees
    EpisodeSummary(env)                      # per-episode success / violation flags
    ScaleActions(env)                        # policy acts in [-1, 1]^m

:func:`dnmpc_gym.training.train.make_env` builds it from a config. The
evaluation never uses :class:`TrainingReward`: it scores on the env's own
reward and MPC cost, so shaping cannot flatter a policy.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from dnmpc_gym.envs.infos import violated_specs

__all__ = ["ScaleActions", "TrainingReward", "EpisodeSummary", "correction_norm", "REWARD_KINDS"]

REWARD_KINDS = ("shaped", "mpc")


def correction_norm(filter_info: dict[str, Any] | None) -> float:
    """``||u_applied - u_proposed||`` (action units) from a safety-filter info dict.

    Uses ``correction`` if given (a vector or its norm), else ``applied - proposed``;
    0 when there is no filter info.
    """
    if not filter_info:
        return 0.0
    corr = filter_info.get("correction")
    if corr is None and "applied" in filter_info and "proposed" in filter_info:
        corr = np.asarray(filter_info["applied"], float) - np.asarray(filter_info["proposed"], float)
    if corr is None:
        return 0.0
    arr = np.asarray(corr, dtype=float)
    return float(np.linalg.norm(arr)) if arr.ndim else float(abs(arr))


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


class TrainingReward(BaseParallelWrapper):
    """Replaces the env reward by the training reward; the env's terms stay in infos.

    With ``d`` an agent's distance to its goal position (m), ``F h`` its MPC
    stage cost over the step (the env reward without its violation penalty),
    ``viol`` 1 if the agent was involved in a violated spec during the step,
    ``success`` 1 on the step every agent arrives, ``c`` the safety filter's
    correction ``||u_applied - u_proposed|| / u~`` (0 without a filter):

    * ``kind="shaped"`` (default): ``progress (d_prev - d) - mpc_coef F h
      + arrival_bonus arrived + success_bonus' success - violation_penalty viol
      - correction_penalty c``. Dense progress makes the task learnable in
      minutes; the small MPC term keeps the DNMPC's preference for low effort
      and small heading error; ``arrived`` (1 while the agent is within the
      goal tolerance) pulls every agent the last few centimetres, which the
      team success needs. Success ends the episode, so it pays
      ``success_bonus' = success_bonus + arrival_bonus x (steps left)``: an
      agent never gains by postponing the team's success to collect arrival
      bonuses.
    * ``kind="mpc"``: ``-F h - violation_penalty viol - correction_penalty c``,
      the DNMPC's own objective. Hard to learn from scratch: the return is
      large and negative, so ending the episode early by a violation looks
      attractive unless the penalty exceeds the cost still to come.

    ``progress_metric`` chooses ``d``: ``"geodesic"`` (default) is the
    obstacle-aware shortest-path distance of
    :class:`~dnmpc_gym.training.geodesic.GeodesicField` (recomputed when the
    scenario changes), whose progress never points into an obstacle;
    ``"euclidean"`` is ``infos[agent]["position_error"]``, which has a local
    optimum in front of every obstacle between an agent and its goal.

    Adds ``infos[agent]["mpc_cost"]`` (``F h``) and ``["train_reward"]``.
    """

    def __init__(
        self,
        env: Any,
        kind: str = "shaped",
        progress: float = 1.0,
        mpc_coef: float = 0.01,
        success_bonus: float = 10.0,
        violation_penalty: float = 10.0,
        correction_penalty: float = 0.0,
        progress_metric: str = "geodesic",
        arrival_bonus: float = 0.2,
    ) -> None:
        super().__init__(env)
        if kind not in REWARD_KINDS:
            raise ValueError(f"reward kind must be one of {REWARD_KINDS}, got {kind!r}")
        if progress_metric not in ("geodesic", "euclidean"):
            raise ValueError(f"progress_metric must be 'geodesic' or 'euclidean', got {progress_metric!r}")
        self.progress_metric = progress_metric
        self._field: Any = None
        self._field_scenario: Any = None
        self.kind = kind
        self.progress = float(progress)
        self.mpc_coef = float(mpc_coef)
        self.success_bonus = float(success_bonus)
        self.violation_penalty = float(violation_penalty)
        self.correction_penalty = float(correction_penalty)
        self.arrival_bonus = float(arrival_bonus)
        self._prev_error: dict[str, float] = {}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        if self.progress_metric == "geodesic":
            sc = self.env.unwrapped.scenario
            if self._field is None or self._field_scenario is not sc:
                from dnmpc_gym.training.geodesic import GeodesicField

                self._field = GeodesicField(sc)
                self._field_scenario = sc
        self._prev_error = self._distances(infos)
        return obs, infos

    def _distances(self, infos: dict[str, dict[str, Any]]) -> dict[str, float]:
        """Distance to goal (m) per agent under ``progress_metric``."""
        if self.progress_metric == "euclidean":
            return {a: float(infos[a]["position_error"]) for a in infos}
        base = self.env.unwrapped
        P = base.positions()
        return {a: self._field.distance(i, P[i]) for i, a in enumerate(base.possible_agents) if a in infos}

    def step(self, actions: dict[str, Any]):
        obs, rewards, terms, truncs, infos = self.env.step(actions)
        env_penalty = float(getattr(self.env.unwrapped, "violation_penalty", 0.0))
        bounds = {a: float(np.max(self.env.unwrapped.action_space(a).high)) for a in rewards}
        out = {}
        dist = self._distances(infos) if self.kind == "shaped" else {}
        for a, r in rewards.items():
            info = infos[a]
            viol = 1.0 if violated_specs(info) else 0.0
            mpc_cost = -(float(r) + env_penalty * viol)
            corr = correction_norm(info.get("safety_filter")) / bounds[a]
            if self.kind == "mpc":
                rew = -mpc_cost
            else:
                d = dist[a]
                rew = self.progress * (self._prev_error.get(a, d) - d) - self.mpc_coef * mpc_cost
                rew += self.arrival_bonus * float(bool(info.get("arrived")))
                if info.get("success"):
                    base = self.env.unwrapped
                    left = max(int(getattr(base, "max_steps", 0)) - int(getattr(base, "steps", 0)), 0)
                    rew += self.success_bonus + self.arrival_bonus * left
                self._prev_error[a] = d
            rew -= self.violation_penalty * viol + self.correction_penalty * corr
            info["mpc_cost"] = mpc_cost
            info["train_reward"] = rew
            out[a] = rew
        return obs, out, terms, truncs, infos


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
            for s in violated_specs(info):
                self._violated[s] = True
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
            for spec in ("agents", "neighbours", "obstacles", "boundary"):
                summary[f"violated_{spec}"] = float(self._violated.get(spec, False))
            for info in infos.values():
                info["episode_summary"] = dict(summary)
        return obs, rewards, terms, truncs, infos
