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

from typing import Any

import numpy as np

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


class ActionChecker:
    """Validates and projects the actions of one team (see the module docstring).

    Args:
        names: the agents' names; input_dims: ``m`` per agent;
        bounds: ``u~`` per agent; normalize: normalised actions.
    """

    def __init__(self, names: tuple[str, ...], input_dims: list[int], bounds: np.ndarray, normalize: bool) -> None:
        self.names = tuple(names)
        self.shapes = [(int(m),) for m in input_dims]
        self.bounds = np.asarray(bounds, dtype=float)
        self.normalize = bool(normalize)
        self.homogeneous = len(set(self.shapes)) == 1
        self.uo = np.concatenate([[0], np.cumsum(input_dims)]).astype(int)
        self.alive = frozenset(self.names)
        self._tol_sq = (self.bounds * (1 + _TOL)) ** 2
        self._no_proj = np.zeros(len(self.names), dtype=bool)
        self._m = self.shapes[0] if self.homogeneous else None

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
            if U is not None and U.shape == (len(self.names), *self._m):
                V = U * self.bounds[:, None] if self.normalize else U
                sq = np.add.reduce(V * V, axis=1)
                inside = sq <= self._tol_sq
                if inside.all():  # the common case: finite, in the ball
                    return V.reshape(-1), self._no_proj
                if np.isfinite(sq).all():  # finite, some outside: project them
                    proj = ~inside
                    V[proj] *= (self.bounds[proj] / np.sqrt(sq[proj]))[:, None]
                    return V.reshape(-1), proj
                if np.isfinite(U).all():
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
        fin = np.isfinite(U).all(axis=2)
        if not fin.all():
            b, i = (int(v) for v in np.argwhere(~fin)[0])
            raise ValueError(f"action for copy {b}, {self.names[i]} is not finite: {U[b, i].tolist()}")
        U = self._apply(U)
        return U.reshape(num_envs, N * m), self._last_proj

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
