"""Real third-party clients on navigation_v0: TorchRL, SuperSuit + Stable-Baselines3, RLlib."""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

# -- TorchRL ----------------------------------------------------------------------------------


def _torchrl():
    torch = pytest.importorskip("torch")
    pz = pytest.importorskip("torchrl.envs.libs.pettingzoo")
    utils = pytest.importorskip("torchrl.envs.utils")
    torch.set_num_threads(1)
    return torch, pz.PettingZooWrapper, utils.check_env_specs


def _constant_policy(torch, action):
    def policy(td):
        shape = td["agent", "observation"].shape[:-1]
        td["agent", "action"] = torch.as_tensor(action, dtype=torch.float32).expand(*shape, len(action)).clone()
        return td

    return policy



@pytest.mark.parametrize("filtered", [False, True], ids=["parallel_env", "SafetyFilterWrapper(flat_infos=True)"])
def test_torchrl_pettingzoo_wrapper(filtered: bool) -> None:
    """PettingZooWrapper builds its specs from our spaces and infos, check_env_specs passes,
    and a rollout through TorchRL is the episode stepped by hand."""
    torch, PettingZooWrapper, check_env_specs = _torchrl()

    def make():
        env = navigation_v0.parallel_env(scenario="paper", max_steps=12)
        return SafetyFilterWrapper(env, flat_infos=True) if filtered else env

    env = PettingZooWrapper(make(), return_state=True, use_mask=False, seed=0)
    assert env.group_map == {"agent": ["agent_0", "agent_1", "agent_2"]}
    check_env_specs(env, seed=0)
    env.set_seed(0)
    action = [3.0, 0.5]
    td = env.rollout(20, policy=_constant_policy(torch, action), break_when_any_done=True)
    # the paper's disturbance is deterministic: the same episode stepped by hand
    ref = make()
    ref.reset(seed=0)
    rewards = []
    while ref.agents:
        _, rew, *_ = ref.step({a: np.array(action) for a in ref.agents})
        rewards.append([rew[a] for a in ref.possible_agents])
    T = len(rewards)
    assert td.batch_size == torch.Size([T])
    obs_dim = ref.observation_space("agent_0").shape[0]
    assert td["agent", "observation"].shape == (T, 3, obs_dim)
    np.testing.assert_allclose(td["next", "agent", "reward"][..., 0].numpy(), np.array(rewards, np.float32),
                               rtol=1e-6)
    assert bool(td["next", "done"][-1]) and not td["next", "done"][:-1].any()
    assert td["state"].shape == (T, ref.state().shape[0])
    infos = td["next", "agent", "info"]
    assert "position_error" in infos.keys()
    if filtered:  # the filter's report as flat numeric keys, e.g. whether it intervened, per step and agent
        assert infos["safety_filter_intervened"].shape[:2] == (T, 3)
        assert infos["safety_filter_applied"].shape[:2] == (T, 3)


# -- SuperSuit + SB3 --------------------------------------------------------------------------


def _supersuit_venv(n_copies: int, **env_kwargs):
    ss = pytest.importorskip("supersuit")
    pytest.importorskip("stable_baselines3")
    env = navigation_v0.parallel_env(**env_kwargs)
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(venv, n_copies, num_cpus=0, base_class="stable_baselines3")


def test_supersuit_copies_draw_their_own_random_scenarios_and_disturbances() -> None:
    """concat_vec_envs_v1 clones one env with cloudpickle: the clones must not share RNG draws."""
    N = 3
    venv = _supersuit_venv(3, scenario="random", random_kwargs={"n_agents": N, "n_obstacles": 2})
    obs = venv.reset()
    assert obs.shape[0] == 3 * N
    firsts = [obs[c * N] for c in range(3)]
    assert not np.allclose(firsts[0], firsts[1]) and not np.allclose(firsts[1], firsts[2])
    venv.close()
    # the paper scenario with a random bounded disturbance: same start, same actions, different draws
    venv = _supersuit_venv(2, scenario="paper", disturbance="ball")
    obs0 = venv.reset()
    np.testing.assert_array_equal(obs0[:N], obs0[N:])
    obs, *_ = venv.step(np.zeros((2 * N, 2), np.float32))
    assert not np.allclose(obs[:N], obs[N:])
    venv.close()


def test_supersuit_seeded_copies_are_reproducible() -> None:
    """ConcatVecEnv.reset(seed=s) resets copy c with s + c: two stacks seeded alike agree."""
    N = 3
    runs = []
    for _ in range(2):
        venv = _supersuit_venv(2, scenario="random", random_kwargs={"n_agents": N, "n_obstacles": 2},
                               disturbance="ball")
        obs, _ = venv.venv.reset(seed=11)
        step_obs, *_ = venv.step(np.full((2 * N, 2), 0.3, np.float32))
        runs.append((obs, step_obs))
        venv.close()
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert not np.allclose(runs[0][0][:N], runs[0][0][N:])  # seeds 11 and 12: different scenarios


def test_supersuit_stack_trains_with_sb3_ppo(tmp_path, monkeypatch) -> None:
    import tempfile

    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.vec_env import VecMonitor

    pytest.importorskip("torch").set_num_threads(1)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))  # where SB3's default logger would make SB3-<date>
    venv = VecMonitor(_supersuit_venv(2, scenario="paper", max_steps=20, disturbance="ball"))
    model = PPO("MlpPolicy", venv, n_steps=32, batch_size=64, n_epochs=1, device="cpu", verbose=0)
    # without a logger of its own, learn() creates an empty tempdir/SB3-<date> directory on every call
    model.set_logger(Logger(folder=None, output_formats=[]))
    model.learn(total_timesteps=2 * 3 * 32 * 2)
    assert model.num_timesteps >= 2 * 3 * 32 * 2
    assert not list(tmp_path.glob("SB3-*"))
    venv.close()


# -- RLlib ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_rllib_parallel_pettingzoo_env() -> None:
    """RLlib's ParallelPettingZooEnv (the ``dist`` extra) steps the env through its MultiAgentEnv API."""
    wrappers = pytest.importorskip("ray.rllib.env.wrappers.pettingzoo_env")
    env = wrappers.ParallelPettingZooEnv(navigation_v0.parallel_env(scenario="paper", max_steps=5))
    obs, infos = env.reset(seed=0)
    assert set(obs) == {"agent_0", "agent_1", "agent_2"}
    assert env.observation_space["agent_0"].contains(obs["agent_0"])
    done = False
    steps = 0
    while not done:
        obs, rew, terms, truncs, infos = env.step({a: np.array([1.0, 0.0], np.float32) for a in obs})
        steps += 1
        done = terms["__all__"] or truncs["__all__"]
    assert steps == 5 and truncs["__all__"] and not terms["__all__"]
    assert all(np.isfinite(r) for r in rew.values())


@pytest.mark.slow
def test_rllib_ppo_trains_on_the_env() -> None:
    """RLlib's PPO (new API stack, one shared policy) runs training iterations on navigation_v0."""
    ray = pytest.importorskip("ray")
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.env.wrappers.pettingzoo_env import ParallelPettingZooEnv
    from ray.tune.registry import register_env

    from dnmpc_gym.envs.wrappers import ScaleActions

    register_env("navigation_v0_test", lambda cfg: ParallelPettingZooEnv(
        ScaleActions(navigation_v0.parallel_env(scenario="paper", max_steps=20), limit=4.0)))
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        algo = (PPOConfig().environment("navigation_v0_test").env_runners(num_env_runners=0)
                .multi_agent(policies={"shared"}, policy_mapping_fn=lambda agent_id, episode, **kw: "shared")
                .training(train_batch_size_per_learner=240, minibatch_size=120, num_epochs=1)
                .build_algo())
        res = algo.train()
        assert res["env_runners"]["num_env_steps_sampled_lifetime"] >= 240
        assert np.isfinite(res["env_runners"]["episode_return_mean"])
        algo.stop()
    finally:
        ray.shutdown()


@pytest.mark.slow
def test_rllib_ppo_trains_a_shared_policy(tmp_path) -> None:
    """examples/rllib_ppo.py: RLlib PPO (new API stack), one module for every agent, two iterations."""
    ray = pytest.importorskip("ray")
    pytest.importorskip("ray.rllib")
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location("rllib_ppo", Path(__file__).parents[1] / "examples" / "rllib_ppo.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        algo = mod.build_config({"max_steps": 20}, train_batch_size=200, minibatch_size=100, epochs=1,
                                num_env_runners=0).build_algo()
        r1 = algo.train()
        r2 = algo.train()
        assert r2["num_env_steps_sampled_lifetime"] > r1["num_env_steps_sampled_lifetime"] >= 200
        assert set(algo.config.policies) == {"shared"}  # one module for every agent
        assert algo.get_module("shared") is not None
        ret = r2["env_runners"]["episode_return_mean"]
        assert np.isfinite(ret)
        algo.stop()
    finally:
        ray.shutdown()
