"""The continuous check's second-order models against the searches they shortcut and against geometry.

The refinement certifies a sub-step's extremum with a Taylor model of ``|r|^2`` about the stationary point
Newton's method finds (``_ct_taylor._taylor`` / ``_taylor_lower``, called from ``_ct_scalar._refine``),
bisecting only where the model does not decide; the first-violation search finds a crossing by certified
Newton's method (``_first_newton``) before its left-first search (both patched where ``_ct_scalar`` calls
them). With either model switched off the reference path must report the same minima to the tolerance and
the same first-violation times to the time tolerance, and both must match hand-computed geometry (a grazing
fly-by, a contact just after and just before a sub-step boundary).
"""

from __future__ import annotations

import math
from unittest import mock

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings

from dnmpc_gym.constraints import ConstraintSet
from dnmpc_gym.dynamics import SingleIntegrator, Unicycle
from dnmpc_gym.envs import _ct_scalar
from dnmpc_gym.envs.continuous import (
    TIME_TOLERANCE,
    TOLERANCE,
    ColumnLayout,
    model_codes,
    period_clearances,
)
from tests.test_continuous import (
    BACKENDS,
    _dense_reference,
    _interior_encounter,
    rk4_period,
    trajectories,
)


def _no_taylor(*args):
    return False, 0.0, 0.0, 0.0, 0.0


def _no_newton(*args):
    return -1.0


def _pair_set(radius: float = 0.5, sensing: float = 50.0) -> ConstraintSet:
    cs = ConstraintSet.__new__(ConstraintSet)
    cs.agent_names = ("agent_0", "agent_1")
    cs.radii = np.array([radius, radius])
    cs.sensing_ranges = np.array([sensing, sensing])
    cs.neighbour_mask = np.array([[False, True], [True, False]])
    cs.obstacle_centres = np.zeros((0, 2))
    cs.obstacle_radii = np.zeros(0)
    cs.workspace_centre = np.zeros(2)
    cs.workspace_radius = 100.0
    cs.obstacle_names = ()
    return cs


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(trajectories())
def test_models_agree_with_the_searches_they_shortcut(case):
    dyn, X, u, W, dt, cs = case
    N = X.shape[1]
    lay = ColumnLayout.from_constraints(cs)
    model = model_codes([dyn] * N)
    got = period_clearances(X, u, W, dt, model, lay, backend="numpy")
    with mock.patch.object(_ct_scalar, "_taylor", _no_taylor), mock.patch.object(_ct_scalar, "_first_newton",
                                                                                  _no_newton):
        plain = period_clearances(X, u, W, dt, model, lay, backend="numpy")
    finite = np.isfinite(plain.clearance)
    assert np.array_equal(np.isfinite(got.clearance), finite)
    np.testing.assert_allclose(got.clearance[finite], plain.clearance[finite], atol=TOLERANCE, rtol=0)
    decided = finite & (np.abs(plain.clearance) > TOLERANCE)
    assert np.array_equal((got.clearance <= 0)[decided], (plain.clearance <= 0)[decided])
    crossed = decided & (plain.clearance < 0) & (plain.first_violation_party >= 0) & (got.first_violation_party >= 0)
    np.testing.assert_allclose(got.first_violation_time[crossed], plain.first_violation_time[crossed],
                               atol=TIME_TOLERANCE + 1e-15, rtol=0)


def _count_decisions(X, u, W, dt, dyn, cs):
    """The clearances and how many refinement intervals the Taylor model decided (reference path)."""
    calls = {"decided": 0}
    real = _ct_scalar._taylor_lower

    def counting(sgn, off, ts, h, h1, h2, H3, a, b):
        v = real(sgn, off, ts, h, h1, h2, H3, a, b)
        if v > -math.inf:
            calls["decided"] += 1
        return v

    with mock.patch.object(_ct_scalar, "_taylor_lower", counting):
        res = period_clearances(X, u, W, dt, model_codes([dyn] * X.shape[1]), ColumnLayout.from_constraints(cs))
    return res, calls["decided"]


@pytest.mark.parametrize("seed", range(6))
def test_turning_fly_by_inside_a_substep_is_decided_by_the_taylor_model(seed):
    """Two turning unicycles whose closest approach (about 1 m) lies between samples: the model decides it,
    to 1e-6 m of a dense independent integration, on both back-ends."""
    dyn, X, u, W, dt, cs = _interior_encounter(100 + seed)
    res, decided = _count_decisions(X, u, W, dt, dyn, cs)
    assert decided > 0
    ref, _ = _dense_reference(dyn, X, u, W, dt, ColumnLayout.from_constraints(cs))
    np.testing.assert_allclose(res.clearance[:2], ref[:2], atol=TOLERANCE + 1e-9, rtol=0)
    for b in BACKENDS[1:]:
        other = period_clearances(X, u, W, dt, model_codes([dyn] * 2), ColumnLayout.from_constraints(cs), backend=b)
        assert np.array_equal(other.clearance, res.clearance)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("gap", [-2e-6, -0.5e-6, 0.5e-6, 2e-6])
def test_grazing_straight_fly_by_to_the_tolerance(backend, gap):
    """Two integrators pass at the lateral distance 1 + gap between samples (hand-computed minimum): the
    reported minimum is within [true, true + tol] and the violation flag follows the sign of the gap."""
    dyn = SingleIntegrator(2)
    dt, S = 0.01, 4
    b = 1.0 + gap
    # relative motion along x at 20 m/s, closest approach at 0.0137 s (inside sub-step 2)
    t_star = 0.0137
    x0 = np.array([[-10.0 * t_star, b / 2], [10.0 * t_star, -b / 2]])
    u = np.array([[10.0, 0.0], [-10.0, 0.0]])
    W = np.zeros((S, 2, 2))
    X = rk4_period(dyn, x0, u, W, dt)
    res = period_clearances(X, u, W, dt, model_codes([dyn] * 2), ColumnLayout.from_constraints(_pair_set()),
                            backend=backend)
    true = b - 1.0
    assert true - 1e-12 <= res.clearance[0, 0] <= true + TOLERANCE
    assert (res.clearance[0, 0] <= 0) == (gap < 0)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("where", [3e-8, -3e-8, 2e-9, 0.4])
def test_first_contact_near_a_substep_boundary(backend, where):
    """Head-on unicycles at 30 m/s relative, lateral offset 0.6 m: contact where the along-track distance is
    0.8 m, placed ``where`` seconds after the sample at 0.05 s (negative: before it; 0.4: inside a sub-step,
    as a fraction). The first-violation time is within the time tolerance after the hand-computed contact,
    in the right sub-step, with both agents naming each other."""
    dt = 0.01
    t_c = 0.05 + (where if abs(where) < 1e-3 else where * dt)
    lat = 0.6
    along = math.sqrt(1.0 - lat * lat)
    d0 = along + 30.0 * t_c  # along-track distance at t = 0
    x0 = np.array([[-d0 / 2, lat / 2, 0.0], [d0 / 2, -lat / 2, math.pi]])
    u = np.array([[15.0, 0.0], [15.0, 0.0]])
    W = np.zeros((10, 2, 3))
    dyn = Unicycle()
    X = rk4_period(dyn, x0, u, W, dt)
    res = period_clearances(X, u, W, dt, model_codes([dyn] * 2), ColumnLayout.from_constraints(_pair_set()),
                            backend=backend)
    tf = res.first_violation_time[0]
    # the unicycle's heading pi makes its x motion -15 cos(0) exactly only up to rounding: 1e-12 s of slack
    assert np.all(tf >= t_c - 1e-12) and np.all(tf <= t_c + TIME_TOLERANCE + 1e-12)
    assert res.first_violation_party[0].tolist() == [1, 0]
    assert res.clearance[0] == pytest.approx([lat - 1.0, lat - 1.0], abs=TOLERANCE)
