"""An SB3 ``VecEnv`` over copies of a PettingZoo parallel env, one slot per agent (the per-copy stack).

Training on ``navigation_v0`` without the safety filter uses the batched
engine instead (:class:`~dnmpc_gym.training.engine_vec_env.EngineVecEnv`, same
slots and conventions); this per-copy adapter serves any PettingZoo parallel
env, and the filter in the loop (``SafetyFilterWrapper`` runs per copy).

Parameter sharing: every agent of every env copy is one slot of a single
Stable-Baselines3 ``VecEnv``, so one policy sees each agent's observation as a
sample. With ``C`` copies of an env with ``N`` agents the ``VecEnv`` has
``C * N`` slots and **agent k of copy c is slot ``c * N + k``** (agents in
``possible_agents`` order). Observations ``(C*N, obs_dim)``, rewards
``(C*N,)``, dones ``(C*N,)`` and infos (a list of ``C*N`` dicts) all follow
that layout.

Why our own adapter and not SuperSuit
-------------------------------------
We tried the route the PettingZoo tutorials use,
``supersuit.pettingzoo_env_to_vec_env_v1`` + ``concat_vec_envs_v1(...,
base_class="stable_baselines3")``, with SuperSuit 3.11, SB3 2.9, PettingZoo
1.27 and Gymnasium 1.4 on ``navigation_v0``. It steps, but:

1. ``PPO(..., seed=s)`` crashes: SB3 calls ``env.seed(s)``, which
   ``SB3VecEnvWrapper`` forwards to ``ConcatVecEnv``, which has no ``seed``
   (``AttributeError: 'ConcatVecEnv' object has no attribute 'seed'``);
   ``SB3VecEnvWrapper.reset`` also drops SB3's stored seeds and options.
2. Copies are made by ``cloudpickle``-cloning one env instance. (This used to
   clone the RNG state too, so unseeded copies drew identical episodes;
   ``navigation_v0`` now gives an unpickled copy a fresh stream, and
   ``tests/test_clients.py`` checks that SuperSuit's copies differ.)
3. ``SB3VecEnvWrapper.step_wait`` folds truncation into ``done`` without
   setting ``infos[i]["TimeLimit.truncated"]``, so SB3 never bootstraps at a
   time limit and treats every truncation as a true termination (the bias
   discussed in PettingZoo #1126; the terminal observation itself only
   arrived with SuperSuit PR #233, after the SB3 2.0 fixes of PR #218).

1 and 3 are patchable, but the patches would sit on private SuperSuit classes
that have broken with every SB3/Gymnasium major release (SuperSuit #217,
#220, PR #206, PR #226). This module is ~200 lines we test ourselves
(``tests/test_training_vec_env.py``) instead.

Episode ends
------------
``navigation_v0`` ends an episode for all agents at once (a violated spec or
success terminates everyone; the step limit truncates everyone). When a copy's
episode ends, each of its slots reports ``done=True`` with
``infos[i]["terminal_observation"]`` (that agent's last observation) and
``infos[i]["TimeLimit.truncated"] = truncated and not terminated``; the copy is
reset at once and the returned observation is the first one of the next
episode (SB3's auto-reset convention). An env in which some agents finish
before others is rejected with a ``ValueError`` (no silent zero-padding).

Seeding: ``seed(s)`` makes the next ``reset()`` reset copy ``c`` with seed
``s + c``; later auto-resets are unseeded and continue each copy's own RNG, so
a seeded run is reproducible. Copies are built by calling the factory once per
copy (in the worker process when ``subprocess=True``), so they share no state.

Usage::

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.training.vec_env import MultiAgentVecEnv
    venv = MultiAgentVecEnv([lambda: navigation_v0.parallel_env(scenario="paper")] * 4,
                            subprocess=True)
    venv.seed(0)
    obs = venv.reset()                      # (4 * 3, 24) float32
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable, Sequence
from typing import Any

import cloudpickle
import gymnasium
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import (
    VecEnv,
    VecEnvIndices,
    VecEnvObs,
    VecEnvStepReturn,
)

__all__ = ["MultiAgentVecEnv", "ParallelEnvRunner"]

EnvFactory = Callable[[], Any]


class ParallelEnvRunner:
    """Steps one PettingZoo parallel env with arrays in ``possible_agents`` order.

    This is the per-copy logic of :class:`MultiAgentVecEnv`; it runs in the
    main process or inside a worker.

    Args:
        env: a PettingZoo ``ParallelEnv`` whose agents share one observation
            space and one action space.
    """

    def __init__(self, env: Any) -> None:
        self.env = env
        self.agents: list[str] = list(env.possible_agents)
        obs_spaces = [env.observation_space(a) for a in self.agents]
        act_spaces = [env.action_space(a) for a in self.agents]
        if any(s != obs_spaces[0] for s in obs_spaces) or any(s != act_spaces[0] for s in act_spaces):
            raise ValueError(
                "parameter sharing needs every agent to have the same observation and action "
                f"space; got {dict(zip(self.agents, obs_spaces, strict=True))} and "
                f"{dict(zip(self.agents, act_spaces, strict=True))}"
            )
        self.observation_space: gymnasium.spaces.Space = obs_spaces[0]
        self.action_space: gymnasium.spaces.Space = act_spaces[0]

    def _stack(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        missing = [a for a in self.agents if a not in obs]
        if missing:
            raise ValueError(f"env returned no observation for agents {missing}")
        return np.stack([np.asarray(obs[a], dtype=self.observation_space.dtype) for a in self.agents])

    def reset(self, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, list[dict]]:
        """Reset; returns observations ``(N, obs_dim)`` and per-agent infos."""
        obs, infos = self.env.reset(seed=seed, options=options or None)
        return self._stack(obs), [dict(infos.get(a, {})) for a in self.agents]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict], list[dict] | None]:
        """Step with ``actions`` of shape ``(N, act_dim)``; auto-reset when the episode ends.

        Returns ``(obs (N, obs_dim), rewards (N,) float32, dones (N,) bool, infos,
        reset_infos)``; ``reset_infos`` is ``None`` unless the copy was reset.
        """
        act = {a: actions[k] for k, a in enumerate(self.agents)}
        obs, rewards, terms, truncs, infos = self.env.step(act)
        done = np.array([bool(terms[a]) or bool(truncs[a]) for a in self.agents])
        if done.any() and not done.all():
            raise ValueError(
                "MultiAgentVecEnv needs all agents to finish together; after this step "
                f"{[a for a, d in zip(self.agents, done, strict=True) if d]} are done but "
                f"{[a for a, d in zip(self.agents, done, strict=True) if not d]} are not"
            )
        rew = np.array([rewards[a] for a in self.agents], dtype=np.float32)
        out_infos = [dict(infos.get(a, {})) for a in self.agents]
        if done.all():
            last = self._stack(obs)
            for k, a in enumerate(self.agents):
                out_infos[k]["terminal_observation"] = last[k]
                out_infos[k]["TimeLimit.truncated"] = bool(truncs[a]) and not bool(terms[a])
            next_obs, reset_infos = self.reset()
            return next_obs, rew, done, out_infos, reset_infos
        return self._stack(obs), rew, done, out_infos, None

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        return getattr(self.env, name)(*args, **kwargs)

    def get(self, name: str) -> Any:
        return getattr(self.env, name)

    def set(self, name: str, value: Any) -> None:
        setattr(self.env, name, value)

    def close(self) -> None:
        self.env.close()


def _worker(remote: Any, parent_remote: Any, factory_bytes: bytes) -> None:
    parent_remote.close()
    try:
        import torch

        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover
        pass
    runner = ParallelEnvRunner(cloudpickle.loads(factory_bytes)())
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "step":
                remote.send(runner.step(data))
            elif cmd == "reset":
                remote.send(runner.reset(*data))
            elif cmd == "spaces":
                remote.send((runner.observation_space, runner.action_space, len(runner.agents),
                             list(runner.agents), getattr(runner.env, "metadata", {}),
                             getattr(runner.env, "render_mode", None)))
            elif cmd == "call":
                name, args, kwargs = data
                remote.send(runner.call(name, *args, **kwargs))
            elif cmd == "get":
                remote.send(runner.get(data))
            elif cmd == "set":
                remote.send(runner.set(*data))
            elif cmd == "close":
                runner.close()
                remote.close()
                break
            else:  # pragma: no cover
                raise NotImplementedError(cmd)
    except KeyboardInterrupt:  # pragma: no cover
        pass
    except Exception as exc:  # send the error back rather than hang the parent
        try:
            remote.send(exc)
        except Exception:  # pragma: no cover
            pass
        raise


class _Remote:
    """A :class:`ParallelEnvRunner` in a subprocess, with the same methods."""

    def __init__(self, factory: EnvFactory, ctx: Any) -> None:
        self.remote, work_remote = ctx.Pipe()
        self.process = ctx.Process(
            target=_worker, args=(work_remote, self.remote, cloudpickle.dumps(factory)), daemon=True
        )
        self.process.start()
        work_remote.close()

    def send(self, cmd: str, data: Any = None) -> None:
        self.remote.send((cmd, data))

    def recv(self) -> Any:
        out = self.remote.recv()
        if isinstance(out, Exception):
            raise out
        return out

    def close(self) -> None:
        try:
            self.send("close")
        except (BrokenPipeError, EOFError):  # pragma: no cover
            pass
        self.process.join(timeout=5)
        if self.process.is_alive():  # pragma: no cover
            self.process.terminate()


class MultiAgentVecEnv(VecEnv):
    """SB3 ``VecEnv``: ``len(env_fns)`` parallel-env copies, one slot per agent.

    Args:
        env_fns: factories returning a PettingZoo ``ParallelEnv`` (called once
            per copy; in the worker process when ``subprocess=True``). All
            copies must have the same agents and spaces.
        subprocess: run each copy in its own process (``SubprocVecEnv``-style
            pipes); worth it when a step is expensive (e.g. with the safety
            filter), not for the bare env.
        start_method: multiprocessing start method (default ``"forkserver"``
            where available, else ``"spawn"``; ``fork`` is unsafe with torch
            threads).
    """

    def __init__(self, env_fns: Sequence[EnvFactory], subprocess: bool = False,
                 start_method: str | None = None) -> None:
        if not env_fns:
            raise ValueError("MultiAgentVecEnv needs at least one env factory")
        self.subprocess = bool(subprocess)
        self.n_copies = len(env_fns)
        if self.subprocess:
            if start_method is None:
                start_method = "forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn"
            ctx = mp.get_context(start_method)
            self._remotes = [_Remote(fn, ctx) for fn in env_fns]
            for r in self._remotes:
                r.send("spaces")
            specs = [r.recv() for r in self._remotes]
            obs_space, act_space, n_agents, agents, metadata, render_mode = specs[0]
            self._runners: list[ParallelEnvRunner] = []
        else:
            self._runners = [ParallelEnvRunner(fn()) for fn in env_fns]
            r0 = self._runners[0]
            specs = [(r.observation_space, r.action_space, len(r.agents), r.agents) for r in self._runners]
            obs_space, act_space, n_agents, agents = specs[0][:4]
            metadata = dict(getattr(r0.env, "metadata", {}))
            render_mode = getattr(r0.env, "render_mode", None)
        for c, spec in enumerate(specs[1:], start=1):
            if spec[0] != obs_space or spec[1] != act_space or spec[3] != agents:
                raise ValueError(f"env copy {c} has different agents or spaces from copy 0")
        self.agents: list[str] = list(agents)
        self.n_agents = int(n_agents)
        super().__init__(self.n_copies * self.n_agents, obs_space, act_space)
        self.metadata = {**metadata, **self.metadata}
        self.render_mode = render_mode
        self._actions: np.ndarray | None = None
        self._closed = False

    # -- index helpers ------------------------------------------------------
    def slot(self, copy: int, agent: int) -> int:
        """The slot of agent index ``agent`` in env copy ``copy``: ``copy * N + agent``."""
        return copy * self.n_agents + agent

    def _copies_of(self, indices: VecEnvIndices) -> list[int]:
        slots = self._get_indices(indices)
        return [int(i) // self.n_agents for i in slots]

    # -- VecEnv API -----------------------------------------------------------
    def reset(self) -> VecEnvObs:
        seeds = [self._seeds[self.slot(c, 0)] for c in range(self.n_copies)]
        options = [self._options[self.slot(c, 0)] for c in range(self.n_copies)]
        if self.subprocess:
            for c, r in enumerate(self._remotes):
                r.send("reset", (seeds[c], options[c]))
            results = [r.recv() for r in self._remotes]
        else:
            results = [run.reset(seeds[c], options[c]) for c, run in enumerate(self._runners)]
        self.reset_infos = [info for _, infos in results for info in infos]
        self._reset_seeds()
        self._reset_options()
        return np.concatenate([obs for obs, _ in results], axis=0)

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Copy ``c`` is reset with ``seed + c`` at the next :meth:`reset`."""
        if seed is None:
            seed = int(np.random.default_rng().integers(0, 2**31 - 1))
        self._seeds = [seed + i // self.n_agents for i in range(self.num_envs)]
        return [seed + c for c in range(self.n_copies)]

    def step_async(self, actions: np.ndarray) -> None:
        actions = np.asarray(actions)
        if actions.shape[0] != self.num_envs:
            raise ValueError(f"expected {self.num_envs} actions (copies x agents), got shape {actions.shape}")
        self._actions = actions
        if self.subprocess:
            for c, r in enumerate(self._remotes):
                r.send("step", actions[c * self.n_agents : (c + 1) * self.n_agents])

    def step_wait(self) -> VecEnvStepReturn:
        assert self._actions is not None, "step_wait() without step_async()"
        if self.subprocess:
            results = [r.recv() for r in self._remotes]
        else:
            N = self.n_agents
            results = [run.step(self._actions[c * N : (c + 1) * N]) for c, run in enumerate(self._runners)]
        self._actions = None
        obs = np.concatenate([res[0] for res in results], axis=0)
        rewards = np.concatenate([res[1] for res in results], axis=0)
        dones = np.concatenate([res[2] for res in results], axis=0)
        infos: list[dict[str, Any]] = []
        for c, res in enumerate(results):
            infos.extend(res[3])
            if res[4] is not None:
                for k, info in enumerate(res[4]):
                    self.reset_infos[self.slot(c, k)] = info
        return obs, rewards, dones, infos

    def close(self) -> None:
        if self._closed:
            return
        if self.subprocess:
            for r in self._remotes:
                r.close()
        else:
            for run in self._runners:
                run.close()
        self._closed = True

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """The attribute of the copy behind each slot (repeated for its agents)."""
        copies = self._copies_of(indices)
        if self.subprocess:
            for c in copies:
                self._remotes[c].send("get", attr_name)
            return [self._remotes[c].recv() for c in copies]
        return [self._runners[c].get(attr_name) for c in copies]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set an attribute on every copy behind ``indices`` (once per copy)."""
        for c in sorted(set(self._copies_of(indices))):
            if self.subprocess:
                self._remotes[c].send("set", (attr_name, value))
                self._remotes[c].recv()
            else:
                self._runners[c].set(attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        """Call a method once per copy behind ``indices``; one result per copy."""
        out = []
        for c in sorted(set(self._copies_of(indices))):
            if self.subprocess:
                self._remotes[c].send("call", (method_name, method_args, method_kwargs))
                out.append(self._remotes[c].recv())
            else:
                out.append(self._runners[c].call(method_name, *method_args, **method_kwargs))
        return out

    def env_is_wrapped(self, wrapper_class: type[gymnasium.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        """PettingZoo envs are never wrapped in Gymnasium wrappers."""
        return [False] * len(self._get_indices(indices))

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One frame per env copy (not per slot)."""
        return self.env_method("render")

    def __del__(self) -> None:  # pragma: no cover
        try:
            self.close()
        except Exception:
            pass
