"""The DNMPC build's per-agent values made once per what they depend on are each agent's own values.

The constraint point times (per sampling time, horizon and point counts), the obstacle reach margin
(per model, input bound, points and tube bound), the k-d tree of the obstacle centres (per array of
centres) and the coordinator's own tube bounds (per w and gain bound) are remembered; compared here
with the values computed afresh for every agent (the code before, kept below), and each comparison
shown to fail on a broken memo.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial import cKDTree

import dnmpc_gym.controllers.ocp_parts as ocp_parts
import dnmpc_gym.controllers.row_selection as row_selection
from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers.dnmpc import DNMPC
from dnmpc_gym.controllers.neighbourhood import ReachableObstacles, position_speed_bound
from dnmpc_gym.controllers.ocp_parts import constraint_point_times
from dnmpc_gym.controllers.row_selection import (
    obstacle_reach_margin,
    own_tube_bound,
    smooth_gain_bound,
)
from dnmpc_gym.dynamics import SingleIntegrator, Unicycle


def _ref_point_times(h, K, points_first, points_later):
    return np.concatenate([h / points_first * np.arange(1, points_first + 1)]
                          + [k * h + h / points_later * np.arange(1, points_later + 1) for k in range(1, K)])


def _ref_reach_margin(dynamics, input_bound, point_times, tube_bound):
    v = position_speed_bound(dynamics, input_bound)
    if v is None:
        return None
    t = np.asarray(point_times, dtype=float)
    dt = float(np.max(np.diff(np.concatenate([[0.0], t]))))
    a = row_selection._smooth_max(dynamics.path_acceleration, dynamics.input_dim, float(input_bound))
    return float(v * t[-1] + max(float(tube_bound), 0.0) + dt * dt * a / 4.0 + v * dt)


def test_point_times_are_fresh_and_the_formulas():
    for h, K, pf, pl in [(0.1, 6, 10, 2), (0.05, 12, 4, 3), (0.2, 1, 10, 2), (np.float64(0.1), 6, 10, 2), (1, 3, 2, 1)]:
        a = constraint_point_times(h, K, pf, pl)
        assert a.tobytes() == _ref_point_times(h, K, pf, pl).tobytes() and a.dtype == np.float64
        a[0] = -1.0  # each caller's own array
        assert constraint_point_times(h, K, pf, pl)[0] != -1.0


def test_reach_margin_remembered_is_computed():
    t = constraint_point_times(0.1, 6, 10, 2)
    for dyn in (Unicycle(), SingleIntegrator(2), SingleIntegrator(3)):
        for ub in (0.5, 1.0, np.float64(2.0)):
            for tube in (0.0, 0.013, np.float64(0.2), -0.1):
                for _ in range(2):  # computed, then remembered
                    assert obstacle_reach_margin(dyn, ub, t, tube) == _ref_reach_margin(dyn, ub, t, tube)
    assert obstacle_reach_margin(Unicycle(), 1.0, t[:5], 0.0) == _ref_reach_margin(Unicycle(), 1.0, t[:5], 0.0)


def test_a_broken_memo_is_caught(monkeypatch):
    t = constraint_point_times(0.1, 6, 10, 2)
    monkeypatch.setattr(row_selection, "_reach_margin", lambda *a: 1.0)
    row_selection._REACH_MARGIN.clear()
    assert obstacle_reach_margin(Unicycle(), 0.77, t, 0.0) != _ref_reach_margin(Unicycle(), 0.77, t, 0.0)
    row_selection._REACH_MARGIN.clear()
    key = (0.1, 6, 10, 2)
    ocp_parts._POINT_TIMES[(float, 0.1, int, 6, int, 10, int, 2)] = np.zeros(3)
    assert constraint_point_times(*key).tobytes() != _ref_point_times(*key).tobytes()
    ocp_parts._POINT_TIMES.clear()


def test_shared_centre_trees_select_as_their_own():
    rng = np.random.default_rng(1)
    centres = rng.uniform(-5, 5, (30, 2))
    bounds = rng.uniform(0.3, 1.0, 30)
    a, b = ReachableObstacles(centres, bounds, 1.0), ReachableObstacles(centres.copy(), bounds * 1.1, 0.5)
    assert a._tree is b._tree
    for p in rng.uniform(-6, 6, (200, 2)):
        for r in (a, b):
            ball = np.asarray(cKDTree(centres).query_ball_point(p, r=r._rho_max), dtype=np.intp)
            dist = np.sqrt(np.sum((centres[ball] - p) ** 2, axis=1))
            assert np.array_equal(r.select(p), np.sort(ball[dist <= r.reach[ball]]))
    assert ReachableObstacles(centres + 1.0, bounds, 1.0)._tree is not a._tree


@pytest.mark.parametrize("make", [lambda: swarms.obstacle_field(60, seed=1), lambda: scenarios.random(8, 3, seed=4)])
def test_coordinator_tube_bounds_are_each_agents(make):
    """The own tube bounds ``_plan_obstacle_rows`` makes once per (w, gain bound) are each agent's,
    with agents of different disturbance bounds in the team."""
    sc = make()
    sc = dataclasses.replace(sc, agents=[dataclasses.replace(a, disturbance_bound=a.disturbance_bound * (1.0 + 0.5 * (k % 3)))
                                         for k, a in enumerate(sc.agents)])  # several w in the team
    ctrl = DNMPC(sc, obstacle_rows="reachable")
    times = constraint_point_times(sc.sampling_time, ctrl.K, ctrl.config.points_first, ctrl.config.points_later)
    want = [own_tube_bound(ctrl._own_tube_param(i, times), times, smooth_gain_bound(a.dynamics, a.input_bound))
            for i, a in enumerate(sc.agents)]
    assert ctrl._obstacle_tube.tolist() == want
    assert len(set(want)) > 1


def test_options_repr_remembered_is_the_formula(monkeypatch):
    """The structure key's options part remembered per options is the formula's string, also for
    values equal but of other types or reprs (1, 1.0, True; 0.0 and -0.0; dicts)."""
    base = dict(K=6, points_first=10, points_later=2, slots=9, cost="track", terminal_set="off", eps_omega=0.0035,
                terminal_penalty=100.0, solver="sqp", solver_options={}, filter_regularisation=1e-3, max_iter=30)
    variants = [{}, {"eps_omega": 0.0}, {"eps_omega": -0.0}, {"max_iter": 30.0}, {"max_iter": True}, {"max_iter": 1},
                {"solver_options": {"qpsol": "qpoases"}}, {"solver_options": {"qpsol": "qrqp"}}, {"neighbour_slots": 5},
                {"obstacle_slots": np.int64(3)}, {"obstacle_slots": 3}, {"eps_omega": np.float64(0.0035)}]
    for _ in range(2):  # computed, then remembered
        for v in variants:
            opts = {**base, **v}
            assert ocp_parts._options_repr(opts) == repr(sorted((k, repr(x)) for k, x in opts.items()))
    keys = {ocp_parts._options_repr({**base, **v}) for v in variants}
    assert len(keys) == len(variants)  # (numpy 2 prints np.int64(3), not 3)
    # a memo keyed by value alone would give 0.0 and -0.0 (or 1 and True) one string: told apart
    monkeypatch.setattr(ocp_parts, "_EXACT_TYPES", (int, str, bool, type(None), float))
    ocp_parts._OPTIONS_REPR.clear()
    ocp_parts._options_repr({**base, "eps_omega": 0.0})
    assert ocp_parts._options_repr({**base, "eps_omega": -0.0}) != repr(sorted((k, repr(x)) for k, x in {**base, "eps_omega": -0.0}.items()))
    ocp_parts._OPTIONS_REPR.clear()


def test_the_bounded_memo_keeps_none_and_empties_when_full():
    from dnmpc_gym.controllers.memo import BoundedMemo

    memo, calls = BoundedMemo(2), []
    make = lambda v: (lambda: calls.append(v) or v)  # noqa: E731
    assert memo.get_or_make("a", make(None)) is None and memo.get_or_make("a", make(1)) is None  # None kept
    assert memo.get_or_make("b", make(2)) == 2 and calls == [None, 2]
    assert memo.get_or_make("c", make(3)) == 3 and set(memo) == {"c"}  # full: emptied, then stored
    with pytest.raises(ValueError, match="size must be at least 1, got 0"):
        BoundedMemo(0)
