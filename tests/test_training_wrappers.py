"""Training wrappers and the geodesic progress field."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("scipy")

from dnmpc_gym.envs import navigation_v0  # noqa: E402
from dnmpc_gym.envs.wrappers import (  # noqa: E402
    EpisodeSummary,
    ScaleActions,
    TrainingReward,
    correction_norm,
)
from dnmpc_gym.envs.wrappers.shaped_reward import RewardConfig  # noqa: E402
from dnmpc_gym.geodesic import GeodesicField  # noqa: E402
from dnmpc_gym.scenarios import paper  # noqa: E402


def test_geodesic_field_on_the_paper_scenario() -> None:
    sc = paper()
    g = GeodesicField(sc)
    for i, a in enumerate(sc.agents):
        assert g.distance(i, a.goal[:2]) == pytest.approx(0.0, abs=0.02)
    # free line of sight behind the obstacles: geodesic ~ Euclidean (8-connected grid: <= 8 % longer)
    p = np.array([3.0, 3.5])
    assert 3.0 <= g.distance(0, p) <= 3.0 * 1.09
    # agent_1 (goal y = 2.3) must pass through the gap or round an obstacle: longer than straight
    start = np.asarray(sc.agents[1].start[:2])
    euclid = float(np.linalg.norm(start - sc.agents[1].goal[:2]))
    assert g.distance(1, start) > euclid + 0.3
    # finite and continuous inside an obstacle and outside the grid
    assert np.isfinite(g.distance(0, np.array([0.0, 2.0])))
    assert np.isfinite(g.distance(0, np.array([50.0, 50.0])))
    a, b = g.distance(0, np.array([-2.0, 3.0])), g.distance(0, np.array([-2.0, 3.01]))
    assert abs(a - b) < 0.02


def test_scale_actions_maps_the_unit_box_to_the_capped_input_box() -> None:
    env = ScaleActions(navigation_v0.parallel_env(scenario="paper"), limit=4.0)
    assert env.action_space("agent_0").low.tolist() == [-1.0, -1.0]
    np.testing.assert_allclose(env.to_env("agent_0", [0.5, -2.0]), [2.0, -4.0])
    np.testing.assert_allclose(env.from_env("agent_0", [2.0, 100.0]), [0.5, 1.0])
    env.reset(seed=0)
    _, _, _, _, infos = env.step({a: np.array([0.5, 0.0]) for a in env.agents})
    np.testing.assert_allclose(infos["agent_0"]["applied_action"], [2.0, 0.0])
    full = ScaleActions(navigation_v0.parallel_env(scenario="paper"))
    np.testing.assert_allclose(full.high("agent_0"), [15.0, 15.0])


@pytest.mark.parametrize("metric", ["geodesic", "euclidean"])
def test_training_reward_terms(metric: str) -> None:
    base = navigation_v0.parallel_env(scenario="paper")
    env = TrainingReward(base, progress=1.0, mpc_coef=0.0, success_bonus=0.0, violation_penalty=0.0,
                         progress_metric=metric)
    env.reset(seed=0)
    before = env._prev_error.copy()
    obs, rew, _, _, infos = env.step({a: np.array([2.0, 0.0]) for a in env.agents})
    after = env._distances(infos)
    for a in env.possible_agents:
        assert rew[a] == pytest.approx(before[a] - after[a])
        assert infos[a]["mpc_cost"] > 0 and infos[a]["train_reward"] == rew[a]
    # driving 0.2 m straight at the goal is ~0.2 m of progress for agent_0 (clear line to the gap)
    assert rew["agent_0"] == pytest.approx(0.2, abs=0.03)
    # pure MPC reward: -F h, i.e. the env reward when nothing is violated
    env2 = TrainingReward(navigation_v0.parallel_env(scenario="paper"), kind="mpc")
    ref = navigation_v0.parallel_env(scenario="paper")
    env2.reset(seed=0)
    ref.reset(seed=0)
    act = {a: np.array([1.0, 0.1]) for a in ref.agents}
    _, r2, *_ = env2.step(act)
    _, r_ref, *_ = ref.step(act)
    assert r2 == pytest.approx(r_ref)


def test_violation_penalty_and_episode_summary() -> None:
    env = EpisodeSummary(TrainingReward(navigation_v0.parallel_env(scenario="paper"), violation_penalty=7.0,
                                        progress=0.0, mpc_coef=0.0))
    env.reset(seed=0)
    # agent_1 drives into agent_0 (turn towards it, then forward)
    infos = {}
    while env.agents:
        obs, rew, terms, truncs, infos = env.step({"agent_0": np.zeros(2), "agent_1": np.array([3.0, 3.0]),
                                                  "agent_2": np.zeros(2)})
    s = infos["agent_1"]["episode_summary"]
    assert s["violated"] == 1.0 and s["success"] == 0.0 and s["length"] >= 1
    assert sum(s[f"violated_{k}"] for k in ("agents", "neighbours", "obstacles", "boundary")) >= 1
    assert rew["agent_1"] == pytest.approx(-7.0)


def test_correction_norm() -> None:
    assert correction_norm(None) == 0.0
    assert correction_norm({"correction": [3.0, 4.0]}) == pytest.approx(5.0)
    assert correction_norm({"correction": 2.5}) == pytest.approx(2.5)
    assert correction_norm({"applied": [1.0, 1.0], "proposed": [1.0, 0.0]}) == pytest.approx(1.0)


class _FakeNav:
    """Minimal stand-in for navigation_v0: one agent arrives at step 2, team success at step 3."""

    possible_agents = ["a", "b"]
    violation_penalty = 0.0
    max_steps = 10

    def __init__(self) -> None:
        import gymnasium

        self._space = gymnasium.spaces.Box(-1, 1, (2,))
        self.unwrapped = self
        self.metadata = {}
        self.render_mode = None

    def action_space(self, agent):
        return self._space

    def reset(self, seed=None, options=None):
        self.steps = 0
        self.agents = list(self.possible_agents)
        return {a: 0 for a in self.agents}, {a: {"position_error": 1.0} for a in self.agents}

    def step(self, actions):
        self.steps += 1
        arrived = {"a": self.steps >= 2, "b": self.steps >= 3}
        success = self.steps >= 3
        infos = {a: {"position_error": 1.0, "arrived": arrived[a], "success": success,
                     "violated": np.zeros(4, bool), "mpc_cost": 0.0}
                 for a in self.possible_agents}
        done = dict.fromkeys(self.possible_agents, success)
        return ({a: 0 for a in self.agents}, dict.fromkeys(self.possible_agents, 0.0), done,
                dict.fromkeys(self.possible_agents, False), infos)


def test_success_pays_the_arrival_bonus_it_forgoes() -> None:
    env = TrainingReward(_FakeNav(), progress=0.0, mpc_coef=0.0, success_bonus=10.0, arrival_bonus=0.5,
                         progress_metric="euclidean")
    env.reset()
    r1 = env.step({})[1]
    r2 = env.step({})[1]
    r3 = env.step({})[1]
    assert r1 == {"a": 0.0, "b": 0.0}
    assert r2 == {"a": 0.5, "b": 0.0}
    # step 3 of 10: both arrived (0.5 each) + success 10 + 0.5 x 7 steps left
    assert r3["a"] == pytest.approx(0.5 + 10.0 + 0.5 * 7)
    assert r3["b"] == pytest.approx(r3["a"])


def test_margin_penalty_from_the_hand_computed_start_clearance() -> None:
    """The paper's agents start 1.2 m apart with radii 0.5 m: 0.2 m of clearance, half of a 0.4 m margin;
    connectivity (2.0 m range) and the obstacles keep more than 0.4 m, so each agent pays 2.0 x 0.5."""
    env = TrainingReward(navigation_v0.parallel_env(scenario="paper", disturbance="zero"), progress=0.0,
                         mpc_coef=0.0, arrival_bonus=0.0, margin=0.4, margin_penalty=2.0)
    env.reset(seed=0)
    _, rew, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    for a in env.possible_agents:
        assert infos[a]["clearance"][0] == pytest.approx(0.2, abs=1e-9)
        assert rew[a] == pytest.approx(-1.0, abs=1e-9)
    with pytest.raises(ValueError, match="needs margin > 0"):
        TrainingReward(navigation_v0.parallel_env(scenario="paper"), margin_penalty=1.0)
    # one margin per spec: 0.1 m short of 0.3 between agents, 0.05 of 0.1 at the boundary
    per_spec = RewardConfig(margin=[0.3, 0.1, 0.1, 0.1], margin_penalty=1.0)
    assert per_spec.margin == (0.3, 0.1, 0.1, 0.1)
    np.testing.assert_allclose(per_spec.margin_shortfall(np.array([[0.2, 0.8, np.inf, 0.05]])), [1 / 3 + 0.5])
    with pytest.raises(ValueError, match="one per spec"):
        RewardConfig(margin=[0.3, 0.1])
