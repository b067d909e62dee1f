"""Behaviour cloning from DNMPC demonstrations: record them, pre-train an SB3 actor on them.

``dnmpc-gym demos --episodes N --out FILE.npz`` runs the DNMPC (or any
:mod:`~dnmpc_gym.training.policies` policy) on ``navigation_v0`` and stores,
per agent and step, the observation the RL policy would see and the action
the reference chose, in the RL policy's scaled units (``action / high``,
``high = min(u~, action_limit)``, clipped to ``[-1, 1]``). The env is driven
by that clipped action, i.e. the reference as the RL policy could express it,
so the demonstrations only visit states the student can reach. With
``action_noise = sigma`` the *executed* action is perturbed by Gaussian noise
of std ``sigma`` (scaled units) while the *recorded* label stays the
reference's clean action (DART-style noise injection): the closed-loop
reference then demonstrates how to recover from the small errors a clone
makes, which plain BC never sees. ``--dagger RUN`` goes one step further
(DAgger): a trained policy drives part of the time and the reference labels
the states *it* reaches; merge files with ``--merge`` and clone again.

File format (``numpy.savez_compressed``):

=============  ===============  =================================================
key            shape            content
=============  ===============  =================================================
obs            (M, obs_dim)     float32 observations (unnormalised)
actions        (M, m)           float32 scaled actions in [-1, 1]
raw_actions    (M, m)           the reference's actions, env units (before clipping)
episode        (M,)             episode index
agent          (M,)             agent index (``possible_agents`` order)
step           (M,)             step within the episode
rewards        (M,)             env reward of that agent and step
success        (episodes,)      1 if the episode ended in success
meta           ()               JSON: scenario, policy, action_limit, seed, clip fraction
=============  ===============  =================================================

``train --init bc:FILE`` calls :func:`pretrain` before RL: the observation
normaliser's statistics are initialised on the demo observations, then the
actor is fitted by MSE between its *mean* action and the demo action (PPO:
the Gaussian mean; SAC: the tanh-squashed mean). The log-std is left alone,
so RL still explores. MSE on the mean rather than log-likelihood: the
likelihood would also shrink the std to the demos' spread and starve PPO of
exploration.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.jsonutil import jsonable as _jsonable
from dnmpc_gym.policies import DNMPCPolicy, PolicyBase, action_box, as_policy
from dnmpc_gym.rollout import rollout
from dnmpc_gym.training.teams import random_team

__all__ = ["record_demos", "load_demos", "merge_demos", "pretrain", "DemoRecorder", "actor_parameters"]


class DemoRecorder(PolicyBase):
    """Runs a reference policy and records, per agent and step, the observation and its label.

    The label is the reference's action in the RL policy's scaled units
    (``action / high``, ``high = min(u~, action_limit)``, clipped to
    ``[-1, 1]``); the executed action is that label times ``high``, plus
    Gaussian noise of std ``action_noise`` (scaled units, DART), or the
    ``student``'s action with probability ``student_prob`` (DAgger). ``rows``
    holds the current episode's ``obs``, ``actions`` (labels), ``raw_actions``
    (the reference's, env units), ``agent`` and ``step``. With ``padding``
    (an :class:`~dnmpc_gym.training.mixed_shapes.ObservationPadding`) the
    recorded observations are the padded ones a mixed-shape run sees.
    """

    def __init__(self, reference: Any, action_limit: float | None = 4.0, action_noise: float = 0.0,
                 student: Any = None, student_prob: float = 0.5, rng: np.random.Generator | None = None,
                 padding: Any = None) -> None:
        self.reference = as_policy(reference)
        self.padding = padding
        self.student = as_policy(student) if student is not None else None
        self.name = getattr(self.reference, "name", type(self.reference).__name__)
        self.action_limit, self.action_noise, self.student_prob = action_limit, float(action_noise), student_prob
        self.rng = rng if rng is not None else np.random.default_rng()
        self.rows: dict[str, list] = {k: [] for k in ("obs", "actions", "raw_actions", "agent", "step")}
        self.clipped = 0
        self.total = 0
        self._step = 0

    def reset(self, env: Any, seed: int | None = None) -> None:
        self.reference.reset(env, seed=seed)
        if self.student is not None:
            self.student.reset(env, seed=seed)
        self._step = 0

    def __call__(self, observations: dict[str, np.ndarray], env: Any) -> dict[str, np.ndarray]:
        raw = self.reference(observations, env)
        use_student = self.student is not None and self.rng.uniform() < self.student_prob
        student_act = self.student(observations, env) if use_student else {}
        act = {}
        seen = self.padding.pad_dict(observations, env) if self.padding is not None else observations
        for k, a in enumerate(env.possible_agents):
            high = action_box(env, a, self.action_limit)
            u = np.asarray(raw[a], dtype=float)
            scaled = u / high
            self.clipped += int(np.any(np.abs(scaled) > 1.0 + 1e-9))
            self.total += 1
            scaled = np.clip(scaled, -1.0, 1.0)
            executed = scaled
            if self.action_noise > 0:
                executed = np.clip(scaled + self.rng.normal(0.0, self.action_noise, scaled.shape), -1.0, 1.0)
            act[a] = executed * high
            if use_student:
                act[a] = np.clip(np.asarray(student_act[a], dtype=float), -high, high)
            self.rows["obs"].append(seen[a])
            self.rows["actions"].append(scaled.astype(np.float32))
            self.rows["raw_actions"].append(u)
            self.rows["agent"].append(k)
            self.rows["step"].append(self._step)
        self._step += 1
        return act

    def stats(self) -> dict[str, Any]:
        return dict(self.reference.stats()) if callable(getattr(self.reference, "stats", None)) else {}


def record_demos(
    out: str | Path,
    episodes: int = 10,
    scenario: str = "paper",
    seed: int = 0,
    policy: Any = None,
    action_limit: float | None = 4.0,
    env_kwargs: dict[str, Any] | None = None,
    random_kwargs: dict[str, Any] | None = None,
    dnmpc_config: dict[str, Any] | None = None,
    only_success: bool = False,
    action_noise: float = 0.0,
    student: Any = None,
    student_prob: float = 0.5,
    verbose: bool = True,
    padding: dict[str, Any] | None = None,
    teams: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Record ``episodes`` episodes of ``policy`` (default the DNMPC) to ``out`` (.npz).

    Episode ``e`` is ``env.reset(seed=seed + e)``, the same seeding as
    evaluation. With ``only_success`` failed episodes are dropped;
    ``action_noise`` perturbs the executed (not the recorded) action, see the
    module docstring. With a ``student`` policy (DAgger), each step executes
    the student's action with probability ``student_prob`` (the reference's
    otherwise) while always recording the reference's label, so the demos
    cover the states the student visits.

    Random teams (the random presets): with ``scenario="random"`` and ``teams``
    (keyword arguments of :func:`~dnmpc_gym.training.presets.random_team`,
    e.g. ``{"n_agents": [3, 6], "n_obstacles": [1, 4]}``) episode ``e`` runs
    on the team ``random_team(seed + e, **teams)``, a new N, L and scenario per
    episode; ``padding`` (:meth:`ObservationPadding.to_dict
    <dnmpc_gym.training.mixed_shapes.ObservationPadding.to_dict>`) records the
    padded observations the mixed-shape run's policy sees.
    Returns the metadata (also stored in the file).
    """
    env_kwargs = dict(env_kwargs or {})
    team_of = None
    if teams is not None:
        if scenario != "random":
            raise ValueError(f"teams={teams} draws random teams: it needs scenario='random', got {scenario!r}")
        team_kw = {k: tuple(v) if isinstance(v, list) else v for k, v in teams.items()}

        def team_of(s: int) -> Any:
            return random_team(s, **team_kw)

        env_kwargs.pop("random_kwargs", None)
        env = navigation_v0.parallel_env(scenario=team_of(seed), **env_kwargs)
    else:
        if scenario == "random":
            env_kwargs.setdefault("random_kwargs", dict(random_kwargs or {"n_agents": 3, "n_obstacles": 2}))
        env = navigation_v0.parallel_env(scenario=scenario, **env_kwargs)
    pad = None
    if padding is not None:
        from dnmpc_gym.training.mixed_shapes import ObservationPadding  # noqa: PLC0415 - SB3 import

        pad = ObservationPadding(**padding)
    if policy is None:
        policy = DNMPCPolicy(**(dnmpc_config or {}))
    recorder = DemoRecorder(policy, action_limit=action_limit, action_noise=action_noise, student=student,
                            student_prob=student_prob, rng=np.random.default_rng(seed + 10_000), padding=pad)
    cols: dict[str, list] = {k: [] for k in ("obs", "actions", "raw_actions", "episode", "agent", "step", "rewards")}
    successes = []
    t0 = time.time()
    kept = 0
    for e in range(episodes):
        recorder.rows = {k: [] for k in ("obs", "actions", "raw_actions", "agent", "step")}
        opts = {"scenario": team_of(seed + e)} if team_of is not None else None
        ep = rollout(env, recorder, seed=seed + e, options=opts)
        successes.append(ep.success)
        if verbose:
            print(f"demo episode {e}: {ep.length} steps, success={ep.success}, {time.time() - t0:.1f} s")
        if only_success and not ep.success:
            continue
        kept += 1
        for k, v in recorder.rows.items():
            cols[k].extend(v)
        cols["episode"].extend([e] * len(recorder.rows["obs"]))
        cols["rewards"].extend(ep.rewards.reshape(-1).tolist())
    clipped, total = recorder.clipped, recorder.total
    meta = {
        "scenario": scenario,
        "policy": recorder.name,
        "episodes": episodes,
        "kept_episodes": kept,
        "seed": seed,
        "action_limit": action_limit,
        "agents": list(env.possible_agents),
        "obs_dim": int(pad.width) if pad is not None else int(env.observation_space(env.possible_agents[0]).shape[0]),
        "padding": padding,
        "teams": teams,
        "clip_fraction": clipped / max(total, 1),
        "action_noise": action_noise,
        "student": getattr(student, "name", None) if student is not None else None,
        "student_prob": student_prob if student is not None else 0.0,
        "success_rate": float(np.mean(successes)) if successes else 0.0,
        "samples": len(cols["obs"]),
        "wall_time_s": time.time() - t0,
        "env_kwargs": {k: v for k, v in env_kwargs.items() if isinstance(v, (int, float, str, dict, list))},
        "policy_stats": _jsonable(recorder.stats()),
    }
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    obs_dim = meta["obs_dim"]
    m = int(env.action_space(env.possible_agents[0]).shape[0])
    np.savez_compressed(
        out,
        obs=np.asarray(cols["obs"], dtype=np.float32).reshape(-1, obs_dim),
        actions=np.asarray(cols["actions"], dtype=np.float32).reshape(-1, m),
        raw_actions=np.asarray(cols["raw_actions"], dtype=np.float64).reshape(-1, m),
        episode=np.asarray(cols["episode"], dtype=np.int32),
        agent=np.asarray(cols["agent"], dtype=np.int32),
        step=np.asarray(cols["step"], dtype=np.int32),
        rewards=np.asarray(cols["rewards"], dtype=np.float64),
        success=np.asarray(successes, dtype=np.int8),
        meta=np.array(json.dumps(meta)),
    )
    env.close()
    return meta


def merge_demos(paths: list[str | Path], out: str | Path) -> dict[str, Any]:
    """Concatenate demo files (episode indices renumbered); returns the merged metadata."""
    parts = [load_demos(p) for p in paths]
    keys = ("obs", "actions", "raw_actions", "agent", "step", "rewards")
    merged = {k: np.concatenate([d[k] for d in parts]) for k in keys}
    offset, eps = 0, []
    for d in parts:
        eps.append(d["episode"] + offset)
        offset += int(d["episode"].max()) + 1 if len(d["episode"]) else 0
    merged["episode"] = np.concatenate(eps).astype(np.int32)
    merged["success"] = np.concatenate([d["success"] for d in parts])
    meta = {**parts[0]["meta"], "merged_from": [str(p) for p in paths], "parts": [d["meta"] for d in parts],
            "samples": int(len(merged["obs"]))}
    np.savez_compressed(out, **merged, meta=np.array(json.dumps(meta)))
    return meta


def load_demos(path: str | Path) -> dict[str, Any]:
    """The arrays of a demo file plus ``meta`` as a dict."""
    with np.load(path, allow_pickle=False) as data:
        out = {k: data[k] for k in data.files}
    out["meta"] = json.loads(str(out["meta"]))
    return out


def _actor_mean(model: Any, obs: Any) -> Any:
    """The actor's mean action for a batch of (normalised) observations, differentiable."""
    policy = model.policy
    if hasattr(policy, "actor"):  # SAC: tanh-squashed mean
        return policy.actor(obs, deterministic=True)
    return policy.get_distribution(obs).distribution.mean  # PPO: Gaussian mean


def actor_parameters(model: Any) -> list:
    """The parameters of ``model``'s actor network (PPO: policy MLP and action head; SAC: the actor)."""
    policy = model.policy
    if hasattr(policy, "actor"):
        return list(policy.actor.parameters())
    params = list(policy.action_net.parameters())
    params += list(policy.mlp_extractor.policy_net.parameters())
    if not policy.share_features_extractor:
        params += list(policy.pi_features_extractor.parameters())
    return params


def pretrain(
    model: Any,
    path: str | Path,
    venv: Any = None,
    epochs: int = 30,
    batch_size: int = 256,
    learning_rate: float = 1e-3,
    val_fraction: float = 0.1,
    seed: int = 0,
    padding: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Fit ``model``'s actor to the demos in ``path`` (MSE on the mean action).

    Args:
        model: an SB3 PPO or SAC model whose action space is the scaled ``[-1, 1]^m``.
        path: a demo ``.npz`` from :func:`record_demos`.
        venv: the training ``VecNormalize``, if any: its observation
            statistics are first updated with the demo observations, and the
            actor is trained on normalised observations, as RL will feed it.
        epochs, batch_size, learning_rate: Adam on the actor's parameters only.
        val_fraction: fraction of episodes (at least one if there are two or
            more) held out to report a validation MSE.
        padding: the run's observation padding (``ObservationPadding.to_dict()``), if any: demos
            recorded with another padding (or none) are refused, even when the widths agree.

    Returns:
        ``{"samples", "epochs", "train_mse", "val_mse", "val_mse_before", "demo_meta"}``.
    """
    import torch

    demos = load_demos(path)
    obs, act = demos["obs"], demos["actions"]
    if obs.shape[0] == 0:
        raise ValueError(f"{path} holds no demonstrations")
    obs_dim = model.observation_space.shape[0]
    demo_padding = demos["meta"].get("padding")
    if padding is not None and demo_padding is not None and dict(demo_padding) != dict(padding):
        raise ValueError(f"demos in {path} were recorded with the observation padding {demo_padding}, the run "
                         f"pads with {padding}: record them again for this run")
    if obs.shape[1] != obs_dim or act.shape[1] != model.action_space.shape[0]:
        raise ValueError(f"demos in {path} have obs/action dims {obs.shape[1]}/{act.shape[1]}, the model "
                         f"{obs_dim}/{model.action_space.shape[0]}")
    if venv is not None and hasattr(venv, "obs_rms"):
        venv.obs_rms.update(obs.astype(np.float64))
        obs_in = venv.normalize_obs(obs)
    else:
        obs_in = obs
    rng = np.random.default_rng(seed)
    eps = np.unique(demos["episode"])
    n_val = max(1, int(round(val_fraction * len(eps)))) if len(eps) > 1 and val_fraction > 0 else 0
    val_eps = set(rng.choice(eps, size=n_val, replace=False).tolist()) if n_val else set()
    is_val = np.isin(demos["episode"], list(val_eps))
    x_tr = torch.as_tensor(obs_in[~is_val], dtype=torch.float32)
    y_tr = torch.as_tensor(act[~is_val], dtype=torch.float32)
    x_va = torch.as_tensor(obs_in[is_val], dtype=torch.float32)
    y_va = torch.as_tensor(act[is_val], dtype=torch.float32)
    model.policy.set_training_mode(True)
    opt = torch.optim.Adam(actor_parameters(model), lr=learning_rate)
    gen = torch.Generator().manual_seed(seed)

    def val_mse() -> float | None:
        if len(x_va) == 0:
            return None
        with torch.no_grad():
            return float(torch.mean((_actor_mean(model, x_va) - y_va) ** 2))

    before = val_mse()
    train_mse = float("nan")
    for _ in range(int(epochs)):
        perm = torch.randperm(len(x_tr), generator=gen)
        total, count = 0.0, 0
        for start in range(0, len(x_tr), batch_size):
            idx = perm[start : start + batch_size]
            loss = torch.mean((_actor_mean(model, x_tr[idx]) - y_tr[idx]) ** 2)
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += loss.item() * len(idx)
            count += len(idx)
        train_mse = total / max(count, 1)
    model.policy.set_training_mode(False)
    return {"samples": int(len(obs)), "epochs": int(epochs), "train_mse": train_mse, "val_mse": val_mse(),
            "val_mse_before": before, "demo_meta": demos["meta"], "path": str(path)}
