"""One policy protocol for everything that chooses the agents' actions, and its adapters.

A :class:`Policy` is called once per env step with the observations and the
(possibly wrapped) PettingZoo env, and returns one action per live agent in
the env's action units::

    class Policy(Protocol):
        def reset(self, env, seed: int | None = None) -> None: ...   # after every env.reset
        def __call__(self, observations: dict, env) -> dict[str, np.ndarray]: ...

Optionally ``stats() -> dict`` (solver statistics, reported by evaluation),
``predicted_positions() -> {agent: (K+1, n)}`` (plans, drawn on video frames)
and a ``name``. Policies read the true state through ``env.state()`` and the
scenario through ``env.unwrapped.scenario``, never env internals.
:func:`dnmpc_gym.rollout.rollout` runs any of them for one episode.

What answers it, and the adapters for what does not:

* :class:`ControllerPolicy` — a controller with ``act(state, t)`` (e.g.
  :class:`~dnmpc_gym.controllers.DNMPC` for one fixed scenario); behind a
  ``SafetyFilterWrapper`` it hands the controller's plans to the filter;
* :class:`DNMPCPolicy` — the DNMPC, rebuilt whenever the env's scenario changes
  (the ``random`` scenario draws a new one per reset);
* :class:`FilteredPolicy` — any policy with its actions projected by a
  :class:`~dnmpc_gym.controllers.SafetyFilter` (``filter(state, t, proposed, plans)``),
  without wrapping the env;
* :class:`CallablePolicy` — a plain function ``fn(observations, env) -> actions``;
* :class:`RandomPolicy`, :class:`GreedyPolicy` — baselines;
* learned SB3 models: :class:`dnmpc_gym.training.policies.SB3Policy` (needs the
  ``train`` extra).

:func:`as_policy` picks the adapter for an object.

Usage::

    from dnmpc_gym.controllers import DNMPC
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.policies import as_policy
    from dnmpc_gym.rollout import rollout

    env = navigation_v0.parallel_env(scenario="paper")
    episode = rollout(env, as_policy(DNMPC(env.scenario)), seed=0)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Protocol, runtime_checkable

import numpy as np

from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.envs.actions import action_box

__all__ = [
    "Policy",
    "PolicyBase",
    "ControllerPolicy",
    "DNMPCPolicy",
    "FilteredPolicy",
    "CallablePolicy",
    "RandomPolicy",
    "GreedyPolicy",
    "as_policy",
    "action_box",
    "Timed",
]

Actions = dict[str, np.ndarray]


@runtime_checkable
class Policy(Protocol):
    """A decentralised policy over all agents of one env (see the module docstring)."""

    def reset(self, env: Any, seed: int | None = None) -> None:
        """Called after every ``env.reset(seed=seed)``."""

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        """``{agent: action}`` for every live agent, in the env's action units."""


class PolicyBase:
    """Convenience base: a no-op ``reset``, empty ``stats`` and a ``name``."""

    name = "policy"

    def reset(self, env: Any, seed: int | None = None) -> None:
        """Called after every ``env.reset``."""

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        raise NotImplementedError

    def stats(self) -> dict[str, Any]:
        return {}


def _hand_plans_to_filter(env: Any, controller: Any) -> None:
    """Behind a ``SafetyFilterWrapper`` (it has ``proposed_plans``): give it the controller's plans."""
    plans = getattr(controller, "plans", None)
    if plans is None or not hasattr(env, "proposed_plans"):
        return
    env.proposed_plans = {
        a: p.inputs for a, p in zip(env.unwrapped.possible_agents, plans, strict=True) if p is not None
    }


class ControllerPolicy(PolicyBase):
    """A controller ``act(state, t) -> {agent: action}`` (the DNMPC's signature) as a :class:`Policy`.

    The controller reads ``env.state()`` and ``env.unwrapped.t`` (seconds);
    ``reset`` calls ``controller.reset()``. The controller is built for one
    scenario: use :class:`DNMPCPolicy` when the env draws a new one per reset.
    """

    def __init__(self, controller: Any, name: str | None = None) -> None:
        if not callable(getattr(controller, "act", None)):
            raise TypeError(f"{type(controller).__name__} has no act(state, t) method")
        self.controller = controller
        self.name = name or type(controller).__name__.lower()

    def reset(self, env: Any, seed: int | None = None) -> None:
        if hasattr(self.controller, "reset"):
            self.controller.reset()

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        actions = self.controller.act(env.state(), float(env.unwrapped.t))
        _hand_plans_to_filter(env, self.controller)
        return {a: np.asarray(actions[a], dtype=float) for a in env.agents}

    def predicted_positions(self) -> dict[str, np.ndarray]:
        return self.controller.predicted_positions() if hasattr(self.controller, "predicted_positions") else {}

    def stats(self) -> dict[str, Any]:
        return dict(self.controller.stats()) if hasattr(self.controller, "stats") else {}


class DNMPCPolicy(ControllerPolicy):
    """The reference DNMPC (``DNMPC(scenario, **config)``), rebuilt when the env's scenario changes.

    ``stats()`` is the current controller's; the statistics of controllers
    replaced by a new scenario are kept in ``previous_stats``.
    """

    def __init__(self, **config: Any) -> None:
        self.config = config
        self.controller: Any = None
        self.name = "dnmpc"
        self._scenario: Any = None
        self.previous_stats: list[dict[str, Any]] = []

    def reset(self, env: Any, seed: int | None = None) -> None:
        sc = env.unwrapped.scenario
        if self.controller is None or not (sc is self._scenario or sc == self._scenario):
            if self.controller is not None:
                self.previous_stats.append(self.stats())
            self.controller = DNMPC(sc, **self.config)
            self._scenario = sc
        self.controller.reset()

    def stats(self) -> dict[str, Any]:
        return dict(self.controller.stats()) if self.controller is not None else {}


class FilteredPolicy(PolicyBase):
    """``policy``'s actions projected by a safety filter ``filter(state, t, proposed, plans=None)``.

    The same projection ``SafetyFilterWrapper`` applies, on the policy side:
    the env sees only safe actions and needs no wrapper. Plans of a planning
    policy (``policy.controller.plans``) go to the filter so that a feasible
    plan passes through as planned. ``last_info`` is the filter's per-agent report.

    Args:
        policy: any :class:`Policy` (or what :func:`as_policy` accepts).
        safety_filter: a :class:`~dnmpc_gym.controllers.SafetyFilter` built for the env's scenario.
    """

    def __init__(self, policy: Any, safety_filter: Any) -> None:
        self.policy = as_policy(policy)
        self.filter = safety_filter
        self.name = f"filter:{getattr(self.policy, 'name', 'policy')}"

    def reset(self, env: Any, seed: int | None = None) -> None:
        self.policy.reset(env, seed=seed)
        self.filter.reset()

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        proposed = self.policy(observations, env)
        controller = getattr(self.policy, "controller", None)
        plans = None
        if getattr(controller, "plans", None) is not None:
            plans = {a: p.inputs for a, p in zip(env.unwrapped.possible_agents, controller.plans, strict=True)
                     if p is not None}
        return self.filter.filter(env.state(), float(env.unwrapped.t), proposed, plans=plans)

    @property
    def last_info(self) -> dict[str, Any]:
        return self.filter.last_info

    def predicted_positions(self) -> dict[str, np.ndarray]:
        return self.filter.predicted_positions()

    def stats(self) -> dict[str, Any]:
        return {"policy": _stats_of(self.policy), "filter": dict(self.filter.stats())}


class CallablePolicy(PolicyBase):
    """A function ``fn(observations, env) -> {agent: action}`` as a :class:`Policy` (stateless)."""

    def __init__(self, fn: Callable[[dict[str, np.ndarray], Any], Actions], name: str | None = None) -> None:
        self.fn = fn
        self.name = name or getattr(fn, "__name__", "callable")

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        return self.fn(observations, env)


class RandomPolicy(PolicyBase):
    """Uniform actions on ``[-high, high]``, ``high = min(u~, action_limit)`` (env units); seeded per episode."""

    name = "random"

    def __init__(self, action_limit: float | None = 4.0) -> None:
        self.action_limit = action_limit
        self.rng = np.random.default_rng(0)

    def reset(self, env: Any, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        out = {}
        for a in env.agents:
            high = action_box(env, a, self.action_limit)
            out[a] = self.rng.uniform(-high, high)
        return out


class GreedyPolicy(PolicyBase):
    """Drive straight at the goal, ignoring every constraint (unicycle or single integrator).

    Unicycle: ``v = k_v d cos(alpha)``, ``omega = k_w alpha`` with ``d`` the
    distance to the goal (m) and ``alpha`` the bearing error (rad); single
    integrator: ``u = -k_v e``. Saturated at ``action_limit`` (env units).
    """

    name = "greedy"

    def __init__(self, k_v: float = 1.0, k_w: float = 3.0, action_limit: float | None = 4.0) -> None:
        self.k_v, self.k_w, self.action_limit = float(k_v), float(k_w), action_limit

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        base = env.unwrapped
        sc = base.scenario
        states = base.agent_states()
        out = {}
        for i, a in enumerate(base.possible_agents):
            if a not in env.agents:
                continue
            x = states[i]
            dyn = sc.dynamics[i]
            goal = sc.agents[i].goal
            high = action_box(env, a, self.action_limit)
            n = dyn.position_dim
            delta = np.asarray(goal[:n]) - x[:n]
            if dyn.input_dim == 2 and dyn.state_dim == 3:  # unicycle
                d = float(np.linalg.norm(delta))
                alpha = float(np.arctan2(delta[1], delta[0]) - x[2]) if d > 1e-9 else 0.0
                alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
                u = np.array([self.k_v * d * np.cos(alpha), self.k_w * alpha])
            else:
                u = self.k_v * delta
            out[a] = np.clip(u, -high, high)
        return out


def as_policy(obj: Any) -> Policy:
    """``obj`` as a :class:`Policy`: itself if it already is one, else the fitting adapter.

    A controller with ``act(state, t)`` becomes a :class:`ControllerPolicy`,
    a plain function ``fn(observations, env)`` a :class:`CallablePolicy`.
    """
    if isinstance(obj, PolicyBase) or (callable(obj) and callable(getattr(obj, "reset", None))
                                       and not hasattr(obj, "act")):
        return obj
    if callable(getattr(obj, "act", None)):
        return ControllerPolicy(obj)
    if callable(obj):
        return CallablePolicy(obj)
    raise TypeError(f"{type(obj).__name__} is not a policy: expected __call__(observations, env) with "
                    "reset(env, seed), a controller with act(state, t), or a function (observations, env)")


def _stats_of(policy: Any) -> dict[str, Any]:
    return dict(policy.stats()) if callable(getattr(policy, "stats", None)) else {}


class Timed:
    """Wall-clock of a block, in milliseconds (``with Timed() as t: ...; t.ms``)."""

    def __enter__(self) -> Timed:
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.ms = (time.perf_counter() - self._t0) * 1e3
