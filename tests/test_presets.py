"""Training presets: per-episode disturbance mixtures, padded observations, mixed team shapes."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.disturbances import EpisodeMixture, PaperSinusoid, UniformBall, make_disturbance
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.observations import ObservationLayout
from dnmpc_gym.training.mixed_shapes import ObservationPadding
from dnmpc_gym.training.presets import PRESETS, SHAPES, preset_config, random_team


def test_mixture_draws_one_model_per_episode_from_the_copys_stream():
    mix = make_disturbance("mix:paper,ball")
    assert isinstance(mix, EpisodeMixture) and not mix.state_dependent
    w = np.full(3, 0.1)
    x = np.zeros((3, 3))
    picks = []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        d0 = mix.sample_period(rng, np.array([0.0, 0.01]), x, w)
        comp = mix.current(rng)
        picks.append(type(comp))
        later = mix.sample_period(rng, np.array([0.5, 0.51]), x, w)
        assert mix.current(rng) is comp  # the same model all episode
        if isinstance(comp, PaperSinusoid):
            np.testing.assert_allclose(later[:, 0, 0], 0.1 * np.sin(2 * np.array([0.5, 0.51])))
            np.testing.assert_allclose(d0[0], 0.0)
        else:
            assert np.all(np.linalg.norm(later, axis=2) <= 0.1 + 1e-12)
    assert {PaperSinusoid, UniformBall} == set(picks)
    # the tightening bound is the largest of the components' (the sinusoid's sqrt(3) w~)
    assert mix.norm_bound(0.1, 3) == pytest.approx(0.1 * np.sqrt(3))
    with pytest.raises(ValueError, match="weights"):
        EpisodeMixture(["paper", "ball"], weights=[1.0, -1.0])
    with pytest.raises(ValueError, match="unknown disturbance"):
        make_disturbance("mix:paper,typo")


def test_mixture_env_is_reproducible_under_a_seed():
    def run(seed):
        env = navigation_v0.parallel_env(scenario="paper", disturbance="mix:paper,ball")
        out = []
        for ep in range(3):
            env.reset(seed=seed + ep)
            for _ in range(3):
                env.step({a: np.array([1.0, 0.2]) for a in env.agents})
            out.append(env.state().copy())
        return np.array(out)

    np.testing.assert_array_equal(run(5), run(5))


def test_padding_keeps_every_part_and_fills_the_rest_as_the_env_would():
    sc = scenarios.random(3, 2, seed=4)
    env = navigation_v0.parallel_env(scenario=sc)
    obs, _ = env.reset(seed=0)
    lay = ObservationLayout(sc)
    own = int(lay.widths[0] - lay.common_width)
    pad = ObservationPadding.for_scenario(sc, 6, 4, time_feature=True)
    o = np.stack([obs[a] for a in env.possible_agents])
    p = pad.pad(o, 3, 2, t=0.5, duration=sc.duration)
    n = 2
    assert p.shape == (3, own + 5 * 4 + 5 + 4 * 3 + 1 + 3)
    np.testing.assert_array_equal(p[:, :own], o[:, :own])
    np.testing.assert_array_equal(p[:, own : own + 2 * (n + 2)], o[:, own : own + 2 * (n + 2)])
    assert np.all(p[:, own + 2 * (n + 2) : own + 5 * (n + 2)] == 0)  # absent agents: present flag 0
    ob0 = own + 5 * (n + 2) + 5
    src = own + 2 * (n + 2) + 2
    np.testing.assert_array_equal(p[:, ob0 : ob0 + 2 * (n + 1)], o[:, src : src + 2 * (n + 1)])
    np.testing.assert_array_equal(p[:, ob0 + 2 * (n + 1) : ob0 + 3 * (n + 1)], o[:, src : src + n + 1])  # obstacle 0 again
    assert p[0, -4] == o[0, -1]  # boundary clearance
    np.testing.assert_allclose(p[0, -3:], [0.5 / sc.duration, np.sin(1.0), np.cos(1.0)], rtol=1e-6)
    with pytest.raises(ValueError, match="N = 7"):
        pad.pad(np.zeros((7, 10)), 7, 2)
    with pytest.raises(ValueError, match="do not match"):
        pad.pad(o[:, :-1], 3, 2)


def test_presets_and_held_out_teams():
    assert set(PRESETS) == {"paper", "random", "random-filter"}
    cfg = preset_config("paper", seed=3)
    assert cfg["out"] == "runs/paper_seed3" and cfg["init"] == "bc:runs/paper_seed3/demos.npz"
    # 8.5 min of BC + PPO: with the demos' recording inside the 10-minute budget
    assert cfg["max_minutes"] == 8.5 and cfg["torch_threads"] == 1
    assert preset_config("random")["max_minutes"] == 10.0
    # the random presets' budgets are timesteps (the same model on any machine), ending on a rollout boundary:
    # 16 team shapes x n_envs copies x N agents slots x n_steps samples per PPO rollout
    for name in ("random", "random-filter"):
        rc = preset_config(name)
        slots = sum(rc["n_envs"] * n for n, _ in rc["shapes"])
        assert rc["timesteps"] < 10**6 and rc["timesteps"] % (slots * rc["hyperparams"]["n_steps"]) == 0, name
    # the paper preset too, on its 64 copies x 3 agents x 64 steps; random-filter continues the random preset
    pc = preset_config("paper")
    assert pc["timesteps"] % (pc["n_envs"] * 3 * pc["hyperparams"]["n_steps"]) == 0 and pc["timesteps"] < 2 * 10**6
    assert preset_config("random-filter")["warm_start"] == "preset:random"
    # each training seed records its own demos; --hp keys merge into the preset's batched configuration
    assert cfg["demos"]["seed"] == 3000 and preset_config("paper", seed=0)["demos"]["seed"] == 0
    merged = preset_config("paper", hyperparams={"n_epochs": 5})
    assert merged["n_envs"] == 64 and merged["hyperparams"] == {"n_steps": 64, "batch_size": 4096, "n_epochs": 5}
    assert PRESETS["paper"]["hyperparams"]["n_epochs"] == 3  # the preset itself is not modified
    from dnmpc_gym.envs.wrappers.shaped_reward import RewardConfig

    reward = RewardConfig(**cfg["reward_kwargs"])  # the margin term is on, one margin per spec
    assert reward.margin_penalty > 0 and len(reward.margin) == 4
    assert preset_config("random-filter")["filter_forecast"] and preset_config("random")["shapes"]
    with pytest.raises(ValueError, match="unknown preset"):
        preset_config("papr")
    seen = {(sc.n_agents, len(sc.obstacles)) for sc in (random_team(s) for s in range(60))}
    assert seen <= set(SHAPES) and len(seen) >= 10
    assert random_team(11).to_dict() == random_team(11).to_dict()


def test_training_with_the_filter_in_the_loop_forecasts_the_policy_being_trained(tmp_path, monkeypatch):
    pytest.importorskip("stable_baselines3")
    from dnmpc_gym.controllers.policy_forecast import PolicyForecast
    from dnmpc_gym.training.filter_hook import TrainingForecast
    from dnmpc_gym.training.train import TrainConfig, train

    calls = []
    real = PolicyForecast.plans

    def counting(self, env, state, t, proposed, K):
        plans = real(self, env, state, t, proposed, K)
        assert isinstance(self.policy, TrainingForecast)
        calls.append({a: p.copy() for a, p in plans.items()})
        return plans

    monkeypatch.setattr(PolicyForecast, "plans", counting)
    cfg = TrainConfig(scenario="paper", safety_filter=True, filter_forecast=True, subprocess=False, n_envs=1,
                      timesteps=96, out=str(tmp_path / "run"), progress_bar=False, checkpoint_freq=10_000,
                      reward_kwargs={"correction_penalty": 0.5}, env_kwargs={"max_steps": 20},
                      hyperparams={"n_steps": 32, "batch_size": 32, "n_epochs": 1})
    record = train(cfg)
    assert record["num_timesteps"] >= 96
    steps = record["num_timesteps"] // 3  # env steps: one forecast per filtered step
    assert len(calls) == steps
    K = next(iter(calls[0].values())).shape[0]
    assert K == 6 and all(p.shape == (K, 2) and np.all(np.isfinite(p)) for c in calls for p in c.values())


def _world_obs(theta, goal_err, others, obstacles, own_pos):
    """A hand-built padded-width-free observation of a unicycle team N = 3, L = 2 (see observations.py)."""
    row = [*own_pos, np.cos(theta), np.sin(theta), *goal_err]
    for rel, in_n in others:
        row += [*rel, in_n, 1.0]
    row += [0.7, 0.2]  # neighbour distances
    for rel, clear in obstacles:
        row += [*rel, clear]
    row += [1.5]  # boundary clearance
    return np.asarray([row], np.float32)


def _rot(v, phi):
    c, s = np.cos(phi), np.sin(phi)
    return [c * v[0] - s * v[1], s * v[0] + c * v[1]]


def test_ego_frame_rotates_planar_vectors_and_lists_obstacles_nearest_first():
    pad = ObservationPadding(3, 2, 7, 2, ego_frame=True)
    # heading pi/2 (facing +y): a goal error (1, 0) in the world is (0, -1) in the body frame
    # (x_i - x_des points to the agent's right: the goal lies on its left)
    o = _world_obs(np.pi / 2, [1.0, 0.0, 0.3], [([0.0, 2.0], 1.0), ([-1.0, 0.0], 0.0)],
                   [([3.0, 0.0], 2.0), ([0.0, -1.0], 0.5)], [0.5, 0.0])
    p = pad.pad(o, 3, 2)[0]
    np.testing.assert_allclose(p[4:7], [0.0, -1.0, 0.3], atol=1e-6)  # the heading error is not rotated
    np.testing.assert_allclose(p[0:2], [0.0, -0.5], atol=1e-6)
    np.testing.assert_allclose(p[7:11], [2.0, 0.0, 1.0, 1.0], atol=1e-6)  # the agent ahead: +x in the body frame
    np.testing.assert_allclose(p[11:15], [0.0, 1.0, 0.0, 1.0], atol=1e-6)  # the one on its left (-x world)
    ob = 7 + 2 * 4 + 2
    # the obstacle 0.5 m clear comes first: (0, -1) world is behind the agent: (-1, 0) in the body frame
    np.testing.assert_allclose(p[ob : ob + 6], [-1.0, 0.0, 0.5, 0.0, -3.0, 2.0], atol=1e-6)
    # the same team rotated by any angle gives the same observation but for the world cos/sin of the heading
    for phi in (0.3, -2.0, 3.0):
        r = _world_obs(np.pi / 2 + phi, [*_rot([1.0, 0.0], phi), 0.3],
                       [(_rot([0.0, 2.0], phi), 1.0), (_rot([-1.0, 0.0], phi), 0.0)],
                       [(_rot([3.0, 0.0], phi), 2.0), (_rot([0.0, -1.0], phi), 0.5)], _rot([0.5, 0.0], phi))
        q = pad.pad(r, 3, 2)[0]
        keep = np.r_[0:2, 4 : len(q)]
        np.testing.assert_allclose(q[keep], p[keep], atol=1e-5)
    plain = ObservationPadding(3, 2, 7, 2).pad(o, 3, 2)[0]
    np.testing.assert_array_equal(plain[4:6], o[0, 4:6])  # off by default: the world frame, unchanged
    assert "ego_frame" not in ObservationPadding(3, 2, 7, 2).to_dict()
    assert ObservationPadding(**pad.to_dict()).ego_frame
    with pytest.raises(ValueError, match="one heading angle"):
        ObservationPadding(3, 2, 6, 3, ego_frame=True)


def test_demos_on_random_teams_record_padded_observations_per_team(tmp_path):
    from dnmpc_gym.training.bc import load_demos, record_demos
    from dnmpc_gym.training.policies import GreedyPolicy

    pad = ObservationPadding(4, 2, 7, 2, time_feature=True, ego_frame=True)
    teams = {"n_agents": [3, 4], "n_obstacles": [1, 2]}
    meta = record_demos(tmp_path / "d.npz", episodes=4, scenario="random", seed=20, policy=GreedyPolicy(),
                        env_kwargs={"max_steps": 6}, padding=pad.to_dict(), teams=teams, verbose=False)
    d = load_demos(tmp_path / "d.npz")
    assert d["obs"].shape[1] == pad.width == meta["obs_dim"]
    for e in range(4):
        sc = random_team(20 + e, n_agents=(3, 4), n_obstacles=(1, 2))
        rows = d["episode"] == e
        assert d["agent"][rows].max() + 1 == sc.n_agents  # episode e ran on team random_team(20 + e)
        env = navigation_v0.parallel_env(scenario=sc, max_steps=6)
        obs, _ = env.reset(seed=20 + e, options={"scenario": sc})
        first = pad.pad(np.stack([obs[a] for a in env.possible_agents]), sc.n_agents, len(sc.obstacles),
                        0.0, sc.duration)
        np.testing.assert_allclose(d["obs"][rows][: sc.n_agents], first, rtol=1e-6, atol=1e-6)
    with pytest.raises(ValueError, match="scenario='random'"):
        record_demos(tmp_path / "x.npz", episodes=1, scenario="paper", teams=teams, verbose=False)
    from dnmpc_gym.training.bc import pretrain

    class Model:  # only the spaces are read before the padding check
        observation_space = gymnasium.spaces.Box(-1, 1, (pad.width,))
        action_space = gymnasium.spaces.Box(-1, 1, (2,))

    world = {k: v for k, v in pad.to_dict().items() if k != "ego_frame"}
    with pytest.raises(ValueError, match="observation padding"):  # same width, another frame: refused
        pretrain(Model(), tmp_path / "d.npz", padding=world)
