"""The continuous check's pruning changes no reported value: the branch and bound against the unpruned search.

The unpruned search (``_ct_core._PRUNE = False``) bounds and refines every sub-step of every active
column; the shipped one skips the columns and sub-steps whose certified bound cannot go below the
running minimum minus the tolerance (the whole-period bound, the speed bounds from a sub-step's start
and from both ends, the chord bounds). Both are within ``[true, true + tol]``, so they differ by at
most ``tol``; the violation flags agree away from that band, and the first-violation times agree.
The batches include adversarial ones: every (spec, agent) minimum moved to within a few tolerances
of 0 (grazing contacts, where a pruning slip would flip a flag).
"""

from __future__ import annotations

import math
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dnmpc_gym.dynamics import Unicycle
from dnmpc_gym.envs import _ct_core, _ct_scalar
from dnmpc_gym.envs.continuous import TOLERANCE, ColumnLayout, model_codes, period_clearances
from tests import test_continuous as _tc
from tests.test_continuous import BACKENDS, _dense_reference, rk4_period, trajectories


def _run(X, u, W, dt, model, lay, prune: bool, backend: str = "numpy"):
    if prune:
        return period_clearances(X, u, W, dt, model, lay, backend=backend)
    with mock.patch.object(_ct_core, "_PRUNE", False):
        return period_clearances(X, u, W, dt, model, lay, backend="numpy")


def _grazing(lay: ColumnLayout, clear: np.ndarray, deltas: np.ndarray) -> ColumnLayout:
    """The layout with each (spec, agent)'s offsets shifted so that its minimum becomes ``deltas[b, i]``
    (clearance = sign * distance + offset, so a common shift of a spec's columns shifts its minimum)."""
    off = lay.offset.copy()
    for b in range(4):
        cols = slice(int(lay.starts[b]), int(lay.ends[b]))
        for i in range(off.shape[0]):
            if np.isfinite(clear[b, i]):
                off[i, cols] += deltas[b, i] - clear[b, i]
    return ColumnLayout(lay.fixed, off, lay.sign, lay.source, lay.block, lay.starts, lay.ends, lay.party)


def _assert_same_report(got, ref, tol: float = TOLERANCE) -> None:
    finite = np.isfinite(ref.clearance)
    assert np.array_equal(np.isfinite(got.clearance), finite)
    np.testing.assert_allclose(got.clearance[finite], ref.clearance[finite], atol=tol, rtol=0)
    decided = finite & (np.abs(ref.clearance) > tol)  # outside the tolerance band the flags must agree
    assert np.array_equal((got.clearance <= 0)[decided], (ref.clearance <= 0)[decided])
    both = (got.clearance <= 0) & (ref.clearance <= 0)
    crossed = both & (got.first_violation_party >= 0) & (ref.first_violation_party >= 0)
    # a crossing found by both searches: the same sub-step search, so the same time, bit for bit
    assert np.array_equal(got.first_violation_time[crossed], ref.first_violation_time[crossed])
    assert np.all(got.first_violation_time[got.clearance > 0] == -1.0)
    assert np.all(got.first_violation_time[got.clearance <= 0] >= 0.0)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(trajectories())
def test_pruning_changes_no_reported_value(case):
    dyn, X, u, W, dt, cs = case
    N = X.shape[1]
    lay = ColumnLayout.from_constraints(cs)
    model = model_codes([dyn] * N)
    ref = _run(X, u, W, dt, model, lay, prune=False)
    for b in BACKENDS:
        _assert_same_report(_run(X, u, W, dt, model, lay, prune=True, backend=b), ref)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(trajectories(), st.integers(0, 2**32 - 1))
def test_pruning_changes_nothing_at_grazing_contact(case, seed):
    """Every (spec, agent) minimum moved to within +-3 tol of 0: pruned and unpruned report the same, and
    both match the dense independent integration to 1e-6 m."""
    dyn, X, u, W, dt, cs = case
    N = X.shape[1]
    model = model_codes([dyn] * N)
    lay0 = ColumnLayout.from_constraints(cs)
    clear0 = _run(X, u, W, dt, model, lay0, prune=False).clearance
    rng = np.random.default_rng(seed)
    deltas = rng.choice([-3.0, -1.0, -0.5, 0.0, 0.5, 1.0, 3.0], size=clear0.shape) * TOLERANCE
    lay = _grazing(lay0, clear0, deltas)
    ref = _run(X, u, W, dt, model, lay, prune=False)
    for b in BACKENDS:
        _assert_same_report(_run(X, u, W, dt, model, lay, prune=True, backend=b), ref)
    dense, _ = _dense_reference(dyn, X, u, W, dt, lay)
    finite = np.isfinite(dense)
    got = _run(X, u, W, dt, model, lay, prune=True)
    np.testing.assert_allclose(got.clearance[finite], dense[finite], atol=TOLERANCE + 1e-9, rtol=0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-15.0, 15.0), st.floats(-40.0, 40.0), st.floats(-math.pi, math.pi), st.floats(-1.0, 1.0),
       st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.sampled_from([0.005, 0.01, 0.02, 0.05]),
       st.floats(-50.0, 50.0), st.floats(-50.0, 50.0))
def test_jump_bound_covers_rk4_against_the_exact_arc(v, omega, theta, w1, w2, w3, dt, x, y):
    """The whole-period and two-end bounds step over the jumps between an arc's exact end and the next
    sub-step's RK4 start: the jump bound (Simpson's error) covers them, checked against the simulator's RK4."""
    dyn = Unicycle()
    x0 = np.array([x, y, theta])
    u = np.array([v, omega])
    w = np.array([w1, w2, w3])
    X = rk4_period(dyn, x0[None], u[None], w[None, None], dt)[:, 0]
    exact = dyn.substep_position(x0, u, w, dt)
    om = omega + w3
    bound = _ct_scalar._jump(1, v, om, abs(X[1, 0]) + abs(X[1, 1]), dt)
    assert np.linalg.norm(X[1, :2] - exact) <= bound


def test_a_single_integrator_beyond_three_dimensions_is_refused_by_name():
    from dnmpc_gym.dynamics import SingleIntegrator
    from dnmpc_gym.envs.continuous import ContinuousTimeUnavailable

    assert model_codes([SingleIntegrator(1), SingleIntegrator(3)]).tolist() == [0, 0]
    with pytest.raises(ContinuousTimeUnavailable, match=r"agent_1 is a single integrator in 4 dimensions"):
        model_codes([SingleIntegrator(2), SingleIntegrator(4)])


@st.composite
def _alike_starts(draw):
    """Unicycles that start with (nearly) the same velocity, so the relative position starts (almost) at rest
    or moving apart, and then turn at different rates: the sub-step's start is a candidate minimum that a
    certificate from the start's derivatives may decide (or must not, where the turn brings them closer)."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    N = int(rng.integers(2, 4))
    S = int(rng.integers(1, 4))
    dt = float(rng.choice([0.01, 0.02, 0.05]))
    dyn = Unicycle()
    P0 = rng.uniform(-1.0, 1.0, (N, 2))
    theta = rng.uniform(-np.pi, np.pi) + rng.normal(0.0, 1e-3, N) * rng.integers(0, 2)
    v = rng.uniform(0.5, 12.0) + rng.normal(0.0, 1e-3, N) * rng.integers(0, 2)
    x0 = np.concatenate([P0, theta[:, None] * np.ones((N, 1))], axis=1)
    u = np.stack([v * np.ones(N), rng.uniform(-30.0, 30.0, N)], axis=1)
    W = np.zeros((S, N, 3))
    if rng.random() < 0.5:  # a drift apart along the relative position in the first sub-step, or none
        W[0, :, :2] = (P0 - P0.mean(axis=0)) * rng.uniform(0.0, 0.05)
    X = rk4_period(dyn, x0, u, W, dt)
    cs = _tc._layout(rng, N, int(rng.integers(0, 2)), 2, P0)
    return dyn, X, u, W, dt, cs


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_alike_starts(), st.integers(0, 2**32 - 1))
def test_starts_at_relative_rest_change_no_reported_value(case, seed):
    """Agents that start with the same velocity and turn apart or together, every minimum moved to within a
    few tolerances of 0: pruned (with the start certificate) and unpruned agree, and both match the dense
    independent integration to 1e-6 m."""
    dyn, X, u, W, dt, cs = case
    N = X.shape[1]
    model = model_codes([dyn] * N)
    lay0 = ColumnLayout.from_constraints(cs)
    clear0 = _run(X, u, W, dt, model, lay0, prune=False).clearance
    deltas = np.random.default_rng(seed).choice([-3.0, -1.0, 0.0, 1.0, 3.0, 1e3], size=clear0.shape) * TOLERANCE
    lay = _grazing(lay0, clear0, deltas)
    ref = _run(X, u, W, dt, model, lay, prune=False)
    for b in BACKENDS:
        _assert_same_report(_run(X, u, W, dt, model, lay, prune=True, backend=b), ref)
    dense, _ = _dense_reference(dyn, X, u, W, dt, lay)
    finite = np.isfinite(dense)
    got = _run(X, u, W, dt, model, lay, prune=True)
    np.testing.assert_allclose(got.clearance[finite], dense[finite], atol=TOLERANCE + 1e-9, rtol=0)
