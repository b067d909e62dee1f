"""Dynamics: one definition serving numpy, CasADi and the simulator; RK4 accuracy; angles."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from conftest import make_env

from dnmpc_gym import AgentSpec, Scenario, SingleIntegrator, Unicycle, Workspace
from dnmpc_gym.dynamics import DYNAMICS_REGISTRY, Dynamics, make_dynamics
from dnmpc_gym.envs.simulator import Simulator, period_functions


@pytest.mark.parametrize("dyn", [Unicycle(), SingleIntegrator(2), SingleIntegrator(3)], ids=repr)
def test_numpy_and_casadi_agree(dyn):
    rng = np.random.default_rng(0)
    x = rng.normal(size=(7, dyn.state_dim))
    u = rng.normal(size=(7, dyn.input_dim))
    X = ca.SX.sym("x", dyn.state_dim)
    U = ca.SX.sym("u", dyn.input_dim)
    f = ca.Function("f", [X, U], [dyn.f_casadi(X, U)])
    g = ca.Function("g", [X, U], [dyn.rk4_casadi(X, U, 0.05, steps=2)])
    for k in range(7):
        np.testing.assert_allclose(np.asarray(f(x[k], u[k])).ravel(), dyn.f_numpy(x[k], u[k]), atol=1e-14)
        two = dyn.rk4_numpy(dyn.rk4_numpy(x[k], u[k], 0.025), u[k], 0.025)
        np.testing.assert_allclose(np.asarray(g(x[k], u[k])).ravel(), two, atol=1e-13)
    np.testing.assert_allclose(dyn.f_numpy(x, u)[3], dyn.f_numpy(x[3], u[3]))  # vectorised over agents


def test_unicycle_vector_field():
    f = Unicycle().f_numpy(np.array([1.0, 2.0, np.pi / 2]), np.array([2.0, 0.5]))
    np.testing.assert_allclose(f, [0.0, 2.0, 0.5], atol=1e-15)


def test_unicycle_arc_matches_closed_form():
    """Constant (v, omega) traces a circle of radius v/omega; the simulator's RK4 at 10 sub-steps is accurate."""
    agents = [
        AgentSpec("agent_0", [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], dynamics="unicycle", input_bound=10),
        AgentSpec("agent_1", [0.0, 1.5, 0.0], [0.0, 1.5, 0.0], dynamics="unicycle", input_bound=10),
    ]
    sc = Scenario(agents=agents, workspace=Workspace([0, 0], 20))
    sim = Simulator(sc, substeps=10, disturbance="zero")
    v, w, T = 2.0, 1.0, 0.1
    x0 = np.concatenate([a.start for a in agents])
    x1, traj, ws = sim.step(x0, np.array([v, w, 0.0, 0.0]), 0.0, np.random.default_rng(0))
    exact = [v / w * np.sin(w * T), v / w * (1 - np.cos(w * T)), w * T]
    np.testing.assert_allclose(x1[:3], exact, atol=1e-10)
    np.testing.assert_allclose(x1[3:], agents[1].start)
    assert traj.shape == (10, 6) and np.all(ws == 0)
    np.testing.assert_allclose(traj[-1], x1)


def test_single_integrator_dims_and_errors():
    d = SingleIntegrator(3)
    assert (d.state_dim, d.input_dim, d.position_dim) == (3, 3, 3)
    assert d.to_dict() == {"name": "single_integrator", "dim": 3}
    assert make_dynamics({"name": "single_integrator", "dim": 3}) == d
    with pytest.raises(ValueError, match=r"SingleIntegrator dim must be a positive integer, got 0"):
        SingleIntegrator(0)
    with pytest.raises(ValueError, match=r"unknown dynamics 'x'"):
        make_dynamics("x")


def test_angles_wrap_and_errors_are_modulo_2pi():
    uni = Unicycle()
    x = np.array([0.0, 0.0, 3 * np.pi + 0.1])
    np.testing.assert_allclose(uni.wrap(x), [0.0, 0.0, -np.pi + 0.1])
    e = uni.state_error(np.array([1.0, 2.0, np.pi - 0.05]), np.array([0.0, 0.0, -np.pi + 0.05]))
    np.testing.assert_allclose(e, [1.0, 2.0, -0.1], atol=1e-12)
    np.testing.assert_allclose(uni.nearest_goal(np.array([0, 0, 6.2]), np.array([0, 0, 0.0])), [0, 0, 2 * np.pi])
    assert SingleIntegrator(2).wrap(np.array([10.0, 20.0])).tolist() == [10.0, 20.0]


class DoubleIntegrator1D(Dynamics):
    """x = [p, v], u = [a]: adding a model is one class."""

    name = "test_double_integrator_1d"
    state_dim, input_dim, position_dim = 2, 1, 1

    def rhs(self, x, u, ops):
        return [x[1], u[0]]


def test_a_new_model_is_one_class_and_runs_in_the_env():
    DYNAMICS_REGISTRY[DoubleIntegrator1D.name] = DoubleIntegrator1D
    try:
        agents = [
            AgentSpec("agent_0", [0.0, 0.0], [3.0, 0.0], dynamics=DoubleIntegrator1D.name, input_bound=5.0),
            AgentSpec("agent_1", [1.5, 0.0], [4.5, 0.0], dynamics=DoubleIntegrator1D(), input_bound=5.0),
        ]
        sc = Scenario(agents=agents, workspace=Workspace([0.0], 20.0))
        env = make_env(sc)
        obs, _ = env.reset(seed=0)
        # obs: position 1 + velocity ("other own state") 1 + goal error 2 + 1 slot (1 + 2) + 1 neighbour + 1 boundary
        assert obs["agent_0"].shape == (1 + 1 + 2 + 3 + 1 + 1,)
        for _ in range(5):
            obs, *_ = env.step({"agent_0": np.array([1.0]), "agent_1": np.array([1.0])})
        # p = a t^2 / 2 after 0.5 s at 1 m/s^2; RK4 is exact for this linear model
        np.testing.assert_allclose(env.agent_states()[0], [0.125, 0.5], atol=1e-12)
        assert obs["agent_0"][1] == pytest.approx(0.5)  # the velocity is observed
        assert Scenario.from_dict(sc.to_dict()) == sc
    finally:
        del DYNAMICS_REGISTRY[DoubleIntegrator1D.name]


def test_period_functions_are_cached():
    dyns = (Unicycle(), Unicycle())
    a = period_functions(dyns, 0.01, 10)
    b = period_functions((Unicycle(), Unicycle()), 0.01, 10)
    c = period_functions(dyns, 0.02, 10)
    assert a[0] is b[0] and a[0] is not c[0]
