"""Policies that act on ``navigation_v0`` in env units, for evaluation and demos.

Every policy has ``reset(env, seed)`` (called after ``env.reset``),
``act(env, observations) -> {agent: action}`` (raw env units, e.g. ``[v,
omega]`` in m/s and rad/s) and ``stats() -> dict``. ``env`` is the (possibly
wrapped) PettingZoo env; controllers read ``env.state()`` and the scenario
through ``env.unwrapped`` and never its internals.

Names used by ``dnmpc-gym evaluate --policies`` (:func:`make_policy`):

* ``dnmpc`` — :class:`DNMPCPolicy`, the reference controller
  (``dnmpc_gym.controllers.DNMPC``, imported lazily);
* ``ppo:PATH`` / ``sac:PATH`` — :class:`SB3Policy`, a trained run directory
  (or its ``model.zip`` / a checkpoint), deterministic (mean action);
* ``random`` — :class:`RandomPolicy`, uniform on the RL policy's action box
  (``u~`` capped at ``action_limit``, 4 by default, as in training);
* ``greedy`` — :class:`GreedyPolicy`, a go-to-goal proportional controller
  that ignores every constraint (a sanity baseline and a demo source that
  needs no solver).

``filter:NAME`` is not a policy: the evaluator runs ``NAME`` inside
``SafetyFilterWrapper``.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.training.normalization import load_normalization

__all__ = ["Policy", "RandomPolicy", "GreedyPolicy", "DNMPCPolicy", "SB3Policy", "make_policy",
           "has_dnmpc"]


class Policy:
    """Base class: a decentralised policy over all agents of one env."""

    name = "policy"

    def reset(self, env: Any, seed: int | None = None) -> None:
        """Called after every ``env.reset``."""

    def act(self, env: Any, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def stats(self) -> dict[str, Any]:
        return {}


def _action_box(env: Any, agent: str, limit: float | None) -> np.ndarray:
    high = np.asarray(env.action_space(agent).high, dtype=float)
    return high if limit is None else np.minimum(high, float(limit))


class RandomPolicy(Policy):
    """Uniform actions on ``[-high, high]``, ``high = min(u~, action_limit)``; seeded per episode."""

    name = "random"

    def __init__(self, action_limit: float | None = 4.0) -> None:
        self.action_limit = action_limit
        self.rng = np.random.default_rng(0)

    def reset(self, env: Any, seed: int | None = None) -> None:
        self.rng = np.random.default_rng(seed)

    def act(self, env: Any, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out = {}
        for a in env.agents:
            high = _action_box(env, a, self.action_limit)
            out[a] = self.rng.uniform(-high, high)
        return out


class GreedyPolicy(Policy):
    """Drive straight at the goal, ignoring every constraint (unicycle or single integrator).

    Unicycle: ``v = k_v d cos(alpha)``, ``omega = k_w alpha`` with ``d`` the
    distance to the goal and ``alpha`` the bearing error; single integrator:
    ``u = -k_v e``. Saturated at ``action_limit``.
    """

    name = "greedy"

    def __init__(self, k_v: float = 1.0, k_w: float = 3.0, action_limit: float | None = 4.0) -> None:
        self.k_v, self.k_w, self.action_limit = float(k_v), float(k_w), action_limit

    def act(self, env: Any, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        base = env.unwrapped
        sc = base.scenario
        out = {}
        for i, a in enumerate(base.possible_agents):
            if a not in env.agents:
                continue
            x = base.agent_states()[i]
            dyn = sc.dynamics[i]
            goal = sc.agents[i].goal
            high = _action_box(env, a, self.action_limit)
            n = dyn.position_dim
            delta = np.asarray(goal[:n]) - x[:n]
            if dyn.input_dim == 2 and dyn.state_dim == 3:  # unicycle
                d = float(np.linalg.norm(delta))
                alpha = float(np.arctan2(delta[1], delta[0]) - x[2]) if d > 1e-9 else 0.0
                alpha = (alpha + np.pi) % (2 * np.pi) - np.pi
                u = np.array([self.k_v * d * np.cos(alpha), self.k_w * alpha])
            else:
                u = self.k_v * delta
            out[a] = np.clip(u, -high, high)
        return out


def has_dnmpc() -> bool:
    """Whether ``dnmpc_gym.controllers.DNMPC`` exists yet (it is built in parallel)."""
    try:
        import dnmpc_gym.controllers as c
    except ImportError:  # pragma: no cover
        return False
    return hasattr(c, "DNMPC")


class DNMPCPolicy(Policy):
    """The reference DNMPC (``dnmpc_gym.controllers.DNMPC(scenario, **config)``).

    The controller is rebuilt when the env's scenario changes (the random
    scenario draws a new one every episode) and ``reset()`` otherwise.
    """

    name = "dnmpc"

    def __init__(self, **config: Any) -> None:
        if not has_dnmpc():
            raise RuntimeError("dnmpc_gym.controllers.DNMPC is not available in this checkout")
        self.config = config
        self.controller: Any = None
        self._scenario: Any = None
        self._stats: list[dict[str, Any]] = []

    def reset(self, env: Any, seed: int | None = None) -> None:
        from dnmpc_gym.controllers import DNMPC

        sc = env.unwrapped.scenario
        if self.controller is None or not (sc is self._scenario or sc == self._scenario):
            if self.controller is not None:
                self._stats.append(self._controller_stats())
            self.controller = DNMPC(sc, **self.config)
            self._scenario = sc
        self.controller.reset()

    def act(self, env: Any, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        state = env.state()
        t = float(env.unwrapped.t)
        actions = self.controller.act(state, t)
        if hasattr(env, "proposed_plans"):  # behind a SafetyFilterWrapper: hand over the whole plans
            env.proposed_plans = {
                a: p.inputs for a, p in zip(env.unwrapped.possible_agents, self.controller.plans, strict=True)
                if p is not None
            }
        return {a: np.asarray(actions[a], dtype=float) for a in env.agents}

    def _controller_stats(self) -> dict[str, Any]:
        try:
            return dict(self.controller.stats())
        except Exception:  # pragma: no cover - optional API
            return {}

    def stats(self) -> dict[str, Any]:
        return self._controller_stats() if self.controller is not None else {}


class SB3Policy(Policy):
    """A trained SB3 policy from a run directory (``model.zip``, ``vecnormalize.npz``, ``config.json``).

    Trust: the normalisation statistics are read from ``vecnormalize.npz``
    (arrays, ``allow_pickle=False``); a ``vecnormalize.pkl`` is never loaded
    (convert a trusted one with
    :func:`dnmpc_gym.training.normalization.convert_pickle`). ``model.zip`` is
    loaded by SB3: the weights with ``torch.load(weights_only=True)``, but the
    zip's ``data`` JSON holds cloudpickled objects that SB3 unpickles, so a
    ``model.zip`` from an untrusted directory can run code.

    Observations are normalised with the saved statistics (not updated), the
    mean action is taken (``deterministic=True``) and scaled back to env
    units with the run's ``action_limit``. One batched forward pass serves all
    agents (parameter sharing).

    Args:
        path: run directory, its ``model.zip``, or a checkpoint
            ``checkpoints/model_<steps>_steps.zip`` (its VecNormalize file is used).
        deterministic: mean action (default) or a sample.
    """

    name = "sb3"

    def __init__(self, path: str | Path, deterministic: bool = True) -> None:
        import torch
        from stable_baselines3 import PPO, SAC

        from dnmpc_gym.training.train import load_config

        torch.set_num_threads(1)
        p = Path(path)
        model_path = p / "model.zip" if p.is_dir() else p
        if not model_path.exists():
            raise FileNotFoundError(f"no SB3 model at {model_path}")
        record = load_config(model_path)
        self.config: dict[str, Any] = record.get("config", record)
        algo = self.config.get("algo", "ppo")
        vn_path = model_path.parent / "vecnormalize.npz"
        m = __import__("re").search(r"model_(\d+)_steps\.zip$", model_path.name)
        if m:
            vn_path = model_path.parent / f"model_vecnormalize_{m.group(1)}_steps.npz"
        self.vecnorm = None
        if self.config.get("normalize", True):
            if not vn_path.exists():
                pkl = vn_path.with_suffix(".pkl")
                hint = (f"; only the pickle {pkl} exists, which is never loaded here (a pickle runs code). "
                        f"If you trust it, convert it once with "
                        f"dnmpc_gym.training.normalization.convert_pickle({str(pkl)!r})") if pkl.exists() else ""
                raise FileNotFoundError(
                    f"model {model_path} was trained with VecNormalize but {vn_path} is missing{hint}")
            self.vecnorm = load_normalization(vn_path)
        self.model = {"ppo": PPO, "sac": SAC}[algo].load(str(model_path), device="cpu")
        self.algo = algo
        self.name = f"{algo}:{p}"
        self.action_limit = self.config.get("action_limit")
        self.deterministic = deterministic

    def act(self, env: Any, observations: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        agents = [a for a in env.unwrapped.possible_agents if a in observations and a in env.agents]
        obs = np.stack([observations[a] for a in agents]).astype(np.float32)
        if self.vecnorm is not None:
            obs = self.vecnorm.normalize_obs(obs)
        act, _ = self.model.predict(obs, deterministic=self.deterministic)
        act = np.clip(act, -1.0, 1.0)
        return {a: act[k].astype(float) * _action_box(env, a, self.action_limit) for k, a in enumerate(agents)}


def make_policy(spec: str, action_limit: float | None = 4.0, dnmpc_config: dict[str, Any] | None = None) -> Policy:
    """A policy from its ``--policies`` name (without the ``filter:`` prefix)."""
    kind, _, arg = spec.partition(":")
    if kind == "random":
        return RandomPolicy(action_limit=action_limit)
    if kind == "greedy":
        return GreedyPolicy(action_limit=action_limit)
    if kind == "dnmpc":
        return DNMPCPolicy(**(dnmpc_config or {}))
    if kind in ("ppo", "sac", "sb3"):
        if not arg:
            raise ValueError(f"policy {spec!r} needs a path: {kind}:RUN_DIR")
        pol = SB3Policy(arg)
        if kind != "sb3" and pol.algo != kind:
            raise ValueError(f"{arg} holds a {pol.algo} model, not {kind}")
        return pol
    raise ValueError(f"unknown policy {spec!r}: use dnmpc, random, greedy, ppo:PATH or sac:PATH "
                     "(each optionally prefixed by filter:)")


class Timed:
    """Wall-clock of a block, in milliseconds (``with Timed() as t: ...; t.ms``)."""

    def __enter__(self) -> Timed:
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.ms = (time.perf_counter() - self._t0) * 1e3
