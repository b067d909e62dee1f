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

from typing import Any

import numpy as np
from pettingzoo.utils.wrappers import BaseParallelWrapper

from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.geodesic import GeodesicField

__all__ = ["TrainingReward", "correction_norm", "violation_specs", "REWARD_KINDS", "SPECS"]

REWARD_KINDS = ("shaped", "mpc")
SPECS: tuple[str, ...] = tuple(s.value for s in SAFETY_SPECS)


def violation_specs(info: dict[str, Any]) -> set[str]:
    """The specs an agent violated during the step, from its info.

    Reads the list of ``{"spec", ...}`` records, or fixed per-spec flags
    (``violated`` in ``SPECS`` order), whichever the env reports.
    """
    v = info.get("violations")
    if isinstance(v, list):
        return {str(e["spec"]) for e in v}
    flags = info.get("violated")
    if flags is not None:
        return {s for s, f in zip(SPECS, np.asarray(flags).reshape(-1), strict=False) if f}
    return set()


def env_mpc_cost(env: Any, info: dict[str, Any], reward: float) -> float:
    """``F_i h`` of the step: ``info["mpc_cost"]`` (the env's), for envs without it minus the unpenalised reward."""
    if "mpc_cost" in info:
        return float(info["mpc_cost"])
    penalty = float(getattr(env.unwrapped, "violation_penalty", 0.0))
    return -(float(reward) + penalty * float(bool(violation_specs(info))))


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
    :class:`~dnmpc_gym.geodesic.GeodesicField` (recomputed when the
    scenario changes), whose progress never points into an obstacle;
    ``"euclidean"`` is ``infos[agent]["position_error"]``, which has a local
    optimum in front of every obstacle between an agent and its goal.

    Keeps ``infos[agent]["mpc_cost"]`` (``F h``) and adds ``["train_reward"]``.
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
        bounds = {a: float(np.max(self.env.unwrapped.action_space(a).high)) for a in rewards}
        out = {}
        dist = self._distances(infos) if self.kind == "shaped" else {}
        for a, r in rewards.items():
            info = infos[a]
            viol = 1.0 if violation_specs(info) else 0.0
            mpc_cost = env_mpc_cost(self.env, info, r)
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
