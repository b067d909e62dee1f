"""Where an observation-based policy is going: its own inputs over the filter's horizon.

The safety filter checks a proposal as the first input of a plan over the
horizon ``K h``; a policy that gives it no plan is assumed to stop after the
first input (see :mod:`dnmpc_gym.controllers.safety_filter`), so every
proposal whose *stop* is inadmissible (e.g. a terminal row at ``K``) is
corrected, although the policy itself would have gone on. :class:`PolicyForecast`
gives the filter the policy's own plan: it rolls the policy out on the
nominal model (no disturbance) over the horizon,

    u_0 = the proposal,   x_{k+1} = nominal step of x_k under u_k,
    u_k = policy(o(x_k))  for k = 1 .. K-1,

with the observations ``o(x_k)`` built from the predicted states by the env's
own observation builder (a private one-copy :class:`~dnmpc_gym.envs.engine.Engine`
of the scenario: same RK4 sub-steps, same observation kernel, disturbance
``"zero"``, no terminations), one batched call of the policy per horizon step
for all agents, and the policy's actions validated and projected onto the
input ball as the env does (:class:`~dnmpc_gym.envs.actions.ActionChecker`).
The plan ``(K, m)`` per agent goes to ``SafetyFilter.filter(plans=...)``
through ``SafetyFilterWrapper.proposed_plans`` (the mechanism the DNMPC's plans
use), so an admissible policy passes through exactly (``applied ==
proposed``) and the filter still checks every applied input: the forecast
changes only which tail the pass-through tries first, never what is checked.

What it accepts (:func:`as_forecast_policy`):

* an SB3 model (``.predict(obs, deterministic=True)`` on the stacked
  observations; actions in ``[-1, 1]^m`` scaled by ``action_limit`` as
  :class:`~dnmpc_gym.envs.wrappers.ScaleActions` does, observations normalised by
  ``vecnorm.normalize_obs`` if a ``VecNormalize`` is given);
* a plain callable ``fn(observations) -> {agent: action}`` (env units), or
  ``fn(observations, env)`` (the protocol's function form);
* anything answering :class:`dnmpc_gym.policies.Policy` (``__call__(observations, env)``),
  e.g. :class:`dnmpc_gym.training.policies.SB3Policy`. The ``env`` it gets
  during the forecast is a :class:`PredictedEnv`: the predicted state behind
  the env's read-only API (``state()``, ``agent_states()``, ``positions()``,
  ``t``, ``scenario``, the spaces), so a policy reading ``env.state()`` sees the
  prediction, not the present.

The policy must be a function of what it reads (a stateless or deterministic
policy): the forecast calls it ``K - 1`` extra times per step. Controllers
that plan themselves (``ControllerPolicy``, ``DNMPCPolicy``) already hand their
plans to the filter and are refused here.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

import numpy as np

from dnmpc_gym.envs.actions import ActionChecker, predict_in_box
from dnmpc_gym.envs.engine import Engine
from dnmpc_gym.scenario import Scenario

__all__ = ["PolicyForecast", "PredictedEnv", "as_forecast_policy"]

Actions = dict[str, np.ndarray]


class PredictedEnv:
    """The read-only env API at a predicted state (what a policy may read during a forecast).

    Answers ``agents``, ``possible_agents``, ``action_space(a)``,
    ``observation_space(a)``, ``state()``, ``agent_states()``, ``positions()``,
    ``t`` (s), ``x``, ``scenario`` and ``unwrapped`` (itself).
    """

    def __init__(self, env: Any, engine: Engine) -> None:
        self._env = env
        self._engine = engine
        self.scenario = engine.scenario
        self.possible_agents = list(engine.names)
        self.agents = list(engine.names)

    @property
    def unwrapped(self) -> PredictedEnv:
        return self

    def action_space(self, agent: str) -> Any:
        return self._env.action_space(agent)

    def observation_space(self, agent: str) -> Any:
        return self._env.observation_space(agent)

    @property
    def x(self) -> np.ndarray:
        return self._engine.X[0].copy()

    @property
    def t(self) -> float:
        return float(self._engine.t[0])

    def state(self) -> np.ndarray:
        return np.concatenate([self._engine.X[0], [self._engine.t[0]]])

    def agent_states(self) -> list[np.ndarray]:
        xo = self._engine.team.xo
        return [self._engine.X[0, xo[i] : xo[i + 1]].copy() for i in range(len(self.possible_agents))]

    def positions(self) -> np.ndarray:
        n = self.scenario.position_dim
        return np.array([x[:n] for x in self.agent_states()])


def _positional_arity(fn: Callable) -> int | None:
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return None
    if any(p.kind is p.VAR_POSITIONAL for p in params):
        return None
    return sum(p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD) and p.default is p.empty for p in params)


def as_forecast_policy(policy: Any, action_limit: float | None = 4.0, vecnorm: Any = None) -> Callable[[dict, Any], Actions]:
    """``policy`` as ``fn(observations, env) -> {agent: action in env units}`` (see the module docstring).

    Args:
        policy: an SB3 model, a callable ``fn(obs)`` / ``fn(obs, env)``, or a :class:`~dnmpc_gym.policies.Policy`.
        action_limit: for an SB3 model only: the cap (env units) its ``[-1, 1]`` actions are scaled by
            (training's ``action_limit``; ``None``: the env's full box).
        vecnorm: for an SB3 model only: its ``VecNormalize`` (observations normalised, statistics not updated).

    Raises:
        TypeError: ``policy`` is a planning controller (it hands its own plans) or not a policy at all.
    """
    if hasattr(policy, "act") or hasattr(policy, "controller"):
        raise TypeError(f"{type(policy).__name__} plans itself (act(state, t)); it hands its own plans to the "
                        "filter (ControllerPolicy / DNMPCPolicy) and needs no forecast")
    if callable(getattr(policy, "predict", None)) and hasattr(policy, "policy"):
        return _SB3Forecast(policy, action_limit, vecnorm)
    if not callable(policy):
        raise TypeError(f"{type(policy).__name__} is not a policy: expected an SB3 model (.predict), a callable "
                        "fn(observations) or fn(observations, env), or a dnmpc_gym.policies.Policy")
    if _positional_arity(policy) == 1:
        return lambda obs, env: policy(obs)
    return policy


class _SB3Forecast:
    """An SB3 model's deterministic actions, scaled as ``ScaleActions`` scales them."""

    def __init__(self, model: Any, action_limit: float | None, vecnorm: Any) -> None:
        self.model, self.action_limit, self.vecnorm = model, action_limit, vecnorm

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> Actions:
        agents = [a for a in env.possible_agents if a in observations]
        return predict_in_box(self.model, observations, agents, env, self.action_limit, self.vecnorm)


class PolicyForecast:
    """The policy's own plan over the horizon, rolled out on the nominal model (see the module docstring).

    Args:
        policy: what :func:`as_forecast_policy` accepts.
        action_limit, vecnorm: for an SB3 model, see :func:`as_forecast_policy`.

    Attributes:
        policy: the original object (``set_policy`` replaces it, e.g. a model being trained).
        last_positions: ``{agent: (K, n)}`` positions predicted by the last :meth:`plans` call.
    """

    def __init__(self, policy: Any, action_limit: float | None = 4.0, vecnorm: Any = None) -> None:
        self.action_limit, self.vecnorm = action_limit, vecnorm
        self.set_policy(policy)
        self._engine: Engine | None = None
        self._scenario: Scenario | None = None
        self.last_positions: dict[str, np.ndarray] = {}

    def set_policy(self, policy: Any, vecnorm: Any = None) -> None:
        """Forecast ``policy`` from now on (``vecnorm``: a new ``VecNormalize`` for an SB3 model, if given)."""
        if vecnorm is not None:
            self.vecnorm = vecnorm
        self.policy = policy
        self._fn = as_forecast_policy(policy, self.action_limit, self.vecnorm)

    def _bind(self, base: Any) -> Engine:
        sc = base.scenario
        if self._engine is None or sc is not self._scenario:
            self._engine = Engine(sc, 1, substeps=int(getattr(base, "substeps", 10)), disturbance="zero",
                                  terminate_on="none", accelerator=getattr(base, "accelerator", None))
            self._checker = ActionChecker(tuple(sc.agent_names), [d.input_dim for d in sc.dynamics],
                                          np.array([a.input_bound for a in sc.agents]), False)
            self._widths = self._engine.obs_layout.widths.tolist()
            self._scenario = sc
        return self._engine

    def plans(self, env: Any, state: np.ndarray, t: float, proposed: Actions, horizon_steps: int) -> Actions:
        """``{agent: inputs (K, m)}``: the proposal, then the policy's own inputs on the nominal model.

        Args:
            env: the env the filter wraps (its ``unwrapped`` gives the scenario, sub-steps, spaces).
            state: the flat agent states (``env.state()`` without the trailing time is also accepted).
            t: time (s).
            proposed: ``{agent: action}`` for every agent (env units): row 0 of each plan.
            horizon_steps: K, the filter's horizon in sampling periods.

        Raises:
            ValueError: the policy returns no action for an agent, or a non-finite or misshaped one
                (the message names the agent and the horizon step).
        """
        base = env.unwrapped
        eng = self._bind(base)
        names = eng.names
        K = int(horizon_steps)
        nxt = eng.nxt
        state = np.asarray(state, dtype=float)
        eng.X[0] = state[:nxt]
        eng.t[0] = float(t)
        eng.steps[0] = int(round(float(t) / eng.h))
        u, _ = self._checker.from_dict({a: np.asarray(proposed[a], float) for a in names}, list(names))
        rows = [u.copy()]
        view = PredictedEnv(env, eng)
        n = base.scenario.position_dim
        cidx = eng._team_args[0].T
        pos = []
        for k in range(1, K):
            eng.step(u[None])
            pos.append(eng.X[0][cidx].copy())
            o = eng.geo.observations[0]
            obs = {a: o[i, :w].copy() for i, (a, w) in enumerate(zip(names, self._widths, strict=True))}
            acts = self._fn(obs, view)
            missing = [a for a in names if a not in acts]
            if missing:
                raise ValueError(f"policy forecast, horizon step {k}: no action for {missing}")
            try:
                u, _ = self._checker.from_dict({a: acts[a] for a in names}, list(names))
            except ValueError as exc:
                raise ValueError(f"policy forecast, horizon step {k}: {exc}") from exc
            rows.append(u.copy())
        U = np.array(rows)
        uo = eng.team.uo
        self.last_positions = {a: np.array([p[i, :n] for p in pos]).reshape(len(pos), n)
                               for i, a in enumerate(names)}
        return {a: U[:, uo[i] : uo[i + 1]].copy() for i, a in enumerate(names)}
