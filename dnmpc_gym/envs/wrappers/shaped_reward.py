"""``TrainingReward``: the reward an RL learner sees (dense shaping or the MPC cost), env terms kept in infos.

The training stack, innermost first (built by
:func:`dnmpc_gym.training.train.make_env`)::

    navigation_v0.parallel_env(...)          # true system, -F h reward, specs
    SafetyFilterWrapper(env, ...)            # optional: project actions (raw units)
    TrainingReward(env, kind="shaped", ...)  # the reward the learner sees
    EpisodeSummary(env)                      # per-episode success / violation flags
    ScaleActions(env, limit=4.0)             # policy acts in [-1, 1]^m

Evaluation never uses :class:`TrainingReward`: it scores on the env's own
reward and ``infos[agent]["mpc_cost"]``, so shaping cannot flatter a policy.

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import TrainingReward

    env = TrainingReward(navigation_v0.parallel_env(scenario="paper"), kind="shaped")
    env.reset(seed=0)
    _, rewards, *_ , infos = env.step({a: [1.0, 0.0] for a in env.agents})
    infos["agent_0"]["train_reward"] == rewards["agent_0"]
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.envs.infos import violated_specs
from dnmpc_gym.geodesic import GeodesicField

__all__ = ["TrainingReward", "RewardConfig", "correction_norm", "env_mpc_cost", "REWARD_KINDS", "SPECS"]

REWARD_KINDS = ("shaped", "mpc")
SPECS: tuple[str, ...] = tuple(s.value for s in SAFETY_SPECS)


def env_mpc_cost(info: dict[str, Any]) -> float:
    """``F_i h`` of the step, from the env's ``info["mpc_cost"]`` (never the reward inverted)."""
    try:
        return float(info["mpc_cost"])
    except KeyError:
        raise KeyError(f"the env's info has no 'mpc_cost' (keys: {sorted(info)}); TrainingReward and the "
                       "evaluation need navigation_v0's infos") from None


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


@dataclass(frozen=True)
class RewardConfig:
    """The coefficients of the training reward (see :class:`TrainingReward`); one formula for
    the PettingZoo wrapper and for the batched SB3 VecEnv on the engine."""

    kind: str = "shaped"
    progress: float = 1.0
    mpc_coef: float = 0.01
    success_bonus: float = 10.0
    violation_penalty: float = 10.0
    correction_penalty: float = 0.0
    progress_metric: str = "geodesic"
    arrival_bonus: float = 0.2
    margin: float | tuple[float, ...] = 0.0
    margin_penalty: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in REWARD_KINDS:
            raise ValueError(f"reward kind must be one of {REWARD_KINDS}, got {self.kind!r}")
        if self.progress_metric not in ("geodesic", "euclidean"):
            raise ValueError(f"progress_metric must be 'geodesic' or 'euclidean', got {self.progress_metric!r}")
        margin = np.asarray(self.margin, dtype=float)
        if margin.ndim > 1 or (margin.ndim == 1 and margin.shape != (len(SPECS),)):
            raise ValueError(f"margin must be one number or one per spec {SPECS} (m), got {self.margin!r}")
        if not isinstance(self.margin, (int, float)):
            object.__setattr__(self, "margin", tuple(float(v) for v in margin))  # hashable, JSON-able
        if self.margin_penalty < 0 or (self.margin_penalty > 0 and not np.all(margin > 0)):
            raise ValueError(f"margin_penalty must be >= 0 and needs margin > 0 (m) for every spec, got "
                             f"margin_penalty={self.margin_penalty}, margin={self.margin}")

    def margin_shortfall(self, clearance: np.ndarray) -> np.ndarray:
        """``sum_specs clip((margin - clearance) / margin, 0, 1)`` per agent, from clearances ``(..., 4)`` (m).

        ``margin``: one number or one per spec (agents, neighbours, obstacles,
        boundary). 0 while every spec keeps its margin, up to 1 per spec at
        clearance 0 (a violation is the ``violation_penalty``'s); ``inf`` (nothing to check) counts 0.
        """
        c = np.asarray(clearance, dtype=float)
        m = np.asarray(self.margin, dtype=float)
        return np.clip((m - c) / m, 0.0, 1.0).sum(axis=-1)

    def __call__(self, d_prev: np.ndarray, d: np.ndarray, mpc_cost: np.ndarray, arrived: np.ndarray,
                 success: np.ndarray, violated: np.ndarray, correction: np.ndarray,
                 steps_left: np.ndarray, clearance: np.ndarray | None = None) -> np.ndarray:
        """Rewards ``(B, N)`` from per-agent arrays ``(B, N)`` and per-copy ``success``, ``steps_left`` ``(B,)``.

        ``d_prev``, ``d``: distance to the goal before / after the step (m);
        ``mpc_cost``: ``F h``; ``arrived``, ``violated``: 0/1; ``correction``:
        the filter's ``||u_applied - u_proposed|| / u~``; ``clearance`` ``(B, N, 4)``:
        the step's smallest clearance per spec (m; needed with ``margin_penalty``).
        """
        if self.kind == "mpc":
            rew = -np.asarray(mpc_cost, float)
        else:
            rew = self.progress * (d_prev - d) - self.mpc_coef * mpc_cost
            rew = rew + self.arrival_bonus * np.asarray(arrived, float)
            bonus = np.where(success, self.success_bonus + self.arrival_bonus * np.maximum(steps_left, 0), 0.0)
            rew = rew + bonus[:, None]
        rew = rew - self.violation_penalty * np.asarray(violated, float) - self.correction_penalty * correction
        if self.margin_penalty > 0:
            if clearance is None:
                raise ValueError("margin_penalty > 0 needs the step's clearances (infos['clearance'])")
            rew = rew - self.margin_penalty * self.margin_shortfall(clearance)
        return rew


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
      team success needs. With ``margin_penalty > 0``, each agent also pays
      ``margin_penalty x sum_specs clip((margin - clearance) / margin, 0, 1)``
      (``infos[agent]["clearance"]``, per spec): a policy that keeps ``margin``
      metres from every constraint is one whose forecast the safety filter's
      tightened rows can accept. Success ends the episode, so it pays
      ``success_bonus' = success_bonus + arrival_bonus x (steps left)``: an
      agent never gains by postponing the team's success to collect arrival
      bonuses.
    * ``kind="mpc"``: ``-F h - violation_penalty viol - correction_penalty c``,
      the DNMPC's own objective. Hard to learn from scratch: the return is
      large and negative, so ending the episode early by a violation looks
      attractive unless the penalty exceeds the cost still to come.

    ``progress_metric`` chooses ``d``: ``"geodesic"`` (default) is the
    obstacle-aware shortest-path distance of
    :class:`~dnmpc_gym.geodesic.GeodesicField` (recomputed when the
    scenario changes), whose progress never points into an obstacle;
    ``"euclidean"`` is ``infos[agent]["position_error"]``, which has a local
    optimum in front of every obstacle between an agent and its goal.

    Keeps ``infos[agent]["mpc_cost"]`` (``F h``) and adds ``["train_reward"]``.
    """

    def __init__(self, env: Any, kind: str = "shaped", **coefficients: Any) -> None:
        super().__init__(env)
        self.config = RewardConfig(kind=kind, **coefficients)
        self.kind = kind
        self.progress_metric = self.config.progress_metric
        self._field: Any = None
        self._field_scenario: Any = None
        self._prev_error: dict[str, float] = {}

    def reset(self, seed: int | None = None, options: dict | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        if self.progress_metric == "geodesic":
            sc = self.env.unwrapped.scenario
            if self._field is None or self._field_scenario is not sc:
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
        base = self.env.unwrapped
        agents = list(rewards)
        dist = self._distances(infos) if self.kind == "shaped" else dict.fromkeys(agents, 0.0)
        mpc_cost = np.array([[env_mpc_cost(infos[a]) for a in agents]])
        arrived = np.array([[bool(infos[a].get("arrived")) for a in agents]])
        success = np.array([any(bool(infos[a].get("success")) for a in agents)])
        violated = np.array([[bool(violated_specs(infos[a])) for a in agents]])
        corr = np.array([[correction_norm(infos[a].get("safety_filter"))
                          / float(np.max(base.action_space(a).high)) for a in agents]])
        left = np.array([int(getattr(base, "max_steps", 0)) - int(getattr(base, "steps", 0))])
        d = np.array([[dist[a] for a in agents]])
        d_prev = np.array([[self._prev_error.get(a, dist[a]) for a in agents]])
        clear = (np.array([[np.asarray(infos[a]["clearance"], float) for a in agents]])
                 if self.config.margin_penalty > 0 else None)
        rew = self.config(d_prev, d, mpc_cost, arrived, success, violated, corr, left, clear)[0]
        if self.kind == "shaped":
            self._prev_error.update(dist)
        out = {}
        for k, a in enumerate(agents):
            infos[a]["mpc_cost"] = float(mpc_cost[0, k])
            infos[a]["train_reward"] = float(rew[k])
            out[a] = float(rew[k])
        return obs, out, terms, truncs, infos
