"""``SafetyFilterWrapper``: every action of a PettingZoo parallel env goes through the safety filter.

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario="paper"))
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)
        print(infos["agent_0"]["safety_filter"]["intervened"])
    print(env.episode_stats())

On ``step(actions)`` the wrapper reads the true state of the wrapped env
(``env.unwrapped.state()`` and ``env.unwrapped.t``), projects the actions
through :class:`~dnmpc_gym.controllers.SafetyFilter` (the DNMPC's per-agent
problem with the cost ``||u_0 - u_RL||^2``; see that module for the pass-through
rule, the fallback chain and the reported keys), steps the env with the safe
actions and adds ``infos[agent]["safety_filter"]``: ``proposed``, ``applied``,
``intervened``, ``correction``, ``solver_status``, ``fallback_level``,
``solve_ms`` and the rest of the filter's ``last_info`` entry. Wall-clock times (``solve_ms``,
``filter_ms``) are left out of the infos by default, so that the wrapped env
stays deterministic for a given seed (PettingZoo's ``parallel_seed_test``
compares infos); pass ``timing_in_infos=True`` to have them there, or read
them from ``wrapper.filter.last_info`` and :meth:`episode_stats`. The env's own
``applied_action`` / ``action_projected`` then describe the filtered action.
Spaces, agents, ``state()`` and everything else are the wrapped env's.

The filter is built for the env's scenario. Without a ``config``, the
tightening uses the env's disturbance model (unless ``disturbance`` is given)
and the applied interval gets one constraint point per env sub-step (unless
``points_first`` is given); a ``config`` is used as it is. If ``reset()`` brings a new scenario (``scenario="random"`` draws one
per reset, or ``options={"scenario": ...}``) the filter is rebuilt (about
0.1 s per agent).

Rendering: ``env.unwrapped.render_overlays`` gets the filter's published plans
(``"plans"``), two arrows per agent from where the action was chosen
(``"arrows"``: the proposed action in red, the applied one in dark green, as the
displacement they command over one period ``h``, labelled ``RL`` / ``safe``
when the filter intervened) and a ``"text"`` line with the agents corrected.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from pettingzoo.utils import BaseParallelWrapper

from dnmpc_gym.controllers.policy_forecast import PolicyForecast
from dnmpc_gym.controllers.safety_filter import SafetyFilter, SafetyFilterConfig

__all__ = ["SafetyFilterWrapper"]

#: arrow colours: the proposed (RL) action and the applied (filtered) one.
PROPOSED_COLOUR = "#d62728"
APPLIED_COLOUR = "#006400"
#: wall-clock entries of the filter's report, kept out of the infos unless ``timing_in_infos``.
TIMING_KEYS = ("solve_ms", "filter_ms")


class SafetyFilterWrapper(BaseParallelWrapper):
    """Filter every action through the tightened MPC constraints before the env sees it.

    Args:
        env: a ``navigation_v0`` parallel env (or a wrapper of one).
        config: a :class:`~dnmpc_gym.controllers.safety_filter.SafetyFilterConfig`.
        timing_in_infos: include ``solve_ms``/``filter_ms`` in
            ``infos[agent]["safety_filter"]`` (makes infos non-deterministic).
        flat_infos: instead of the ``"safety_filter"`` dict, put the report's
            numeric entries into the agent's info as flat keys
            ``safety_filter_<key>`` (numbers and fixed-shape arrays only; the
            strings ``solver_status``/``applied_plan`` are left out and
            ``in_problem`` becomes its count ``safety_filter_n_in_problem``):
            what TorchRL's ``PettingZooWrapper`` needs, which turns every info
            value into a tensor. The full report stays in ``filter.last_info``.
        policy: the observation-based policy whose actions are filtered (an SB3
            model, a callable ``fn(observations)``, a
            :class:`~dnmpc_gym.policies.Policy`, or a
            :class:`~dnmpc_gym.controllers.policy_forecast.PolicyForecast`): at
            every step its own plan over the horizon is predicted on the nominal
            model and handed to the filter as ``proposed_plans`` (unless a plan was
            set), so an admissible policy passes through unchanged and the filter's
            tail reference is the policy's plan. ``None``: no plan; the filter
            still looks for a checked continuation of each proposal (toward a stop).
        **overrides: its fields, e.g. ``tightening="dynamics"``,
            ``solver="sqp"``, ``intervention_tol=1e-4``.

    Attributes:
        filter: the :class:`~dnmpc_gym.controllers.SafetyFilter` in use.
    """

    def __init__(
        self, env: Any, config: SafetyFilterConfig | None = None, timing_in_infos: bool = False,
        flat_infos: bool = False, policy: Any = None, **overrides: Any
    ) -> None:
        super().__init__(env)
        self.timing_in_infos = bool(timing_in_infos)
        self.flat_infos = bool(flat_infos)
        #: A policy that plans over the horizon (e.g. the DNMPC) may set
        #: ``{agent: inputs (K, m)}`` here before ``step``; the plans go to
        #: ``SafetyFilter.filter(plans=...)`` (so a feasible plan passes through as planned)
        #: and are cleared by the step.
        self.proposed_plans: dict[str, Any] | None = None
        self._config = config
        self._overrides = dict(overrides)
        self.filter = self._build()
        self.forecast: PolicyForecast | None = None
        if policy is not None:
            self.set_policy(policy)

    def set_policy(self, policy: Any, vecnorm: Any = None) -> None:
        """Forecast ``policy``'s plans from now on (``None``: no forecast; see the ``policy`` argument)."""
        if policy is None or isinstance(policy, PolicyForecast):
            self.forecast = policy
        elif self.forecast is None:
            self.forecast = PolicyForecast(policy, vecnorm=vecnorm)
        else:
            self.forecast.set_policy(policy, vecnorm=vecnorm)

    # -- the filter ------------------------------------------------------------
    def _build(self) -> SafetyFilter:
        base = self.env.unwrapped
        kw = dict(self._overrides)
        config = None
        if self._config is not None:
            config = replace(self._config)  # a copy: the overrides must not change the caller's config
        else:
            kw.setdefault("points_first", int(getattr(base, "substeps", SafetyFilterConfig.points_first)))
            if getattr(base, "disturbance_arg", None) is not None:
                kw.setdefault("disturbance", base.disturbance_arg)
        self._scenario = base.scenario
        return SafetyFilter(base.scenario, config, **kw)

    # -- PettingZoo API ----------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        obs, infos = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        if base.scenario is not self._scenario:
            self.filter = self._build()
        self.filter.reset()
        if getattr(base, "render_mode", None) is not None:
            self._clear_overlays(base)
        for a, info in infos.items():  # the same keys at reset as at every step
            self._put(info, self.filter.blank_report(a))
        return obs, infos

    def step(self, actions: dict[str, Any]):
        base = self.env.unwrapped
        if not base.agents:
            return self.env.step(actions)  # the env raises its own error
        extra = sorted(set(actions) - set(base.agents))
        if extra:
            raise ValueError(f"actions given for agents that are not alive: {extra}; alive: {base.agents}")
        state = base.state()
        plans, self.proposed_plans = self.proposed_plans, None
        if plans is None and self.forecast is not None and set(actions) == set(base.possible_agents):
            plans = self.forecast.plans(self.env, state, base.t, actions, self.filter.K)
        applied = self.filter.filter(state, base.t, actions, plans=plans)
        if getattr(base, "render_mode", None) is not None:
            self._set_overlays(base, state)
        obs, rewards, terminations, truncations, infos = self.env.step(applied)
        for a, info in infos.items():
            rep = self.filter.last_info.get(a)
            if rep is not None:
                self._put(info, rep)
        return obs, rewards, terminations, truncations, infos

    def _report(self, rep: dict[str, Any]) -> dict[str, Any]:
        return rep if self.timing_in_infos else {k: v for k, v in rep.items() if k not in TIMING_KEYS}

    def _put(self, info: dict[str, Any], rep: dict[str, Any]) -> None:
        rep = self._report(rep)
        if not self.flat_infos:
            info["safety_filter"] = rep
            return
        for k, v in rep.items():
            if k == "in_problem":
                info["safety_filter_n_in_problem"] = len(v)
            elif not isinstance(v, str):
                info[f"safety_filter_{k}"] = np.asarray(v, dtype=float) if isinstance(v, (list, tuple)) else v

    # -- reporting ---------------------------------------------------------------
    def episode_stats(self) -> dict[str, Any]:
        """The filter's counts since the last ``reset()`` (see :meth:`SafetyFilter.stats`)."""
        return self.filter.stats()

    # -- rendering ---------------------------------------------------------------
    def _clear_overlays(self, base: Any) -> None:
        ov = dict(getattr(base, "render_overlays", {}) or {})
        for k in ("plans", "arrows", "text"):
            ov.pop(k, None)
        base.render_overlays = ov

    def _set_overlays(self, base: Any, state: np.ndarray) -> None:
        sf = self.filter
        sc = sf.scenario
        h = sc.sampling_time
        arrows = []
        corrected = []
        for a, x in zip(sc.agents, sf.split_state(state), strict=True):
            info = sf.last_info.get(a.name)
            if info is None:
                continue
            dyn = a.dynamics
            n = dyn.position_dim
            start = x[:n]
            vel = [np.asarray(dyn.f_numpy(x, u), float)[:n] * h for u in (info["proposed"], info["applied"])]
            hit = bool(info["intervened"])
            arrows.append((start, vel[0], PROPOSED_COLOUR, "RL" if hit else None))
            arrows.append((start, vel[1], APPLIED_COLOUR, "safe" if hit else None))
            if hit:
                corrected.append(f"{a.name} ({info['correction']:.2f}, level {info['fallback_level']})")
        ov = dict(getattr(base, "render_overlays", {}) or {})
        ov["plans"] = sf.predicted_positions()
        ov["arrows"] = arrows
        ov["text"] = "filter: " + (", ".join(corrected) if corrected else "no correction")
        base.render_overlays = ov
