"""MultiAgentVecEnv: slot layout, episode ends, truncation flags, seeding, SB3 checks."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from pettingzoo import ParallelEnv  # noqa: E402
from stable_baselines3.common.env_checker import check_env  # noqa: E402
from stable_baselines3.common.vec_env import VecCheckNan  # noqa: E402

from dnmpc_gym.training.vec_env import MultiAgentVecEnv  # noqa: E402


class ToyParallel(ParallelEnv):
    """Deterministic 3-agent env whose observations reveal who and when they are.

    obs of agent k = [seed_id, k, t, episode, last action[0]]; reward = 10 k + t.
    An episode lasts ``3 + seed_id % 2`` steps (the length is fixed at the
    seeded reset); an odd seed truncates, an even one terminates.
    """

    metadata = {"name": "toy_v0"}

    def __init__(self, n_agents: int = 3) -> None:
        self.possible_agents = [f"a{k}" for k in range(n_agents)]
        self._obs = gymnasium.spaces.Box(-1e6, 1e6, (5,), np.float32)
        self._act = gymnasium.spaces.Box(-1e6, 1e6, (2,), np.float32)
        self.seed_id = -1
        self.episode = -1
        self.render_mode = None

    def observation_space(self, agent):
        return self._obs

    def action_space(self, agent):
        return self._act

    def _ob(self, k: int, a0: float) -> np.ndarray:
        return np.array([self.seed_id, k, self.t, self.episode, a0], dtype=np.float32)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.seed_id = seed
        self.episode += 1
        self.t = 0
        self.agents = list(self.possible_agents)
        return {a: self._ob(k, -1.0) for k, a in enumerate(self.agents)}, {a: {"reset": True} for a in self.agents}

    def step(self, actions):
        self.t += 1
        length = 3 + self.seed_id % 2
        end = self.t >= length
        truncated = end and self.seed_id % 2 == 1
        terminated = end and not truncated
        obs = {a: self._ob(k, float(actions[a][0])) for k, a in enumerate(self.possible_agents)}
        rew = {a: 10.0 * k + self.t for k, a in enumerate(self.possible_agents)}
        terms = dict.fromkeys(self.possible_agents, terminated)
        truncs = dict.fromkeys(self.possible_agents, truncated)
        infos = {a: {"k": k} for k, a in enumerate(self.possible_agents)}
        if end:
            self.agents = []
        return obs, rew, terms, truncs, infos


class DyingAgentEnv(ToyParallel):
    """agent a0 terminates alone at step 1: not supported, must raise."""

    def step(self, actions):
        obs, rew, terms, truncs, infos = super().step(actions)
        terms["a0"] = True
        return obs, rew, terms, truncs, infos


def _slot_actions(venv: MultiAgentVecEnv) -> np.ndarray:
    a = np.zeros((venv.num_envs, 2), dtype=np.float32)
    a[:, 0] = np.arange(venv.num_envs)
    return a


@pytest.mark.parametrize("subprocess", [False, True])
def test_slots_align_and_episode_ends(subprocess: bool) -> None:
    venv = MultiAgentVecEnv([ToyParallel, ToyParallel], subprocess=subprocess)
    try:
        N = 3
        assert venv.num_envs == 2 * N and venv.n_agents == N
        venv.seed(10)  # copy 0: seed 10 (3 steps, terminates); copy 1: seed 11 (4 steps, truncates)
        obs = venv.reset()
        assert obs.shape == (6, 5) and obs.dtype == np.float32
        for c in range(2):
            for k in range(N):
                i = venv.slot(c, k)
                assert i == c * N + k
                assert obs[i, 0] == 10 + c and obs[i, 1] == k and obs[i, 2] == 0
        assert all(info == {"reset": True} for info in venv.reset_infos)
        acts = _slot_actions(venv)
        for t in range(1, 5):
            obs, rew, dones, infos = venv.step(acts)
            assert rew.shape == (6,) and dones.shape == (6,) and dones.dtype == bool
            for c in range(2):
                length = 3 + c
                for k in range(N):
                    i = c * N + k
                    local_t = t if t <= length else t - length  # copy 0 restarted after step 3
                    assert rew[i] == pytest.approx(10 * k + local_t)
                    assert infos[i]["k"] == k
                    assert dones[i] == (t == length)
                    if t == length:
                        term = infos[i]["terminal_observation"]
                        assert term[0] == 10 + c and term[1] == k and term[2] == t
                        assert term[4] == i  # the action of slot i reached agent k of copy c
                        assert infos[i]["TimeLimit.truncated"] is (c == 1)
                        # auto-reset: the returned obs is the next episode's first
                        assert obs[i, 2] == 0 and obs[i, 3] == 1 and obs[i, 4] == -1
                        assert venv.reset_infos[i] == {"reset": True}
                    elif t < length:
                        assert "terminal_observation" not in infos[i]
                        assert obs[i, 2] == t and obs[i, 4] == i
        # copy 0 restarted at t = 3: one more step puts it at t = 1 of episode 1
        obs, *_ = venv.step(acts)
        assert obs[0, 2] == 2 and obs[0, 3] == 1
        assert venv.get_attr("seed_id") == [10, 10, 10, 11, 11, 11]
        assert venv.get_attr("seed_id", indices=[4]) == [11]
        venv.set_attr("seed_id", 7, indices=[0])
        assert venv.get_attr("seed_id") == [7, 7, 7, 11, 11, 11]
        assert venv.env_is_wrapped(gymnasium.Wrapper) == [False] * 6
    finally:
        venv.close()


def test_unequal_agent_ends_are_rejected() -> None:
    venv = MultiAgentVecEnv([DyingAgentEnv])
    venv.reset()
    with pytest.raises(ValueError, match="finish together"):
        venv.step(np.zeros((3, 2), np.float32))


def test_wrong_number_of_actions_is_rejected() -> None:
    venv = MultiAgentVecEnv([ToyParallel])
    venv.reset()
    with pytest.raises(ValueError, match="expected 3 actions"):
        venv.step(np.zeros((2, 2), np.float32))


def _nav(**kw):
    from dnmpc_gym.envs import navigation_v0

    return navigation_v0.parallel_env(**kw)


class _NavFactory:
    def __init__(self, **kw):
        self.kw = kw

    def __call__(self):
        return _nav(**self.kw)


def test_navigation_slots_match_the_env_and_seeding() -> None:
    """Slot c*N+k holds agent k of copy c reset with seed s+c, step for step."""
    venv = MultiAgentVecEnv([_NavFactory(scenario="random")] * 2)
    refs = [_nav(scenario="random") for _ in range(2)]
    venv.seed(3)
    obs = venv.reset()
    ref_obs = [r.reset(seed=3 + c)[0] for c, r in enumerate(refs)]
    agents = refs[0].possible_agents
    N = len(agents)
    assert not np.allclose(obs[0], obs[N])  # different seeds -> different random scenarios
    rng = np.random.default_rng(0)
    for _ in range(5):
        for c in range(2):
            for k, a in enumerate(agents):
                np.testing.assert_allclose(obs[c * N + k], ref_obs[c][a])
        acts = rng.uniform(-0.3, 0.3, size=(2 * N, 2)).astype(np.float32)
        obs, rew, dones, infos = VecCheckNan(venv, raise_exception=True).step(acts)
        for c, r in enumerate(refs):
            ref_obs[c], ref_rew, *_ = r.step({a: acts[c * N + k] for k, a in enumerate(agents)})
            for k, a in enumerate(agents):
                assert rew[c * N + k] == pytest.approx(ref_rew[a], rel=1e-6)
    venv.close()


def test_navigation_truncation_is_flagged() -> None:
    venv = MultiAgentVecEnv([_NavFactory(scenario="paper", max_steps=3)])
    venv.seed(0)
    venv.reset()
    for _ in range(3):
        _, _, dones, infos = venv.step(np.zeros((3, 2), np.float32))
    assert dones.all()
    assert all(i["TimeLimit.truncated"] for i in infos)
    assert all(i["terminal_observation"].shape == (venv.observation_space.shape[0],) for i in infos)


class SingleAgentView(gymnasium.Env):
    """agent_0 of navigation_v0 as a Gymnasium env (the others hold still), for SB3's check_env."""

    def __init__(self) -> None:
        self.par = _nav(scenario="paper")
        self.agent = self.par.possible_agents[0]
        self.observation_space = self.par.observation_space(self.agent)
        self.action_space = self.par.action_space(self.agent)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        obs, infos = self.par.reset(seed=seed)
        return obs[self.agent], infos[self.agent]

    def step(self, action):
        acts = {a: np.zeros(2) for a in self.par.agents}
        acts[self.agent] = action
        obs, rew, terms, truncs, infos = self.par.step(acts)
        return obs[self.agent], float(rew[self.agent]), terms[self.agent], truncs[self.agent], infos[self.agent]


def test_sb3_check_env_on_single_agent_view() -> None:
    with pytest.warns(UserWarning):  # SB3 recommends a symmetric [-1, 1] box; ours is [-u~, u~]
        check_env(SingleAgentView(), warn=True)


# -- the engine's VecEnv ------------------------------------------------------------------------


def _stacks(n_envs: int, **cfg_kw):
    from dnmpc_gym.training.train import TrainConfig, make_engine_vec_env

    cfg = TrainConfig(n_envs=n_envs, progress_bar=False, **cfg_kw).to_dict()
    old = MultiAgentVecEnv([lambda: __import__("dnmpc_gym.training.train", fromlist=["make_env"]).make_env(cfg)]
                           * n_envs)
    return make_engine_vec_env(cfg), old


@pytest.mark.parametrize("scenario,reward,margin", [("paper", "shaped", 0.0), ("random", "shaped", 0.0),
                                                    ("paper", "mpc", 0.0), ("paper", "shaped", 0.4)])
def test_engine_vec_env_matches_the_per_copy_stack(scenario: str, reward: str, margin: float) -> None:
    """Same slots, observations, training rewards, dones, terminal observations and episode
    summaries as MultiAgentVecEnv over make_env copies, through episode ends and auto-resets
    (with the margin term: the paper's agents start 0.2 m apart, inside a 0.4 m margin)."""
    kw = dict(scenario=scenario, reward=reward, env_kwargs={"max_steps": 15, "disturbance": "ball"},
              random_kwargs={"n_agents": 3, "n_obstacles": 2},
              reward_kwargs={"margin": margin, "margin_penalty": 2.0} if margin else {})
    new, old = _stacks(3, **kw)
    assert new.num_envs == old.num_envs == 9 and new.n_agents == old.n_agents == 3
    assert new.observation_space == old.observation_space and new.action_space == old.action_space
    new.seed(4)
    old.seed(4)
    np.testing.assert_array_equal(new.reset(), old.reset())
    rng = np.random.default_rng(0)
    ends = 0
    team_cost = np.zeros(3)  # the per-copy stack's sum of infos[slot]["mpc_cost"] per copy
    for _ in range(40):
        acts = rng.uniform(-1.2, 1.2, size=(9, 2)).astype(np.float32)  # some outside [-1, 1]: clipped
        o1, r1, d1, i1 = new.step(acts)
        o2, r2, d2, i2 = old.step(acts)
        team_cost += np.array([i2[i]["mpc_cost"] for i in range(9)]).reshape(3, 3).sum(axis=1)
        assert (o1.dtype, r1.dtype, d1.dtype) == (np.float32, np.float32, np.bool_) and len(i1) == 9
        assert o1.shape == (9, *new.observation_space.shape) and r1.shape == d1.shape == (9,)
        np.testing.assert_array_equal(o1, o2)
        np.testing.assert_array_equal(d1, d2)
        np.testing.assert_allclose(r1, r2, rtol=1e-5, atol=2e-5)  # geodesic from float32 obs positions
        for i in np.flatnonzero(d2):
            ends += 1
            np.testing.assert_array_equal(i1[i]["terminal_observation"], i2[i]["terminal_observation"])
            assert i1[i]["TimeLimit.truncated"] == i2[i]["TimeLimit.truncated"]
            summary = dict(i1[i]["episode_summary"])
            # the engine's summary also carries the team's episode MPC cost (its step infos are empty)
            assert summary.pop("mpc_cost") == pytest.approx(team_cost[i // 3], rel=1e-12) and team_cost[i // 3] > 0
            assert summary == i2[i]["episode_summary"]
        for b in np.flatnonzero(d2[::3]):
            team_cost[b] = 0.0
    assert ends >= 9  # every copy ended at least once (violations or the 15-step limit)
    new.close()
    old.close()


def test_engine_vec_env_seeding_attrs_and_sb3_wrappers() -> None:
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.training.engine_vec_env import EngineVecEnv

    def make():
        return EngineVecEnv(navigation_v0.vector_env(num_envs=4, scenario="random", max_steps=5), action_limit=2.0)

    a, b = make(), make()
    a.seed(9)
    b.seed(9)
    np.testing.assert_array_equal(a.reset(), b.reset())
    o = a.reset()  # unseeded: each copy continues its own stream
    assert not np.allclose(o[:3], o[3:6])
    assert a.get_attr("num_agents") == [3] * 12 and a.get_attr("num_agents", indices=[2]) == [3]
    assert a.env_method("state", indices=[0, 1])[0].shape == (4, a.venv.state_dim)
    assert a.env_is_wrapped(gymnasium.Wrapper) == [False] * 12
    with pytest.raises(ValueError, match="expected 12 actions"):
        a.step(np.zeros((3, 2), np.float32))
    venv = VecNormalize(VecMonitor(VecCheckNan(make(), raise_exception=True)))
    venv.seed(0)
    venv.reset()
    episodes = 0
    for _ in range(6):
        _, _, dones, infos = venv.step(np.zeros((12, 2), np.float32))
        for i in np.flatnonzero(dones):
            assert infos[i]["episode"]["l"] == 5 and infos[i]["TimeLimit.truncated"]
            episodes += 1
    assert episodes == 12
    venv.close()
