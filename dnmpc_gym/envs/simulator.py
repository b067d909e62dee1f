"""The true system: RK4 integration of every agent with disturbances, sub-step by sub-step.

The simulator never imports a controller (do-mpc style). One control period
``h`` is split into ``substeps`` RK4 steps of ``dt = h / substeps``; the input
is held over the period (zero-order hold, as the DNMPC assumes) and the
disturbance is held over each sub-step (sampled at the sub-step's start time).

For disturbance models that do not depend on the state (the paper's
sinusoid, the uniform ball, zero: ``Disturbance.state_dependent`` is false)
the disturbances of all sub-steps are drawn in one call
(:meth:`~dnmpc_gym.disturbances.Disturbance.sample_period`) and the whole
period is one CasADi :class:`casadi.Function` generated from each model's
single definition (:meth:`~dnmpc_gym.dynamics.Dynamics.f_casadi`), evaluated
through CasADi's buffer interface on preallocated numpy arrays (no argument
conversion: about 5 us for the paper's three unicycles and ten sub-steps). A
state-dependent disturbance (a user callable) takes a per-sub-step path.

The CasADi functions depend only on the agents' dynamics, ``dt`` and
``substeps``, so they are built once per such combination and shared
(:func:`period_functions`): an environment that draws a new random scenario at
every reset does not rebuild them.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from dnmpc_gym.disturbances import Disturbance, make_disturbance
from dnmpc_gym.dynamics import Dynamics
from dnmpc_gym.scenario import Scenario

__all__ = ["Simulator", "period_functions"]

_FUNCTION_CACHE: dict[tuple, tuple[ca.Function, ca.Function]] = {}


def _rk4_with_w(dyn: Dynamics, x, u, w, dt: float):
    def f(z):
        return dyn.f_casadi(z, u) + w

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def period_functions(dynamics: tuple[Dynamics, ...], dt: float, substeps: int) -> tuple[ca.Function, ca.Function]:
    """``(period, substep)`` CasADi functions for agents with these dynamics (cached).

    ``period(x, u, W) -> X``: flat state ``x`` (sum n_x), flat input ``u``
    (sum m), disturbances ``W`` (sum n_x, substeps), states at the end of every
    sub-step ``X`` (sum n_x, substeps). ``substep(x, u, w) -> x+`` is one RK4
    sub-step of ``dt`` seconds.
    """
    key = (
        tuple((type(d).__module__, type(d).__qualname__, repr(sorted(d.to_dict().items()))) for d in dynamics),
        float(dt),
        int(substeps),
    )
    hit = _FUNCTION_CACHE.get(key)
    if hit is not None:
        return hit
    nx = [d.state_dim for d in dynamics]
    nu = [d.input_dim for d in dynamics]
    xo = np.concatenate([[0], np.cumsum(nx)]).astype(int)
    uo = np.concatenate([[0], np.cumsum(nu)]).astype(int)
    X = ca.SX.sym("x", int(xo[-1]))
    U = ca.SX.sym("u", int(uo[-1]))
    W1 = ca.SX.sym("w", int(xo[-1]))
    W = ca.SX.sym("W", int(xo[-1]), int(substeps))

    def advance(x, w):
        parts = [
            _rk4_with_w(d, x[xo[i] : xo[i + 1]], U[uo[i] : uo[i + 1]], w[xo[i] : xo[i + 1]], dt)
            for i, d in enumerate(dynamics)
        ]
        return ca.vertcat(*parts)

    substep = ca.Function("substep", [X, U, W1], [advance(X, W1)])
    x = X
    traj = []
    for s in range(int(substeps)):
        x = advance(x, W[:, s])
        traj.append(x)
    period = ca.Function("period", [X, U, W], [ca.horzcat(*traj)])
    _FUNCTION_CACHE[key] = (period, substep)
    return period, substep


class Simulator:
    """Integrates the agents of a scenario over one control period.

    Args:
        scenario: the scenario (dynamics per agent).
        substeps: RK4 sub-steps per control period (>= 1).
        disturbance: a disturbance model or its name (default: the scenario's).

    States are flat vectors (the agents' states concatenated in scenario
    order, lengths may differ); positions are returned stacked,
    ``(..., N, n)``.
    """

    def __init__(self, scenario: Scenario, substeps: int = 10, disturbance: Disturbance | str | None = None) -> None:
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.scenario = scenario
        self.substeps = int(substeps)
        self.dt = scenario.sampling_time / self.substeps
        self.disturbance = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
        self.disturbance.bind(scenario)  # geometry-dependent models (adversarial) read the scenario
        self.dyn = scenario.dynamics
        self.n_agents = len(self.dyn)
        self.nx = np.array([d.state_dim for d in self.dyn])
        self.nu = np.array([d.input_dim for d in self.dyn])
        self.offsets = np.concatenate([[0], np.cumsum(self.nx)]).astype(int)
        self.uoffsets = np.concatenate([[0], np.cumsum(self.nu)]).astype(int)
        self.pos_dim = scenario.position_dim
        self.homogeneous = len({repr(d.to_dict()) for d in self.dyn}) == 1
        self.w_tilde = np.array([a.disturbance_bound for a in scenario.agents], dtype=float)
        self._names = scenario.agent_names
        self._period, self._substep = period_functions(self.dyn, self.dt, self.substeps)
        self._pos_index = np.concatenate(
            [self.offsets[i] + np.arange(self.pos_dim) for i in range(self.n_agents)]
        )
        #: ``(n, N)`` flat index of coordinate k of agent i.
        self.coord_index = self._pos_index.reshape(self.n_agents, self.pos_dim).T.copy()
        #: flat indices of the angle components (wrapped to [-pi, pi)).
        self.angle_index = np.array(
            [self.offsets[i] + k for i, d in enumerate(self.dyn) for k in d.angle_indices], dtype=int
        )
        self._bind_buffers()
        # Sub-step start times relative to the period start.
        self._offsets_t = np.arange(self.substeps) * self.dt

    def _bind_buffers(self) -> None:
        """Preallocated arrays bound to CasADi's buffer interface (column-major matrices)."""
        nxt, nut = int(self.offsets[-1]), int(self.uoffsets[-1])
        self._xbuf = np.zeros(nxt)
        self._ubuf = np.zeros(nut)
        self._wbuf = np.zeros((nxt, self.substeps), order="F")
        self._obuf = np.zeros((nxt, self.substeps), order="F")
        self._buffer, self._eval = self._period.buffer()
        self._buffer.set_arg(0, memoryview(self._xbuf))
        self._buffer.set_arg(1, memoryview(self._ubuf))
        self._buffer.set_arg(2, memoryview(self._wbuf.reshape(-1, order="F")))
        self._buffer.set_res(0, memoryview(self._obuf.reshape(-1, order="F")))

    # -- pickling (the buffer interface holds raw pointers) ---------------
    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        for key in ("_buffer", "_eval", "_xbuf", "_ubuf", "_wbuf", "_obuf"):
            state.pop(key, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._bind_buffers()

    # -- state layout -----------------------------------------------------
    def flat(self, states: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(states)

    def split(self, flat: np.ndarray) -> list[np.ndarray]:
        return [flat[self.offsets[i] : self.offsets[i + 1]].copy() for i in range(self.n_agents)]

    def positions_of(self, flat: np.ndarray) -> np.ndarray:
        """``(..., N, n)`` positions from flat states ``(..., sum n_x)``."""
        return flat[..., self._pos_index].reshape(*flat.shape[:-1], self.n_agents, self.pos_dim)

    def coords_of(self, flat: np.ndarray) -> np.ndarray:
        """Coordinate-major positions ``(n, S, N)`` from flat states ``(S, sum n_x)``."""
        return flat[:, self.coord_index].transpose(1, 0, 2)

    def wrap_flat(self, flat: np.ndarray, inplace: bool = False) -> np.ndarray:
        """Flat states with the angle components wrapped to [-pi, pi) (a copy unless ``inplace``)."""
        out = flat if inplace else np.array(flat, dtype=float, copy=True)
        if self.angle_index.size:
            idx = self.angle_index
            out[..., idx] = (out[..., idx] + np.pi) % (2 * np.pi) - np.pi
        return out

    # -- disturbances -----------------------------------------------------
    def _w_flat(self, rng: np.random.Generator, t: float, flat_x: np.ndarray) -> np.ndarray:
        """Disturbance of every agent at one time, flat ``(sum n_x,)``."""
        if self.homogeneous:
            x = flat_x.reshape(self.n_agents, -1)
            return self.disturbance.sample(rng, t, x, self.w_tilde, self._names).reshape(-1)
        parts = []
        for i in range(self.n_agents):
            xi = flat_x[self.offsets[i] : self.offsets[i + 1]][None, :]
            parts.append(self.disturbance.sample(rng, t, xi, self.w_tilde[i : i + 1], self._names[i : i + 1])[0])
        return np.concatenate(parts)

    def _w_period(self, rng: np.random.Generator, t: float, flat_x: np.ndarray) -> np.ndarray:
        """Disturbances of every sub-step of a period, ``(substeps, sum n_x)``."""
        times = t + self._offsets_t
        if self.homogeneous:
            x = flat_x.reshape(self.n_agents, -1)
            w = self.disturbance.sample_period(rng, times, x, self.w_tilde, self._names)
            return w.reshape(self.substeps, -1)
        parts = []
        for i in range(self.n_agents):
            xi = flat_x[self.offsets[i] : self.offsets[i + 1]][None, :]
            parts.append(
                self.disturbance.sample_period(rng, times, xi, self.w_tilde[i : i + 1], self._names[i : i + 1])[:, 0]
            )
        return np.concatenate(parts, axis=1)

    # -- stepping ---------------------------------------------------------
    def step(
        self, flat_x: np.ndarray, flat_u: np.ndarray, t: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one control period of constant input ``flat_u`` from time ``t`` (s).

        Returns:
            ``(x_next, trajectory, disturbances)``: the flat state at ``t + h``
            (angles not wrapped), the flat states at every sub-step end
            ``(substeps, sum n_x)``, and the disturbances applied
            ``(substeps, sum n_x)``. All three are fresh arrays.
        """
        if not getattr(self.disturbance, "state_dependent", True):
            ws = self._w_period(rng, t, flat_x)
            self._xbuf[:] = flat_x
            self._ubuf[:] = flat_u
            self._wbuf[:] = ws.T
            self._eval()
            traj = self._obuf.T.copy()
            return traj[-1].copy(), traj, ws
        traj = np.empty((self.substeps, flat_x.size))
        wss = np.empty((self.substeps, flat_x.size))
        x = np.asarray(flat_x, dtype=float)
        for s in range(self.substeps):
            w = self._w_flat(rng, t + s * self.dt, x)
            x = np.asarray(self._substep(x, flat_u, w)).reshape(-1)
            traj[s] = x
            wss[s] = w
        return x.copy(), traj, wss
