"""Constraint tightening models and the certificate checks (paper Lemma 3, Theorem 2).

At prediction time ``s`` (seconds after the sampling time t_k) every state
constraint of agent i is shrunk by ``c(s)``, the radius of a ball that covers
the deviation of the true state from the nominal prediction (Pontryagin
difference, Lemma 3). Keep-out bounds grow by ``c(s)``, keep-in bounds shrink
(:func:`~dnmpc_gym.constraints.tighten`). A row between two agents is
tightened by both agents' tubes, ``c_i(s) + c_j(a_j + min(s, h))`` with
``a_j`` the age of j's published plan (see ``_Coordinator._slot_data``), and
:func:`certificate` checks the bands with that sum.

Tubes are refused with :class:`InvalidTighteningError` when a parameter or a
value is negative or not finite (``"constant:c=-0.6"``, ``"constant:c=nan"``).

Models:

* :class:`LipschitzTube` - the paper's ``c(s) = (w / L)(exp(L s) - 1)``.
  With the paper's ``L = L_f = 10.7354`` and ``w = 0.1`` the neighbour band is
  empty from step 4 on (SPEC 4.2): :func:`certificate` detects it and
  :class:`~dnmpc_gym.controllers.DNMPC` refuses it unless told otherwise.
* :class:`ConstantTube` - ``c(s) = c`` for ``s > 0``.
* :class:`NoTightening` - ``c = 0`` (the nominal problem; only the margin eps).

``make_tightening("lipschitz:L=1")``-style strings are accepted so the choice
is one token in configs and results.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec
from dnmpc_gym.disturbances import make_disturbance
from dnmpc_gym.scenario import Scenario

__all__ = [
    "Tightening",
    "LipschitzTube",
    "ConstantTube",
    "NoTightening",
    "make_tightening",
    "certificate",
    "EmptyTightenedSetError",
    "InvalidTighteningError",
]


class EmptyTightenedSetError(ValueError):
    """The tightened constraint set of some agent is empty at some horizon step."""


class InvalidTighteningError(ValueError):
    """A tightening with a negative, non-finite or malformed parameter or value."""


def _check_param(model: str, field: str, value: Any, positive: bool = False) -> None:
    ok = isinstance(value, (int, float, np.floating, np.integer)) and np.isfinite(value)
    ok = ok and (value > 0 if positive else value >= 0)
    if not ok:
        need = "finite and > 0" if positive else "finite and >= 0"
        raise InvalidTighteningError(f"tightening {model!r}: {field} must be {need}, got {value!r}")


class Tightening:
    """Base class: ``c(s)`` in metres for prediction times ``s`` (seconds)."""

    def __call__(self, s: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass(frozen=True)
class LipschitzTube(Tightening):
    """``c(s) = (w / L)(exp(L s) - 1)``; ``w`` is the disturbance norm bound (m/s),
    ``L`` a Lipschitz constant (1/s). ``w=None`` takes each agent's bound."""

    L: float = 1.0
    w: float | None = None

    def __post_init__(self) -> None:
        _check_param("lipschitz", "L (1/s)", self.L, positive=True)
        if self.w is not None:
            _check_param("lipschitz", "w (m/s)", self.w)

    def __call__(self, s, w: float | None = None):
        w_ = self.w if self.w is not None else w
        if w_ is None:
            raise ValueError("LipschitzTube needs a disturbance bound w")
        s = np.asarray(s, dtype=float)
        return (w_ / self.L) * np.expm1(self.L * s)

    def to_dict(self) -> dict[str, Any]:
        return {"model": "lipschitz", "L": self.L, "w": self.w}


@dataclass(frozen=True)
class ConstantTube(Tightening):
    """``c(s) = c`` metres at every prediction time."""

    c: float = 0.02

    def __post_init__(self) -> None:
        _check_param("constant", "c (m)", self.c)

    def __call__(self, s, w: float | None = None):
        return np.full(np.shape(s), float(self.c))

    def to_dict(self) -> dict[str, Any]:
        return {"model": "constant", "c": self.c}


@dataclass(frozen=True)
class NoTightening(Tightening):
    """No tightening: only the margin eps."""

    def __call__(self, s, w: float | None = None):
        return np.zeros(np.shape(s))

    def to_dict(self) -> dict[str, Any]:
        return {"model": "none"}


def make_tightening(spec: Tightening | str | dict | None) -> Tightening:
    """From an instance, ``"none"``, ``"constant:c=0.02"``, ``"lipschitz:L=1"``
    (``,w=...`` optional) or a ``to_dict()`` mapping."""
    if spec is None:
        return NoTightening()
    if isinstance(spec, Tightening):
        return spec
    if isinstance(spec, str):
        name, _, rest = spec.partition(":")
        kw = {}
        for part in filter(None, rest.split(",")):
            k, _, v = part.partition("=")
            try:
                kw[k.strip()] = float(v)
            except ValueError:
                raise InvalidTighteningError(
                    f"tightening {spec!r}: {k.strip()!r} needs a number, got {v.strip()!r}"
                ) from None
        spec = {"model": name.strip(), **kw}
    spec = dict(spec)
    model = spec.pop("model", None)
    table = {"lipschitz": LipschitzTube, "constant": ConstantTube, "none": NoTightening}
    if model not in table:
        raise ValueError(f"unknown tightening {model!r}; choose one of {sorted(table)}")
    fields = set(table[model].__dataclass_fields__)
    unknown = sorted(set(spec) - fields)
    if unknown:
        raise InvalidTighteningError(f"tightening {model!r} has no parameter {unknown}; parameters: {sorted(fields)}")
    return table[model](**spec)


def certificate(
    scenario: Scenario,
    tightening: Tightening | str | None,
    horizon: float,
    sampling_time: float | None = None,
    disturbance: Any = None,
    L_V: float | None = None,
    eps_Psi: float | None = None,
    eps_Omega: float | None = None,
    scheme: str = "round_robin",
) -> dict[str, Any]:
    """What holds for a scenario and a controller configuration.

    Returns a JSON-ready dict with, per agent and horizon step k = 1..K: the
    agent's own tube ``c = c_i(kh)``; per neighbour j the tube of j's plan
    ``c_other = c_j(a_ij + min(kh, h))`` (``a_ij`` the age of j's plan when i
    solves: 0 for agents earlier in the round robin, h for later ones and in the
    concurrent scheme; h for every agent in the colouring scheme, whose order changes
    every period, so the certificate holds for any order; see ``_Coordinator._slot_data``) and the neighbour band
    ``[lower, upper]`` of the pair's rows, ``lower = r_i + r_j + m``, ``upper =
    d_i - m`` with ``m = eps + c + c_other``, and whether it is empty; the boundary
    bound ``r_D - r_i - eps - c``; the largest combined tube ``c_i + c_j`` that keeps
    every band non-empty; whether the goal configuration lies in the tightened
    set at step K (else the agents cannot rest at their goals); Theorem 2's
    condition (3) ``w <= (eps_Psi - eps_Omega) / ((L_V / L)(exp(L h) - 1) exp(L (T_p - h)))``
    when its constants are given; and Assumption 2. ``empty_steps`` lists the
    (agent, step) pairs whose tightened set is empty. All bounds come from the
    scenario's :class:`~dnmpc_gym.constraints.ConstraintSet`.

    Raises:
        InvalidTighteningError: the tube is negative or not finite somewhere.
    """
    tight = make_tightening(tightening)
    if scheme not in ("round_robin", "colouring", "concurrent"):
        raise ValueError(f"scheme must be 'round_robin', 'colouring' or 'concurrent', got {scheme!r}")
    h = float(sampling_time or scenario.sampling_time)
    K = int(round(horizon / h))
    dist = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
    cs = scenario.constraint_set()
    eps = scenario.margin
    names = scenario.agent_names
    index = {name: k for k, name in enumerate(names)}
    steps_s = h * np.arange(1, K + 1)
    w_norm = [dist.norm_bound(a.disturbance_bound, a.dynamics.state_dim) for a in scenario.agents]
    own, other = [], []  # c_i(kh); c_j(a + min(kh, h)) for a = 0 and a = h
    for a, w in zip(scenario.agents, w_norm, strict=True):
        c = np.asarray(tight(steps_s, w=w), dtype=float)
        c_other = {age: np.asarray(tight(age + np.minimum(steps_s, h), w=w), dtype=float) for age in (0.0, h)}
        for what, values in (("c", c), ("c_other", np.concatenate(list(c_other.values())))):
            bad = ~np.isfinite(values) | (values < 0)
            if bad.any():
                raise InvalidTighteningError(
                    f"tightening {tight.to_dict()} gives {a.name} a tube {what} = {values[bad][0]!r} m "
                    f"(must be finite and >= 0)"
                )
        own.append(c)
        other.append(c_other)
    goals = cs.distances(scenario.goal_positions())["pairs"]
    agents_out = []
    empty = []
    goal_outside = []
    for i, a in enumerate(scenario.agents):
        neighbours = [index[j_name] for j_name in scenario.neighbour_sets[a.name]]
        ages = {j: 0.0 if (scheme == "round_robin" and j < i) else h for j in neighbours}
        steps = []
        for k in range(K):
            c = float(own[i][k])
            band = []
            for j in neighbours:
                c_j = float(other[j][ages[j]][k])
                lo, hi = (float(v) for v in cs.pair_bounds(i, j, eps + c + c_j))
                band.append({"neighbour": names[j], "c_other": c_j, "lower": lo, "upper": hi,
                             "empty": bool(lo >= hi)})
            boundary = float(cs.bounds(eps + c)[Spec.BOUNDARY][i])
            is_empty = any(b["empty"] for b in band) or boundary <= 0
            if is_empty:
                empty.append({"agent": a.name, "step": k + 1, "c": c})
            steps.append({"step": k + 1, "time": (k + 1) * h, "c": c, "neighbour_band": band,
                          "boundary_bound": boundary, "empty": is_empty})
        # largest combined tube c_i + c_j keeping every neighbour band non-empty: lo + m < hi - m
        widths = [cs.band_width(i, j) - 2 * eps for j in neighbours]
        goal_rows = []
        for j, b in zip(neighbours, steps[-1]["neighbour_band"], strict=True):
            inside = bool(b["lower"] < goals[i, j] < b["upper"])
            goal_rows.append({"neighbour": names[j], "goal_distance": float(goals[i, j]), "inside": inside})
            if not inside:
                goal_outside.append({"agent": a.name, "neighbour": names[j]})
        agents_out.append({"agent": a.name, "w_norm_bound": w_norm[i], "steps": steps,
                           "largest_feasible_pair_c": 0.5 * min(widths) if widths else None,
                           "goal_rows_at_K": goal_rows})
    out: dict[str, Any] = {
        "tightening": tight.to_dict(),
        "horizon_s": horizon,
        "sampling_time_s": h,
        "scheme": scheme,
        "agents": agents_out,
        "empty_steps": empty,
        "feasible": not empty,
        "goal_outside_tightened_set": goal_outside,
    }
    if isinstance(tight, LipschitzTube) and None not in (L_V, eps_Psi, eps_Omega):
        L = tight.L
        w_max = (eps_Psi - eps_Omega) / ((L_V / L) * np.expm1(L * h) * np.exp(L * (horizon - h)))
        out["theorem2_condition3"] = {
            "w_max": float(w_max),
            "per_agent": [
                {"agent": a["agent"], "w": a["w_norm_bound"], "holds": bool(a["w_norm_bound"] <= w_max)}
                for a in agents_out
            ],
        }
    a2 = []
    b = cs.bounds(0.0)
    others = ~np.eye(scenario.n_agents, dtype=bool)
    for i, a in enumerate(scenario.agents):
        need = float(np.max(np.concatenate([b[Spec.AGENTS][i, others[i]], b[Spec.OBSTACLES][i]])))
        d = float(b[Spec.NEIGHBOURS][i])
        a2.append({"agent": a.name, "d": d, "required_more_than": need, "holds": bool(d > need)})
    out["assumption2"] = a2
    return out


def describe_empty(cert: dict[str, Any]) -> str:
    """A one-paragraph message naming the first empty step and its numbers."""
    first = cert["empty_steps"][0]
    agent = next(a for a in cert["agents"] if a["agent"] == first["agent"])
    step = agent["steps"][first["step"] - 1]
    bad = [b for b in step["neighbour_band"] if b["empty"]]
    t = cert["tightening"]
    detail = (
        f"the band for neighbour {bad[0]['neighbour']} is [{bad[0]['lower']:.3f}, {bad[0]['upper']:.3f}] m"
        if bad
        else f"the boundary bound is {step['boundary_bound']:.3f} m"
    )
    return (
        f"tightened constraint set is empty: {first['agent']} at horizon step {first['step']} "
        f"(s = {step['time']:.2f} s) has c = {step['c']:.3f} m with tightening {t}, so {detail}; "
        f"the largest combined tube c_i + c_j of a neighbour pair that keeps its bands non-empty is "
        f"{agent['largest_feasible_pair_c']:.3f} m. Every FHOCP would be infeasible. "
        f"Use a smaller Lipschitz constant (e.g. tightening='lipschitz:L=1'), a constant tube, "
        f"tightening='none', or pass allow_empty_tightened_set=True to run anyway."
    )
