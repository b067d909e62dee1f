"""The constraint tightening models (the tubes ``c(s)``) and their errors, moved out of
:mod:`~dnmpc_gym.controllers.tightening` unchanged (which still exports every name and describes the
models); the certificate checks stay there.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "Tightening",
    "DynamicsTube",
    "LipschitzTube",
    "ConstantTube",
    "NoTightening",
    "make_tightening",
    "EmptyTightenedSetError",
    "InvalidTighteningError",
    "TubeValidityWarning",
    "speed_integral",
    "max_tube_gain",
]

class EmptyTightenedSetError(ValueError):
    """The tightened constraint set of some agent is empty at some horizon step."""


class InvalidTighteningError(ValueError):
    """A tightening with a negative, non-finite or malformed parameter or value."""


class TubeValidityWarning(UserWarning):
    """A fixed tube smaller than the agent model's tube somewhere in the horizon: the
    robustness argument does not hold for plans faster than the speed the message names."""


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


def speed_integral(t: np.ndarray, gains: np.ndarray, h: float) -> np.ndarray:
    """``G(t) = int_0^t g(tau) tau dtau`` (s^2 times the gain) for the piecewise-constant
    gain ``g = gains[k]`` on ``[k h, (k+1) h)`` and 0 after the last interval (the stop)."""
    t = np.asarray(t, dtype=float)
    gains = np.asarray(gains, dtype=float).reshape(-1)
    k = np.arange(len(gains))
    lo = k * h
    hi = np.minimum(t[..., None], (k + 1) * h)
    part = np.where(hi > lo, 0.5 * (hi * hi - lo * lo), 0.0)
    return part @ gains


def max_tube_gain(dynamics: Any, input_bound: float) -> float:
    """The largest :meth:`~dnmpc_gym.dynamics.Dynamics.tube_gain` over the input ball
    (checked at ``+-u~`` along each input axis and at 0; the shipped gains are norms of
    input components, largest on an axis). ``nan`` if the model provides no gain."""
    m = dynamics.input_dim
    pts = [np.zeros(m)] + [s * input_bound * np.eye(m)[k] for k in range(m) for s in (1.0, -1.0)]
    vals = [dynamics.tube_gain(list(u)) for u in pts]
    if any(v is None for v in vals):
        return float("nan")
    return float(max(float(v) for v in vals))


@dataclass(frozen=True)
class DynamicsTube(Tightening):
    """The tube of the agent's own model: ``c(s) = w s + w int_0^s g(u(tau)) tau dtau`` (m),
    ``g`` the model's :meth:`~dnmpc_gym.dynamics.Dynamics.tube_gain` of the plan's input
    (``|v|`` for the unicycle, 0 for the single integrator).

    Why: with the same input, the non-position components (the heading) drift from the
    nominal by at most ``w t`` (their rates do not depend on the state), the position rate
    then differs by at most ``g(u) w t`` plus the disturbance's own ``w``; integrating gives
    ``c``. ``c`` is 0 at ``s = 0`` and convex on every control interval (``c' = w + w g s``
    grows while ``u`` is held), which the FHOCP's inter-sample rows use.

    Called as a function of ``s`` alone, it is the tube at rest (``g = 0``), the smallest
    one: what the certificate's bands use. :meth:`own` and :meth:`other` give it for a plan.
    ``w=None`` takes each agent's bound.
    """

    w: float | None = None

    def __post_init__(self) -> None:
        if self.w is not None:
            _check_param("dynamics", "w (m/s)", self.w)

    def _w(self, w: float | None) -> float:
        w_ = self.w if self.w is not None else w
        if w_ is None:
            raise ValueError("DynamicsTube needs a disturbance bound w")
        return float(w_)

    def __call__(self, s, w: float | None = None):
        return self._w(w) * np.asarray(s, dtype=float)

    def own(self, s: np.ndarray, gains: np.ndarray, h: float, w: float | None = None) -> np.ndarray:
        """The tube of a plan with per-interval gains ``gains`` (K,) made now, at times ``s`` (s)."""
        w_ = self._w(w)
        s = np.asarray(s, dtype=float)
        return w_ * s + w_ * speed_integral(s, gains, h)

    def other(self, s: np.ndarray, gains: np.ndarray, h: float, age: float, w: float | None = None) -> np.ndarray:
        """How far another agent's true position can be, ``s`` seconds after now (held after
        ``h``), from its plan made ``age`` seconds ago and shifted by its measured offset: the
        heading is off by up to ``w age`` now, so ``w s' + w (G(age + s') - G(age))``, ``s' = min(s, h)``."""
        w_ = self._w(w)
        s1 = np.minimum(np.asarray(s, dtype=float), h)
        return w_ * s1 + w_ * (speed_integral(age + s1, gains, h) - speed_integral(np.asarray(age), gains, h))

    def to_dict(self) -> dict[str, Any]:
        return {"model": "dynamics", "w": self.w}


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
    """From an instance, ``"dynamics"``, ``"none"``, ``"constant:c=0.02"``, ``"lipschitz:L=1"``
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
    table = {"dynamics": DynamicsTube, "lipschitz": LipschitzTube, "constant": ConstantTube, "none": NoTightening}
    if model not in table:
        raise ValueError(f"unknown tightening {model!r}; choose one of {sorted(table)}")
    fields = set(table[model].__dataclass_fields__)
    unknown = sorted(set(spec) - fields)
    if unknown:
        raise InvalidTighteningError(f"tightening {model!r} has no parameter {unknown}; parameters: {sorted(fields)}")
    return table[model](**spec)
