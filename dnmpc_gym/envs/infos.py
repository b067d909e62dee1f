"""Infos of ``navigation_v0``: the same keys at ``reset`` and ``step``, fixed shapes, numbers and arrays only.

Per agent (parallel env) or per copy and agent (vector env, arrays with
leading ``(B, N)``):

=====================  ==========  ===================================================
key                    type        content
=====================  ==========  ===================================================
``time``               float       seconds since the episode start
``position_error``     float       ``||p_i - p_i,des||`` (m)
``heading_error``      float       largest absolute angle error (rad; 0 without angles)
``arrived``            bool        within ``goal_tolerance`` of the goal
``success``            bool        every agent arrived
``clearance``          (4,) float  smallest clearance over the continuous period per
                                   spec (between the sub-steps too, to 1e-6 m, never
                                   above the true minimum by more), in
                                   ``SAFETY_SPECS`` order (agents, neighbours,
                                   obstacles, boundary), metres; ``inf`` where a
                                   spec has nothing to check
``violated``           (4,) bool   the spec was violated during the step
``violation_time``     (4,) float  time of the first violation (s, to 1e-9 s), ``inf``
                                   where none (not nan: nan != nan breaks equality
                                   checks such as PettingZoo's seed test); for a model
                                   without closed-form sub-step motion (sub-step
                                   checks only) the end of the first violating sub-step
``cost``               float       1.0 if any spec was violated during the step (as in
                                   safety-gymnasium), else 0.0
``mpc_cost``           float       the MPC running cost of the period ``F_i h`` (so the
                                   reward need not be inverted)
``action_projected``   bool        the action was outside the input ball
``applied_action``     (m,) float  the input actually applied
``numerical_error``    bool        a state became non-finite (the episode ends)
=====================  ==========  ===================================================

The detailed list of the step's violations (spec, other party, clearance,
time) is ``env.last_violations`` (``{agent: [{"spec", "other", "clearance",
"time"}, ...]}``), and ``env.episode_violations`` counts the violating
agent-steps per spec over the episode.
"""

from __future__ import annotations

import operator
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.envs._params import StepGeometry

__all__ = ["INFO_KEYS", "CopyView", "agent_infos", "infos_builder", "keyed_dicts", "row_getter", "violation_list", "violated_specs"]

INFO_KEYS = ("time", "position_error", "heading_error", "arrived", "success", "clearance", "violated",
             "violation_time", "cost", "mpc_cost", "action_projected", "applied_action", "numerical_error")

_SPEC_VALUES = tuple(s.value for s in SAFETY_SPECS)


def row_getter(n: int) -> Callable[[Any], tuple]:
    """``rows(a) -> (a[0], ..., a[n - 1])`` in one C call (:func:`operator.itemgetter`; a tuple for ``n = 1`` too)."""
    if n == 1:
        return lambda a: (a[0],)
    return operator.itemgetter(*range(n))


def keyed_dicts(names: tuple[str, ...]) -> tuple[Callable[[Sequence], dict], Callable[[Any], dict]]:
    """``(by_agent, same)``: ``by_agent(v) -> {names[0]: v[0], ...}`` and ``same(x) -> {names[0]: x, ...}``.

    Compiled from a dict display, as :func:`collections.namedtuple` compiles its class: about
    three times faster than ``dict(zip(names, v))`` for a few agents (the parallel env builds
    several such dicts per step). The source holds only placeholders ``_k0, _k1, ...``; the
    names themselves are bound in the function's namespace, never written into the source.
    """
    keys = {f"_k{i}": a for i, a in enumerate(names)}
    by_agent = ", ".join(f"_k{i}: v[{i}]" for i in range(len(names)))
    same = ", ".join(f"_k{i}: x" for i in range(len(names)))
    source = f"def by_agent(v):\n    return {{{by_agent}}}\ndef same(x):\n    return {{{same}}}\n"
    exec(compile(source, "<keyed_dicts>", "exec"), keys)  # placeholders only (see above)
    return keys["by_agent"], keys["same"]


def agent_infos(names: tuple[str, ...], geo: StepGeometry, b: int, t: float, arrived: list[bool],
                projected: list[bool], applied: Sequence[np.ndarray], numerical_error: bool) -> dict[str, dict[str, Any]]:
    """The infos of copy ``b`` per agent (``arrived``, ``projected``, ``applied``: per agent), from the
    geometry's info blocks (:class:`~dnmpc_gym.envs._params.StepGeometry`); see :class:`CopyView`.

    Every array handed out is a row of an array made for this call, so a stored info
    never changes later."""
    return CopyView(names, geo, b).infos(t, arrived, projected, applied, numerical_error)


class CopyView:
    """Views of copy ``b`` of an engine's step geometry (the same memory, no copies), and the infos built
    from them. Made once per engine (the parallel env's view); rebuild it for a new or unpickled engine.
    """

    __slots__ = ("names", "rows", "by_agent", "same", "_N", "_rows2", "per_agent", "spec", "violated", "build")

    def __init__(self, names: tuple[str, ...], geo: StepGeometry, b: int = 0) -> None:
        N = len(names)
        self.names, self._N = tuple(names), N
        #: ``rows(a) -> (a[0], ..., a[N - 1])``
        self.rows = row_getter(N)
        #: ``by_agent(v) -> {names[i]: v[i]}``, ``same(x) -> {names[i]: x}`` (:func:`keyed_dicts`)
        self.by_agent, self.same = keyed_dicts(self.names)
        self._rows2 = row_getter(2 * N)
        self.per_agent = geo.per_agent[:, b]  # (4, N): position_error, heading_error, cost, mpc_cost
        self.spec = geo.spec_rows[b].reshape(2 * N, 4)  # clearances (rows 0..N-1), violation times (N..2N-1)
        self.violated = geo.spec_violated[b]
        #: :func:`infos_builder` of the names
        self.build = infos_builder(self.names)

    def infos(self, t: float, arrived: list[bool], projected: list[bool], applied: Sequence[np.ndarray],
              numerical_error: bool) -> dict[str, dict[str, Any]]:
        """The infos per agent (the keys of :data:`INFO_KEYS`; arrays: rows of arrays made for this call)."""
        return self.build(t, False not in arrived, numerical_error, self.per_agent.tolist(), arrived,
                          self.spec.copy(), self.violated.copy(), projected, applied)


def infos_builder(names: tuple[str, ...]) -> Callable[..., dict[str, dict[str, Any]]]:
    """``build(t, success, numerical_error, per_agent, arrived, spec, violated, projected, applied)``: the
    infos per agent in one dict display per agent (keys in :data:`INFO_KEYS` order).

    ``per_agent``: the rows ``position_error, heading_error, cost, mpc_cost`` (lists of N); ``spec``:
    ``(2 N, 4)`` clearances (rows ``0 .. N - 1``) and violation times (rows ``N .. 2 N - 1``);
    ``violated`` ``(N, 4)``; ``arrived``, ``projected``, ``applied``: per agent. The arrays handed out are
    rows of ``spec`` and ``violated`` (give fresh arrays). Compiled from a display as
    :func:`keyed_dicts`: the source holds only placeholders for the agents' names.
    """
    N = len(names)
    keys = {f"_k{i}": a for i, a in enumerate(names)}
    per = []
    for i in range(N):
        vals = {"time": "t", "position_error": f"pe[{i}]", "heading_error": f"he[{i}]", "arrived": f"arrived[{i}]",
                "success": "success", "clearance": f"spec[{i}]", "violated": f"bad[{i}]",
                "violation_time": f"spec[{N + i}]", "cost": f"cost[{i}]", "mpc_cost": f"mc[{i}]",
                "action_projected": f"projected[{i}]", "applied_action": f"applied[{i}]",
                "numerical_error": "numerical_error"}
        assert tuple(vals) == INFO_KEYS
        per.append(f"_k{i}: {{" + ", ".join(f"{k!r}: {v}" for k, v in vals.items()) + "}")
    source = ("def build(t, success, numerical_error, per_agent, arrived, spec, bad, projected, applied):\n"
              "    pe, he, cost, mc = per_agent\n"
              f"    return {{{', '.join(per)}}}\n")
    exec(compile(source, "<infos_builder>", "exec"), keys)  # placeholders only (see above)
    return keys["build"]


def violation_list(names: tuple[str, ...], clearance: np.ndarray, other: np.ndarray, time: np.ndarray,
                   other_names: list[list[str | None]]) -> dict[str, list[dict[str, Any]]]:
    """``{agent: [{"spec", "other", "clearance", "time"}, ...]}`` from one copy's ``(4, N)`` clearances,
    other parties and violation times (SAFETY_SPECS order; only agents with a violation appear)."""
    cl = clearance.tolist()
    ot = other.tolist()
    tm = time.tolist()
    out: dict[str, list[dict[str, Any]]] = {}
    for i, a in enumerate(names):
        for k in range(4):
            c = cl[k][i]
            if c <= 0.0:
                out.setdefault(a, []).append(
                    {"spec": _SPEC_VALUES[k], "other": other_names[k][ot[k][i]], "clearance": c, "time": tm[k][i]}
                )
    return out


def violated_specs(info: dict[str, Any]) -> list[str]:
    """The names of the specs an agent's info reports as violated during the step (SAFETY_SPECS order)."""
    flags = info.get("violated")
    if flags is None:
        return []
    return [_SPEC_VALUES[k] for k in np.flatnonzero(np.asarray(flags))]
