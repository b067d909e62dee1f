"""Actions: validation, the projection onto the input ball, and normalised actions.

The paper's input set is the ball ``||u_i|| <= u~_i``. An action outside it
(beyond a relative tolerance of ``1e-9``) is projected radially onto it,
``u <- u~ u / ||u||`` (:func:`project_to_ball`, shared with the safety
filter), and reported (``action_projected``). NaN/inf and wrong shapes raise
``ValueError`` naming the copy (vector env) and the agent.

**Normalised actions** (``normalize_actions=True``): the action space is
``Box(-1, 1, (m,))`` and an action ``a`` is applied as ``u = u~ a``
(component-wise scale by the agent's bound ``u~``), then projected onto the
ball as above. So ``a`` inside the unit ball maps onto the input ball
one-to-one, and a corner of the box (e.g. ``[1, 1]``, norm ``sqrt(2)``) is
projected to norm ``u~`` and flagged.
"""

from __future__ import annotations

import math
import operator
from typing import Any

import numpy as np

from dnmpc_gym.envs._accel import _jit, entry

__all__ = ["project_to_ball", "ActionChecker", "action_box", "predict_in_box"]

_TOL = 1e-9


def project_to_ball(U: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """Project the rows of ``U`` ``(..., m)`` onto the balls ``||u|| <= bound`` (``(...,)``), in place.

    Returns the boolean mask of the projected rows. Rows within ``bound (1 +
    1e-9)`` are left as given; huge finite rows (whose square overflows) are
    projected through ``hypot``. ``U`` must be finite.
    """
    sq = np.add.reduce(U * U, axis=-1) if np.isfinite(U).all() else None
    tol = bound * (1 + _TOL)
    if sq is None or not np.isfinite(sq).all():
        with np.errstate(over="ignore"):
            norms = np.hypot.reduce(U, axis=-1)
        proj = norms > tol
        U[proj] *= (bound[proj] / norms[proj])[..., None]
        return proj
    proj = sq > tol * tol
    if proj.any():
        U[proj] *= (bound[proj] / np.sqrt(sq[proj]))[..., None]
    return proj


@_jit
def _project_rows(V, bounds, tol_sq, normalize, proj):  # pragma: no cover - jitted
    """The common case of :class:`ActionChecker` compiled: rows ``V`` ``(R, m)`` (agent ``r % N``) scaled by
    ``bounds`` if ``normalize``, projected onto their balls in place, ``proj`` ``(R,)`` set.

    Returns -1 when done; the first row with a non-finite entry (``V`` unchanged); or -2 (``V``
    unchanged) when numpy's own arithmetic is needed: ``m >= 8`` (numpy then sums the squares
    pairwise) or a square overflows. The same operations as numpy's in the same order (a sum of
    fewer than 8 squares is sequential there), so the results are equal bit for bit.
    """
    R, m = V.shape
    N = bounds.shape[0]
    for r in range(R):
        for k in range(m):
            if not math.isfinite(V[r, k]):
                return r
    if m >= 8:
        return -2
    for r in range(R):
        b = bounds[r % N] if normalize else 1.0
        sq = 0.0
        for k in range(m):
            v = V[r, k] * b if normalize else V[r, k]
            sq = v * v if k == 0 else sq + v * v
        if not math.isfinite(sq):
            return -2
    for r in range(R):
        i = r % N
        sq = 0.0
        for k in range(m):
            if normalize:
                V[r, k] = V[r, k] * bounds[i]
            v = V[r, k]
            sq = v * v if k == 0 else sq + v * v
        proj[r] = not sq <= tol_sq[i]
        if proj[r]:
            f = bounds[i] / math.sqrt(sq)
            for k in range(m):
                V[r, k] = V[r, k] * f
    return -1


_PROJECT: list = []


def _project(V: np.ndarray, bounds: np.ndarray, tol_sq: np.ndarray, normalize: bool, proj: np.ndarray) -> int:
    """:func:`_project_rows` through its compiled entry point (float64 C arrays, a bool flags array)."""
    if not _PROJECT:
        _PROJECT.append(entry(_project_rows, V, bounds, tol_sq, normalize, proj))
    return _PROJECT[0](V, bounds, tol_sq, normalize, proj)


class ActionChecker:
    """Validates and projects the actions of one team (see the module docstring).

    Args:
        names: the agents' names; input_dims: ``m`` per agent;
        bounds: ``u~`` per agent; normalize: normalised actions.
    """

    def __init__(self, names: tuple[str, ...], input_dims: list[int], bounds: np.ndarray, normalize: bool) -> None:
        self.names = tuple(names)
        self.shapes = [(int(m),) for m in input_dims]
        self.bounds = np.ascontiguousarray(bounds, dtype=float)
        self.normalize = bool(normalize)
        self.homogeneous = len(set(self.shapes)) == 1
        self.uo = np.concatenate([[0], np.cumsum(input_dims)]).astype(int)
        self.alive = frozenset(self.names)
        self._tol_sq = (self.bounds * (1 + _TOL)) ** 2
        self._no_proj = np.zeros(len(self.names), dtype=bool)
        self._m = self.shapes[0] if self.homogeneous else None
        self._shape2 = (len(self.names), *self._m) if self.homogeneous else None
        self._fast = _project
        #: ``actions -> (actions[name_0], ..., actions[name_N-1])`` in one C call (a tuple for N = 1 too)
        self._take = (operator.itemgetter(*self.names) if len(self.names) > 1
                      else (lambda d, a=self.names[0]: (d[a],)))
        self._n = len(self.names)
        self._proj = np.empty(len(self.names), dtype=bool)  # the flags of :meth:`rows_from_dict` (read as a list)

    def rows_from_dict(self, actions: dict[str, Any], alive: list[str]) -> tuple[np.ndarray, list[bool]]:
        """``(U, projected)`` for a dict of actions, as :meth:`from_dict` (the same numbers, the same
        errors), with ``U`` the applied inputs ``(N, m)`` of a team with one input size (else flat,
        ``(sum m,)``) and ``projected`` a list. The path of the parallel env's ``step``."""
        if self.homogeneous and len(actions) == self._n:  # with every name present: exactly the team's names
            try:
                U = np.array(self._take(actions), dtype=float)
            except (KeyError, TypeError, ValueError):
                U = None
            if U is not None and U.shape == self._shape2:
                fast = _PROJECT[0] if _PROJECT else self._fast  # (the compiled entry point once built)
                if fast(U, self.bounds, self._tol_sq, self.normalize, self._proj) == -1:
                    return U, self._proj.tolist()  # finite: scaled and projected in place
        u, proj = self.from_dict(actions, alive)  # the general path (and its errors); U untouched so far
        return (u.reshape(self._shape2) if self.homogeneous else u), proj.tolist()

    # -- parallel API: a dict of actions ----------------------------------
    def from_dict(self, actions: dict[str, Any], alive: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """``(u, projected)``: the flat applied input ``(sum m,)`` and the projected flags ``(N,)``."""
        if actions.keys() != self.alive:
            extra = sorted(set(actions) - set(alive))
            if extra:
                raise ValueError(f"actions given for agents that are not alive: {extra}; alive: {alive}")
            missing = [a for a in alive if a not in actions]
            if missing:
                raise ValueError(f"no action for alive agents {missing}")
        parts = []
        if self.homogeneous:
            try:
                U = np.array([actions[a] for a in self.names], dtype=float)
            except (TypeError, ValueError):
                U = None
            if U is not None and U.shape == self._shape2:
                proj = np.empty(len(self.names), dtype=bool)
                code = self._fast(U, self.bounds, self._tol_sq, self.normalize, proj)
                if code == -1:  # finite: scaled and projected in place
                    return U.reshape(-1), proj
                if code == -2 and np.isfinite(U).all():
                    parts = None
        if parts is not None:
            for a, shape in zip(self.names, self.shapes, strict=True):
                try:
                    u = np.asarray(actions[a], dtype=float)
                except (TypeError, ValueError) as exc:
                    raise ValueError(f"action for {a} is not a numeric array: {actions[a]!r}") from exc
                if u.shape != shape:
                    raise ValueError(f"action for {a} has shape {u.shape}, expected {shape}")
                if not np.isfinite(u).all():
                    raise ValueError(f"action for {a} is not finite: {u.tolist()}")
                parts.append(u)
            if self.homogeneous:
                U = np.array(parts)
        if self.homogeneous:
            return self._apply(U[None])[0].reshape(-1), self._last_proj[0]
        proj = np.zeros(len(self.names), dtype=bool)
        for i, u in enumerate(parts):
            u = u.copy()
            if self.normalize:
                u *= self.bounds[i]
            proj[i] = project_to_ball(u[None], self.bounds[i : i + 1])[0]
            parts[i] = u
        return np.concatenate(parts), proj

    # -- vector API: an array (B, N, m) ------------------------------------
    def from_array(self, actions: Any, num_envs: int) -> tuple[np.ndarray, np.ndarray]:
        """``(U, projected)`` for actions ``(B, N, m)``: flat inputs ``(B, N m)`` and flags ``(B, N)``."""
        if not self.homogeneous:
            raise ValueError("array actions need one input dimension for every agent")
        m = self.shapes[0][0]
        N = len(self.names)
        try:
            U = np.array(actions, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"actions are not a numeric array of shape ({num_envs}, {N}, {m})") from exc
        if U.shape != (num_envs, N, m):
            raise ValueError(f"actions have shape {U.shape}, expected ({num_envs}, {N}, {m}) (copies, agents, inputs)")
        proj = np.empty((num_envs, N), dtype=bool)
        flat = U.reshape(num_envs * N, m)
        code = self._fast(flat, self.bounds, self._tol_sq, self.normalize, proj.reshape(-1)) if U.size else -1
        if code >= 0:
            b, i = divmod(code, N)
            raise ValueError(f"action for copy {b}, {self.names[i]} is not finite: {U[b, i].tolist()}")
        if code == -2:
            U = self._apply(U)
            proj = self._last_proj
        return U.reshape(num_envs, N * m), proj

    def _apply(self, U: np.ndarray) -> np.ndarray:
        if self.normalize:
            U *= self.bounds[:, None]
        bound = np.broadcast_to(self.bounds, U.shape[:2])
        self._last_proj = project_to_ball(U, bound)
        return U


def action_box(env: Any, agent: str, limit: float | None) -> np.ndarray:
    """Upper corner of the action box of ``agent``, ``min(high, limit)`` per component (env units)."""
    high = np.asarray(env.action_space(agent).high, dtype=float)
    return high if limit is None else np.minimum(high, float(limit))


def predict_in_box(model: Any, observations: dict[str, np.ndarray], agents: list[str], env: Any,
                   action_limit: float | None, normalize: Any = None,
                   deterministic: bool = True) -> dict[str, np.ndarray]:
    """One batched ``model.predict`` for ``agents`` (parameter sharing), mapped to env units.

    The observations are stacked as float32, normalised by ``normalize.normalize_obs``
    if given, the model's actions in ``[-1, 1]`` are clipped and scaled by
    :func:`action_box` (what :class:`~dnmpc_gym.envs.wrappers.ScaleActions` does in training).
    """
    obs = np.stack([observations[a] for a in agents]).astype(np.float32)
    if normalize is not None:
        obs = normalize.normalize_obs(obs)
    act, _ = model.predict(obs, deterministic=deterministic)
    act = np.clip(np.asarray(act, dtype=float), -1.0, 1.0)
    return {a: act[k] * action_box(env, a, action_limit) for k, a in enumerate(agents)}
