"""Bounded disturbance models ``w_i(x_i, t)`` (paper Sec. III, ``||w_i|| <= w~_i``).

Every model is sampled by the simulator once per integration sub-step and held
over that sub-step (zero-order hold at the sub-step resolution, 10 ms with the
defaults).  ``sample`` returns an array of shape ``(N, state_dim)``.

``norm_bound(w_tilde, state_dim)`` is the bound on ``||w_i||`` the model
actually guarantees; the tightening uses it.  For the paper's sinusoid
``w = w~ sin(2t) [1, ..., 1]`` this is ``sqrt(n) w~`` (0.173 for the paper's
unicycle with w~ = 0.1), *not* w~: the paper's own disturbance exceeds the
bound it assumes.  We simulate the paper's disturbance as written and tighten
with the bound it really has (see REPRODUCTION.md).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

__all__ = [
    "Disturbance",
    "PaperSinusoid",
    "UniformBall",
    "ZeroDisturbance",
    "CallableDisturbance",
    "make_disturbance",
]


class Disturbance:
    """Base class. Subclasses implement :meth:`sample`."""

    name = "base"

    #: ``True`` when the model depends on the state: the simulator then samples
    #: it at every sub-step from the current state with :meth:`sample`. The
    #: built-in state-independent models set it to ``False`` so that a whole
    #: control period is drawn at once with :meth:`sample_period`.
    state_dependent: bool = True

    def norm_bound(self, w_tilde: float, state_dim: int) -> float:
        """Largest ``||w_i||`` this model produces for an agent with bound ``w_tilde``."""
        return float(w_tilde)

    def sample(
        self,
        rng: np.random.Generator,
        t: float,
        x: np.ndarray,
        w_tilde: np.ndarray,
        agent_names: tuple[str, ...] = (),
    ) -> np.ndarray:
        """Disturbance for every agent at time ``t`` (s), states ``x`` of shape ``(N, n_x)``."""
        raise NotImplementedError

    def sample_period(
        self,
        rng: np.random.Generator,
        times: np.ndarray,
        x: np.ndarray,
        w_tilde: np.ndarray,
        agent_names: tuple[str, ...] = (),
    ) -> np.ndarray:
        """Disturbances at several times ``(S,)`` (s) with the states ``x`` ``(N, n_x)`` held.

        Returns ``(S, N, n_x)``. The default calls :meth:`sample` once per
        time; state-independent models override it with one vectorised draw.
        """
        return np.stack([self.sample(rng, float(t), x, w_tilde, agent_names) for t in np.asarray(times)])

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class PaperSinusoid(Disturbance):
    """The paper's ``w_i = w~_i sin(omega t) [1, ..., 1]^T`` (omega = 2 rad/s)."""

    name = "paper"

    def __init__(self, frequency: float = 2.0) -> None:
        self.frequency = float(frequency)

    def norm_bound(self, w_tilde: float, state_dim: int) -> float:
        return float(w_tilde) * float(np.sqrt(state_dim))

    state_dependent = False

    def sample(self, rng, t, x, w_tilde, agent_names=()):  # noqa: D102
        return (np.asarray(w_tilde, dtype=float) * np.sin(self.frequency * t))[:, None] * np.ones_like(x)

    def sample_period(self, rng, times, x, w_tilde, agent_names=()):  # noqa: D102
        s = np.sin(self.frequency * np.asarray(times, dtype=float))
        amp = np.multiply.outer(s, np.asarray(w_tilde, dtype=float))  # (S, N): w~_i sin(omega t_s)
        n, d = np.shape(x)
        return np.repeat(amp, d, axis=1).reshape(len(s), n, d)


class UniformBall(Disturbance):
    """Uniform in the ball ``||w_i|| <= w~_i``, drawn from the env's seeded RNG."""

    name = "ball"
    state_dependent = False

    def sample(self, rng, t, x, w_tilde, agent_names=()):  # noqa: D102
        n, d = x.shape
        g = rng.standard_normal((n, d))
        g /= np.maximum(np.linalg.norm(g, axis=1, keepdims=True), 1e-300)
        radius = np.asarray(w_tilde, dtype=float) * rng.random(n) ** (1.0 / d)
        return g * radius[:, None]

    def sample_period(self, rng, times, x, w_tilde, agent_names=()):  # noqa: D102
        n, d = x.shape
        S = len(times)
        g = rng.standard_normal((S, n, d))
        g /= np.maximum(np.sqrt(np.einsum("snd,snd->sn", g, g))[..., None], 1e-300)
        radius = np.asarray(w_tilde, dtype=float) * rng.random((S, n)) ** (1.0 / d)
        return g * radius[..., None]


class ZeroDisturbance(Disturbance):
    """No disturbance (the nominal system)."""

    name = "zero"
    state_dependent = False

    def norm_bound(self, w_tilde: float, state_dim: int) -> float:
        return 0.0

    def sample(self, rng, t, x, w_tilde, agent_names=()):  # noqa: D102
        return np.zeros_like(x)

    def sample_period(self, rng, times, x, w_tilde, agent_names=()):  # noqa: D102
        return np.zeros((len(times), *np.shape(x)))


class CallableDisturbance(Disturbance):
    """A user function ``fn(x_i, t, agent) -> w_i`` (state of one agent, time in s, agent name).

    A returned vector longer than the agent's bound ``w~_i`` (plus ``1e-9``)
    raises :class:`ValueError`: nothing is clipped silently.
    """

    name = "callable"

    def __init__(self, fn: Callable[[np.ndarray, float, str], Any]) -> None:
        if not callable(fn):
            raise TypeError(f"disturbance function must be callable, got {type(fn).__name__}")
        self.fn = fn

    def sample(self, rng, t, x, w_tilde, agent_names=()):  # noqa: D102
        out = np.empty_like(x, dtype=float)
        names = agent_names or tuple(f"agent_{i}" for i in range(len(x)))
        for i, name in enumerate(names):
            w = np.asarray(self.fn(x[i].copy(), float(t), name), dtype=float).reshape(-1)
            if w.shape != (x.shape[1],):
                raise ValueError(
                    f"disturbance for {name} has shape {w.shape}, expected ({x.shape[1]},)"
                )
            if not np.all(np.isfinite(w)):
                raise ValueError(f"disturbance for {name} at t={t:.3f} s is not finite: {w}")
            norm = float(np.linalg.norm(w))
            if norm > w_tilde[i] + 1e-9:
                raise ValueError(
                    f"disturbance for {name} at t={t:.3f} s has norm {norm:.4f}, "
                    f"more than its bound w~ = {w_tilde[i]:.4f}"
                )
            out[i] = w
        return out

    def __repr__(self) -> str:
        return f"CallableDisturbance({getattr(self.fn, '__name__', repr(self.fn))})"


_NAMED: dict[str, type[Disturbance]] = {
    "paper": PaperSinusoid,
    "ball": UniformBall,
    "uniform": UniformBall,
    "zero": ZeroDisturbance,
    "none": ZeroDisturbance,
}


def make_disturbance(spec: Disturbance | str | Callable | None) -> Disturbance:
    """``"paper"``, ``"ball"``, ``"zero"``/``None``, a :class:`Disturbance`, or a callable."""
    if spec is None:
        return ZeroDisturbance()
    if isinstance(spec, Disturbance):
        return spec
    if isinstance(spec, str):
        if spec not in _NAMED:
            raise ValueError(f"unknown disturbance {spec!r}; choose one of {sorted(_NAMED)} or pass a callable")
        return _NAMED[spec]()
    if callable(spec):
        return CallableDisturbance(spec)
    raise TypeError(f"cannot make a disturbance from {type(spec).__name__}")
