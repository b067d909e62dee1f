"""Disturbance models: bounds, seeding, batched sampling, and the callable's bound check."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_env, tiny_scenario

from dnmpc_gym import AgentSpec, Obstacle, Scenario, Workspace
from dnmpc_gym.disturbances import (
    ADVERSARIAL_MODES,
    DISTURBANCE_NAMES,
    Adversarial,
    CallableDisturbance,
    Disturbance,
    PaperSinusoid,
    UniformBall,
    ZeroDisturbance,
    make_disturbance,
)
from dnmpc_gym.scenarios import random as random_scenario


def test_paper_sinusoid_is_the_papers_formula():
    d = PaperSinusoid()
    x = np.zeros((3, 3))
    w = d.sample(None, 0.7, x, np.array([0.1, 0.2, 0.0]))
    np.testing.assert_allclose(w, np.array([0.1, 0.2, 0.0])[:, None] * np.sin(1.4) * np.ones((3, 3)))
    # its norm is sqrt(n) w~, more than the bound the paper assumes (documented)
    assert d.norm_bound(0.1, 3) == pytest.approx(0.1 * np.sqrt(3))
    assert not d.state_dependent


@pytest.mark.parametrize("model", [PaperSinusoid(), ZeroDisturbance()], ids=repr)
def test_sample_period_equals_per_time_samples(model):
    times = np.linspace(0.3, 0.39, 10)
    x = np.random.default_rng(0).normal(size=(4, 3))
    wt = np.array([0.1, 0.2, 0.3, 0.0])
    batched = model.sample_period(None, times, x, wt)
    single = np.stack([model.sample(None, t, x, wt) for t in times])
    assert batched.shape == (10, 4, 3)
    np.testing.assert_array_equal(batched, single)


@pytest.mark.parametrize("dim", [2, 3])
def test_uniform_ball_within_bound_and_uniform(dim):
    d = UniformBall()
    wt = np.array([0.5, 0.05])
    w = d.sample_period(np.random.default_rng(1), np.zeros(4000), np.zeros((2, dim)), wt)
    norms = np.linalg.norm(w, axis=2)
    assert np.all(norms <= wt + 1e-12)
    # uniform in the ball: P(||w|| < w~/2) = 2^-dim
    frac = np.mean(norms[:, 0] < 0.25)
    assert frac == pytest.approx(0.5**dim, abs=0.03)
    single = d.sample(np.random.default_rng(1), 0.0, np.zeros((2, dim)), wt)
    assert single.shape == (2, dim) and np.all(np.linalg.norm(single, axis=1) <= wt + 1e-12)


def test_uniform_ball_is_seeded():
    d = UniformBall()
    a = d.sample_period(np.random.default_rng(5), np.zeros(3), np.zeros((2, 2)), np.ones(2))
    b = d.sample_period(np.random.default_rng(5), np.zeros(3), np.zeros((2, 2)), np.ones(2))
    c = d.sample_period(np.random.default_rng(6), np.zeros(3), np.zeros((2, 2)), np.ones(2))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


def test_callable_within_bound_is_used_as_is():
    def wind(x, t, agent):
        return np.array([0.05, 0.0]) if agent == "agent_0" else np.zeros(2)

    d = make_disturbance(wind)
    assert isinstance(d, CallableDisturbance) and d.state_dependent
    w = d.sample(None, 0.0, np.zeros((2, 2)), np.array([0.1, 0.1]), ("agent_0", "agent_1"))
    np.testing.assert_array_equal(w, [[0.05, 0.0], [0.0, 0.0]])


def test_callable_exceeding_its_bound_is_an_error_not_a_clip():
    d = make_disturbance(lambda x, t, agent: np.array([0.3, 0.4]))
    with pytest.raises(ValueError, match=r"disturbance for agent_1 at t=1.250 s has norm 0.5000, more than its bound "
                       r"w~ = 0.1000"):
        d.sample(None, 1.25, np.zeros((2, 2)), np.array([1.0, 0.1]), ("agent_0", "agent_1"))


def test_callable_shape_and_finiteness_checked():
    with pytest.raises(ValueError, match=r"disturbance for agent_0 has shape \(3,\), expected \(2,\)"):
        make_disturbance(lambda x, t, a: np.zeros(3)).sample(None, 0.0, np.zeros((1, 2)), np.ones(1), ("agent_0",))
    with pytest.raises(ValueError, match=r"disturbance for agent_0 at t=0.000 s is not finite"):
        make_disturbance(lambda x, t, a: np.array([np.nan, 0.0])).sample(
            None, 0.0, np.zeros((1, 2)), np.ones(1), ("agent_0",)
        )


def test_callable_exceeding_its_bound_stops_the_env():
    sc = tiny_scenario([(0.0, 0.0), (1.5, 0.0)], goals=[(0.0, 3.0), (1.5, 3.0)])
    sc = sc.replace(agents=[a.__class__(**{**a.to_dict(), "disturbance_bound": 0.01}) for a in sc.agents])
    env = make_env(sc, disturbance=lambda x, t, agent: np.array([0.0, 0.02 if t > 0.155 else 0.0]))
    env.reset(seed=0)
    zero = {a: np.zeros(2) for a in env.agents}
    env.step(zero)  # t in [0, 0.1): within the bound
    with pytest.raises(ValueError, match=r"disturbance for agent_0 at t=0.160 s has norm 0.0200, more than its bound"):
        env.step(zero)


def test_state_dependent_callable_sees_the_current_state():
    seen = []

    def drag(x, t, agent):
        seen.append((agent, t, x.copy()))
        return -0.1 * np.clip(x, -0.05, 0.05)

    sc = tiny_scenario([(0.0, 0.0), (1.5, 0.0)])
    sc = sc.replace(agents=[a.__class__(**{**a.to_dict(), "disturbance_bound": 0.01}) for a in sc.agents])
    env = make_env(sc, disturbance=drag, substeps=4)
    env.reset(seed=0)
    env.step({"agent_0": np.array([1.0, 0.0]), "agent_1": np.zeros(2)})
    times = sorted({round(t, 6) for _, t, _ in seen})
    assert times == [0.0, 0.025, 0.05, 0.075]  # sampled at every sub-step start
    xs = [x for a, t, x in seen if a == "agent_0"]
    assert xs[1][0] == pytest.approx(0.025, abs=1e-3)  # the state had moved


def test_make_disturbance():
    assert isinstance(make_disturbance("paper"), PaperSinusoid)
    assert isinstance(make_disturbance("ball"), UniformBall)
    assert isinstance(make_disturbance(None), ZeroDisturbance)
    d = UniformBall()
    assert make_disturbance(d) is d
    with pytest.raises(ValueError, match=r"unknown disturbance 'gale'"):
        make_disturbance("gale")
    with pytest.raises(TypeError, match=r"cannot make a disturbance from int"):
        make_disturbance(3)


def test_user_subclass_defaults_to_the_per_substep_path():
    class Gust(Disturbance):
        def sample(self, rng, t, x, w_tilde, agent_names=()):
            return np.zeros_like(x)

    assert Gust.state_dependent
    sc = tiny_scenario([(0.0, 0.0), (1.5, 0.0)])
    env = make_env(sc, disturbance=Gust())
    env.reset(seed=0)
    env.step({a: np.zeros(2) for a in env.agents})
    np.testing.assert_array_equal(env.positions(), sc.start_positions())


# -- adversarial models -------------------------------------------------------------------


def _adv_scenario(dynamics="single_integrator", starts=((0.0, 0.0), (3.0, 0.0)), w=0.2):
    agents = [
        AgentSpec(name=f"agent_{i}", start=s, goal=[s[0], s[1] - 1.0, *s[2:]], radius=0.5, sensing_range=4.0,
                  input_bound=5.0,
                  disturbance_bound=w, dynamics=dynamics, Q=1.0, R=0.1)
        for i, s in enumerate(starts)
    ]
    return Scenario(agents=agents, obstacles=[Obstacle([0.0, 4.0], 1.0)], workspace=Workspace([-2.0, 0.0], 8.0),
                    neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"]})


def _bound(mode, sc):
    d = make_disturbance("worst_case" if mode == "worst_case" else f"adversarial:{mode}")
    d.bind(sc)
    return d


@pytest.mark.parametrize(
    ("mode", "expected"),
    [
        # agent_0 at the origin: agent_1 at (3, 0) is 3 - 1 = 2.0 m clear, the obstacle at (0, 4) 4 - 1.5 = 2.5 m,
        # the boundary (centre (-2, 0), 8 m) 7.5 - 2 = 5.5 m, the neighbour 4 - 3 = 1.0 m of slack.
        ("toward_agents", [1.0, 0.0]),
        ("toward_obstacles", [0.0, 1.0]),
        ("toward_boundary", [1.0, 0.0]),  # outward from the centre (-2, 0)
        ("away_from_neighbours", [-1.0, 0.0]),
        ("worst_case", [-1.0, 0.0]),  # the smallest clearance is the connectivity slack (1.0 m)
    ],
)
def test_adversarial_pushes_where_it_hurts(mode, expected):
    sc = _adv_scenario()
    d = _bound(mode, sc)
    x = sc.start_positions()
    w = d.sample(None, 0.0, x, np.array([0.2, 0.2]))
    np.testing.assert_allclose(w[0], 0.2 * np.array(expected), atol=1e-12)
    assert d.state_dependent and d.norm_bound(0.2, 2) == 0.2


def test_adversarial_lateral_and_rotation_for_the_unicycle():
    sc = _adv_scenario("unicycle", starts=((0.0, 0.0, 0.0), (0.0, 2.2, 0.0))).replace(obstacles=[])
    x = np.array([a.start for a in sc.agents])
    # agent_0's smallest clearance: agent_1 straight to its left, 2.2 - 1 = 1.2 m (connectivity slack 1.8 m)
    lat = _bound("lateral", sc).sample(None, 0.0, x, np.array([0.2, 0.2]))
    np.testing.assert_allclose(lat[0], [0.0, 0.2, 0.0], atol=1e-12)  # perpendicular to heading 0, toward agent_1
    rot = _bound("rotation", sc).sample(None, 0.0, x, np.array([0.2, 0.2]))
    np.testing.assert_allclose(rot[0], [0.0, 0.0, 0.2], atol=1e-12)  # turning left, toward agent_1
    np.testing.assert_allclose(rot[1], [0.0, 0.0, -0.2], atol=1e-12)  # agent_1 turns right, toward agent_0
    np.testing.assert_allclose(lat[1], [0.0, -0.2, 0.0], atol=1e-12)


@pytest.mark.parametrize("mode", ADVERSARIAL_MODES)
@pytest.mark.parametrize("dynamics", ["unicycle", "single_integrator"])
def test_adversarial_norm_is_at_the_bound_and_never_above(mode, dynamics):
    if dynamics == "single_integrator" and mode in ("lateral", "rotation"):
        pytest.skip("heading modes need a heading")
    rng = np.random.default_rng(7)
    sc = random_scenario(5, 3, seed=11, dynamics=dynamics)
    d = _bound(mode, sc)
    nx = sc.agents[0].dynamics.state_dim
    for _ in range(200):
        x = rng.normal(scale=4.0, size=(5, nx))
        wt = rng.uniform(0.0, 3.0, 5) * rng.choice([1.0, 1e-9, 1e7], 5)
        w = d.sample(rng, 0.0, x, wt)
        norms = np.linalg.norm(w, axis=1)
        assert np.all(norms <= wt), (norms - wt).max()
        np.testing.assert_allclose(norms, wt, rtol=1e-14)


def test_adversarial_names_are_validated():
    assert set(DISTURBANCE_NAMES) >= {"worst_case", "adversarial:toward_agents", "adversarial:toward_obstacles",
                                      "adversarial:toward_boundary", "adversarial:away_from_neighbours", "ball"}
    assert repr(make_disturbance("adversarial:toward_obstacles")) == "Adversarial('toward_obstacles')"
    with pytest.raises(ValueError, match=r"unknown disturbance 'adversarial:sideways'; choose one of .*'worst_case'"):
        make_disturbance("adversarial:sideways")
    with pytest.raises(ValueError, match=r"unknown adversarial mode 'up'; choose one of \['toward_agents'"):
        Adversarial("up")
    with pytest.raises(ValueError, match=r"'adversarial:rotation' pushes on the heading, but agent_0 has "
                                         r"SingleIntegrator\(dim=2\)"):
        make_disturbance("adversarial:rotation").bind(_adv_scenario())
    with pytest.raises(RuntimeError, match=r"not bound to a scenario: call bind\(scenario\) first"):
        make_disturbance("worst_case").sample(None, 0.0, np.zeros((2, 2)), np.ones(2))


def test_adversarial_without_obstacles_falls_back_to_the_worst_case():
    sc = _adv_scenario().replace(obstacles=[])
    d = _bound("toward_obstacles", sc)
    w = d.sample(None, 0.0, sc.start_positions(), np.array([0.2, 0.2]))
    np.testing.assert_allclose(w[0], [-0.2, 0.0], atol=1e-12)  # the connectivity slack is the smallest


def test_adversarial_in_the_env_closes_in_faster_than_zero():
    sc = _adv_scenario(w=0.5)
    gaps = {}
    for name in ("zero", "adversarial:toward_agents"):
        env = make_env(sc, disturbance=name)
        env.reset(seed=0)
        for _ in range(5):
            _, _, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
        gaps[name] = infos["agent_0"]["clearance"][0]
    # standing agents pushed toward each other at 0.5 m/s each: 2 * 0.5 * 0.5 s = 0.5 m closer
    assert gaps["zero"] == pytest.approx(2.0)
    assert gaps["adversarial:toward_agents"] == pytest.approx(1.5, abs=1e-9)
