"""The FHOCP's row selection: the bounds that decide which rows an agent's FHOCP can leave out.

An obstacle row binds only within reach of the agent's position over the horizon
(:func:`obstacle_reach_margin`, from the model's speed bound, the own tube's largest value
:func:`own_tube_bound` with the smooth tube gain's largest value over the input box
:func:`smooth_gain_bound`, and the inter-sample terms); the obstacles within that reach fill the
FHOCP's obstacle slots (:class:`~dnmpc_gym.controllers.neighbourhood.ReachableObstacles`,
:meth:`~dnmpc_gym.controllers.ocp.AgentOCP.obstacle_params`). Moved out of
:mod:`~dnmpc_gym.controllers.ocp` unchanged (which still exports these names).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.controllers.memo import BoundedMemo
from dnmpc_gym.controllers.neighbourhood import position_speed_bound
from dnmpc_gym.dynamics import SmoothNumpyOps

__all__ = ["obstacle_reach_margin", "own_tube_bound", "smooth_gain_bound"]


def _box_corners(m: int, bound: float) -> list[np.ndarray]:
    """The ``3^m`` points of ``{-bound, 0, bound}^m``: corners, edge midpoints, centre."""
    return [bound * (np.array(idx, dtype=float) - 1.0) for idx in np.ndindex(*([3] * m))]


#: :func:`_smooth_max` of a model's method (model, method, m, bound) -> value: agents of one model
#: and input bound share it (a pure function of them; at most ``_SMOOTH_MAX_SIZE`` entries)
_SMOOTH_MAX_SIZE = 1024
_SMOOTH_MAX = BoundedMemo(_SMOOTH_MAX_SIZE)


def _smooth_max(fn: Any, m: int, bound: float) -> float:
    """The largest of ``fn(u, SmoothNumpyOps)`` over the corners, edge midpoints and centre of the
    box ``[-bound, bound]^m`` (0 where the model gives ``None``). For the shipped models' gains and
    path accelerations (products of smooth ``|u_k|``, each increasing in ``|u_k|``) the largest over
    the box is at a corner. Remembered per model (its ``to_dict``), method, ``m`` and ``bound``
    when ``fn`` is a model's method."""
    def make() -> float:
        vals = [fn(list(u), SmoothNumpyOps) for u in _box_corners(m, bound)]
        return float(max((float(v) for v in vals if v is not None), default=0.0))

    model = getattr(fn, "__self__", None)
    if model is None or not hasattr(model, "to_dict"):
        return make()
    key = (type(model).__qualname__, repr(sorted(model.to_dict().items())), fn.__name__, int(m), float(bound))
    return _SMOOTH_MAX.get_or_make(key, make)


def smooth_gain_bound(dynamics: Any, input_bound: float) -> float:
    """The largest smooth tube gain (1/s, the FHOCP's ``tube_gain`` with :class:`SmoothNumpyOps`)
    over the input box ``[-u~, u~]^m``; 0 if the model has none (the FHOCP then uses 0)."""
    return _smooth_max(dynamics.tube_gain, dynamics.input_dim, float(input_bound))


def own_tube_bound(c: np.ndarray, point_times: np.ndarray, gain_bound: float) -> float:
    """The largest the FHOCP's own tube ``c[0, p] + c[1, p] * int_0^{t_p} g(u) tau dtau`` (m) can be
    at any constraint point for any plan in the input box: ``g`` (the smooth tube gain the FHOCP
    uses) at most ``gain_bound`` (:func:`smooth_gain_bound`), and ``int_0^t tau dtau = t^2 / 2``.
    ``c`` ``(2, P)`` or ``(P,)`` (a fixed tube); negative entries count as 0."""
    c = np.asarray(c, dtype=float)
    if c.ndim == 1:
        c = np.vstack([c, np.zeros_like(c)])
    g = float(gain_bound)
    t = np.asarray(point_times, dtype=float)
    return float(np.max(np.maximum(c[0], 0.0) + np.maximum(c[1], 0.0) * g * t * t / 2.0, initial=0.0))


def obstacle_reach_margin(dynamics: Any, input_bound: float, point_times: np.ndarray, tube_bound: float
                          ) -> float | None:
    """How far (m) beyond its bound ``beta_l = r_i + r_l + eps`` an obstacle row of the FHOCP can
    bind, from the agent's position now; ``None`` if the model has no speed bound
    (:func:`~dnmpc_gym.controllers.neighbourhood.position_speed_bound`).

    The row at a point ``x_p`` is ``|x_p - o|^2 - lam_p - (beta + tau_p + nu_p)^2 >= 0`` (now: ``beta
    - eps`` and ``tau = 0``), with the own tube ``0 <= tau_p <= C`` (``tube_bound``, see
    :func:`own_tube_bound`), the arc's deviation ``nu_p = (dt_p^2 + dt_{p+1}^2) / 8 a <= Dt^2 A / 4``
    (``A`` the largest smooth path acceleration over the input box, ``Dt`` the longest interval
    between points) and the chords' term ``lam_p = (|s_p|^2 + |s_{p+1}|^2) / 4 <= (v Dt)^2 / 2``
    (``v`` the speed bound, ``|s| <= v Dt``). The nominal point is within ``v t_p <= v T`` of the
    position now ``x_0``. So if ``|x_0 - o| > beta + m`` with ``m = v T + C + Dt^2 A / 4 + v Dt``
    (the value returned), then ``|x_p - o| > beta + C + nu + v Dt >= 0`` and ``|x_p - o|^2 > (beta +
    C + nu)^2 + (v Dt)^2 >= (beta + tau_p + nu_p)^2 + lam_p``: the row holds strictly at every point
    for every plan in the input bound, and can be left out."""
    t = np.asarray(point_times, dtype=float)
    if not hasattr(dynamics, "to_dict"):
        return _reach_margin(dynamics, input_bound, t, tube_bound)
    # a pure function of the model, the bound, the points and the tube (the value uses the bounds as floats only)
    key = (type(dynamics), repr(sorted(dynamics.to_dict().items())), float(input_bound), t.shape, t.tobytes(),
           float(tube_bound))
    return _REACH_MARGIN.get_or_make(key, lambda: _reach_margin(dynamics, input_bound, t, tube_bound))


#: :func:`obstacle_reach_margin` per model, input bound, constraint points and tube bound (agents of one
#: model share it; at most ``_SMOOTH_MAX_SIZE`` entries)
_REACH_MARGIN = BoundedMemo(_SMOOTH_MAX_SIZE)


def _reach_margin(dynamics: Any, input_bound: float, t: np.ndarray, tube_bound: float) -> float | None:
    """:func:`obstacle_reach_margin`'s value (``t`` the constraint points, s)."""
    v = position_speed_bound(dynamics, input_bound)
    if v is None:
        return None
    dt = float(np.max(np.diff(np.concatenate([[0.0], t]))))
    a = _smooth_max(dynamics.path_acceleration, dynamics.input_dim, float(input_bound))
    return float(v * t[-1] + max(float(tube_bound), 0.0) + dt * dt * a / 4.0 + v * dt)
