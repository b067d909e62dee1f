"""Residual policy learning over a scripted prior (Silver et al. 2018; Johannink et al. 2019).

The learned policy's action is ``prior(obs) + residual(obs)``: the prior is an
observation-only scripted controller (:class:`PotentialFieldPrior`), the
residual an SB3 network whose mean starts near zero (SB3 initialises PPO's
action layer with gain 0.01), so training starts at the prior's success rate
and PPO only has to learn the correction.

The prior reads the **padded body-frame observation** of
:class:`~dnmpc_gym.training.mixed_shapes.ObservationPadding` (``ego_frame``,
planar unicycles) and nothing else, so it can be rolled out by the safety
filter on predicted states like any observation-based policy. Per agent, in
its body frame (x ahead):

* a go-to-goal velocity ``v_goal = e_g min(v_max, k_goal ||g||)`` toward the goal
  (``g`` the goal position minus the own position), slowing down near it so that
  the 0.1 m tolerance is met;
* around each obstacle within ``obstacle_influence`` metres of clearance: the
  component of the velocity toward it is removed in proportion to the
  closeness ``w`` (1 at ``obstacle_stop`` clearance), a tangential
  (circulating) term of the same speed is blended in on the side of the goal
  (the obstacle is passed on the side the goal lies), and a repulsion grows as
  ``w^2``;
* the same removal and repulsion from agents closer than ``agent_influence``
  metres of clearance (``||x_j - x_i|| - 2 r``) and from the workspace boundary;
* an attraction toward every neighbour (``j in N_i``) farther than
  ``neighbour_keep`` metres, growing to ``k_neighbour`` m/s at the sensing range;
* unicycle heading control: ``v = ||v_des|| cos(alpha)``,
  ``omega = k_heading alpha`` with ``alpha`` the bearing of ``v_des`` in the
  body frame.

The output is in env units (m/s, rad/s), clipped to ``action_limit``.
:class:`ResidualVecEnv` adds the prior to the actions of an SB3 VecEnv (the
policy then learns the residual in the policy's ``[-1, 1]`` action units);
:class:`PriorPolicy` is the prior alone as a :class:`~dnmpc_gym.policies.Policy`.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnvWrapper

from dnmpc_gym.policies import PolicyBase
from dnmpc_gym.training._prior_kernel import PARAMS, prior_rows
from dnmpc_gym.training.mixed_shapes import ObservationPadding

__all__ = ["PotentialFieldPrior", "PriorConfig", "PriorPolicy", "ResidualVecEnv", "make_prior", "residual_action"]


@dataclasses.dataclass
class PriorConfig:
    """Gains and distances of :class:`PotentialFieldPrior` (metres, m/s, rad/s)."""

    v_max: float = 1.2
    k_goal: float = 1.0
    obstacle_influence: float = 0.9
    obstacle_stop: float = 0.15
    k_obstacle: float = 1.0
    agent_influence: float = 0.5
    agent_stop: float = 0.1
    k_agent: float = 1.0
    boundary_influence: float = 0.6
    k_boundary: float = 1.0
    neighbour_keep: float = 1.8
    sensing_range: float = 2.5
    k_neighbour: float = 1.0
    neighbour_ahead: float = 0.3
    k_side: float = 1.0
    k_stretch_side: float = 2.0
    agent_radius: float = 0.4
    k_heading: float = 3.0
    action_limit: float = 2.0
    gamma: float = 2.0
    clearance_floor: float = 0.05
    reverse: bool = False


class PotentialFieldPrior:
    """The scripted prior on padded body-frame observations ``(M, width) -> (M, 2)`` (env units).

    Args:
        padding: the run's :class:`ObservationPadding` (``ego_frame`` on, planar unicycles).
        config: :class:`PriorConfig` or its fields as a dict.
    """

    def __init__(self, padding: ObservationPadding, config: PriorConfig | dict[str, Any] | None = None) -> None:
        if not padding.ego_frame or padding.n != 2 or padding.own != 7:
            raise ValueError(f"the potential-field prior needs body-frame observations of planar unicycles "
                             f"(ego_frame on, position_dim 2, own width 7), got ego_frame = {padding.ego_frame}, "
                             f"position_dim = {padding.n}, own width = {padding.own}")
        self.padding = padding
        self.config = config if isinstance(config, PriorConfig) else PriorConfig(**dict(config or {}))
        K = padding.n_max - 1
        self._agents = 7
        self._obstacles = 7 + K * 4 + K
        self._boundary = self._obstacles + padding.l_max * 3

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The actions ``(M, 2)`` (env units) for padded observations ``(M, width)``: the compiled twin of
        :meth:`reference` (:mod:`dnmpc_gym.training._prior_kernel`; equal to rounding, ~100x faster on a team)."""
        o = self._check(obs)
        out = np.empty((len(o), 2))
        params = np.array([float(getattr(self.config, f)) for f in PARAMS])
        return prior_rows(np.ascontiguousarray(o), params, self._agents, self._obstacles, self._boundary,
                          self.padding.n_max, self.padding.l_max, bool(self.config.reverse), out)

    def _check(self, obs: np.ndarray) -> np.ndarray:
        o = np.asarray(obs, dtype=np.float64)
        if o.ndim != 2 or o.shape[1] != self.padding.width:
            raise ValueError(f"the prior expects padded observations of shape (M, {self.padding.width}), "
                             f"got {o.shape}")
        return o

    def reference(self, obs: np.ndarray) -> np.ndarray:
        """The prior in numpy (the definition; :meth:`__call__` is its compiled twin)."""
        cfg = self.config
        o = self._check(obs)
        M = len(o)
        eps = 1e-9
        g = -o[:, 4:6]  # goal minus own position (body frame)
        dg = np.linalg.norm(g, axis=1)
        gh = g / np.maximum(dg, eps)[:, None]
        speed = np.minimum(cfg.v_max, cfg.k_goal * dg)
        v = gh * speed[:, None]
        push = np.zeros((M, 2))
        caps: list[tuple[np.ndarray, np.ndarray]] = []  # (unit vector toward the constraint, allowed approach m/s)
        Km = self.padding.n_max - 1
        sl = o[:, self._agents : self._agents + 4 * Km].reshape(M, Km, 4)
        nmask = (sl[:, :, 2] > 0.5) & (sl[:, :, 3] > 0.5)
        centroid = (sl[:, :, :2] * nmask[:, :, None]).sum(axis=1) / np.maximum(nmask.sum(axis=1), 1)[:, None]
        ch = centroid / np.maximum(np.linalg.norm(centroid, axis=1), eps)[:, None]
        # obstacles are passed on the side of the goal and of the neighbours (a team passes on one side)
        # (and strongly toward a stretched neighbour: follow the side it took)
        dqs = np.linalg.norm(sl[:, :, :2], axis=2)
        stretch = np.clip((dqs - cfg.neighbour_keep) / max(cfg.sensing_range - cfg.neighbour_keep, eps), 0.0, 1.0)
        pull = (sl[:, :, :2] / np.maximum(dqs, eps)[:, :, None] * (stretch * nmask)[:, :, None]).sum(axis=1)
        side_ref = gh + cfg.k_side * ch + cfg.k_stretch_side * pull
        # obstacles (padding repeats the first one: skip exact repeats)
        L = self.padding.l_max
        ob = o[:, self._obstacles : self._obstacles + 3 * L].reshape(M, L, 3)
        seen = np.zeros((M, L), bool)
        for k in range(1, L):
            seen[:, k] = (np.abs(ob[:, k : k + 1] - ob[:, :k]).max(axis=2) < 1e-6).any(axis=1)
        for k in range(L):
            p, c = ob[:, k, :2], ob[:, k, 2]
            dp = np.linalg.norm(p, axis=1)
            ph = p / np.maximum(dp, eps)[:, None]  # toward the obstacle
            w = np.clip((cfg.obstacle_influence - c) / (cfg.obstacle_influence - cfg.obstacle_stop), 0.0, 1.0)
            w = np.where(seen[:, k], 0.0, w)
            toward = np.einsum("ij,ij->i", v, ph)
            # the tangent on the goal's side: perpendicular to ph, with a positive projection on the goal direction
            tang = np.stack([-ph[:, 1], ph[:, 0]], axis=1)
            side = np.sign(np.einsum("ij,ij->i", tang, side_ref))
            side = np.where(side == 0, 1.0, side)
            tang = tang * side[:, None]
            ahead = toward > 0
            sp = np.linalg.norm(v, axis=1)
            v = v - (w * np.maximum(toward, 0.0))[:, None] * ph
            v = v + (np.where(ahead, w, 0.0) * sp)[:, None] * tang
            push -= (cfg.k_obstacle * w**2)[:, None] * ph
            caps.append((np.where(seen[:, k, None], 0.0, ph), cfg.gamma * (c - cfg.clearance_floor)))
        # other agents (present slots) and neighbours (in N_i)
        for k in range(Km):
            q, neigh, present = sl[:, k, :2], sl[:, k, 2] > 0.5, sl[:, k, 3] > 0.5
            dq = np.linalg.norm(q, axis=1)
            qh = q / np.maximum(dq, eps)[:, None]
            c = dq - 2 * cfg.agent_radius
            w = np.clip((cfg.agent_influence - c) / (cfg.agent_influence - cfg.agent_stop), 0.0, 1.0)
            w = np.where(present, w, 0.0)
            toward = np.einsum("ij,ij->i", v, qh)
            v = v - (w * np.maximum(toward, 0.0))[:, None] * qh
            push -= (cfg.k_agent * w**2)[:, None] * qh
            caps.append((np.where(present[:, None], qh, 0.0), 0.5 * cfg.gamma * (c - cfg.clearance_floor)))
            span = max(cfg.sensing_range - cfg.neighbour_keep, eps)
            wn = np.clip((dq - cfg.neighbour_keep) / span, 0.0, 1.0)
            # only the agent not behind holds back for a stretched neighbour (the lagging one keeps going:
            # both holding back deadlocks a team at an obstacle)
            lagging = np.einsum("ij,ij->i", qh, gh) < cfg.neighbour_ahead
            wn = np.where(neigh & present & lagging, wn, 0.0)
            away = np.einsum("ij,ij->i", v, -qh)
            v = v - (wn * np.maximum(away, 0.0))[:, None] * (-qh)
            push += (cfg.k_neighbour * wn)[:, None] * qh
            # the holding agent's distance to the neighbour must not grow faster than gamma (range - floor - dist)
            caps.append((np.where((neigh & present & lagging)[:, None], -qh, 0.0),
                         cfg.gamma * (cfg.sensing_range - cfg.clearance_floor - 0.05 - dq)))
        # workspace boundary: own position relative to the centre is the outward normal
        pos = o[:, 0:2]
        nrm = pos / np.maximum(np.linalg.norm(pos, axis=1), eps)[:, None]
        b = o[:, self._boundary]
        w = np.clip((cfg.boundary_influence - b) / cfg.boundary_influence, 0.0, 1.0)
        out = np.einsum("ij,ij->i", v, nrm)
        v = v - (w * np.maximum(out, 0.0))[:, None] * nrm
        push -= (cfg.k_boundary * w**2)[:, None] * nrm
        caps.append((nrm, cfg.gamma * (b - cfg.clearance_floor)))
        v = v + push
        sp = np.linalg.norm(v, axis=1)
        scale = np.minimum(1.0, cfg.v_max / np.maximum(sp, eps))
        v = v * scale[:, None]
        sp = np.minimum(sp, cfg.v_max)
        alpha = np.arctan2(v[:, 1], v[:, 0])
        lin = sp * np.cos(alpha)
        # the unicycle moves along its heading (body x): cap the forward speed so that no clearance c closes
        # faster than gamma (c - floor) (a discrete control-barrier condition on lin * e_x . u_toward)
        lo, hi = np.full(M, -np.inf), np.full(M, np.inf)
        for u, allowed in caps:
            ux = u[:, 0]
            allowed = np.maximum(allowed, 0.0)
            with np.errstate(divide="ignore", invalid="ignore"):
                bound = allowed / ux
            hi = np.where(ux > 1e-6, np.minimum(hi, bound), hi)
            lo = np.where(ux < -1e-6, np.maximum(lo, bound), lo)
        lin = np.where(lo <= hi, np.clip(lin, lo, hi), 0.0)
        if cfg.reverse:  # a desired direction behind the agent: back up, turning the rear toward it
            behind = np.abs(alpha) > np.pi / 2
            alpha = np.where(behind, (alpha + np.pi) % (2 * np.pi) - np.pi, alpha)
        ang = cfg.k_heading * alpha
        act = np.stack([lin, ang], axis=1)
        act = np.where((sp < 1e-6)[:, None], 0.0, act)
        return np.clip(act, -cfg.action_limit, cfg.action_limit)


def make_prior(padding: ObservationPadding | dict[str, Any], spec: dict[str, Any] | None) -> PotentialFieldPrior:
    """The prior of a run's ``config["prior"]`` (``{"name": "potential_field", **PriorConfig fields}``)."""
    spec = dict(spec or {})
    name = spec.pop("name", "potential_field")
    if name != "potential_field":
        raise ValueError(f"unknown prior {name!r}: the only prior is 'potential_field'")
    pad = padding if isinstance(padding, ObservationPadding) else ObservationPadding(**padding)
    return PotentialFieldPrior(pad, spec)


class PriorPolicy(PolicyBase):
    """The prior alone as a :class:`~dnmpc_gym.policies.Policy` (observations padded like training's)."""

    def __init__(self, prior: PotentialFieldPrior) -> None:
        self.prior = prior
        self.padding = prior.padding
        self.name = "prior:potential_field"

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        agents = [a for a in env.unwrapped.possible_agents if a in observations and a in env.agents]
        if not agents:
            return {}
        padded = self.padding.pad_dict({a: observations[a] for a in agents}, env)
        act = self.prior(np.stack([padded[a] for a in agents]))
        return {a: act[k] for k, a in enumerate(agents)}


class ResidualVecEnv(VecEnvWrapper):
    """An SB3 VecEnv whose actions are residuals: the env receives ``clip(prior(obs) / high + a, -1, 1)``.

    Wraps a VecEnv of padded observations (:class:`~dnmpc_gym.training.mixed_shapes.MixedShapeVecEnv`)
    that acts in ``[-1, 1]^2`` scaled by ``high`` (env units per component). The observations passed on
    are unchanged (the policy sees what the prior sees). Optionally a time-out costs
    ``timeout_penalty`` (training reward units) on the last step of an episode that ends without
    success and without a violation: without it, waiting out the clock is free, and PPO learns to
    be timid rather than to pass (RESULTS.md).

    Args:
        venv: the VecEnv (raw, unnormalised observations).
        prior: the :class:`PotentialFieldPrior` (env units).
        high: the action scale (env units per component), ``min(u~, action_limit)``.
        timeout_penalty: subtracted from each agent's reward on a time-out (>= 0).
    """

    def __init__(self, venv: Any, prior: PotentialFieldPrior, high: Any, timeout_penalty: float = 0.0) -> None:
        super().__init__(venv)
        self.prior = prior
        self.high = np.broadcast_to(np.asarray(high, dtype=np.float64), venv.action_space.shape).copy()
        if np.any(self.high <= 0):
            raise ValueError(f"the action scale high must be positive per component, got {self.high}")
        if timeout_penalty < 0:
            raise ValueError(f"timeout_penalty must be >= 0, got {timeout_penalty}")
        self.timeout_penalty = float(timeout_penalty)
        self.n_agents = getattr(venv, "n_agents", 1)
        self._obs: np.ndarray | None = None

    def prior_action(self, obs: np.ndarray) -> np.ndarray:
        """The prior's action in the policy's ``[-1, 1]`` units for observations ``(M, width)``."""
        return np.clip(self.prior(obs) / self.high, -1.0, 1.0)

    def reset(self) -> np.ndarray:
        self._obs = self.venv.reset()
        return self._obs

    def step_async(self, actions: np.ndarray) -> None:
        if self._obs is None:
            raise RuntimeError("ResidualVecEnv.step_async before reset")
        composed = np.clip(self.prior_action(self._obs) + np.asarray(actions, dtype=np.float64), -1.0, 1.0)
        self.venv.step_async(composed.astype(np.float32))

    def step_wait(self):
        obs, rew, done, infos = self.venv.step_wait()
        self._obs = obs
        if self.timeout_penalty > 0 and np.any(done):
            rew = np.array(rew, dtype=np.float32)
            for k in np.flatnonzero(done):
                summary = infos[k].get("episode_summary") or {}
                if summary and not summary.get("success") and not summary.get("violated"):
                    rew[k] -= self.timeout_penalty
        return obs, rew, done, infos


def residual_action(prior: PotentialFieldPrior, padded_obs: np.ndarray, residual: np.ndarray,
                    high: Any) -> np.ndarray:
    """``clip(prior(obs) / high + residual, -1, 1) * high``: the residual policy's action in env units."""
    high = np.asarray(high, dtype=np.float64)
    scaled = np.clip(np.clip(prior(padded_obs) / high, -1.0, 1.0) + np.asarray(residual, dtype=np.float64),
                     -1.0, 1.0)
    return scaled * high
