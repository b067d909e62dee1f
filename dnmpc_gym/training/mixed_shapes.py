"""One shared policy for teams of several sizes: padded observations and a VecEnv over team shapes.

An observation of ``navigation_v0`` has a width that depends on N and L
(:mod:`dnmpc_gym.envs.observations`): own part, ``K = N - 1`` slots of other
agents ``(x_j - x_i, in N_i, present)``, ``K`` neighbour distances, ``L``
obstacles ``(x_O - x_i, clearance)``, the boundary clearance. To train one
actor on N = 3..6 and L = 1..4, :class:`ObservationPadding` maps each
observation to the width of ``(N_max, L_max)``:

* missing agent slots and neighbour distances are zeros, which is exactly what
  the env writes for an agent out of sensing range (``present = 0``);
* missing obstacles repeat the agent's first obstacle (the same obstacle seen
  twice: no new information, nothing invented);
* optionally a time/phase feature ``[t / T, sin(2 t), cos(2 t)]`` (``T`` the
  scenario's duration, 2 rad/s the paper sinusoid's frequency) is appended;
* optionally (``ego_frame``, 2-D agents with one heading angle, e.g. the
  unicycle) every planar vector (own position, goal position error, other
  agents' and obstacles' relative positions) is rotated into the agent's body
  frame, ``R(-theta) v``, and the obstacles are listed nearest first (by
  clearance): the same task in another direction of the workspace then gives
  the same observation, which a shared policy trained on random scenarios
  (random directions) needs to generalise; the world-frame ``cos``/``sin``
  of the heading are kept (the disturbance is world-fixed).

:class:`MixedShapeVecEnv` concatenates one SB3 VecEnv per team shape
(:class:`~dnmpc_gym.training.engine_vec_env.EngineVecEnv`, or the per-copy
:class:`~dnmpc_gym.training.vec_env.MultiAgentVecEnv` when the filter is in
the loop), each drawing a fresh random scenario of its shape per episode;
slots are the sub-VecEnvs' slots in order, observations padded.
:class:`dnmpc_gym.training.policies.SB3Policy` applies the same padding when
the run's ``config.json`` has ``obs_padding``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import gymnasium
import numpy as np
from stable_baselines3.common.vec_env.base_vec_env import VecEnv

from dnmpc_gym.envs.observations import ObservationLayout

__all__ = ["ObservationPadding", "MixedShapeVecEnv", "TIME_FEATURES"]

#: width of the optional time/phase feature.
TIME_FEATURES = 3


class ObservationPadding:
    """Pads observations of teams with ``N <= n_max`` agents and ``1 <= L <= l_max`` obstacles.

    Args:
        n_max, l_max: the largest team and obstacle count.
        own_width: width of the own part (position, heading, goal error); the
            same for every team of one dynamics model.
        position_dim: n.
        time_feature: append ``[t / T, sin(2 t), cos(2 t)]``.
        ego_frame: planar vectors in the agent's body frame, obstacles nearest first (see the module
            docstring); needs ``position_dim == 2`` and one heading angle.
    """

    def __init__(self, n_max: int, l_max: int, own_width: int, position_dim: int = 2,
                 time_feature: bool = False, ego_frame: bool = False) -> None:
        self.n_max, self.l_max = int(n_max), int(l_max)
        self.own, self.n = int(own_width), int(position_dim)
        self.time_feature = bool(time_feature)
        self.ego_frame = bool(ego_frame)
        if self.ego_frame and (self.n != 2 or self.own < 7 or (self.own - 7) % 2):
            raise ValueError(f"ego_frame needs planar agents with one heading angle (position_dim 2, own part "
                             f"2 n + 3 + 2 r wide), got position_dim = {self.n}, own width = {self.own}")
        K = self.n_max - 1
        self.width = self.own + K * (self.n + 2) + K + self.l_max * (self.n + 1) + 1 + (
            TIME_FEATURES if self.time_feature else 0)

    @classmethod
    def for_scenario(cls, scenario: Any, n_max: int, l_max: int, time_feature: bool = False,
                     ego_frame: bool = False) -> ObservationPadding:
        lay = ObservationLayout(scenario)
        if ego_frame:
            for a in scenario.agents:
                if len(a.dynamics.angle_indices) != 1 or scenario.position_dim != 2:
                    raise ValueError(f"ego_frame needs planar agents with one heading angle; {a.name} has "
                                     f"{len(a.dynamics.angle_indices)} angles in {scenario.position_dim}-D")
        return cls(n_max, l_max, int(lay.widths[0] - lay.common_width), scenario.position_dim, time_feature,
                   ego_frame)

    def to_dict(self) -> dict[str, Any]:
        d = {"n_max": self.n_max, "l_max": self.l_max, "own_width": self.own, "position_dim": self.n,
             "time_feature": self.time_feature}
        if self.ego_frame:  # only when on: records of runs without it stay as they were
            d["ego_frame"] = True
        return d

    def space(self, low: np.ndarray, high: np.ndarray) -> gymnasium.spaces.Box:
        """The padded observation space (bounds padded like the observations; time bounds [-1, 1] / [0, 1])."""
        return gymnasium.spaces.Box(np.full(self.width, -np.inf, np.float32), np.full(self.width, np.inf, np.float32),
                                    dtype=np.float32)

    def pad(self, obs: np.ndarray, n_agents: int, n_obstacles: int, t: np.ndarray | float = 0.0,
            duration: float = 1.0) -> np.ndarray:
        """``(M, w)`` observations of an ``(N, L)`` team at times ``t`` (s, scalar or ``(M,)``) -> ``(M, width)``."""
        obs = np.asarray(obs, dtype=np.float32)
        N, L, n = int(n_agents), int(n_obstacles), self.n
        if N > self.n_max or L > self.l_max or L < 1 or N < 2:
            raise ValueError(f"a team of N = {N} agents and L = {L} obstacles does not fit the padding "
                             f"(2 <= N <= {self.n_max}, 1 <= L <= {self.l_max})")
        K, Km = N - 1, self.n_max - 1
        expect = self.own + K * (n + 2) + K + L * (n + 1) + 1
        if obs.ndim != 2 or obs.shape[1] != expect:
            raise ValueError(f"observations of shape {obs.shape} do not match a team of N = {N}, L = {L} "
                             f"(width {expect})")
        M = obs.shape[0]
        out = np.zeros((M, self.width), np.float32)
        c = 0
        out[:, : self.own] = obs[:, : self.own]
        c, d = self.own, self.own
        out[:, d : d + K * (n + 2)] = obs[:, c : c + K * (n + 2)]
        c, d = c + K * (n + 2), d + Km * (n + 2)
        out[:, d : d + K] = obs[:, c : c + K]
        c, d = c + K, d + Km
        ob = obs[:, c : c + L * (n + 1)]
        out[:, d : d + L * (n + 1)] = ob
        for extra in range(L, self.l_max):
            out[:, d + extra * (n + 1) : d + (extra + 1) * (n + 1)] = ob[:, : n + 1]
        c, d = c + L * (n + 1), d + self.l_max * (n + 1)
        out[:, d] = obs[:, c]
        if self.time_feature:
            tt = np.broadcast_to(np.asarray(t, dtype=float), (M,))
            out[:, d + 1] = tt / float(duration)
            out[:, d + 2] = np.sin(2.0 * tt)
            out[:, d + 3] = np.cos(2.0 * tt)
        if self.ego_frame:
            self._to_ego(out)
        return out

    def _to_ego(self, out: np.ndarray) -> None:
        """Rotate the planar vectors of padded observations ``out`` into the body frame; obstacles nearest first."""
        c, s = out[:, 2:3].astype(np.float64), out[:, 3:4].astype(np.float64)  # cos, sin of the heading
        cols = self._ego_columns()
        # every planar vector (x, y) at once, in float64: the same products and sums per element
        x, y = out[:, cols].astype(np.float64), out[:, cols + 1].astype(np.float64)
        out[:, cols], out[:, cols + 1] = c * x + s * y, -s * x + c * y
        Km, n = self.n_max - 1, self.n
        d = self.own + Km * (n + 2) + Km
        ob = out[:, d : d + self.l_max * (n + 1)].reshape(len(out), self.l_max, n + 1)
        order = np.argsort(ob[:, :, n], axis=1, kind="stable")
        out[:, d : d + self.l_max * (n + 1)] = np.take_along_axis(ob, order[:, :, None], axis=1).reshape(len(out), -1)

    def _ego_columns(self) -> np.ndarray:
        """The first columns of the planar vectors :meth:`_to_ego` rotates: the own position (relative to
        the workspace centre), the goal position error, every agent slot, every obstacle."""
        cols = self.__dict__.get("_ego_cols")
        if cols is None:
            rest = (self.own - 7) // 2
            Km, n = self.n_max - 1, self.n
            d = self.own + Km * (n + 2) + Km
            cols = self._ego_cols = np.array([0, 4 + rest] + [self.own + k * (n + 2) for k in range(Km)]
                                             + [d + k * (n + 1) for k in range(self.l_max)], dtype=np.intp)
        return cols

    def pad_dict(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        """The observations of one env (``env.unwrapped.scenario``, ``.t``), padded, per agent."""
        base = env.unwrapped
        sc = base.scenario
        agents = list(observations)
        rows = self.pad(np.stack([observations[a] for a in agents]), sc.n_agents, len(sc.obstacles),
                        float(base.t), float(sc.duration))
        return dict(zip(agents, rows, strict=True))


class MixedShapeVecEnv(VecEnv):
    """SB3 VecEnvs of different team shapes as one VecEnv with padded observations.

    Args:
        venvs: the sub-VecEnvs (slot layout of each is kept; slots concatenated in order).
        shapes: ``(N, L)`` per sub-VecEnv.
        padding: the :class:`ObservationPadding`.
        times: per sub-VecEnv, ``fn() -> (num_envs,)`` current times (s) of its slots (for the time feature).
        duration: the episode duration T (s) of the time feature.
    """

    def __init__(self, venvs: Sequence[VecEnv], shapes: Sequence[tuple[int, int]], padding: ObservationPadding,
                 times: Sequence[Callable[[], np.ndarray]] | None = None, duration: float = 1.0) -> None:
        self.venvs = list(venvs)
        self.shapes = [tuple(int(v) for v in s) for s in shapes]
        self.padding = padding
        self.times = list(times) if times is not None else [lambda v=v: np.zeros(v.num_envs) for v in self.venvs]
        self.duration = float(duration)
        self.sizes = [v.num_envs for v in self.venvs]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        act = self.venvs[0].action_space
        for v in self.venvs:
            if v.action_space != act:
                raise ValueError(f"every team shape needs the same action space, got {act} and {v.action_space}")
        obs_space = gymnasium.spaces.Box(-np.inf, np.inf, (padding.width,), np.float32)
        super().__init__(int(self.offsets[-1]), obs_space, act)
        self.n_agents = 1  # slots are agents; episodes are counted per sub-VecEnv copy by the monitor
        #: per slot: its team's agent count, and whether it is its team's first slot (a sub-VecEnv's slots are
        #: its copies' agents in order), so an episode log counts one row per team episode
        self.team_sizes = np.concatenate([np.full(n, s[0], dtype=int) for n, s in zip(self.sizes, self.shapes,
                                                                                      strict=True)])
        self.team_starts = np.concatenate([np.arange(n) % s[0] == 0 for n, s in zip(self.sizes, self.shapes,
                                                                                    strict=True)])
        self._prev_t = [np.zeros(s) for s in self.sizes]

    def _pad(self, k: int, obs: np.ndarray, t: np.ndarray) -> np.ndarray:
        N, L = self.shapes[k]
        return self.padding.pad(obs, N, L, t, self.duration)

    def reset(self) -> np.ndarray:
        parts = []
        for k, v in enumerate(self.venvs):
            obs = v.reset()
            t = self.times[k]()
            self._prev_t[k] = t.copy()
            parts.append(self._pad(k, obs, t))
        self.reset_infos = [i for v in self.venvs for i in getattr(v, "reset_infos", [{}] * v.num_envs)]
        return np.concatenate(parts)

    def step_async(self, actions: np.ndarray) -> None:
        for k, v in enumerate(self.venvs):
            v.step_async(actions[self.offsets[k] : self.offsets[k + 1]])

    def step_wait(self):
        obs_p, rew_p, done_p, infos = [], [], [], []
        for k, v in enumerate(self.venvs):
            obs, rew, done, info = v.step_wait()
            t = self.times[k]()
            end_t = self._prev_t[k] + self._h(k)
            for j, inf in enumerate(info):
                if "terminal_observation" in inf:
                    inf["terminal_observation"] = self._pad(k, np.asarray(inf["terminal_observation"])[None],
                                                            end_t[j])[0]
            self._prev_t[k] = t.copy()
            obs_p.append(self._pad(k, obs, t))
            rew_p.append(rew)
            done_p.append(done)
            infos.extend(info)
        return np.concatenate(obs_p), np.concatenate(rew_p), np.concatenate(done_p), infos

    def _h(self, k: int) -> float:
        try:
            return float(self.venvs[k].get_attr("h", [0])[0])
        except Exception:  # noqa: BLE001 - a sub-VecEnv without h: the time feature of terminal obs is approximate
            return 0.1

    def seed(self, seed: int | None = None):
        out = []
        for k, v in enumerate(self.venvs):
            out.extend(v.seed(None if seed is None else seed + 1000 * k))
        return out

    def close(self) -> None:
        for v in self.venvs:
            v.close()

    def _split(self, indices):
        idx = self._get_indices(indices)
        for k in range(len(self.venvs)):
            local = [i - self.offsets[k] for i in idx if self.offsets[k] <= i < self.offsets[k + 1]]
            if local:
                yield k, local

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        return [x for k, loc in self._split(indices) for x in self.venvs[k].get_attr(attr_name, loc)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        for k, loc in self._split(indices):
            self.venvs[k].set_attr(attr_name, value, loc)

    def env_method(self, method_name: str, *args: Any, indices=None, **kwargs: Any) -> list[Any]:
        return [x for k, loc in self._split(indices)
                for x in self.venvs[k].env_method(method_name, *args, indices=loc, **kwargs)]

    def env_is_wrapped(self, wrapper_class: Any, indices=None) -> list[bool]:
        return [False] * len(self._get_indices(indices))

    def get_images(self):
        return [img for v in self.venvs for img in v.get_images()]
