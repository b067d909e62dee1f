"""RK4 of a whole batch of teams, from each model's single ``rhs`` definition.

One control period ``h`` is ``S`` RK4 sub-steps of ``dt = h / S`` with the
input held over the period and the disturbance held over each sub-step:

``k1 = f(x, u) + w``, ``k2 = f(x + dt/2 k1, u) + w``, ``k3 = f(x + dt/2 k2, u) + w``,
``k4 = f(x + dt k3, u) + w``, ``x+ = x + dt/6 (k1 + 2 k2 + 2 k3 + k4)``

(the operation order of :mod:`dnmpc_gym.envs.simulator`'s CasADi RK4).

Two implementations with the same floating-point operations in the same
order, so their results are equal bit for bit:

* :func:`rk4_numpy`, the reference, vectorised over copies and agents with
  :meth:`Dynamics.f_numpy`;
* :func:`rk4_numba`, one numba kernel per team's set of models, generated
  from :meth:`Dynamics.rhs_source` (the ``rhs`` traced into source) and
  compiled once per process and model set.

Both write the states at every sub-step boundary into ``traj`` ``(B, S + 1,
sum n_x)`` (row 0 is the period's start state) for the sub-steps
``s_from .. s_to - 1``, so a state-dependent disturbance can be drawn between
two sub-steps.
"""

from __future__ import annotations

import math  # noqa: F401  (used by the generated kernels)
from collections.abc import Callable, Sequence

import numba
import numpy as np

from dnmpc_gym.dynamics import Dynamics

__all__ = ["TeamLayout", "rk4_numpy", "rk4_numba", "rk4_state_kernel", "groups"]

_KERNELS: dict[tuple, Callable] = {}


def _model_key(d: Dynamics) -> tuple:
    return (type(d).__module__, type(d).__qualname__, repr(sorted(d.to_dict().items())))


class TeamLayout:
    """Where each agent's state and input sit in the flat vectors, grouped by model.

    Attributes:
        models: the distinct models, in order of first appearance.
        members: per model, the agent indices using it.
        xo, uo: ``(N + 1,)`` offsets of the agents' states / inputs in the flat vectors.
    """

    def __init__(self, dynamics: Sequence[Dynamics]) -> None:
        self.dynamics = tuple(dynamics)
        keys: dict[tuple, int] = {}
        self.models: list[Dynamics] = []
        self.members: list[list[int]] = []
        for i, d in enumerate(self.dynamics):
            k = _model_key(d)
            if k not in keys:
                keys[k] = len(self.models)
                self.models.append(d)
                self.members.append([])
            self.members[keys[k]].append(i)
        self.key = tuple(_model_key(d) for d in self.models)
        self.xo = np.concatenate([[0], np.cumsum([d.state_dim for d in self.dynamics])]).astype(np.int64)
        self.uo = np.concatenate([[0], np.cumsum([d.input_dim for d in self.dynamics])]).astype(np.int64)
        #: per model: the members' state offsets and input offsets (int64 arrays).
        self.group_xo = tuple(np.ascontiguousarray(self.xo[m]) for m in self.members)
        self.group_uo = tuple(np.ascontiguousarray(self.uo[m]) for m in self.members)
        #: per model: flat state / input index arrays ``(G, n_x)`` / ``(G, m)``.
        self.group_xidx = tuple(
            self.xo[m][:, None] + np.arange(d.state_dim) for d, m in zip(self.models, self.members, strict=True)
        )
        self.group_uidx = tuple(
            self.uo[m][:, None] + np.arange(d.input_dim) for d, m in zip(self.models, self.members, strict=True)
        )


def rk4_numpy(layout: TeamLayout, traj: np.ndarray, U: np.ndarray, W: np.ndarray, dt: float,
              s_from: int, s_to: int) -> None:
    """The reference RK4 (see the module docstring); ``traj`` is written in place."""
    h2 = dt / 2
    h6 = dt / 6
    for d, xi, ui in zip(layout.models, layout.group_xidx, layout.group_uidx, strict=True):
        u = U[:, ui]  # (B, G, m)
        for s in range(s_from, s_to):
            x = traj[:, s][:, xi]  # (B, G, n_x)
            w = W[:, s][:, xi]

            def f(z, u=u, w=w, d=d):
                return d.f_numpy(z, u) + w

            k1 = f(x)
            k2 = f(x + h2 * k1)
            k3 = f(x + h2 * k2)
            k4 = f(x + dt * k3)
            traj[:, s + 1, xi] = x + h6 * (((k1 + 2.0 * k2) + 2.0 * k3) + k4)


def _source(layout: TeamLayout, state: bool = False) -> str:
    """The kernel's source: arrays in (``kernel(traj, U, W, dt, s_from, s_to, gx0, gu0, ...)``) or, with
    ``state``, one :class:`~dnmpc_gym.envs._fused.EngineState` (``kernel(st, s_from, s_to)``)."""
    if state:
        lines = [
            "def kernel(st, s_from, s_to):",
            "    traj = st.dyn[0]",
            "    U = st.dyn[1]",
            "    W = st.dyn[2]",
            "    dt = st.sc[1]",
            "    gx = st.grp[0]",
            "    gu = st.grp[1]",
            "    gn = st.grp[2]",
        ]
    else:
        lines = ["def kernel(traj, U, W, dt, s_from, s_to, "
                 + ", ".join(f"gx{g}, gu{g}" for g in range(len(layout.models))) + "):"]
    lines += [
        "    h2 = dt / 2",
        "    h6 = dt / 6",
        "    for b in range(traj.shape[0]):",
        "        for s in range(s_from, s_to):",
    ]
    for g, d in enumerate(layout.models):
        nx, m = d.state_dim, d.input_dim
        zs = [f"z{c}" for c in range(nx)]
        us = [f"u{c}" for c in range(m)]
        f = d.rhs_source(zs, us)
        ind = " " * 16
        if state:
            lines.append(f"            for j in range(gn[{g}]):")
            lines += [f"{ind}o = gx[{g}, j]", f"{ind}p = gu[{g}, j]"]
        else:
            lines.append(f"            for j in range(gx{g}.shape[0]):")
            lines += [f"{ind}o = gx{g}[j]", f"{ind}p = gu{g}[j]"]
        lines += [f"{ind}u{c} = U[b, p + {c}]" for c in range(m)]
        lines += [f"{ind}x{c} = traj[b, s, o + {c}]" for c in range(nx)]
        lines += [f"{ind}w{c} = W[b, s, o + {c}]" for c in range(nx)]
        stages = [("k1", None, None), ("k2", "h2", "k1"), ("k3", "h2", "k2"), ("k4", "dt", "k3")]
        for k, step, prev in stages:
            if prev is None:
                lines += [f"{ind}z{c} = x{c}" for c in range(nx)]
            else:
                lines += [f"{ind}z{c} = x{c} + {step} * {prev}_{c}" for c in range(nx)]
            lines += [f"{ind}{k}_{c} = {f[c]} + w{c}" for c in range(nx)]
        lines += [
            f"{ind}traj[b, s + 1, o + {c}] = x{c} + h6 * (((k1_{c} + 2.0 * k2_{c}) + 2.0 * k3_{c}) + k4_{c})"
            for c in range(nx)
        ]
    return "\n".join(lines) + "\n"


def _compiled(layout: TeamLayout, state: bool) -> Callable:
    key = (layout.key, state)
    kern = _KERNELS.get(key)
    if kern is None:
        src = _source(layout, state)
        scope: dict = {"math": math}
        exec(compile(src, f"<rk4 kernel {len(_KERNELS)}>", "exec"), scope)  # noqa: S102 - generated above
        kern = numba.njit(nogil=True)(scope["kernel"])
        _KERNELS[key] = kern
    return kern


def groups(layout: TeamLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(gx, gu, gn)``: per model, its members' state and input offsets (``(G, max members)``, padded) and
    their count, as the state kernel reads them."""
    G = len(layout.models)
    width = max(len(m) for m in layout.members)
    gx = np.zeros((G, width), np.int64)
    gu = np.zeros((G, width), np.int64)
    for g, (xo, uo) in enumerate(zip(layout.group_xo, layout.group_uo, strict=True)):
        gx[g, : xo.size] = xo
        gu[g, : uo.size] = uo
    return gx, gu, np.array([len(m) for m in layout.members], np.int64)


def rk4_state_kernel(layout: TeamLayout) -> Callable:
    """The compiled RK4 of this team's models on an engine state: ``kernel(st, s_from, s_to)``, in place
    (the state's ``grp`` field from :func:`groups`)."""
    return _compiled(layout, True)


def rk4_numba(layout: TeamLayout) -> Callable[[np.ndarray, np.ndarray, np.ndarray, float, int, int], None]:
    """The compiled RK4 for this team's models: ``f(traj, U, W, dt, s_from, s_to)``, in place."""
    kern = _compiled(layout, False)
    groups_t = []
    for gx, gu in zip(layout.group_xo, layout.group_uo, strict=True):
        groups_t += [gx, gu]
    groups_t = tuple(groups_t)

    def run(traj, U, W, dt, s_from, s_to):
        kern(traj, U, W, float(dt), int(s_from), int(s_to), *groups_t)

    return run
