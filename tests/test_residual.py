"""Residual policy learning: the scripted prior's geometry, the zero-residual start, the time-out cost."""

from __future__ import annotations

import json

import gymnasium
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from stable_baselines3.common.vec_env import VecEnv  # noqa: E402

from dnmpc_gym import scenarios  # noqa: E402
from dnmpc_gym.envs import navigation_v0  # noqa: E402
from dnmpc_gym.policies import GreedyPolicy  # noqa: E402
from dnmpc_gym.rollout import rollout  # noqa: E402
from dnmpc_gym.training.mixed_shapes import ObservationPadding  # noqa: E402
from dnmpc_gym.training.policies import SB3Policy  # noqa: E402
from dnmpc_gym.training.presets import random_team  # noqa: E402
from dnmpc_gym.training.residual import (  # noqa: E402
    PotentialFieldPrior,
    PriorConfig,
    PriorPolicy,
    ResidualVecEnv,
    make_prior,
)
from dnmpc_gym.training.train import TrainConfig, build_model, make_vec_env, train, zero_residual  # noqa: E402

#: a padding for N <= 3, L = 1, body frame, no time feature: own 7 | 2 slots x 4 | 2 distances | 1 x 3 | 1
PAD = ObservationPadding(n_max=3, l_max=1, own_width=7, position_dim=2, time_feature=False, ego_frame=True)
CFG = PriorConfig(v_max=1.2, action_limit=2.0)


def _obs(obstacle: tuple[float, float], clearance: float, goal_ahead: float = 5.0) -> np.ndarray:
    """Agent heading +x at (-2, 0) from the centre, goal ``goal_ahead`` m straight ahead, no other agent in range."""
    o = np.zeros(PAD.width)
    o[0:2] = (-2.0, 0.0)
    o[2:4] = (1.0, 0.0)  # cos, sin of the heading
    o[4:7] = (-goal_ahead, 0.0, 0.0)  # x - x_des: the goal is ahead
    o[7 + 8 + 2 : 7 + 8 + 2 + 3] = (*obstacle, clearance)
    o[-1] = 8.0  # boundary clearance
    return o[None]


def test_prior_drives_straight_at_the_goal_in_free_space() -> None:
    u = PotentialFieldPrior(PAD, CFG)(_obs((20.0, 5.0), 19.7))[0]
    np.testing.assert_allclose(u, [1.2, 0.0], atol=1e-12)
    near = PotentialFieldPrior(PAD, CFG)(_obs((20.0, 5.0), 19.7, goal_ahead=0.3))[0]
    np.testing.assert_allclose(near, [0.3, 0.0], atol=1e-12)  # k_goal = 1: slows down near the goal


def test_prior_turns_away_from_an_obstacle_it_is_heading_into() -> None:
    """Obstacle 1.30 m ahead, 0.1 m left of the goal line, clearance 1.3038 - 0.4 - 0.5 = 0.404 m."""
    prior = PotentialFieldPrior(PAD, CFG)
    p = (1.3, 0.1)
    c = float(np.hypot(*p)) - 0.9
    left = prior(_obs(p, c))[0]
    right = prior(_obs((1.3, -0.1), c))[0]
    # passes on the goal's side: the obstacle is left of the goal line, so it turns right (omega < 0)
    assert left[1] < -0.5 and right[1] > 0.5
    np.testing.assert_allclose(left, right * [1.0, -1.0], atol=1e-12)  # mirror image
    # forward speed capped so that the clearance closes no faster than gamma (c - floor):
    # v e_x . p_hat <= 2 (0.404 - 0.05) -> v <= 0.7099 m/s (free space: 1.2)
    bound = CFG.gamma * (c - CFG.clearance_floor) / (p[0] / np.hypot(*p))
    assert 0.0 <= left[0] <= bound + 1e-12 and bound < 0.72
    # at the clearance floor it does not move forward into the obstacle at all
    stuck = prior(_obs((0.96, 0.0), 0.06))[0]
    assert stuck[0] <= CFG.gamma * 0.01 + 1e-12


def test_prior_holds_back_for_a_neighbour_about_to_leave_range() -> None:
    prior = PotentialFieldPrior(PAD, CFG)
    o = _obs((20.0, 5.0), 19.7)
    free = prior(o)[0]
    o[0, 7:11] = (-2.3, 0.0, 1.0, 1.0)  # a neighbour 2.3 m behind (range 2.5 m): the agent must not run away
    held = prior(o)[0]
    # the distance may grow at most gamma (2.5 - 0.05 - 0.05 - 2.3) = 0.2 m/s
    assert held[0] <= 0.2 + 1e-12 < free[0]
    o[0, 9] = 0.0  # the same agent but not a neighbour: no holding back
    np.testing.assert_allclose(prior(o)[0], free, atol=1e-12)


def test_prior_refuses_world_frame_observations() -> None:
    with pytest.raises(ValueError, match="ego_frame"):
        PotentialFieldPrior(ObservationPadding(3, 1, 7, 2, False, False))


def _first_obstacle_hit(policy, seeds) -> dict[int, bool]:
    out = {}
    for s in seeds:
        sc = random_team(s)
        env = navigation_v0.parallel_env(scenario=sc, disturbance="ball")
        ep = rollout(env, policy, seed=s)
        out[s] = bool(ep.violated["obstacles"])
    return out


def test_prior_avoids_the_obstacles_the_greedy_controller_hits() -> None:
    """Closed loop on random teams (not the held-out ones): greedy (straight at the goal) hits obstacles."""
    pad = ObservationPadding.for_scenario(scenarios.random(3, 1, seed=0), 6, 4, True, True)
    seeds = range(900000, 900012)
    greedy = _first_obstacle_hit(GreedyPolicy(k_v=1.0, action_limit=2.0), seeds)
    prior = _first_obstacle_hit(PriorPolicy(PotentialFieldPrior(pad, {"v_max": 1.5})), seeds)
    assert sum(greedy.values()) >= 4
    assert not any(prior[s] for s in seeds if greedy[s])


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(algo="ppo", scenario="random", shapes=[[3, 1], [4, 2]], ego_frame=True, time_feature=True,
                n_envs=1, timesteps=1024, out=str(tmp_path / "run"), progress_bar=False, action_limit=2.0,
                prior={"name": "potential_field", "v_max": 1.5}, timeout_penalty=5.0,
                hyperparams={"n_steps": 64, "batch_size": 256, "n_epochs": 1},
                bc_kwargs={"critic_warmup": 512}, checkpoint_freq=10_000)
    base.update(kw)
    return TrainConfig(**base)


def test_zero_residual_start_is_the_prior(tmp_path) -> None:
    cfg = _cfg(tmp_path)
    venv, _, _ = make_vec_env(cfg)
    model = build_model(cfg, venv)
    zero_residual(model)
    padding = venv.venv.venv.padding  # VecNormalize -> VecMonitor -> ResidualVecEnv -> MixedShapeVecEnv
    prior = make_prior(padding, {"v_max": 1.5, "action_limit": 2.0})
    learned = SB3Policy.from_model(model, vecnorm=venv, action_limit=2.0, padding=padding, prior=prior)
    alone = PriorPolicy(prior)
    sc = scenarios.random(4, 2, seed=900001)  # a team the run's padding fits (N <= 4, L <= 2)
    env = navigation_v0.parallel_env(scenario=sc, disturbance="ball")
    obs, _ = env.reset(seed=1)
    for _ in range(30):
        a, b = learned(obs, env), alone(obs, env)
        assert set(a) == set(b)
        for k in a:
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6)
        obs, *_ = env.step(a)
    # a non-zero residual moves the action
    import torch

    with torch.no_grad():
        model.policy.action_net.bias.fill_(0.25)
    obs, _ = env.reset(seed=1)
    a, b = learned(obs, env), alone(obs, env)
    assert any(not np.allclose(a[k], b[k]) for k in a)
    venv.close()


def test_short_residual_training_run_reloads_with_its_prior(tmp_path) -> None:
    rec = train(_cfg(tmp_path))
    assert rec["prior"] == {"name": "potential_field", "v_max": 1.5, "action_limit": 2.0}
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["config"]["timeout_penalty"] == 5.0 and saved["prior"]["v_max"] == 1.5
    pol = SB3Policy(tmp_path / "run")
    assert pol.prior is not None and pol.prior.config.v_max == 1.5
    env = navigation_v0.parallel_env(scenario=scenarios.random(3, 1, seed=900002), disturbance="ball")
    ep = rollout(env, pol, seed=2)
    assert ep.length > 0


def test_prior_needs_padded_body_frame_observations(tmp_path) -> None:
    with pytest.raises(ValueError, match="ego_frame"):
        _cfg(tmp_path, ego_frame=False)


class _Scripted(VecEnv):
    """Two slots; step k ends slot 0 with the k-th summary."""

    def __init__(self, summaries) -> None:
        super().__init__(2, gymnasium.spaces.Box(-np.inf, np.inf, (PAD.width,), np.float32),
                         gymnasium.spaces.Box(-1, 1, (2,), np.float32))
        self.summaries = list(summaries)
        self.sent: list[np.ndarray] = []

    def reset(self):
        return np.repeat(_obs((20.0, 5.0), 19.7), 2, axis=0).astype(np.float32)

    def step_async(self, actions):
        self.sent.append(np.asarray(actions))

    def step_wait(self):
        summary = self.summaries.pop(0)
        infos = [{"episode_summary": summary} if summary else {}, {}]
        return self.reset(), np.ones(2, np.float32), np.array([bool(summary), False]), infos

    def close(self): ...
    def get_attr(self, *a, **k): return [None, None]
    def set_attr(self, *a, **k): ...
    def env_method(self, *a, **k): return [None, None]
    def env_is_wrapped(self, *a, **k): return [False, False]
    def seed(self, seed=None): return [None, None]


def test_residual_vec_env_adds_the_prior_and_charges_time_outs_only() -> None:
    inner = _Scripted([{"success": 0.0, "violated": 0.0}, {"success": 1.0, "violated": 0.0},
                       {"success": 0.0, "violated": 1.0}, None])
    venv = ResidualVecEnv(inner, PotentialFieldPrior(PAD, CFG), high=2.0, timeout_penalty=3.0)
    venv.reset()
    rewards = []
    for _ in range(4):
        _, r, _, _ = venv.step(np.array([[0.1, -0.2], [0.0, 0.0]], np.float32))
        rewards.append(r.tolist())
    # prior (1.2, 0) m/s / 2 = (0.6, 0) in policy units, plus the residual
    np.testing.assert_allclose(inner.sent[0], [[0.7, -0.2], [0.6, 0.0]], atol=1e-6)
    assert rewards == [[-2.0, 1.0], [1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]  # only the time-out pays
    with pytest.raises(ValueError, match="timeout_penalty"):
        ResidualVecEnv(inner, PotentialFieldPrior(PAD, CFG), high=2.0, timeout_penalty=-1.0)


def test_sweep_evaluates_the_prior_alone_on_the_held_out_episodes(tmp_path) -> None:
    from dnmpc_gym.training.sweep import evaluate_run, prior_rows_spec

    with pytest.raises(ValueError, match="no scripted prior"):
        prior_rows_spec("paper", tmp_path)
    spec = prior_rows_spec("random", tmp_path, episodes=2, disturbances=["ball"])
    spec["eval"]["settings"] = ["prior"]
    eps = evaluate_run(spec)["prior|ball"]
    assert [e["seed"] for e in eps] == [555000, 555001]
    assert [e["n_agents"] for e in eps] == [random_team(s).n_agents for s in (555000, 555001)]
    assert all(np.isnan(e["interventions"]) for e in eps)  # unfiltered
    # resumable episode by episode: a longer evaluation runs only the new episode, the cut last line is rerun
    import dnmpc_gym.training.evaluate as evaluate

    cache = tmp_path / "random" / "prior" / "episodes" / "prior|ball.jsonl"
    assert len(cache.read_text().splitlines()) == 3  # the key, then one line per episode
    cache.write_text(cache.read_text()[:-20])  # an interrupted write of episode 555001
    ran = []
    real = evaluate.run_episode
    evaluate.run_episode = lambda env, pol, s, options=None: ran.append(s) or real(env, pol, s, options=options)
    try:
        spec["eval"]["episodes"] = 3
        longer = evaluate_run(spec)["prior|ball"]
    finally:
        evaluate.run_episode = real
    assert ran == [555001, 555002] and [e["seed"] for e in longer] == [555000, 555001, 555002]
    timing = ("wall_s", "compute_ms", "policy_ms", "filter_ms")
    for a, b in zip(eps, longer[:2], strict=True):  # the same episodes (timing and NaN fields left out)
        assert {k: v for k, v in a.items() if k not in timing and v == v} == \
            {k: v for k, v in b.items() if k not in timing and v == v}
    other = json.loads(json.dumps(spec))
    other["prior"]["v_max"] = 1.0  # another prior: its episodes are not mixed with these
    with pytest.raises(FileExistsError, match="another run or setting"):
        evaluate_run(other)


def _team_observations(seeds, steps: int = 40) -> np.ndarray:
    """Padded body-frame observations of the prior's own closed loop on random teams (N = 3..6, L = 1..4)."""
    pad = ObservationPadding(n_max=6, l_max=4, own_width=7, position_dim=2, time_feature=True, ego_frame=True)
    policy = PriorPolicy(PotentialFieldPrior(pad, {"v_max": 1.5}))
    rows = []
    for s in seeds:
        env = navigation_v0.parallel_env(scenario=random_team(s), disturbance="ball")
        obs, _ = env.reset(seed=s)
        for _ in range(steps):
            if not env.agents:
                break
            padded = pad.pad_dict(obs, env)
            rows += [padded[a] for a in env.agents]
            obs, *_ = env.step(policy(obs, env))
    return np.array(rows)


def test_compiled_prior_equals_the_numpy_definition() -> None:
    """The compiled prior (what runs everywhere) against its numpy definition on real and perturbed inputs."""
    obs = _team_observations(range(900100, 900108))
    rng = np.random.default_rng(0)
    noisy = obs + rng.normal(0.0, 0.3, obs.shape) * (rng.random(obs.shape) < 0.3)  # stretched, crowded rows
    for cfg in ({"v_max": 1.5}, {"v_max": 1.2, "reverse": True, "gamma": 3.0}):
        prior = PotentialFieldPrior(ObservationPadding(6, 4, 7, 2, True, True), cfg)
        for o in (obs, noisy, obs.astype(np.float32)):
            fast, ref = prior(o), prior.reference(o)
            assert fast.shape == ref.shape == (len(o), 2)
            np.testing.assert_allclose(fast, ref, rtol=0.0, atol=1e-12)
        assert np.abs(prior(obs)).max() > 0.5  # the comparison is not of zeros
    assert len(obs) > 500


@pytest.mark.slow
def test_residual_training_with_the_filter_in_the_loop_forecasts_prior_plus_residual(tmp_path) -> None:
    """The random-filter recipe in small: the residual behind the filter, the hook handing the filter the
    policy being trained (prior + network), and the correction penalty in the reward."""
    from dnmpc_gym.training.filter_hook import ForecastHook, TrainingForecast
    from dnmpc_gym.training.presets import preset_config

    base = preset_config("random-filter", seed=0)
    assert base["safety_filter"] and base["filter_forecast"] and base["prior"] and not base["engine"]
    assert base["reward_kwargs"]["correction_penalty"] > 0 and base["max_minutes"] <= 10
    cfg = _cfg(tmp_path, shapes=[[3, 1]], safety_filter=True, filter_forecast=True, engine=False,
               subprocess=False, timesteps=192, hyperparams={"n_steps": 32, "batch_size": 96, "n_epochs": 1},
               bc_kwargs={"critic_warmup": 96}, reward_kwargs={"correction_penalty": 0.5})
    pushed = []
    real_push = ForecastHook._push
    ForecastHook._push = lambda self: pushed.append(self.prior) or real_push(self)
    try:
        rec = train(cfg)
    finally:
        ForecastHook._push = real_push
    assert rec["num_timesteps"] >= 192 and rec["prior"]["v_max"] == 1.5
    assert len(pushed) >= 2 and all(p is not None for p in pushed)  # every rollout, with the prior
    # the forecast of a residual model is what the deployed policy does (prior + network mean)
    pol = SB3Policy(tmp_path / "run")
    fc = TrainingForecast(pol.model.policy, None, 2.0, pol.padding, pol.prior)
    fc.norm = pol.vecnorm  # the saved statistics (normalize_obs, not updated)
    env = navigation_v0.parallel_env(scenario=scenarios.random(3, 1, seed=900003), disturbance="ball")
    obs, _ = env.reset(seed=3)
    a, b = fc(obs, env), pol(obs, env)
    assert set(a) == set(b) == set(env.agents)
    for k in a:
        np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="padding"):
        TrainingForecast(pol.model.policy, None, 2.0, None, pol.prior)


def test_warm_start_from_a_preset_starts_from_its_weights_and_statistics(tmp_path, monkeypatch) -> None:
    """``warm_start="preset:NAME"`` trains NAME with the same seed into ``out/warm_start`` first and starts
    from its weights (the action layer is not zeroed again) and observation statistics; a finished warm
    start is reused, not retrained; a finished one of another config is refused, not overwritten."""
    import torch

    from dnmpc_gym.training import presets

    tiny = {k: v for k, v in _cfg(tmp_path, timesteps=768, bc_kwargs={"critic_warmup": 256}).to_dict().items()
            if k not in ("out", "seed", "progress_bar")}
    monkeypatch.setitem(presets.PRESETS, "tiny", tiny)
    # only the critic warm-up (the actor frozen): the actor must stay exactly the warm start's
    cfg = _cfg(tmp_path, warm_start="preset:tiny", timesteps=128, seed=3,
               hyperparams={"n_steps": 64, "batch_size": 128, "n_epochs": 1}, bc_kwargs={"critic_warmup": 128})
    rec = train(cfg)
    warm = rec["warm_start"]
    assert warm["preset"] == "tiny" and warm["trained_now"] and warm["num_timesteps"] >= 768
    assert rec["wall_time_s_with_warm_start"] > rec["wall_time_s"]
    from stable_baselines3 import PPO

    base = PPO.load(str(tmp_path / "run" / "warm_start" / "model.zip"), device="cpu")
    assert json.loads((tmp_path / "run" / "warm_start" / "config.json").read_text())["config"]["seed"] == 3
    after = PPO.load(str(tmp_path / "run" / "model.zip"), device="cpu")
    b, a = base.policy.state_dict(), after.policy.state_dict()
    assert torch.count_nonzero(b["action_net.weight"]) > 0  # the base learned a residual: not the prior
    for k in b:
        if k.startswith(("mlp_extractor.policy_net", "action_net", "log_std")):
            assert torch.equal(a[k], b[k]), k
    assert any(not torch.equal(a[k], b[k]) for k in b if k.startswith(("value_net", "mlp_extractor.value_net")))
    # the run's statistics continue the warm start's (count grows from the base's, not from 0)
    with np.load(tmp_path / "run" / "warm_start" / "vecnormalize.npz") as d0, \
            np.load(tmp_path / "run" / "vecnormalize.npz") as d1:
        assert float(d1["obs_count"]) > float(d0["obs_count"]) > 700
    # reused when finished (not retrained); refused when it is of another config
    rec2 = train(TrainConfig(**{**cfg.to_dict(), "out": str(tmp_path / "run")}))
    assert not rec2["warm_start"]["trained_now"]
    monkeypatch.setitem(presets.PRESETS, "tiny", {**tiny, "timeout_penalty": 1.0})
    with pytest.raises(FileExistsError, match="another config"):
        train(cfg)
    with pytest.raises(ValueError, match="warm_start must be"):
        _cfg(tmp_path, warm_start="run:x")


def test_episode_log_counts_one_row_per_team_on_mixed_team_sizes(tmp_path) -> None:
    """Teams of 3 and 2 agents in one VecEnv (slots 0-2 and 3-4): one row per team episode with the team's
    summed MPC cost, not one row per agent slot."""
    import csv
    from types import SimpleNamespace

    from stable_baselines3.common.logger import Logger

    from dnmpc_gym.training.callbacks import InfoStatsCallback

    venv, _, _ = make_vec_env(_cfg(tmp_path))  # the real stack exposes the team layout through its wrappers
    assert len(venv.team_sizes) == venv.num_envs and venv.team_starts[0] and sum(venv.team_starts) >= 1
    assert all(venv.team_sizes[i] == venv.team_sizes[i - 1] for i in range(1, venv.num_envs)
               if not venv.team_starts[i])
    venv.close()
    cb = InfoStatsCallback(1, csv_path=tmp_path / "episodes.csv")
    env = SimpleNamespace(num_envs=5, team_sizes=np.array([3, 3, 3, 2, 2]),
                          team_starts=np.array([True, False, False, True, False]))
    cb.model = SimpleNamespace(get_env=lambda: env, get_vec_normalize_env=lambda: None, logger=Logger(None, []))
    cb._on_training_start()
    summary = {"success": 1.0, "violated": 0.0, "interventions": 0.0, "length": 7}
    cb.num_timesteps = 35
    cb.locals = {"infos": [{"mpc_cost": c, "episode_summary": dict(summary)} for c in (1.0, 2.0, 3.0, 10.0, 20.0)],
                 "dones": np.ones(5, dtype=bool), "rewards": np.zeros(5)}
    cb._on_step()
    cb._on_training_end()
    rows = list(csv.DictReader(open(tmp_path / "episodes.csv")))
    assert [(r["copy"], float(r["mpc_cost"])) for r in rows] == [("0", 6.0), ("1", 30.0)]
