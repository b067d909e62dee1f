"""Disturbance models: bounds, seeding, batched sampling, and the callable's bound check."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_env, tiny_scenario

from dnmpc_gym.disturbances import (
    CallableDisturbance,
    Disturbance,
    PaperSinusoid,
    UniformBall,
    ZeroDisturbance,
    make_disturbance,
)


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
