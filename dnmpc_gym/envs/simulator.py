"""The true system: RK4 integration of every agent with disturbances, sub-step by sub-step.

The simulator never imports a controller (do-mpc style). One control period
``h`` is split into ``substeps`` RK4 steps of ``dt = h / substeps``; the input
is held over the period (zero-order hold, as the DNMPC assumes) and the
disturbance is held over each sub-step. For the built-in disturbance models
(which do not depend on the state) the whole period is one CasADi
:class:`casadi.Function` generated from each model's single definition
(:meth:`~dnmpc_gym.dynamics.Dynamics.f_casadi`), called once per period; a
state-dependent user callable takes a per-sub-step path.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from dnmpc_gym.disturbances import Disturbance, make_disturbance
from dnmpc_gym.scenario import Scenario

__all__ = ["Simulator"]


class Simulator:
    """Integrates the agents of a scenario over one control period.

    Args:
        scenario: the scenario (dynamics per agent).
        substeps: RK4 sub-steps per control period (>= 1).
        disturbance: a disturbance model or its name.

    The state is held as a list of per-agent arrays of possibly different
    lengths; positions are returned stacked, ``(substeps + 1, N, n)``
    including the start of the period.
    """

    def __init__(self, scenario: Scenario, substeps: int = 10, disturbance: Disturbance | str | None = None) -> None:
        if int(substeps) != substeps or substeps < 1:
            raise ValueError(f"substeps must be a positive integer, got {substeps!r}")
        self.scenario = scenario
        self.substeps = int(substeps)
        self.dt = scenario.sampling_time / self.substeps
        self.disturbance = make_disturbance(disturbance if disturbance is not None else scenario.disturbance)
        self.dyn = scenario.dynamics
        self.nx = np.array([d.state_dim for d in self.dyn])
        self.nu = np.array([d.input_dim for d in self.dyn])
        self.offsets = np.concatenate([[0], np.cumsum(self.nx)])
        self.uoffsets = np.concatenate([[0], np.cumsum(self.nu)])
        self.pos_dim = scenario.position_dim
        self.homogeneous = len({d.to_dict().__repr__() for d in self.dyn}) == 1
        self.w_tilde = np.array([a.disturbance_bound for a in scenario.agents])
        self._period = self._build_period_function()
        self._substep = self._build_substep_function()
        self._pos_index = np.concatenate(
            [self.offsets[i] + np.arange(self.pos_dim) for i in range(len(self.dyn))]
        )

    # -- CasADi step functions --------------------------------------------
    def _rk4_with_w(self, dyn, x, u, w, dt):
        def f(z):
            return dyn.f_casadi(z, u) + w

        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    def _build_substep_function(self) -> ca.Function:
        nxt, nut = int(self.offsets[-1]), int(self.uoffsets[-1])
        X = ca.SX.sym("x", nxt)
        U = ca.SX.sym("u", nut)
        W = ca.SX.sym("w", nxt)
        parts = []
        for i, dyn in enumerate(self.dyn):
            xs = slice(int(self.offsets[i]), int(self.offsets[i + 1]))
            us = slice(int(self.uoffsets[i]), int(self.uoffsets[i + 1]))
            parts.append(self._rk4_with_w(dyn, X[xs], U[us], W[xs], self.dt))
        return ca.Function("substep", [X, U, W], [ca.vertcat(*parts)])

    def _build_period_function(self) -> ca.Function:
        nxt, nut = int(self.offsets[-1]), int(self.uoffsets[-1])
        X = ca.SX.sym("x", nxt)
        U = ca.SX.sym("u", nut)
        W = ca.SX.sym("w", nxt, self.substeps)
        x = X
        traj = []
        for s in range(self.substeps):
            parts = []
            for i, dyn in enumerate(self.dyn):
                xs = slice(int(self.offsets[i]), int(self.offsets[i + 1]))
                us = slice(int(self.uoffsets[i]), int(self.uoffsets[i + 1]))
                parts.append(self._rk4_with_w(dyn, x[xs], U[us], W[xs, s], self.dt))
            x = ca.vertcat(*parts)
            traj.append(x)
        return ca.Function("period", [X, U, W], [ca.horzcat(*traj)])

    # -- stepping ---------------------------------------------------------
    def flat(self, states: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(states)

    def split(self, flat: np.ndarray) -> list[np.ndarray]:
        return [flat[self.offsets[i] : self.offsets[i + 1]].copy() for i in range(len(self.dyn))]

    def positions_of(self, flat: np.ndarray) -> np.ndarray:
        """``(..., N, n)`` positions from flat states ``(..., sum n_x)``."""
        return flat[..., self._pos_index].reshape(*flat.shape[:-1], len(self.dyn), self.pos_dim)

    def _w_flat(self, rng: np.random.Generator, t: float, flat_x: np.ndarray) -> np.ndarray:
        if self.homogeneous:
            x = flat_x.reshape(len(self.dyn), -1)
            return self.disturbance.sample(rng, t, x, self.w_tilde, self.scenario.agent_names).reshape(-1)
        parts = []
        for i in range(len(self.dyn)):
            xi = flat_x[self.offsets[i] : self.offsets[i + 1]][None, :]
            parts.append(
                self.disturbance.sample(rng, t, xi, self.w_tilde[i : i + 1], self.scenario.agent_names[i : i + 1])[0]
            )
        return np.concatenate(parts)

    def step(
        self, flat_x: np.ndarray, flat_u: np.ndarray, t: float, rng: np.random.Generator
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance one control period.

        Returns:
            ``(x_next, trajectory, disturbances)``: the flat state at ``t + h``,
            the flat states at every sub-step end ``(substeps, sum n_x)``, and the
            disturbances applied ``(substeps, sum n_x)``.
        """
        state_dependent = getattr(self.disturbance, "name", "") == "callable"
        if not state_dependent:
            ws = np.stack(
                [self._w_flat(rng, t + s * self.dt, flat_x) for s in range(self.substeps)], axis=1
            )
            traj = np.asarray(self._period(flat_x, flat_u, ws)).T
            return traj[-1].copy(), traj, ws.T
        traj = np.empty((self.substeps, flat_x.size))
        wss = np.empty((self.substeps, flat_x.size))
        x = flat_x
        for s in range(self.substeps):
            w = self._w_flat(rng, t + s * self.dt, x)
            x = np.asarray(self._substep(x, flat_u, w)).reshape(-1)
            traj[s] = x
            wss[s] = w
        return x.copy(), traj, wss
