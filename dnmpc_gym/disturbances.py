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

The adversarial models (:class:`Adversarial`; ``"worst_case"`` and
``"adversarial:<mode>"``) depend on the scenario's geometry: the simulator
calls :meth:`Disturbance.bind` with the scenario once, before sampling
(a no-op for the other models).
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
    "Adversarial",
    "ADVERSARIAL_MODES",
    "DISTURBANCE_NAMES",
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

    #: ``True`` when :meth:`bind` must see each copy's own scenario before sampling it (a batched
    #: engine whose copies draw their own scenarios then binds copy by copy).
    needs_scenario: bool = False

    def norm_bound(self, w_tilde: float, state_dim: int) -> float:
        """Largest ``||w_i||`` this model produces for an agent with bound ``w_tilde``."""
        return float(w_tilde)

    def bind(self, scenario: Any) -> None:
        """Called once by the simulator with the scenario before any sample (a no-op by default).

        Models that need the geometry (obstacles, workspace, neighbour sets,
        radii) keep what they need here; a new scenario (e.g. a fresh random
        one at reset) calls it again.
        """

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


#: Directions of :class:`Adversarial`: which clearance each agent's push decreases.
ADVERSARIAL_MODES: tuple[str, ...] = (
    "toward_agents",
    "toward_obstacles",
    "toward_boundary",
    "away_from_neighbours",
    "lateral",
    "rotation",
    "worst_case",
)

_MODE_SPECS: dict[str, tuple[int, ...]] = {
    "toward_agents": (0,),
    "away_from_neighbours": (1,),
    "toward_obstacles": (2,),
    "toward_boundary": (3,),
    "lateral": (0, 1, 2, 3),
    "rotation": (0, 1, 2, 3),
    "worst_case": (0, 1, 2, 3),
}

# Shrinks a unit direction times w~ so that rounding can never put ||w|| above w~.
_INSIDE = 1.0 - 8 * np.finfo(float).eps


class Adversarial(Disturbance):
    """State-dependent worst-case pushes of norm ``w~_i`` (exactly at the bound, never above).

    Each agent's disturbance has norm ``w~_i`` (up to a relative ``1e-15``
    below it) and points where it decreases a clearance fastest: the
    position gradient of the smallest clearance among the chosen specs
    (``clearance = sign * (distance - bound)`` of
    :mod:`dnmpc_gym.constraints`, evaluated on the current states of all
    agents):

    * ``toward_agents``: toward the agent with the smallest collision clearance;
    * ``toward_obstacles``: toward the obstacle with the smallest clearance;
    * ``toward_boundary``: outward, toward the workspace boundary;
    * ``away_from_neighbours``: away from the neighbour with the smallest
      connectivity clearance;
    * ``worst_case``: per agent, the direction of its smallest clearance over
      all four specs;
    * ``lateral`` (models with a heading): perpendicular to the heading, on the
      side of the worst-case direction (a unicycle cannot resist it by braking);
    * ``rotation`` (models with a heading): all of ``w~`` on the heading rate,
      turning the agent toward its worst-case direction.

    When the chosen specs have nothing to check for an agent (no obstacle, no
    neighbour) it is pushed in the ``worst_case`` direction instead. Pushes
    act on the position components (``lateral``, the first ``n``) or the
    first angle (``rotation``).

    Needs :meth:`bind` (the simulator calls it) and the whole team in one
    call, i.e. agents with one dynamics model (``ValueError`` otherwise).
    Vectorised over agents.
    """

    name = "adversarial"
    state_dependent = True
    needs_scenario = True

    def __init__(self, mode: str = "worst_case") -> None:
        if mode not in ADVERSARIAL_MODES:
            raise ValueError(f"unknown adversarial mode {mode!r}; choose one of {list(ADVERSARIAL_MODES)}")
        self.mode = mode
        self._geometry: dict[str, Any] | None = None
        self._cache: dict[int, tuple[Any, dict[str, Any]]] = {}

    def bind(self, scenario: Any) -> None:
        hit = self._cache.get(id(scenario))
        if hit is not None and hit[0] is scenario:
            self._geometry = hit[1]
            return
        self._bind(scenario)
        if len(self._cache) >= 256:
            self._cache.clear()
        self._cache[id(scenario)] = (scenario, self._geometry)

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_cache"] = {}
        return state

    def _bind(self, scenario: Any) -> None:
        cs = scenario.constraint_set()
        dyn = scenario.dynamics
        if len({repr(d.to_dict()) for d in dyn}) != 1:
            raise ValueError(
                f"disturbance 'adversarial:{self.mode}' needs agents with one dynamics model "
                f"(it pushes from the whole team's state), got {sorted({repr(d) for d in dyn})}"
            )
        angles = dyn[0].angle_indices
        if self.mode in ("lateral", "rotation") and not angles:
            raise ValueError(
                f"disturbance 'adversarial:{self.mode}' pushes on the heading, but {scenario.agent_names[0]} "
                f"has {dyn[0]!r}, which has no heading"
            )
        self._geometry = {
            "n": scenario.position_dim,
            "names": scenario.agent_names,
            "radii": cs.radii,
            "sensing": cs.sensing_ranges,
            "mask": cs.neighbour_mask,
            "obst": cs.obstacle_centres,
            "obst_r": cs.obstacle_radii,
            "centre": cs.workspace_centre,
            "ws_r": cs.workspace_radius,
            "angle": angles[0] if angles else None,
        }

    def directions(self, x: np.ndarray, mode: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(clearance, direction)``: each agent's smallest clearance among the mode's specs (m)
        and the unit position direction ``(N, n)`` that decreases it fastest."""
        g = self._geometry
        if g is None:
            raise RuntimeError(
                f"disturbance 'adversarial:{self.mode}' is not bound to a scenario: call bind(scenario) first "
                "(the simulator does)"
            )
        mode = mode or self.mode
        n = g["n"]
        x = np.asarray(x, dtype=float)
        N = x.shape[0]
        if N != len(g["radii"]):
            raise ValueError(
                f"disturbance 'adversarial:{self.mode}' got {N} agent states, the bound scenario has "
                f"{len(g['radii'])} agents"
            )
        P = x[:, :n]
        r = g["radii"]
        cols_c, cols_d = [], []
        inf = np.inf
        # agents (keep out): toward j
        D = P[:, None, :] - P[None, :, :]
        d = np.sqrt(np.einsum("ijk,ijk->ij", D, D))
        ca = d - (r[:, None] + r[None, :])
        np.fill_diagonal(ca, inf)
        cols_c.append(ca)
        cols_d.append(-D)
        # neighbours (keep in): away from j
        cn = np.where(g["mask"], g["sensing"][:, None] - d, inf)
        cols_c.append(cn)
        cols_d.append(D)
        # obstacles (keep out): toward the centre
        DO = P[:, None, :] - g["obst"][None, :, :]
        do = np.sqrt(np.einsum("ijk,ijk->ij", DO, DO))
        cols_c.append(do - (r[:, None] + g["obst_r"][None, :]))
        cols_d.append(-DO)
        # boundary (keep in): outward
        DB = P - g["centre"]
        cols_c.append(((g["ws_r"] - r) - np.sqrt(np.einsum("ik,ik->i", DB, DB)))[:, None])
        cols_d.append(DB[:, None, :])
        specs = _MODE_SPECS[mode]
        C = np.concatenate([cols_c[k] for k in specs], axis=1)
        V = np.concatenate([cols_d[k] for k in specs], axis=1)
        if C.shape[1] == 0 or not np.isfinite(C).any(axis=1).all():
            if mode != "worst_case":  # nothing to push toward for some agent: worst case for those
                cw, vw = self.directions(x, "worst_case")
                if C.shape[1] == 0:
                    return cw, vw
                cm, vm = self._pick(C, V)
                none = ~np.isfinite(C).any(axis=1)
                return np.where(none, cw, cm), np.where(none[:, None], vw, vm)
        return self._pick(C, V)

    @staticmethod
    def _pick(C: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        N = C.shape[0]
        arg = np.argmin(C, axis=1)
        rows = np.arange(N)
        v = V[rows, arg]
        norm = np.sqrt(np.einsum("ik,ik->i", v, v))
        unit = np.zeros_like(v)
        ok = norm > 0
        unit[ok] = v[ok] / norm[ok, None]
        unit[~ok, 0] = 1.0  # coincident points: any direction decreases the clearance equally
        return C[rows, arg], unit

    def sample(self, rng, t, x, w_tilde, agent_names=()):  # noqa: D102
        x = np.asarray(x, dtype=float)
        wt = np.asarray(w_tilde, dtype=float) * _INSIDE
        _, u = self.directions(x)
        out = np.zeros_like(x)
        n = self._geometry["n"]
        if self.mode in ("lateral", "rotation"):
            a = self._geometry["angle"]
            heading = np.stack([np.cos(x[:, a]), np.sin(x[:, a])], axis=1)
            cross = heading[:, 0] * u[:, 1] - heading[:, 1] * u[:, 0]
            side = np.where(cross >= 0, 1.0, -1.0)
            if self.mode == "rotation":
                out[:, a] = side * wt
            else:
                out[:, 0] = -heading[:, 1] * side * wt
                out[:, 1] = heading[:, 0] * side * wt
            return out
        out[:, :n] = u * wt[:, None]
        return out

    def __repr__(self) -> str:
        return f"Adversarial({self.mode!r})"


_NAMED: dict[str, type[Disturbance]] = {
    "paper": PaperSinusoid,
    "ball": UniformBall,
    "uniform": UniformBall,
    "zero": ZeroDisturbance,
    "none": ZeroDisturbance,
}


#: Every disturbance name :func:`make_disturbance` accepts.
DISTURBANCE_NAMES: tuple[str, ...] = (*sorted(_NAMED), "worst_case", *(f"adversarial:{m}" for m in ADVERSARIAL_MODES))


def make_disturbance(spec: Disturbance | str | Callable | None) -> Disturbance:
    """``"paper"``, ``"ball"``, ``"zero"``/``None``, ``"worst_case"``, ``"adversarial:<mode>"``
    (:data:`ADVERSARIAL_MODES`), a :class:`Disturbance`, or a callable."""
    if spec is None:
        return ZeroDisturbance()
    if isinstance(spec, Disturbance):
        return spec
    if isinstance(spec, str):
        if spec == "worst_case":
            return Adversarial("worst_case")
        if spec.startswith("adversarial:") and spec.split(":", 1)[1] in ADVERSARIAL_MODES:
            return Adversarial(spec.split(":", 1)[1])
        if spec not in _NAMED:
            raise ValueError(
                f"unknown disturbance {spec!r}; choose one of {list(DISTURBANCE_NAMES)} or pass a callable"
            )
        return _NAMED[spec]()
    if callable(spec):
        return CallableDisturbance(spec)
    raise TypeError(f"cannot make a disturbance from {type(spec).__name__}")
