"""Continuous-time spec checks: caught between sub-steps, exact to 1e-6 m against an independent integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import minimize_scalar

from dnmpc_gym import AgentSpec, Scenario, Workspace
from dnmpc_gym.constraints import ConstraintSet
from dnmpc_gym.dynamics import Dynamics, SingleIntegrator, Unicycle
from dnmpc_gym.envs import continuous
from dnmpc_gym.envs.checks import PeriodChecker
from dnmpc_gym.envs.continuous import (
    TOLERANCE,
    ColumnLayout,
    ContinuousChecker,
    ContinuousTimeUnavailable,
    model_codes,
    period_clearances,
)

BACKENDS = ["numpy"] + (["numba"] if continuous.HAVE_NUMBA else [])


def rk4_period(dyn: Dynamics, x0: np.ndarray, u: np.ndarray, W: np.ndarray, dt: float) -> np.ndarray:
    """Sub-step states ``(S + 1, N, n_x)`` as the simulator integrates them (RK4, w held per sub-step)."""
    X = [np.asarray(x0, dtype=float)]
    for w in W:
        x = X[-1]

        def f(z, w=w):
            return dyn.f_numpy(z, u) + w

        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        X.append(x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))
    return np.stack(X)


# -- the head-on crossing of the issue --------------------------------------------------------
def _head_on(separation_at_samples: float = 1.0001):
    """Two unicycles head-on at 15 m/s each, their closest approach halfway between sub-steps 5 and 6.

    At the samples the relative offset along the line is +-0.15 m and the
    distance ``separation_at_samples``; in between they pass at the lateral
    offset ``b = sqrt(sep^2 - 0.15^2)``, less than ``r_1 + r_2 = 1``.
    """
    b = math.sqrt(separation_at_samples**2 - 0.15**2)
    x0 = 0.825  # relative start 1.65 m = 5.5 sub-steps of 0.3 m
    starts = [[-x0, b / 2, 0.0], [x0, -b / 2, math.pi]]
    agents = [
        AgentSpec(name=f"agent_{i}", start=s, goal=s, radius=0.5, sensing_range=5.0, input_bound=15.0,
                  dynamics="unicycle", Q=1.0, R=0.1)
        for i, s in enumerate(starts)
    ]
    sc = Scenario(agents=agents, obstacles=[], workspace=Workspace([0.0, 0.0], 20.0))
    u = np.array([[15.0, 0.0], [15.0, 0.0]])
    W = np.zeros((10, 2, 3))
    X = rk4_period(Unicycle(), np.array(starts), u, W, 0.01)
    return sc, X, u, W, b


@pytest.mark.parametrize("backend", BACKENDS)
def test_head_on_crossing_between_substeps_is_a_violation_with_the_right_depth(backend):
    sc, X, u, W, b = _head_on()
    cs = sc.constraint_set()
    # The sampled check sees +0.1 mm at every sub-step: the miss the issue reports.
    sampled, _ = PeriodChecker(cs).clearances(X[:, :, :2])
    assert sampled[..., :2].min() == pytest.approx(1e-4, abs=1e-9)
    res = ContinuousChecker(cs, sc.dynamics, backend=backend).period(X, u, W, 0.01)
    # True clearance b - 1 = -11.2 mm (closest approach at t = 0.055 s exactly between samples).
    assert b - 1 == pytest.approx(-0.0112129, abs=1e-6)
    assert res.clearance[0] == pytest.approx([b - 1, b - 1], abs=TOLERANCE)
    # First contact where the distance is 1: relative x = sqrt(1 - b^2), covered at 30 m/s from 1.65 m.
    t_contact = (1.65 - math.sqrt(1 - b * b)) / 30.0
    np.testing.assert_allclose(res.first_violation_time[0], t_contact, atol=1e-8)
    assert res.first_violation_party[0].tolist() == [1, 0]
    assert res.minimum_party[0].tolist() == [1, 0]
    # Other specs hold: no violation time.
    assert np.all(res.first_violation_time[1:] == -1.0)


@pytest.mark.parametrize("backend", BACKENDS)
def test_analytic_worst_case_at_ten_substeps(backend):
    # Samples exactly touching (distance 1): the continuous check finds 1 - sqrt(1 - 0.15^2) = 11.3 mm of overlap.
    sc, X, u, W, b = _head_on(1.0)
    res = ContinuousChecker(sc.constraint_set(), sc.dynamics, backend=backend).period(X, u, W, 0.01)
    assert -res.clearance[0, 0] == pytest.approx(1 - math.sqrt(1 - 0.15**2), abs=TOLERANCE)
    assert -res.clearance[0, 0] == pytest.approx(0.01131, abs=1e-5)


# -- an independent dense reference -----------------------------------------------------------
def _layout(rng, N: int, L: int, n: int, P0: np.ndarray) -> ConstraintSet:
    """A random constraint set around the start positions (bypasses Scenario's start validation)."""
    cs = ConstraintSet.__new__(ConstraintSet)
    cs.agent_names = tuple(f"agent_{i}" for i in range(N))
    cs.radii = rng.uniform(0.1, 0.6, N)
    cs.sensing_ranges = rng.uniform(1.0, 3.0, N)
    mask = rng.random((N, N)) < 0.6
    np.fill_diagonal(mask, False)
    cs.neighbour_mask = mask
    centre = P0.mean(axis=0)
    cs.obstacle_centres = centre + rng.uniform(-1.5, 1.5, (L, n))
    cs.obstacle_radii = rng.uniform(0.1, 0.8, L)
    cs.workspace_centre = centre + rng.uniform(-0.5, 0.5, n)
    cs.workspace_radius = float(np.max(np.linalg.norm(P0 - cs.workspace_centre, axis=1)) + rng.uniform(0.3, 1.0))
    cs.obstacle_names = tuple(f"obstacle_{k}" for k in range(L))
    return cs


def _dense_reference(dyn, X, u, W, dt, lay: ColumnLayout):
    """Per-(spec, agent) minimum clearance from solve_ivp (DOP853, rtol 1e-12) on each sub-step.

    Independent of the code under test: it integrates the vector field, samples
    400 points per sub-step from the dense output, includes the RK4 states,
    and polishes the smallest sample of each (spec, agent) with a bounded
    scalar minimisation on the dense output.
    """
    S, N = W.shape[:2]
    n = lay.fixed.shape[0]
    M = lay.offset.shape[1]
    best = np.full((4, N), np.inf)
    first = np.full((4, N), np.inf)
    sols = []
    for s in range(S):
        row = []
        for i in range(N):
            sol = solve_ivp(lambda t, z, i=i, s=s: dyn.f_numpy(z, u[i]) + W[s, i], (0.0, dt), X[s, i],
                            method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
            row.append(sol.sol)
        sols.append(row)

    def positions(s, ts):  # (len(ts), N, n)
        return np.stack([sols[s][i](ts)[:n].T for i in range(N)], axis=1)

    def clear_cols(P):  # P (T, N, n) -> (T, N, M)
        Q = np.empty((P.shape[0], M, n))
        for c in range(M):
            src = lay.source[c]
            Q[:, c] = P[:, src] if src < N else lay.fixed[:, src - N]
        d = np.linalg.norm(P[:, :, None, :] - Q[:, None, :, :], axis=-1)
        return lay.sign * d + lay.offset

    ts = np.linspace(0.0, dt, 401)
    for s in range(S):
        C = clear_cols(positions(s, ts))  # (T, N, M)
        Cs = np.stack([C[:, :, lay.starts[b]:lay.ends[b]].min(axis=2) if lay.ends[b] > lay.starts[b]
                       else np.full(C.shape[:2], np.inf) for b in range(4)], axis=1)  # (T, 4, N)
        for b in range(4):
            for i in range(N):
                k = int(np.argmin(Cs[:, b, i]))
                if not np.isfinite(Cs[k, b, i]):
                    continue
                v = Cs[k, b, i]
                lo, hi = ts[max(k - 1, 0)], ts[min(k + 1, len(ts) - 1)]
                if hi > lo:
                    r = minimize_scalar(lambda t, s=s, b=b, i=i: clear_cols(positions(s, np.array([t])))[
                        0, i, lay.starts[b]:lay.ends[b]].min(), bounds=(lo, hi), method="bounded",
                        options={"xatol": 1e-12})
                    v = min(v, float(r.fun))
                best[b, i] = min(best[b, i], v)
                viol = np.flatnonzero(Cs[:, b, i] <= 0.0)
                if viol.size and not np.isfinite(first[b, i]):
                    first[b, i] = s * dt + ts[viol[0]]
    # The RK4 states belong to the checked set too.
    Cx = clear_cols(X[:, :, :n])
    for b in range(4):
        if lay.ends[b] > lay.starts[b]:
            best[b] = np.minimum(best[b], Cx[:, :, lay.starts[b]:lay.ends[b]].min(axis=(0, 2)))
    return best, first


@st.composite
def trajectories(draw):
    kind = draw(st.sampled_from(["unicycle", "si2", "si3"]))
    seed = draw(st.integers(0, 2**32 - 1))
    N = draw(st.integers(2, 4))
    L = draw(st.integers(0, 3))
    S = draw(st.integers(1, 6))
    rng = np.random.default_rng(seed)
    dyn = Unicycle() if kind == "unicycle" else SingleIntegrator(2 if kind == "si2" else 3)
    n = dyn.position_dim
    P0 = rng.uniform(-1.2, 1.2, (N, n))
    if kind == "unicycle":
        x0 = np.concatenate([P0, rng.uniform(-np.pi, np.pi, (N, 1))], axis=1)
        speed = rng.uniform(0.0, 15.0, N)
        ang = rng.uniform(0.0, 2 * np.pi, N)
        u = np.stack([speed * np.cos(ang) * rng.choice([1, -1], N), speed * np.sin(ang)], axis=1)
    else:
        x0 = P0
        u = rng.normal(size=(N, n)) * rng.uniform(0.0, 12.0, (N, 1))
    wt = rng.uniform(0.0, 1.0, N)
    g = rng.normal(size=(S, N, dyn.state_dim))
    W = g / np.linalg.norm(g, axis=2, keepdims=True) * wt[None, :, None] * rng.random((S, N, 1))
    dt = float(rng.choice([0.01, 0.02, 0.05]))
    X = rk4_period(dyn, x0, u, W, dt)
    cs = _layout(rng, N, L, n, P0)
    return dyn, X, u, W, dt, cs


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(trajectories())
def test_clearance_matches_dense_independent_integration(case):
    dyn, X, u, W, dt, cs = case
    N = X.shape[1]
    lay = ColumnLayout.from_constraints(cs)
    model = model_codes([dyn] * N)
    ref, ref_first = _dense_reference(dyn, X, u, W, dt, lay)
    results = [period_clearances(X, u, W, dt, model, lay, backend=b) for b in BACKENDS]
    got = results[0]
    finite = np.isfinite(ref)
    assert np.array_equal(np.isfinite(got.clearance), finite)
    # |continuous - dense| <= 1e-6 m (+ the reference's own integration error)
    np.testing.assert_allclose(got.clearance[finite], ref[finite], atol=TOLERANCE + 1e-9, rtol=0)
    # never above the sampled check
    sampled = PeriodChecker(cs).clearances(X[:, :, : dyn.position_dim])[0]
    ps = PeriodChecker(cs)
    samp = np.stack([sampled[..., ps.blocks[sp]].min(axis=(0, 2)) if sampled[..., ps.blocks[sp]].size
                     else np.full(N, np.inf) for sp in ps.blocks])
    assert np.all(got.clearance <= samp + 1e-12)
    # violations and their first times agree with the dense reference (away from grazing contact)
    deep = got.clearance < -1e-4
    assert np.all(got.first_violation_time[got.clearance > 0] == -1.0)
    if deep.any():
        assert np.all(got.first_violation_time[deep] >= 0.0)
        # the dense grid samples every dt/400: the first sampled violation is at most one spacing later
        assert np.all(got.first_violation_time[deep] <= ref_first[deep] + 1e-9)
        assert np.all(got.first_violation_time[deep] >= ref_first[deep] - dt / 400 - 1e-9)
    # both back-ends bit-identical
    for other in results[1:]:
        for f in ("clearance", "first_violation_time", "first_violation_party", "minimum_party"):
            assert np.array_equal(getattr(got, f), getattr(other, f)), f


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(trajectories())
def test_first_violation_screen_changes_nothing(case):
    """The sub-step screen of the first-violation search only skips sub-steps where the bisection finds
    nothing: with the screen off (margin +inf) the reference path returns the same numbers bit for bit."""
    from unittest import mock

    dyn, X, u, W, dt, cs = case
    N = X.shape[1]
    lay = ColumnLayout.from_constraints(cs)
    model = model_codes([dyn] * N)
    got = period_clearances(X, u, W, dt, model, lay, backend="numpy")
    from dnmpc_gym.envs import _ct_scalar, _ct_search

    with mock.patch.object(_ct_scalar, "_SCREEN_MARGIN", math.inf), mock.patch.object(_ct_search, "_SCREEN_MARGIN",
                                                                                      math.inf):
        plain = period_clearances(X, u, W, dt, model, lay, backend="numpy")
    for f in ("clearance", "first_violation_time", "first_violation_party", "minimum_party"):
        assert np.array_equal(getattr(got, f), getattr(plain, f)), f


def test_closed_form_motion_matches_an_ode_solver():
    rng = np.random.default_rng(3)
    for dyn in (Unicycle(), SingleIntegrator(2), SingleIntegrator(3)):
        for _ in range(20):
            x0 = rng.normal(size=dyn.state_dim)
            u = rng.normal(size=dyn.input_dim) * 5
            w = rng.normal(size=dyn.state_dim) * 0.3
            tau = float(rng.uniform(0, 0.05))
            sol = solve_ivp(lambda t, z, dyn=dyn, u=u, w=w: dyn.f_numpy(z, u) + w, (0, tau), x0, rtol=1e-12,
                            atol=1e-13)
            np.testing.assert_allclose(dyn.substep_position(x0, u, w, tau), sol.y[: dyn.position_dim, -1],
                                       atol=1e-10)
    # the acceleration bound holds along the arc (finite differences of the closed form)
    d = Unicycle()
    x0, u, w = np.array([0.0, 0.0, 0.4]), np.array([3.0, 2.0]), np.array([0.1, -0.2, 0.3])
    h = 1e-4
    ts = np.linspace(h, 0.05, 50)
    acc = (d.substep_position(x0, u, w, ts + h) - 2 * d.substep_position(x0, u, w, ts)
           + d.substep_position(x0, u, w, ts - h)) / h**2
    assert np.linalg.norm(acc, axis=1).max() <= d.position_acceleration_bound(u, w) * (1 + 1e-4)
    assert np.linalg.norm(acc, axis=1).max() >= d.position_acceleration_bound(u, w) * 0.999


def test_a_model_without_closed_form_is_refused_by_name():
    class Pendulum(Dynamics):
        name = "pendulum"
        state_dim, input_dim, position_dim = 2, 1, 1

        def rhs(self, x, u, ops):
            return [x[1], u[0]]

    with pytest.raises(ContinuousTimeUnavailable, match=r"agent_1 .*Pendulum.* no closed-form"):
        model_codes([SingleIntegrator(1), Pendulum()])


@pytest.mark.parametrize("backend", BACKENDS)
def test_non_finite_input_gives_nan_not_a_clear_report(backend):
    sc, X, u, W, _ = _head_on()
    X = X.copy()
    X[3, 1, 0] = np.nan
    res = ContinuousChecker(sc.constraint_set(), sc.dynamics, backend=backend).period(X, u, W, 0.01)
    assert np.isnan(res.clearance).all()


def test_bad_arguments_are_named():
    sc, X, u, W, _ = _head_on()
    ch = ContinuousChecker(sc.constraint_set(), sc.dynamics)
    with pytest.raises(ValueError, match="backend"):
        period_clearances(X, u, W, 0.01, ch.model, ch.layout, backend="cuda")
    with pytest.raises(ValueError, match=r"shapes do not match: states \(11, 2, 3\)"):
        ch.period(X, u, W[:5], 0.01)
    with pytest.raises(ValueError, match="tol"):
        period_clearances(X, u, W, 0.01, ch.model, ch.layout, tol=0.0)


# -- through the env ------------------------------------------------------------------------
ACCELERATORS = BACKENDS


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_env_reports_the_head_on_violation_between_substeps(accelerator):
    from dnmpc_gym.envs import navigation_v0

    sc, _, _, _, b = _head_on()
    env = navigation_v0.parallel_env(scenario=sc, disturbance="zero", accelerator=accelerator)
    env.reset(seed=0)
    _, _, term, _, infos = env.step({"agent_0": np.array([15.0, 0.0]), "agent_1": np.array([15.0, 0.0])})
    assert env.engine.continuous_time
    for me, other in (("agent_0", "agent_1"), ("agent_1", "agent_0")):
        assert infos[me]["clearance"][0] == pytest.approx(b - 1, abs=TOLERANCE)  # -11.2 mm, not +0.1 mm
        assert infos[me]["violated"][0] and infos[me]["cost"] == 1.0
        assert infos[me]["violation_time"][0] == pytest.approx((1.65 - math.sqrt(1 - b * b)) / 30.0, abs=1e-8)
        (v,) = env.last_violations[me]
        assert (v["spec"], v["other"]) == ("agents", other)
        assert v["clearance"] == pytest.approx(b - 1, abs=TOLERANCE)
    assert all(term.values())


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(["unicycle", "si2", "si3"]), st.integers(0, 10_000), st.sampled_from(ACCELERATORS))
def test_env_clearance_matches_dense_independent_integration(kind, seed, accelerator):
    from dnmpc_gym import scenarios
    from dnmpc_gym.envs import navigation_v0

    dim = 3 if kind == "si3" else 2
    dyn_name = "unicycle" if kind == "unicycle" else "single_integrator"
    sc = scenarios.random(3, 2, seed, dim=dim, dynamics=dyn_name, disturbance_bound=0.5, input_bound=15.0)
    env = navigation_v0.parallel_env(scenario=sc, disturbance="ball", terminate_on=None, accelerator=accelerator)
    env.reset(seed=seed)
    dyn = sc.agents[0].dynamics
    lay = ColumnLayout.from_constraints(sc.constraint_set())
    N, nx = sc.n_agents, dyn.state_dim
    for _ in range(2):
        _, _, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        g = env.engine.geo
        X = g.trajectory[0].reshape(-1, N, nx)
        u = g.inputs[0].reshape(N, -1)
        W = g.disturbances[0].reshape(-1, N, nx)
        ref, _ = _dense_reference(dyn, X, u, W, g.dt, lay)
        got = np.stack([infos[a]["clearance"] for a in env.possible_agents], axis=1)  # (4, N)
        finite = np.isfinite(ref)
        assert np.array_equal(np.isfinite(got), finite)
        np.testing.assert_allclose(got[finite], ref[finite], atol=TOLERANCE + 1e-9, rtol=0)


def _turning_encounter(seed: int):
    """Two turning unicycles whose closest approach (about 1 m) falls inside a sub-step."""
    rng = np.random.default_rng(seed)
    dyn = Unicycle()
    S, dt = 5, 0.02
    u = np.stack([rng.uniform(3.0, 15.0, 2) * rng.choice([1, -1], 2), rng.uniform(-10.0, 10.0, 2)], axis=1)
    W = rng.normal(size=(S, 2, 3)) * 0.2
    t_star = (rng.integers(0, S) + rng.uniform(0.2, 0.8)) * dt
    k = int(t_star // dt)
    x0 = np.array([0.0, 0.0, rng.uniform(-np.pi, np.pi)])
    X0 = rk4_period(dyn, np.stack([x0, x0]), u, W, dt)[:, 0]
    p_star = dyn.substep_position(X0[k], u[0], W[k, 0], t_star - k * dt)
    ang = rng.uniform(0, 2 * np.pi)
    meet = np.array([*(p_star + rng.uniform(0.97, 1.03) * np.array([np.cos(ang), np.sin(ang)])),
                     rng.uniform(-np.pi, np.pi)])
    # agent_1 backwards from the meeting point to the period's start (fine RK4 steps, w held per sub-step)
    x1 = meet.copy()
    times = np.concatenate([np.arange(k + 1) * dt, [t_star]])
    for j in range(k, -1, -1):
        span = times[j + 1] - times[j]
        for _ in range(200):
            h = -span / 200
            f = lambda z, j=j: dyn.f_numpy(z, u[1]) + W[j, 1]  # noqa: E731
            k1 = f(x1)
            k2 = f(x1 + h / 2 * k1)
            k3 = f(x1 + h / 2 * k2)
            k4 = f(x1 + h * k3)
            x1 = x1 + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    X = rk4_period(dyn, np.stack([x0, x1]), u, W, dt)
    cs = ConstraintSet.__new__(ConstraintSet)
    cs.agent_names = ("agent_0", "agent_1")
    cs.radii = np.array([0.5, 0.5])
    cs.sensing_ranges = np.array([1.5, 1.5])
    cs.neighbour_mask = np.array([[False, True], [True, False]])
    cs.obstacle_centres = np.zeros((0, 2))
    cs.obstacle_radii = np.zeros(0)
    cs.workspace_centre = np.zeros(2)
    cs.workspace_radius = 50.0
    cs.obstacle_names = ()
    return dyn, X, u, W, dt, cs


def _interior_encounter(seed: int):
    """The first of the encounters ``seed * 1000 + j`` whose closest approach lies between two samples,
    clearly below the sampled one (decided on a 2,000-point sampling of the exact motion, not the code under test)."""
    for j in range(1000):
        dyn, X, u, W, dt, cs = _turning_encounter(seed * 1000 + j)
        d_samples = np.linalg.norm(X[:, 0, :2] - X[:, 1, :2], axis=1).min()
        taus = np.linspace(0.0, dt, 400)
        d_dense = min(np.linalg.norm(dyn.substep_position(X[s, 0], u[0], W[s, 0], taus)
                                     - dyn.substep_position(X[s, 1], u[1], W[s, 1], taus), axis=1).min()
                      for s in range(W.shape[0]))
        if d_samples - d_dense > 1e-3 and abs(d_dense - 1.0) < 0.05:
            return dyn, X, u, W, dt, cs
    raise AssertionError("no interior encounter found")


@pytest.mark.parametrize("seed", range(12))
def test_turning_encounter_inside_a_substep_matches_dense_reference(seed):
    dyn, X, u, W, dt, cs = _interior_encounter(seed)
    lay = ColumnLayout.from_constraints(cs)
    ref, _ = _dense_reference(dyn, X, u, W, dt, lay)
    results = [period_clearances(X, u, W, dt, model_codes([dyn] * 2), lay, backend=b) for b in BACKENDS]
    np.testing.assert_allclose(results[0].clearance[:2], ref[:2], atol=TOLERANCE + 1e-9, rtol=0)
    assert abs(ref[0, 0]) < 0.1  # the encounter is close: the agent-agent minimum is what is tested
    for other in results[1:]:
        assert np.array_equal(results[0].clearance, other.clearance)


# -- teams the closed form does not cover, mixed teams ---------------------------------------
class _DoubleIntegrator1D(Dynamics):
    name = "test_continuous_double_integrator"
    state_dim, input_dim, position_dim = 2, 1, 1

    def rhs(self, x, u, ops):
        return [x[1], u[0]]


def test_env_with_a_model_without_closed_form_keeps_the_substep_check():
    from dnmpc_gym.envs import navigation_v0

    agents = [AgentSpec(f"agent_{i}", [1.5 * i, 0.0], [1.5 * i + 3.0, 0.0], dynamics=_DoubleIntegrator1D(),
                        input_bound=5.0) for i in range(2)]
    sc = Scenario(agents=agents, workspace=Workspace([0.0], 20.0))
    env = navigation_v0.parallel_env(scenario=sc, disturbance="zero")
    env.reset(seed=0)
    assert not env.engine.continuous_time
    _, _, _, _, infos = env.step({"agent_0": np.array([1.0]), "agent_1": np.array([0.0])})
    # p_0 = t^2 / 2 = 5 mm after 0.1 s: the gap 1.5 - 0.005 - 1.0 at the last sub-step
    assert infos["agent_0"]["clearance"][0] == pytest.approx(0.5 - 0.005, abs=1e-12)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_mixed_team_unicycle_and_integrator_is_checked_in_continuous_time(accelerator):
    from dnmpc_gym.envs import navigation_v0

    # a unicycle and a 2-D integrator pass head-on at 30 m/s relative, closest halfway between sub-steps 5 and 6
    b = math.sqrt(1.0001**2 - 0.15**2)
    agents = [
        AgentSpec("agent_0", [-0.825, b / 2, 0.0], [-0.825, b / 2, 0.0], dynamics="unicycle", input_bound=15.0,
                  sensing_range=5.0, Q=1.0, R=0.1),
        AgentSpec("agent_1", [0.825, -b / 2], [0.825, -b / 2], dynamics="single_integrator", input_bound=15.0,
                  sensing_range=5.0, Q=1.0, R=0.1),
    ]
    sc = Scenario(agents=agents, workspace=Workspace([0.0, 0.0], 20.0))
    env = navigation_v0.parallel_env(scenario=sc, disturbance="zero", accelerator=accelerator)
    env.reset(seed=0)
    assert env.engine.continuous_time
    _, _, _, _, infos = env.step({"agent_0": np.array([15.0, 0.0]), "agent_1": np.array([-15.0, 0.0])})
    assert infos["agent_0"]["clearance"][0] == pytest.approx(b - 1, abs=TOLERANCE)
    assert infos["agent_1"]["clearance"][0] == pytest.approx(b - 1, abs=TOLERANCE)
    assert infos["agent_1"]["violated"][0]


def test_batch_loop_scratch_of_the_wrong_shape_is_replaced_not_overrun():
    """The batch loop's kept scratch: a caller's scratch that does not fit (another team size) gives the same
    answers as a fitting one, and reusing a dirty scratch changes nothing."""
    from dnmpc_gym.envs import _ct_loops
    from dnmpc_gym.envs import navigation_v0 as nav

    env = nav.parallel_env(accelerator="numba", terminate_on=None)
    env.reset(seed=3)
    eng = env.engine
    chk = eng._continuous
    for _ in range(3):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    chk.__dict__.pop("_scratch", None)
    answers = []
    for call in range(4):  # fresh; kept (dirty); a scratch for one agent and one column; kept again
        if call == 2:
            a, b, _ = chk._scratch
            chk._scratch = (a, b, _ct_loops._scratch(1, 1, 1, 1, 1))
        shape = eng.geo.clearance.shape
        out = (np.empty(shape), np.empty(shape, np.int64), np.empty(shape), np.empty(shape, np.int64))
        pt = eng.params
        chk.check(eng._all, eng.traj, eng.U, eng.W, eng.dt, eng._t0, pt.offset, pt.targets, *out)
        answers.append(out)
    for other in answers[1:]:
        for x, y in zip(answers[0], other, strict=True):
            np.testing.assert_array_equal(x, y)
