"""One episode runner: ``rollout(env, policy)`` for reproduction, evaluation, demos and video.

``rollout`` resets a PettingZoo parallel env (``navigation_v0`` or a wrapper of
it, e.g. ``SafetyFilterWrapper``), runs a :class:`~dnmpc_gym.policies.Policy`
until every agent is done (or ``max_steps``) and returns an :class:`Episode`
of arrays, agents in ``possible_agents`` order:

=====================  ==================  ==========================================
field                  shape               content
=====================  ==================  ==========================================
times                  (T+1,)              seconds, ``0, h, ..., T h``
states                 (T+1, sum n_x)      ``env.state()`` without the time
positions              (T+1, N, n)         metres
position_error         (T+1, N)            ``infos[a]["position_error"]``, distance to the goal (m)
actions                (T, N, m)           what the policy returned (env units)
applied                (T, N, m)           ``infos[a]["applied_action"]`` (after the
                                           input-ball projection and any filter)
rewards                (T, N)              the env's (or the outermost wrapper's) reward
mpc_cost               (T, N)              ``infos[a]["mpc_cost"]``, ``F_i(e_i, u_i) h``
clearance              {spec: (T, N)}      smallest signed clearance over each period (m)
violations             {spec: int}         violating agent-steps per spec
violation_log          list of dicts       ``{"agent", "spec", "other", "clearance", "time"}``
arrival_time           {agent: s or None}  start of the final stay within ``goal_tolerance``
interventions          (T, N) or None      the safety filter changed the action
corrections            (T, N) or None      ``||applied - proposed||`` of the filter (env units)
filter_ms              (T,) or None        the filter's solve time per step (sum over agents)
policy_ms, step_ms     (T,)                wall time of the policy call / the env step
success                bool                every agent arrived on some step (team success)
frames                 list of arrays      ``env.render()`` after reset and every step
=====================  ==================  ==========================================

``on_step(env, episode, infos)`` is called after each step's record and
before its frame is rendered (set ``env.unwrapped.render_overlays`` there, or
stop early by returning ``True``).

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.policies import GreedyPolicy
    from dnmpc_gym.rollout import rollout

    ep = rollout(navigation_v0.parallel_env(scenario="paper"), GreedyPolicy(), seed=0)
    print(ep.length, ep.success, ep.total_mpc_cost, ep.violations)
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dnmpc_gym.envs.wrappers.shaped_reward import SPECS, correction_norm, env_mpc_cost
from dnmpc_gym.policies import as_policy

__all__ = ["Episode", "rollout", "arrival_times", "SPECS"]

@dataclass
class Episode:
    """The record of one episode (see the module docstring for the fields)."""

    agents: list[str]
    seed: int | None
    scenario: Any
    times: np.ndarray
    states: np.ndarray
    positions: np.ndarray
    position_error: np.ndarray
    actions: np.ndarray
    applied: np.ndarray
    rewards: np.ndarray
    mpc_cost: np.ndarray
    clearance: dict[str, np.ndarray]
    violations: dict[str, int]
    violation_log: list[dict[str, Any]]
    arrival_time: dict[str, float | None]
    success: bool
    success_time: float | None
    terminated: bool
    truncated: bool
    policy_ms: np.ndarray
    step_ms: np.ndarray
    wall_time_s: float
    interventions: np.ndarray | None = None
    corrections: np.ndarray | None = None
    filter_ms: np.ndarray | None = None
    final_infos: dict[str, dict[str, Any]] = field(default_factory=dict)
    frames: list[np.ndarray] = field(default_factory=list)

    @property
    def length(self) -> int:
        """Env steps taken."""
        return len(self.rewards)

    @property
    def total_return(self) -> float:
        """Sum over agents and steps of the reward."""
        return float(np.sum(self.rewards))

    @property
    def total_mpc_cost(self) -> float:
        """Sum over agents and steps of ``F_i h`` (the DNMPC's closed-loop cost, rectangle rule)."""
        return float(np.sum(self.mpc_cost))

    @property
    def violated(self) -> dict[str, bool]:
        """Per spec: violated by any agent at any sub-step of the episode."""
        return {s: n > 0 for s, n in self.violations.items()}

    @property
    def min_clearance(self) -> float:
        """Smallest signed clearance over the episode, any spec (m); nan for an empty episode."""
        vals = [float(np.min(v)) for v in self.clearance.values() if np.size(v)]
        return min(vals) if vals else math.nan


def arrival_times(times: np.ndarray, position_error: np.ndarray, agents: list[str],
                  tolerance: float) -> dict[str, float | None]:
    """Per agent, the time (s) from which it stays within ``tolerance`` (m) of its goal to the end, or None.

    ``position_error`` is ``(T+1, N)`` at ``times`` ``(T+1,)``; the reset state is not an arrival.
    """
    out: dict[str, float | None] = dict.fromkeys(agents)
    for k, a in enumerate(agents):
        for step in range(1, len(times)):
            if position_error[step, k] <= tolerance:
                if out[a] is None:
                    out[a] = float(times[step])
            else:
                out[a] = None
    return out


def _violations_of(env: Any, agent: str) -> list[dict[str, Any]]:
    """The detailed violations of ``agent`` in the last step (``env.unwrapped.last_violations``)."""
    return list(env.unwrapped.last_violations.get(agent, []))


def rollout(
    env: Any,
    policy: Any,
    on_step: Callable[[Any, dict[str, Any], dict[str, dict[str, Any]]], bool | None] | None = None,
    seed: int | None = None,
    max_steps: int | None = None,
    options: dict[str, Any] | None = None,
    render: bool | None = None,
) -> Episode:
    """Run one episode of ``policy`` on ``env`` from ``env.reset(seed=seed, options=options)``.

    Args:
        env: a PettingZoo parallel env over ``navigation_v0`` (wrappers allowed).
        policy: a :class:`~dnmpc_gym.policies.Policy`, or anything
            :func:`~dnmpc_gym.policies.as_policy` adapts (a controller with
            ``act(state, t)``, a function ``fn(observations, env)``).
        on_step: ``on_step(env, record, infos)`` after every step; ``record``
            holds the lists built so far (``"rewards"``, ``"applied"``, ...).
            Returning ``True`` ends the episode.
        seed: the reset seed (the policy's ``reset`` gets it too).
        max_steps: stop after this many steps even if agents are alive.
        options: ``env.reset`` options.
        render: record ``env.render()`` frames (default: when the env's
            ``render_mode`` is ``"rgb_array"``).

    Returns:
        The :class:`Episode`.
    """
    policy = as_policy(policy)
    base = env.unwrapped
    if render is None:
        render = getattr(base, "render_mode", None) == "rgb_array"
    obs, infos = env.reset(seed=seed, options=options)
    policy.reset(env, seed=seed)
    t_wall = time.perf_counter()
    names = list(base.possible_agents)
    tol = float(base.scenario.goal_tolerance)
    rec: dict[str, list[Any]] = {k: [] for k in ("actions", "applied", "rewards", "mpc_cost", "clearance",
                                                 "interventions", "corrections", "filter_ms",
                                                 "policy_ms", "step_ms")}
    states = [np.asarray(env.state(), dtype=float)[:-1].copy()]
    positions = [np.asarray(base.positions(), dtype=float).copy()]
    pos_err = [[float(infos[a]["position_error"]) for a in names]]
    frames = [env.render()] if render else []
    violations = dict.fromkeys(SPECS, 0)
    log: list[dict[str, Any]] = []
    success = terminated = truncated = filtered = False
    success_time: float | None = None
    zero = {a: np.zeros(env.action_space(a).shape) for a in names}
    while env.agents and (max_steps is None or len(rec["rewards"]) < max_steps):
        t0 = time.perf_counter()
        actions = policy(obs, env)
        t1 = time.perf_counter()
        obs, rewards, terms, truncs, infos = env.step(actions)
        t2 = time.perf_counter()
        rec["policy_ms"].append((t1 - t0) * 1e3)
        rec["step_ms"].append((t2 - t1) * 1e3)
        rec["actions"].append([np.asarray(actions.get(a, zero[a]), dtype=float) for a in names])
        rec["applied"].append([np.asarray(infos[a]["applied_action"], dtype=float) for a in names])
        rec["rewards"].append([float(rewards[a]) for a in names])
        rec["mpc_cost"].append([env_mpc_cost(infos[a]) for a in names])
        rec["clearance"].append([infos[a]["clearance"] for a in names])
        states.append(np.asarray(env.state(), dtype=float)[:-1].copy())
        positions.append(np.asarray(base.positions(), dtype=float).copy())
        pos_err.append([float(infos[a]["position_error"]) for a in names])
        t = float(infos[names[0]]["time"])
        for a in names:
            for v in _violations_of(env, a):
                violations[str(v["spec"])] += 1
                log.append({"agent": a, **v})
        if not success and any(bool(infos[a].get("success")) for a in names):
            success, success_time = True, t
        terminated = any(bool(terms[a]) for a in names)
        truncated = any(bool(truncs[a]) for a in names)
        sfs = [infos[a].get("safety_filter") for a in names]
        if any(sf is not None for sf in sfs):
            filtered = True
            rec["interventions"].append([bool(sf.get("intervened")) if sf else False for sf in sfs])
            rec["corrections"].append([correction_norm(sf) if sf else 0.0 for sf in sfs])
            solve = [sf.get("solve_ms") for sf in sfs if sf]
            rec["filter_ms"].append(sum(float(s) for s in solve) if solve and None not in solve
                                    else rec["step_ms"][-1])
        stop = on_step(env, rec, infos) if on_step is not None else None
        if render:
            frames.append(env.render())
        if stop:
            break
    T = len(rec["rewards"])
    m = env.action_space(names[0]).shape
    clear = np.asarray(rec["clearance"], dtype=float).reshape(T, len(names), len(SPECS))
    h = float(base.scenario.sampling_time)
    times = np.arange(T + 1) * h
    position_error = np.asarray(pos_err, dtype=float)
    return Episode(
        agents=names,
        seed=seed,
        scenario=base.scenario,
        times=times,
        states=np.array(states),
        positions=np.array(positions),
        position_error=position_error,
        actions=np.asarray(rec["actions"], dtype=float).reshape(T, len(names), *m),
        applied=np.asarray(rec["applied"], dtype=float).reshape(T, len(names), *m),
        rewards=np.asarray(rec["rewards"], dtype=float).reshape(T, len(names)),
        mpc_cost=np.asarray(rec["mpc_cost"], dtype=float).reshape(T, len(names)),
        clearance={s: clear[:, :, k] for k, s in enumerate(SPECS)},
        violations=violations,
        violation_log=log,
        arrival_time=arrival_times(times, position_error, names, tol),
        success=success,
        success_time=success_time,
        terminated=terminated,
        truncated=truncated,
        policy_ms=np.asarray(rec["policy_ms"]),
        step_ms=np.asarray(rec["step_ms"]),
        wall_time_s=time.perf_counter() - t_wall,
        interventions=np.asarray(rec["interventions"], dtype=bool) if filtered else None,
        corrections=np.asarray(rec["corrections"], dtype=float) if filtered else None,
        filter_ms=np.asarray(rec["filter_ms"], dtype=float) if filtered else None,
        final_infos=infos,
        frames=frames,
    )
