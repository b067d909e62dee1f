"""Constraint tightening models and the certificate checks (paper Lemma 3, Theorem 2).

At prediction time ``s`` (seconds after the sampling time t_k) every state
constraint of agent i is shrunk by ``c(s)``, the radius of a ball that covers
the deviation of the true state from the nominal prediction (Pontryagin
difference, Lemma 3). Keep-out bounds grow by ``c(s)``, keep-in bounds shrink.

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

from dnmpc_gym.constraints import Spec, tighten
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
]


class EmptyTightenedSetError(ValueError):
    """The tightened constraint set of some agent is empty at some horizon step."""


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
            kw[k.strip()] = float(v)
        spec = {"model": name.strip(), **kw}
    spec = dict(spec)
    model = spec.pop("model", None)
    table = {"lipschitz": LipschitzTube, "constant": ConstantTube, "none": NoTightening}
    if model not in table:
        raise ValueError(f"unknown tightening {model!r}; choose one of {sorted(table)}")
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
) -> dict[str, Any]:
    """What holds for a scenario and a controller configuration.

    Returns a JSON-ready dict with, per agent and horizon step k = 1..K:
    the tightening ``c(kh)``, the neighbour band ``[lower, upper]``
    (``lower = r_i + r_j + eps + c``, ``upper = d_i - eps - c``) and whether it
    is empty; the boundary bound ``r_D - r_i - eps - c``; the largest
    tightening that keeps every band non-empty; Theorem 2's condition (3)
    ``w <= (eps_Psi - eps_Omega) / ((L_V / L)(exp(L h) - 1) exp(L (T_p - h)))``
    when its constants are given; and Assumption 2. ``empty_steps`` lists the
    (agent, step) pairs whose tightened set is empty.
    """
    tight = make_tightening(tightening)
    h = float(sampling_time or scenario.sampling_time)
    K = int(round(horizon / h))
    dist = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
    cs = scenario.constraint_set()
    eps = scenario.margin
    bounds0 = cs.bounds(eps)
    agents_out = []
    empty = []
    for i, a in enumerate(scenario.agents):
        w = dist.norm_bound(a.disturbance_bound, a.dynamics.state_dim)
        steps = []
        for k in range(1, K + 1):
            c = float(tight(np.array(k * h), w=w))
            band = []
            for j_name in scenario.neighbour_sets[a.name]:
                j = scenario.agent_names.index(j_name)
                lo = float(tighten(Spec.AGENTS, bounds0[Spec.AGENTS][i, j], c))
                hi = float(tighten(Spec.NEIGHBOURS, bounds0[Spec.NEIGHBOURS][i], c))
                band.append({"neighbour": j_name, "lower": lo, "upper": hi, "empty": bool(lo >= hi)})
            boundary = float(tighten(Spec.BOUNDARY, bounds0[Spec.BOUNDARY][i], c))
            is_empty = any(b["empty"] for b in band) or boundary <= 0
            if is_empty:
                empty.append({"agent": a.name, "step": k, "c": c})
            steps.append({"step": k, "time": k * h, "c": c, "neighbour_band": band,
                          "boundary_bound": boundary, "empty": is_empty})
        # largest c keeping every neighbour band non-empty: lo + c < hi - c
        widths = [float(bounds0[Spec.NEIGHBOURS][i] - bounds0[Spec.AGENTS][i, scenario.agent_names.index(j)])
                  for j in scenario.neighbour_sets[a.name]]
        agents_out.append({"agent": a.name, "w_norm_bound": w, "steps": steps,
                           "largest_feasible_c": 0.5 * min(widths) if widths else None})
    out: dict[str, Any] = {
        "tightening": tight.to_dict(),
        "horizon_s": horizon,
        "sampling_time_s": h,
        "agents": agents_out,
        "empty_steps": empty,
        "feasible": not empty,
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
        f"the largest tightening that keeps its neighbour bands non-empty is "
        f"c = {agent['largest_feasible_c']:.3f} m. Every FHOCP would be infeasible. "
        f"Use a smaller Lipschitz constant (e.g. tightening='lipschitz:L=1'), a constant tube, "
        f"tightening='none', or pass allow_empty_tightened_set=True to run anyway."
    )
