"""Agent dynamics models, each defined once for both numpy and CasADi.

A model writes its vector field ``f(x, u)`` once, in :meth:`Dynamics.rhs`, as
a list of state-derivative components built from the components of ``x`` and
``u`` with the math functions of a backend (``numpy`` or ``casadi``).  The
same code then serves

* the simulator (``f_numpy``: ``x`` of shape ``(..., state_dim)``, vectorised
  over agents), and
* the controller (``f_casadi``: CasADi column vectors, SX or MX), and
* the env's compiled (numba) RK4 (``rhs_source``: the same ``rhs`` traced
  into Python source with ``math.cos``/``math.sin``, compiled by
  :mod:`dnmpc_gym.envs._integrate`; the traced expressions keep ``rhs``'s
  operation order, so the compiled and numpy paths agree bit for bit).

Adding a model is one subclass of :class:`Dynamics`.

States are in SI units: positions in metres, headings in radians. The first
``position_dim`` components of the state are the agent's position, which is
what every safety specification is about.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any

import casadi as ca
import numpy as np

__all__ = ["Dynamics", "Unicycle", "SingleIntegrator", "make_dynamics", "DYNAMICS_REGISTRY", "SmoothCasadiOps", "SmoothNumpyOps", "SMOOTH"]


class _Sym:
    """A traced scalar expression: arithmetic builds fully parenthesised Python source."""

    __slots__ = ("src",)

    def __init__(self, src: str) -> None:
        self.src = src

    @staticmethod
    def _s(v: Any) -> str:
        return v.src if isinstance(v, _Sym) else repr(float(v))

    def _bin(self, op: str, other: Any, rev: bool = False) -> _Sym:
        a, b = (self._s(other), self.src) if rev else (self.src, self._s(other))
        return _Sym(f"({a} {op} {b})")

    def __add__(self, o: Any) -> _Sym:
        return self._bin("+", o)

    def __radd__(self, o: Any) -> _Sym:
        return self._bin("+", o, True)

    def __sub__(self, o: Any) -> _Sym:
        return self._bin("-", o)

    def __rsub__(self, o: Any) -> _Sym:
        return self._bin("-", o, True)

    def __mul__(self, o: Any) -> _Sym:
        return self._bin("*", o)

    def __rmul__(self, o: Any) -> _Sym:
        return self._bin("*", o, True)

    def __truediv__(self, o: Any) -> _Sym:
        return self._bin("/", o)

    def __rtruediv__(self, o: Any) -> _Sym:
        return self._bin("/", o, True)

    def __neg__(self) -> _Sym:
        return _Sym(f"(-{self.src})")


class _SourceOps:
    @staticmethod
    def cos(v: Any) -> _Sym:
        return _Sym(f"math.cos({_Sym._s(v)})")

    @staticmethod
    def sin(v: Any) -> _Sym:
        return _Sym(f"math.sin({_Sym._s(v)})")


class _NumpyOps:
    cos = staticmethod(np.cos)
    sin = staticmethod(np.sin)
    abs = staticmethod(np.abs)


class _CasadiOps:
    cos = staticmethod(ca.cos)
    sin = staticmethod(ca.sin)
    abs = staticmethod(ca.fabs)


#: the scale (m/s, rad/s) of :class:`SmoothCasadiOps`' ``|a| <= sqrt(a^2 + SMOOTH^2)``; 0.01 made
#: sqpmethod's QPs fail from rest on the paper scenario (curvature 1 / SMOOTH at a = 0), 0.1 adds
#: at most ``w * 0.1 * T_p^2 / 2`` = 3 mm to the paper's tube.
SMOOTH = 0.1


class SmoothNumpyOps(_NumpyOps):
    """numpy ops with the same smooth ``abs`` as :class:`SmoothCasadiOps`: the coordinator bounds
    another agent's tube with it, so that bound covers the tube that agent's FHOCP used."""

    @staticmethod
    def abs(a: Any) -> Any:  # noqa: A003 - the ops interface
        return np.sqrt(np.asarray(a, dtype=float) ** 2 + SMOOTH * SMOOTH)


class SmoothCasadiOps(_CasadiOps):
    """CasADi ops with ``abs(a) = sqrt(a^2 + SMOOTH^2) >= |a|``: a smooth upper bound for the
    tube and inter-sample terms of the FHOCP (the SQP needs second derivatives at ``a = 0``)."""

    @staticmethod
    def abs(a: Any) -> Any:  # noqa: A003 - the ops interface
        return ca.sqrt(a * a + SMOOTH * SMOOTH)


class Dynamics(ABC):
    """A control-affine or general nonlinear model ``x' = f(x, u)``.

    Attributes:
        name: registry name, used in scenario files.
        state_dim: n_x, length of the state vector.
        input_dim: m, length of the input vector.
        position_dim: the first ``position_dim`` state components are the
            position in the workspace (metres).
        angle_indices: state components that are angles (radians), wrapped to
            [-pi, pi) by the simulator and compared modulo 2 pi by controllers.
    """

    name: str = ""
    state_dim: int
    input_dim: int
    position_dim: int
    angle_indices: tuple[int, ...] = ()

    @abstractmethod
    def rhs(self, x: list[Any], u: list[Any], ops: Any) -> list[Any]:
        """Components of ``f(x, u)``; ``x`` and ``u`` are lists of components."""

    # -- the two backends -------------------------------------------------
    def f_numpy(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Vector field for arrays of shape ``(..., state_dim)`` and ``(..., input_dim)``."""
        xs = [x[..., k] for k in range(self.state_dim)]
        us = [u[..., k] for k in range(self.input_dim)]
        comps = self.rhs(xs, us, _NumpyOps)
        shape = np.broadcast(x[..., 0], u[..., 0]).shape
        return np.stack([np.broadcast_to(c, shape) for c in comps], axis=-1)

    def f_casadi(self, x: Any, u: Any) -> Any:
        """Vector field for CasADi column vectors (SX or MX)."""
        xs = [x[k] for k in range(self.state_dim)]
        us = [u[k] for k in range(self.input_dim)]
        return ca.vertcat(*self.rhs(xs, us, _CasadiOps))

    def rhs_source(self, x_names: list[str], u_names: list[str]) -> list[str]:
        """``rhs`` traced into Python expressions (one per state component) over the
        given variable names, with ``math.cos``/``math.sin`` (for numba)."""
        comps = self.rhs([_Sym(v) for v in x_names], [_Sym(v) for v in u_names], _SourceOps)
        return [_Sym._s(c) for c in comps]

    def rk4_casadi(self, x: Any, u: Any, dt: float, steps: int = 1) -> Any:
        """Nominal state after ``dt`` seconds of constant input ``u`` (RK4, ``steps`` sub-steps)."""
        h = dt / steps
        for _ in range(steps):
            k1 = self.f_casadi(x, u)
            k2 = self.f_casadi(x + h / 2 * k1, u)
            k3 = self.f_casadi(x + h / 2 * k2, u)
            k4 = self.f_casadi(x + h * k3, u)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return x

    def rk4_numpy(self, x: np.ndarray, u: np.ndarray, dt: float) -> np.ndarray:
        """One RK4 step of the nominal model for arrays of shape ``(..., state_dim)``."""
        k1 = self.f_numpy(x, u)
        k2 = self.f_numpy(x + dt / 2 * k1, u)
        k3 = self.f_numpy(x + dt / 2 * k2, u)
        k4 = self.f_numpy(x + dt * k3, u)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    # -- angles -----------------------------------------------------------
    def wrap(self, x: np.ndarray) -> np.ndarray:
        """Wrap the angle components of ``x`` (``(..., state_dim)``) to [-pi, pi)."""
        if not self.angle_indices:
            return x
        x = np.array(x, dtype=float, copy=True)
        idx = list(self.angle_indices)
        x[..., idx] = (x[..., idx] + np.pi) % (2 * np.pi) - np.pi
        return x

    def state_error(self, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """``x - goal`` with angle components taken modulo 2 pi into [-pi, pi)."""
        e = np.asarray(x, dtype=float) - np.asarray(goal, dtype=float)
        return self.wrap(e)

    def nearest_goal(self, x: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """The copy of ``goal`` (angles shifted by multiples of 2 pi) nearest to ``x``."""
        return np.asarray(x, dtype=float) - self.state_error(x, goal)

    # -- what the tube needs (see dnmpc_gym.controllers.tightening.DynamicsTube) --------
    def tube_gain(self, u: list[Any], ops: Any = _NumpyOps) -> Any | None:
        """Lipschitz constant (1/s) of the position rate in the *non-position* state
        components for input ``u``, or ``None`` if the model does not provide one.

        The model's tube (:class:`~dnmpc_gym.controllers.tightening.DynamicsTube`) needs
        three facts, which a model declares by returning a value here: the right-hand side
        does not depend on the position; the non-position components' rates do not depend
        on the state (so a disturbance of norm ``w`` moves them at most ``w t`` from the
        nominal in time ``t``); and ``|f_p(x, u) - f_p(x', u)| <= tube_gain(u) |x - x'|``
        for states with the same position. Then the true position under ``||w|| <= w`` is
        within ``w s + w int_0^s tube_gain(u(tau)) tau dtau`` of the nominal one after ``s``
        seconds of the same input."""
        return None

    def path_acceleration(self, u: list[Any], ops: Any = _NumpyOps) -> Any | None:
        """Bound on ``|p''|`` (m/s^2) of the *nominal* motion under the constant input ``u``
        (the arc's deviation from its chord between constraint points), or ``None``."""
        return None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Dynamics) and self.to_dict() == other.to_dict()

    def __hash__(self) -> int:
        return hash(tuple(sorted(self.to_dict().items())))

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.to_dict().items() if k != "name")
        return f"{type(self).__name__}({args})"


class Unicycle(Dynamics):
    """The paper's unicycle: ``x = [x, y, theta]``, ``u = [v, omega]``.

    ``x' = v cos(theta)``, ``y' = v sin(theta)``, ``theta' = omega``; metres,
    radians, metres per second and radians per second.
    """

    name = "unicycle"
    state_dim = 3
    input_dim = 2
    position_dim = 2
    angle_indices = (2,)

    def rhs(self, x: list[Any], u: list[Any], ops: Any) -> list[Any]:
        return [u[0] * ops.cos(x[2]), u[0] * ops.sin(x[2]), u[1]]

    def tube_gain(self, u: list[Any], ops: Any = _NumpyOps) -> Any:
        """``|v|``: ``|v (cos a, sin a) - v (cos b, sin b)| <= |v| |a - b|`` (the heading's rate
        ``omega`` does not depend on the state)."""
        return ops.abs(u[0])

    def path_acceleration(self, u: list[Any], ops: Any = _NumpyOps) -> Any:
        """``|v| |omega|``: the nominal position turns on a circle at speed ``|v|`` and rate ``omega``."""
        return ops.abs(u[0]) * ops.abs(u[1])

    # -- exact motion within one sub-step (continuous-time checks) --------
    def substep_position(self, x0: np.ndarray, u: np.ndarray, w: np.ndarray, tau: Any) -> np.ndarray:
        """Exact position ``tau`` seconds into a sub-step with ``u`` and ``w`` held.

        The heading turns at the constant rate ``Omega = omega + w3`` and the
        position is an arc plus the drift ``(w1, w2) tau``:
        ``p(tau) = p0 + (w1, w2) tau + v tau sinc(Omega tau / 2) (cos, sin)(theta0 + Omega tau / 2)``
        (``sinc(a) = sin(a) / a``, exact for ``Omega = 0`` too). ``x0`` ``(..., 3)``,
        ``u`` ``(..., 2)``, ``w`` ``(..., 3)``, ``tau`` in seconds (broadcast);
        returns ``(..., 2)`` metres.
        """
        x0, u, w = (np.asarray(a, dtype=float) for a in (x0, u, w))
        tau = np.asarray(tau, dtype=float)
        rate = u[..., 1] + w[..., 2]
        half = 0.5 * rate * tau
        chord = u[..., 0] * tau * np.sinc(half / np.pi)  # numpy's sinc is sin(pi a) / (pi a)
        ang = x0[..., 2] + half
        return np.stack(
            [x0[..., 0] + w[..., 0] * tau + chord * np.cos(ang), x0[..., 1] + w[..., 1] * tau + chord * np.sin(ang)],
            axis=-1,
        )

    def position_acceleration_bound(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Bound on ``|p''|`` (m/s^2) within a sub-step with ``u`` and ``w`` held: ``|v| |omega + w3|``."""
        u, w = np.asarray(u, dtype=float), np.asarray(w, dtype=float)
        return np.abs(u[..., 0]) * np.abs(u[..., 1] + w[..., 2])


class SingleIntegrator(Dynamics):
    """``x' = u`` in R^dim: position in metres, velocity input in metres per second."""

    name = "single_integrator"
    input_dim: int

    def __init__(self, dim: int = 2) -> None:
        if int(dim) != dim or dim < 1:
            raise ValueError(f"SingleIntegrator dim must be a positive integer, got {dim!r}")
        self.dim = int(dim)
        self.state_dim = self.input_dim = self.position_dim = self.dim

    def rhs(self, x: list[Any], u: list[Any], ops: Any) -> list[Any]:
        return list(u)

    def tube_gain(self, u: list[Any], ops: Any = _NumpyOps) -> Any:
        """0: the state is the position, so the true position is within ``w s`` of the nominal."""
        return 0.0 * u[0]

    def path_acceleration(self, u: list[Any], ops: Any = _NumpyOps) -> Any:
        """0: the nominal motion under a constant input is a segment."""
        return 0.0 * u[0]

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "dim": self.dim}

    # -- exact motion within one sub-step (continuous-time checks) --------
    def substep_position(self, x0: np.ndarray, u: np.ndarray, w: np.ndarray, tau: Any) -> np.ndarray:
        """Exact position ``tau`` seconds into a sub-step with ``u`` and ``w`` held: the segment
        ``p0 + (u + w) tau`` (arrays ``(..., dim)``, ``tau`` in seconds, metres)."""
        x0, u, w = (np.asarray(a, dtype=float) for a in (x0, u, w))
        return x0 + (u + w) * np.asarray(tau, dtype=float)[..., None]

    def position_acceleration_bound(self, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Bound on ``|p''|`` (m/s^2) within a sub-step with ``u`` and ``w`` held: 0 (a segment)."""
        return np.zeros(np.broadcast(np.asarray(u)[..., 0], np.asarray(w)[..., 0]).shape)


DYNAMICS_REGISTRY: dict[str, type[Dynamics]] = {
    Unicycle.name: Unicycle,
    SingleIntegrator.name: SingleIntegrator,
}


def make_dynamics(spec: Dynamics | str | dict[str, Any]) -> Dynamics:
    """Build a model from an instance, a registry name or a ``to_dict()`` mapping."""
    if isinstance(spec, Dynamics):
        return spec
    if isinstance(spec, str):
        spec = {"name": spec}
    spec = dict(spec)
    name = spec.pop("name", None)
    if name not in DYNAMICS_REGISTRY:
        raise ValueError(
            f"unknown dynamics {name!r}; known models: {sorted(DYNAMICS_REGISTRY)}"
        )
    return DYNAMICS_REGISTRY[name](**spec)
