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

* :class:`DynamicsTube` (the default, ``"dynamics"``) - derived from the agent's model
  (:meth:`~dnmpc_gym.dynamics.Dynamics.tube_gain`): the true position under
  ``||w|| <= w`` stays within ``c(s) = w s + w int_0^s g(u(tau)) tau dtau`` of the
  nominal, ``g`` the Lipschitz constant of the position rate in the other state
  components (the unicycle: ``|v|``, since its heading error grows at most as ``w t``;
  the single integrator: 0). The tube depends on the plan's own speed: the FHOCP adds it
  to every row as a CasADi term of its inputs, so a plan that drives fast near a
  constraint pays with a wider tube, and the certificate reports the bands at rest (the
  smallest tube) and at the input bound.
* :class:`LipschitzTube` - the paper's ``c(s) = (w / L)(exp(L s) - 1)``.
  With the paper's ``L = L_f = 10.7354`` and ``w = 0.1`` the neighbour band is
  empty from step 4 on (SPEC 4.2): :func:`certificate` detects it and
  :class:`~dnmpc_gym.controllers.DNMPC` refuses it unless told otherwise.
* :class:`ConstantTube` - ``c(s) = c`` for ``s > 0``.
* :class:`NoTightening` - ``c = 0`` (the nominal problem; only the margin eps).

``make_tightening("lipschitz:L=1")``-style strings are accepted so the choice
is one token in configs and results.

A fixed tube (Lipschitz, constant, none) is checked against the model's
(:func:`tube_validity`): where it is smaller than the model's tube at the input
bound the DNMPC warns (:class:`TubeValidityWarning`) with the numbers and the
largest speed gain for which it would hold (``lipschitz:L=1`` holds for a
unicycle only up to ``|v| = 1`` m/s, against ``u~ = 15``).
"""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.tubes import (  # the models, moved there unchanged
    ConstantTube,
    DynamicsTube,
    EmptyTightenedSetError,
    InvalidTighteningError,
    LipschitzTube,
    NoTightening,
    Tightening,
    TubeValidityWarning,
    make_tightening,
    max_tube_gain,
    speed_integral,
)
from dnmpc_gym.disturbances import make_disturbance
from dnmpc_gym.scenario import Scenario

__all__ = [
    "Tightening",
    "DynamicsTube",
    "LipschitzTube",
    "ConstantTube",
    "NoTightening",
    "make_tightening",
    "certificate",
    "EmptyTightenedSetError",
    "InvalidTighteningError",
    "TubeValidityWarning",
    "tube_validity",
    "tightened_set_feasible",
    "CertificateReport",
    "speed_integral",
    "max_tube_gain",
]


def _certificate_tubes(scenario: Scenario, tight: Tightening, h: float, K: int, dist: Any, steps_s: np.ndarray
                       ) -> tuple[list[float], list[np.ndarray], list[dict[float, np.ndarray]]]:
    """:func:`certificate`'s disturbance bounds and tubes per agent: ``w_i``, ``c_i(kh)`` ``(K,)`` and
    ``c_j(a + min(kh, h))`` per plan age ``a`` in ``(0, h)`` (the dynamics tube: at rest); agents of one model
    and bound share them.

    Raises:
        InvalidTighteningError: the tube is negative or not finite somewhere.
    """
    w_norm = [dist.norm_bound(a.disturbance_bound, a.dynamics.state_dim) for a in scenario.agents]
    own, other = [], []  # c_i(kh); c_j(a + min(kh, h)) for a = 0 and a = h (the dynamics tube: at rest)
    tubes: dict[tuple, tuple[np.ndarray, dict[float, np.ndarray]]] = {}  # agents of one model and bound share them
    for a, w in zip(scenario.agents, w_norm, strict=True):
        key = (_model_key(a.dynamics), float(w))
        if key in tubes:
            own.append(tubes[key][0])
            other.append(tubes[key][1])
            continue
        c = np.asarray(tight(steps_s, w=w), dtype=float)
        if isinstance(tight, DynamicsTube):
            c_other = {age: tight.other(steps_s, np.zeros(K), h, age, w=w) for age in (0.0, h)}
        else:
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
        tubes[key] = (c, c_other)
    return w_norm, own, other


def tightened_set_feasible(
    scenario: Scenario,
    tightening: Tightening | str | None,
    horizon: float,
    sampling_time: float | None = None,
    disturbance: Any = None,
    scheme: str = "round_robin",
) -> bool:
    """:func:`certificate`'s ``feasible`` (no agent's tightened set is empty at any horizon step) without
    its report, from :func:`_tightened_bounds` (the same numbers).

    Raises:
        InvalidTighteningError: the tube is negative or not finite somewhere (as :func:`certificate`).
    """
    boundary, _, lower, upper = _tightened_bounds(scenario, tightening, horizon, sampling_time, disturbance, scheme)
    return not (bool(np.any(boundary <= 0)) or bool(np.any(lower >= upper)))


def _certificate_setup(scenario: Scenario, tightening: Tightening | str | None, horizon: float,
                       sampling_time: float | None, disturbance: Any, scheme: str) -> tuple[Tightening, float, int, Any]:
    """The certificate's tightening, sampling time ``h`` (s), horizon steps ``K`` and disturbance model, the scheme
    checked (shared by :func:`certificate` and :func:`_tightened_bounds`)."""
    tight = make_tightening(tightening)
    if scheme not in ("round_robin", "colouring", "concurrent"):
        raise ValueError(f"scheme must be 'round_robin', 'colouring' or 'concurrent', got {scheme!r}")
    h = float(sampling_time or scenario.sampling_time)
    K = int(round(horizon / h))
    dist = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
    return tight, h, K, dist


def _tightened_bounds(scenario: Scenario, tightening: Tightening | str | None, horizon: float,
                      sampling_time: float | None, disturbance: Any, scheme: str
                      ) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], np.ndarray, np.ndarray]:
    """The bounds :func:`certificate` reports, for every agent, neighbour and step at once: the boundary
    bounds ``(r_D - r_i) - (eps + c_i)`` ``(N, K)``, the neighbour pairs ``(i, j)`` in the report's order
    and their bands' ``lower = (r_i + r_j) + m`` and ``upper = d_i - m`` (``inf`` without a keep-in row)
    ``(E, K)``, ``m = (eps + c_i) + c_j`` (the same floating-point operations as the report's)."""
    tight, h, K, dist = _certificate_setup(scenario, tightening, horizon, sampling_time, disturbance, scheme)
    cs = scenario.constraint_set()
    eps = scenario.margin
    _, own, other = _certificate_tubes(scenario, tight, h, K, dist, h * np.arange(1, K + 1))
    c = np.array([np.asarray(o, dtype=float) for o in own]).reshape(scenario.n_agents, K)  # (N, K)
    boundary = (cs.workspace_radius - cs.radii)[:, None] - (eps + c)  # cs.agent_bounds(i, eps + c)[1]
    index = {name: k for k, name in enumerate(scenario.agent_names)}
    pairs = [(i, index[j]) for i, a in enumerate(scenario.agents) for j in scenario.neighbour_sets[a.name]]
    ii, jj = np.array(pairs, dtype=np.intp).reshape(-1, 2).T
    at_once = (jj < ii) if scheme == "round_robin" else np.zeros(len(ii), dtype=bool)  # plan age 0, else h
    c0 = np.array([np.asarray(o[0.0], dtype=float) for o in other]).reshape(scenario.n_agents, K)  # (N, K)
    ch = np.array([np.asarray(o[h], dtype=float) for o in other]).reshape(scenario.n_agents, K)
    m = (eps + c[ii]) + np.where(at_once[:, None], c0[jj], ch[jj])  # (E, K): eps + c_all + c_j
    b = cs.bounds(0.0)
    lower = b[Spec.AGENTS][ii, jj][:, None] + m  # cs.pair_bounds(i, j, m)
    upper = np.where(cs.neighbour_mask[ii, jj][:, None], b[Spec.NEIGHBOURS][ii][:, None] - m, np.inf)
    return boundary, (ii, jj), lower, upper


class CertificateReport:
    """A controller's tightening certificate, made when first read (a part of the coordinator,
    :class:`~dnmpc_gym.controllers.dnmpc._Coordinator`).

    :meth:`_check_certificate` checks at construction what the build needs: the tightened set's
    feasibility (:func:`tightened_set_feasible`, the numbers of :func:`certificate`) and the tube's
    validity (:func:`tube_validity`, the certificate's ``tube_validity``). The report itself
    (:attr:`certificate`: a dict per agent, step and neighbour, thousands at N = 200) is
    :func:`certificate`'s dict, made on first read and kept."""

    def _check_certificate(self, scenario: Scenario, tightening: Tightening, horizon: float, h: float,
                           disturbance: Any, scheme: str, allow_empty: bool) -> list[dict[str, Any]]:
        """Keep the certificate's arguments, refuse an empty tightened set (unless ``allow_empty``) and
        return the tube validity (the certificate's ``tube_validity``).

        Raises:
            EmptyTightenedSetError: the tightened set is empty at some step (:func:`describe_empty`).
            InvalidTighteningError: the tube is negative or not finite somewhere.
        """
        self._certificate_args = (scenario, tightening, horizon, h, disturbance, scheme)
        self._certificate: dict[str, Any] | None = None
        if not tightened_set_feasible(scenario, tightening, horizon, h, disturbance, scheme=scheme) and not allow_empty:
            raise EmptyTightenedSetError(describe_empty(self.certificate))
        if self._certificate is not None:
            return self._certificate["tube_validity"]
        return tube_validity(scenario, tightening, horizon, h, disturbance)

    @property
    def certificate(self) -> dict[str, Any]:
        """:func:`certificate` of the controller's scenario, tightening, horizon, sampling time, disturbance
        and scheme (made on first read, then kept)."""
        cert = self.__dict__.get("_certificate")
        if cert is None:
            scenario, tightening, horizon, h, disturbance, scheme = self._certificate_args
            cert = self._certificate = certificate(scenario, tightening, horizon, h, disturbance, scheme=scheme)
        return cert

    @certificate.setter
    def certificate(self, value: dict[str, Any]) -> None:
        self._certificate = value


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
    tight, h, K, dist = _certificate_setup(scenario, tightening, horizon, sampling_time, disturbance, scheme)
    cs = scenario.constraint_set()
    eps = scenario.margin
    names = scenario.agent_names
    index = {name: k for k, name in enumerate(names)}
    steps_s = h * np.arange(1, K + 1)
    w_norm, own, other = _certificate_tubes(scenario, tight, h, K, dist, steps_s)
    # the dynamics tube of a plan at the input bound's gain over the whole horizon (reported only)
    fast = None
    if isinstance(tight, DynamicsTube):
        fast_of: dict[tuple, np.ndarray] = {}
        for a, w in zip(scenario.agents, w_norm, strict=True):
            key = (_model_key(a.dynamics), float(a.input_bound), float(w))
            if key not in fast_of:
                fast_of[key] = tight.own(steps_s, np.full(K, max_tube_gain(a.dynamics, a.input_bound)), h, w=w)
        fast = [fast_of[(_model_key(a.dynamics), float(a.input_bound), float(w))]
                for a, w in zip(scenario.agents, w_norm, strict=True)]
    goals = cs.distances(scenario.goal_positions())["pairs"]
    agents_out = []
    empty = []
    goal_outside = []
    for i, a in enumerate(scenario.agents):
        neighbours = [index[j_name] for j_name in scenario.neighbour_sets[a.name]]
        ages = {j: 0.0 if (scheme == "round_robin" and j < i) else h for j in neighbours}
        # per neighbour, the K steps at once: the same sums (eps + c) + c_j and bounds as one
        # pair_bounds call per step (elementwise, the same floating-point operations)
        c_all = np.asarray(own[i], dtype=float)
        rows = []
        for j in neighbours:
            c_j = np.asarray(other[j][ages[j]], dtype=float)
            lo, hi = cs.pair_bounds(i, j, eps + c_all + c_j)
            rows.append((names[j], c_j.tolist(), np.asarray(lo, float).tolist(), np.asarray(hi, float).tolist()))
        steps = []
        for k in range(K):
            c = float(own[i][k])
            band = [{"neighbour": name, "c_other": cj[k], "lower": lo[k], "upper": hi[k], "empty": lo[k] >= hi[k]}
                    for name, cj, lo, hi in rows]
            boundary = cs.agent_bounds(i, eps + c)[1]
            is_empty = any(b["empty"] for b in band) or boundary <= 0
            if is_empty:
                empty.append({"agent": a.name, "step": k + 1, "c": c})
            steps.append({"step": k + 1, "time": (k + 1) * h, "c": c, "neighbour_band": band,
                          "boundary_bound": boundary, "empty": is_empty})
            if fast is not None:
                steps[-1]["c_at_input_bound"] = float(fast[i][k])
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
        "tube_validity": tube_validity(scenario, tight, horizon, h, dist),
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
    pair = np.where(np.eye(scenario.n_agents, dtype=bool), -np.inf, b[Spec.AGENTS])
    need_of = np.maximum(pair.max(axis=1), b[Spec.OBSTACLES].max(axis=1, initial=-np.inf))
    for i, a in enumerate(scenario.agents):
        need = float(need_of[i])
        d = float(b[Spec.NEIGHBOURS][i])
        a2.append({"agent": a.name, "d": d, "required_more_than": need, "holds": bool(d > need)})
    out["assumption2"] = a2
    return out


def _check_times(horizon: float, h: float, points_first: int = 10, points_later: int = 2) -> np.ndarray:
    K = int(round(horizon / h))
    return np.concatenate([h / points_first * np.arange(1, points_first + 1)]
                          + [k * h + h / points_later * np.arange(1, points_later + 1) for k in range(1, K)])


def tube_validity(
    scenario: Scenario,
    tightening: Tightening | str | None,
    horizon: float,
    sampling_time: float | None = None,
    disturbance: Any = None,
    point_times: np.ndarray | None = None,
) -> list[dict[str, Any]]:
    """Whether a tube covers every disturbance in the ball for each agent's model.

    Per agent: the model's largest tube gain ``g_max`` over the input ball
    (:func:`max_tube_gain`, the unicycle's ``u~``) and, for a fixed tube, the largest gain
    ``g`` for which it is at least the model's tube at every constraint point (own:
    ``c(s) >= w s + w g s^2 / 2``; the other agent's plan of age a = 0 or h: ``c(a + s') >=
    w s' + w g ((a + s')^2 - a^2) / 2``, ``s' = min(s, h)``), the first point where it falls
    short at ``g_max`` and ``valid = g >= g_max``. :class:`DynamicsTube` is valid by
    construction (``InvalidTighteningError`` if the model provides no ``tube_gain``). A
    model without a gain and a fixed tube: ``valid`` is ``None`` (not derived).
    """
    tight = make_tightening(tightening)
    h = float(sampling_time or scenario.sampling_time)
    dist = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
    s = _check_times(horizon, h) if point_times is None else np.asarray(point_times, dtype=float)
    out = []
    rows: dict[tuple, dict[str, Any]] = {}  # agents of one model, input bound and w share the numbers
    for a in scenario.agents:
        w = float(dist.norm_bound(a.disturbance_bound, a.dynamics.state_dim))
        key = (_model_key(a.dynamics), float(a.input_bound), w)
        if key in rows:
            out.append({**rows[key], "agent": a.name})
            continue
        g_max = max_tube_gain(a.dynamics, a.input_bound)
        row: dict[str, Any] = {"agent": a.name, "model": a.dynamics.name, "w": w, "gain_at_input_bound": g_max}
        if isinstance(tight, DynamicsTube):
            if not np.isfinite(g_max):
                raise InvalidTighteningError(
                    f"tightening 'dynamics' needs the model's tube gain, but {a.name}'s {a.dynamics!r} provides "
                    f"none (Dynamics.tube_gain); derive a tube for it and pass it as tightening=..."
                )
            out.append({**row, "valid": True, "largest_valid_gain": float("inf"), "shortfall": None})
            rows[key] = out[-1]
            continue
        if w == 0.0:
            out.append({**row, "valid": True, "largest_valid_gain": float("inf"), "shortfall": None})
            rows[key] = out[-1]
            continue
        s1 = np.minimum(s, h)
        cases = [("own", s, np.asarray(tight(s, w=w), float), w * s, 0.5 * w * s * s)]
        for age in (0.0, h):
            cases.append((f"other, plan age {age:g} s", s1, np.asarray(tight(age + s1, w=w), float), w * s1,
                          0.5 * w * ((age + s1) ** 2 - age**2)))
        g_ok = float("inf")
        short = None
        for what, times, c, base, per_gain in cases:
            with np.errstate(divide="ignore", invalid="ignore"):
                g = np.where(per_gain > 0, (c - base) / per_gain, np.where(c >= base, np.inf, -np.inf))
            g_ok = min(g_ok, float(np.min(g)))
            need = base + (g_max if np.isfinite(g_max) else 0.0) * per_gain
            bad = np.flatnonzero(c < need - 1e-12)
            if bad.size and short is None:
                k = int(bad[0])
                short = {"case": what, "s": float(times[k]), "c": float(c[k]), "required": float(need[k])}
        valid = None if not np.isfinite(g_max) else bool(g_ok >= g_max)
        out.append({**row, "valid": valid, "largest_valid_gain": g_ok, "shortfall": short})
        rows[key] = out[-1]
    return out


def _model_key(dynamics: Any) -> str:
    """A key equal for equal dynamics models (their parameters)."""
    return repr(sorted(dynamics.to_dict().items()))


def warn_invalid_tube(validity: list[dict[str, Any]], tightening: Tightening) -> None:
    """A :class:`TubeValidityWarning` naming the agents, the numbers and the largest valid speed gain."""
    bad = [v for v in validity if v["valid"] is False]
    if not bad:
        return
    v = bad[0]
    sh = v["shortfall"]
    speed = ("at no speed (it is smaller than w s even at rest)" if v["largest_valid_gain"] < 0
             else f"only for a tube gain up to {v['largest_valid_gain']:.3g} (the {v['model']}'s |v| in m/s)")
    warnings.warn(
        f"tightening {tightening.to_dict()} does not cover the disturbance ||w|| <= {v['w']:.4g} for "
        f"{v['agent']}'s {v['model']} ({len(bad)} agent(s) in all): at s = {sh['s']:.3f} s ({sh['case']}) it "
        f"gives c = {sh['c']:.4f} m, less than the model's {sh['required']:.4f} m at the input bound (gain "
        f"{v['gain_at_input_bound']:.3g}); it holds {speed}. The robustness argument does not hold; "
        f"tightening='dynamics' (the default) is the model's own tube.",
        TubeValidityWarning, stacklevel=3,
    )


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
