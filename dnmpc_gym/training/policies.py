"""Policies by name for ``dnmpc-gym evaluate --policies`` and ``demos``, and learned SB3 policies.

All of them answer :class:`dnmpc_gym.policies.Policy` (``reset(env, seed)``,
``policy(observations, env) -> {agent: action}`` in env units, ``stats()``).
Names used by :func:`make_policy`:

* ``dnmpc`` — :class:`~dnmpc_gym.policies.DNMPCPolicy`, the reference controller;
* ``ppo:PATH`` / ``sac:PATH`` — :class:`SB3Policy`, a trained run directory
  (or its ``model.zip`` / a checkpoint), deterministic (mean action);
* ``random`` — :class:`~dnmpc_gym.policies.RandomPolicy`, uniform on the RL
  policy's action box (``u~`` capped at ``action_limit``, 4 by default, as in training);
* ``greedy`` — :class:`~dnmpc_gym.policies.GreedyPolicy`, a go-to-goal
  proportional controller that ignores every constraint (a sanity baseline
  and a demo source that needs no solver).

``filter:NAME`` is not a policy: the evaluator runs ``NAME`` inside
``SafetyFilterWrapper``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.envs.actions import action_box, predict_in_box
from dnmpc_gym.policies import (
    DNMPCPolicy,
    GreedyPolicy,
    Policy,
    PolicyBase,
    RandomPolicy,
    Timed,
)
from dnmpc_gym.training.fast_actor import FastActor
from dnmpc_gym.training.normalization import load_normalization
from dnmpc_gym.training.run_files import load_config, vecnormalize_path

__all__ = ["Policy", "RandomPolicy", "GreedyPolicy", "DNMPCPolicy", "SB3Policy", "make_policy", "has_dnmpc",
           "Timed"]


def has_dnmpc() -> bool:
    """Whether the DNMPC reference is available (always, since the controllers landed)."""
    return True


class SB3Policy(PolicyBase):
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
    agents (parameter sharing). An in-memory model: :meth:`from_model`.

    Args:
        path: run directory, its ``model.zip``, or a checkpoint
            ``checkpoints/model_<steps>_steps.zip`` (its VecNormalize file is used).
        deterministic: mean action (default) or a sample.
    """

    name = "sb3"

    def __init__(self, path: str | Path, deterministic: bool = True) -> None:
        import torch
        from stable_baselines3 import PPO, SAC

        torch.set_num_threads(1)
        p = Path(path)
        model_path = p / "model.zip" if p.is_dir() else p
        if not model_path.exists():
            raise FileNotFoundError(f"no SB3 model at {model_path}")
        record = load_config(model_path)
        self.config: dict[str, Any] = record.get("config", record)
        algo = self.config.get("algo", "ppo")
        vn_path = vecnormalize_path(model_path).with_suffix(".npz")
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
        self.padding = _padding(record.get("obs_padding"))
        self.prior = _prior(self.padding, record.get("prior"))
        self.actor = FastActor(self.model)

    @classmethod
    def from_model(cls, model: Any, vecnorm: Any = None, action_limit: float | None = 4.0,
                   deterministic: bool = True, padding: Any = None, prior: Any = None) -> SB3Policy:
        """A policy from an SB3 model in memory (acting in ``[-1, 1]^m``) and its ``VecNormalize``, if any.

        ``action_limit`` is the cap used in training (env units), as in
        :class:`~dnmpc_gym.envs.wrappers.ScaleActions`; ``prior`` a
        :class:`~dnmpc_gym.training.residual.PotentialFieldPrior` for a residual model (needs ``padding``).
        """
        self = cls.__new__(cls)
        self.model, self.vecnorm, self.action_limit, self.deterministic = model, vecnorm, action_limit, deterministic
        self.padding = padding
        if prior is not None and padding is None:
            raise ValueError("a residual SB3Policy (prior given) needs the observation padding the prior reads")
        self.prior = prior
        self.actor = FastActor(model)
        self.algo = type(model).__name__.lower()
        self.config = {"algo": self.algo, "action_limit": action_limit, "normalize": vecnorm is not None}
        self.name = f"{self.algo}:memory"
        return self

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        base = env.unwrapped
        agents = [a for a in base.possible_agents if a in observations and a in env.agents]
        if self.padding is not None and self.prior is not None and agents:
            # a residual run on padded observations: the padded rows go to the network and the prior as
            # one array (what pad_dict would give, row by row)
            sc = base.scenario
            rows = self.padding.pad(np.stack([observations[a] for a in agents]), sc.n_agents, len(sc.obstacles),
                                    float(base.t), float(sc.duration))
            return self._residual_rows(rows, agents, env)
        if self.padding is not None:  # a run trained on several team shapes and/or with the time feature
            observations = self.padding.pad_dict({a: observations[a] for a in agents}, env)
        if self.prior is not None:  # a residual policy: the prior's action plus the network's
            return self._residual(observations, agents, env)
        return predict_in_box(self.actor, observations, agents, env, self.action_limit, self.vecnorm,
                              self.deterministic)

    def _residual(self, observations: dict[str, np.ndarray], agents: list[str], env: Any) -> dict[str, np.ndarray]:
        if not agents:
            return {}
        return self._residual_rows(np.stack([observations[a] for a in agents]), agents, env)

    def _residual_rows(self, rows: np.ndarray, agents: list[str], env: Any) -> dict[str, np.ndarray]:
        """The residual policy's actions for the observation rows ``(M, width)`` of ``agents`` (env units)."""
        from dnmpc_gym.training.residual import residual_action

        obs = np.asarray(rows, dtype=np.float32)  # read only below (normalised into a new array)
        net_in = self.vecnorm.normalize_obs(obs) if self.vecnorm is not None else obs
        res, _ = self.actor.predict(net_in, deterministic=self.deterministic)
        act = residual_action(self.prior, obs, np.clip(np.asarray(res, float), -1.0, 1.0), self._high(env, agents))
        return {a: act[k] for k, a in enumerate(agents)}

    def _high(self, env: Any, agents: list[str]) -> np.ndarray:
        """``(M, m)``: :func:`action_box` of each agent, kept while the agents' action spaces are the same
        objects (a forecast asks for them at every horizon step)."""
        spaces = [env.action_space(a) for a in agents]
        hit = self.__dict__.get("_high_cache")
        if (hit is not None and hit[0] == agents and len(hit[1]) == len(spaces)
                and all(x is y for x, y in zip(hit[1], spaces, strict=True))):
            return hit[2]
        high = np.stack([action_box(env, a, self.action_limit) for a in agents])
        high.flags.writeable = False
        self._high_cache = (list(agents), spaces, high)
        return high


def _prior(padding: Any, spec: dict[str, Any] | None) -> Any:
    if not spec:
        return None
    if padding is None:
        raise ValueError(f"a run with prior {spec!r} must record its observation padding (obs_padding)")
    from dnmpc_gym.training.residual import make_prior

    return make_prior(padding, spec)


def _padding(spec: dict[str, Any] | None) -> Any:
    if not spec:
        return None
    from dnmpc_gym.training.mixed_shapes import ObservationPadding

    return ObservationPadding(**spec)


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


