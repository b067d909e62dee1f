"""The guidance's compiled and batched build steps give the numpy reference's numbers to the last bit.

Each fast path (the two-vertex paths sampled and timed at once, the longest step, the hash grid's
pair marking, the pair screen's largest coarse distance, the shortfall's written columns, the group
schedule's delayed paths by slices, the grouping computed once) is compared against the reference
it replaced, on inputs where they would differ if an operation changed (held points, zero-length
segments, times before and after the paths, -0.0, NaN), and the whole guidance with every switch to
the reference against the default on swarms whose flows wait.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.constraints import Spec, clearance_from_distance
from dnmpc_gym.controllers import group_schedule as group_schedule_module
from dnmpc_gym.controllers import path_checks as path_checks_module
from dnmpc_gym.controllers._group_kernel import longest_step_sq, pair_coarse_far, sample_segments
from dnmpc_gym.controllers.guidance import Guidance, GuidanceConfig
from dnmpc_gym.controllers.path_checks import (
    _close_pairs,
    _norm,
    _paths_at_speed,
    _sample_untimed,
    _strided_reach,
    _TimedPath,
)


def _reference_flags(monkeypatch) -> None:
    monkeypatch.setattr(path_checks_module, "_COMPILED_SAMPLES", False)
    monkeypatch.setattr(path_checks_module, "_COMPILED_PAIRS", False)
    monkeypatch.setattr(group_schedule_module, "_COMPILED", False)


def _components_every_time(gd: Guidance) -> tuple[int, np.ndarray]:
    """The neighbour graph's groups computed at every call (the reference of the cached ones)."""
    mask = gd.scenario.constraint_set().neighbour_mask
    n, label = connected_components(mask | mask.T, directed=False)
    return int(n), label


def _paths(rng: np.random.Generator) -> list[_TimedPath]:
    paths = [_TimedPath.at_speed(rng.uniform(-5, 5, (k, 2)), float(rng.uniform(0.3, 2.0)), float(d))
             for k, d in ((2, 0.0), (2, 1.5), (3, 0.0), (2, 0.25), (5, 0.0), (2, 0.0))]
    paths.append(_TimedPath.at_speed(np.array([[1.0, 1.0], [1.0, 1.0]]), 1.0, 0.0))  # zero length
    paths.append(_TimedPath.at_speed(np.array([[-0.0, 0.0], [-0.0, 2.0]]), 1.0, 0.0))  # -0.0 coordinates
    paths.append(_TimedPath(np.array([0.0]), np.array([[1.0, 2.0]])))  # a held point
    return paths


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_sampled_segments_are_numpys_bit_for_bit(seed, monkeypatch):
    """The compiled sampling of two-vertex paths (numpy's clip, then ``p0 (1 - w) + p1 w``) gives
    numpy's array to the last bit, -0.0 included; a NaN time gives numpy's NaN."""
    paths = _paths(np.random.default_rng(seed))
    times = np.concatenate([np.arange(-0.5, 12.0, 0.05), [np.nan, np.inf]])
    fast = _sample_untimed(paths, times)
    monkeypatch.setattr(path_checks_module, "_COMPILED_SAMPLES", False)
    ref = _sample_untimed(paths, times)
    assert fast.tobytes() == ref.tobytes()
    assert np.signbit(ref[7, :, 0]).any()  # the -0.0 path kept its sign: the check can see a change


def test_sample_kernel_fails_on_a_changed_operation():
    """The byte comparison above can fail: ``p0 + (p1 - p0) w`` (another rounding) differs from
    the kernel's ``p0 (1 - w) + p1 w`` on many samples."""
    rng = np.random.default_rng(5)
    t01 = np.array([[0.0, 3.3]])
    p01 = rng.uniform(-7, 7, (1, 2, 2))
    times = np.linspace(0, 3.3, 500)
    out = np.empty((1, 500, 2))
    sample_segments(t01, p01, np.array([3.3]), times, np.array([0], dtype=np.intp), out)
    w = np.clip(times / 3.3, 0, 1)[:, None]
    other = p01[0, 0] + (p01[0, 1] - p01[0, 0]) * w
    assert out[0].tobytes() != other.tobytes()


@pytest.mark.parametrize("seed", [0, 1])
def test_paths_timed_at_once_are_at_speed_each(seed):
    """The two-vertex paths timed at once have ``_TimedPath.at_speed``'s times to the last bit and keep
    their waypoint arrays; the others are ``at_speed``'s own."""
    rng = np.random.default_rng(seed)
    wps = [rng.uniform(-5, 5, (k, 2)) for k in (2, 2, 4, 2, 3, 2)] + [np.array([[1.0, 1.0], [1.0, 1.0]])]
    speeds = rng.uniform(0.2, 2.0, len(wps))
    for delays in (rng.uniform(0, 5, len(wps)), 0.0):
        got = _paths_at_speed(wps, speeds, delays)
        d = np.broadcast_to(delays, (len(wps),))
        for p, w, s, dl in zip(got, wps, speeds, d, strict=True):
            ref = _TimedPath.at_speed(w, s, dl)
            assert p.times.tobytes() == ref.times.tobytes() and p.points is w


def test_longest_step_and_pair_far_are_numpys():
    """The largest step and each pair's largest coarse distance, compiled, equal numpy's
    ``_norm(...).max(...)`` to the last bit; a NaN propagates as in numpy's ``max``."""
    rng = np.random.default_rng(3)
    P = np.cumsum(rng.normal(size=(30, 200, 2)), axis=1)
    P[4, 50:] = P[4, 50]  # a path that stands still
    assert np.sqrt(longest_step_sq(P)) == float(_norm(np.diff(P, axis=1)).max(initial=0.0))
    kept, wider, _ = _strided_reach(P, 1.0, 5, 4)
    assert np.array_equal(kept, P[:, ::4])
    ua, ub = rng.integers(0, 30, 80), rng.integers(0, 30, 80)
    coarse = np.unique(np.concatenate([np.arange(0, 200, 10), [199]]))
    ref = _norm(P[:, coarse][ua] - P[:, coarse][ub]).max(axis=1)
    assert pair_coarse_far(P, coarse, ua, ub).tobytes() == ref.tobytes()
    P[7, 3, 1] = np.nan
    assert np.isnan(longest_step_sq(P))
    got = pair_coarse_far(P, coarse, np.array([7, 1]), np.array([2, 3]))
    assert np.isnan(got[0]) == np.isnan(_norm(P[7, coarse] - P[2, coarse]).max()) and not np.isnan(got[1])


@pytest.mark.parametrize("lag", [None, 1, 7])
def test_close_pairs_compiled_and_batched_equal_the_loop(lag, monkeypatch):
    """The hash grid's pairs marked by the compiled loop, from one ``(N, T, n)`` array, are the numpy
    loop's from the list of paths (the reference)."""
    rng = np.random.default_rng(11)
    P = rng.uniform(-3, 3, (40, 1, 2)) + np.cumsum(rng.normal(scale=0.3, size=(40, 25, 2)), axis=1)
    fast = _close_pairs(P, 0.8, lag)
    assert fast == _close_pairs(list(P), 0.8, lag)
    monkeypatch.setattr(path_checks_module, "_COMPILED_PAIRS", False)
    ref = _close_pairs(list(P), 0.8, lag)
    assert fast == ref and sum(map(len, ref)) > 0


def test_shortfall_written_columns_hold_every_nonzero():
    """The shortfall array with only its written columns set is the array with every screened column
    set (the reference), bit for bit; every column not written is +0.0 throughout."""
    for sc in (swarms.crossing_flows(40, seed=1), swarms.formation_swap(30, seed=0), scenarios.random(8, 2, seed=3)):
        gd = Guidance(sc, GuidanceConfig(formation_first_above=None))
        gd._shortfall = None
        times = gd._group_times()
        out = group_schedule_module.neighbour_shortfall(gd, times)
        written = group_schedule_module.shortfall_written(gd)
        # the reference: every pair's column computed at every sample
        cs = sc.constraint_set()
        ii, jj = np.nonzero(cs.neighbour_mask)
        Q = _sample_untimed(gd._untimed(), times)
        bound = cs.bounds(sc.margin + gd.config.separation / 2)[Spec.NEIGHBOURS]
        ref = np.maximum(-clearance_from_distance(Spec.NEIGHBOURS, _norm(Q[ii] - Q[jj]).T, bound[ii]), 0.0)
        assert out.tobytes() == ref.tobytes()
        rest = np.setdiff1d(np.arange(len(ii)), written)
        assert not np.signbit(out[:, rest]).any() and not out[:, rest].any()


@pytest.mark.parametrize("make", [lambda: swarms.crossing_flows(40, seed=3), lambda: swarms.crossing_flows(60, seed=0, n_flows=3),
                                  lambda: swarms.crossing_flows(120, seed=2), lambda: swarms.formation_swap(50, seed=1),
                                  lambda: swarms.obstacle_field(50, seed=0), lambda: scenarios.random(14, 3, seed=0)])
def test_guidance_fast_paths_change_nothing(make, monkeypatch):
    """The whole guidance with every fast path switched to its reference (numpy sampling and pair
    marking, the loop over members, the grouping recomputed) gives the same mode, order, report and
    paths to the last bit."""
    sc = make()
    fast = Guidance(sc)
    _reference_flags(monkeypatch)
    monkeypatch.setattr(Guidance, "_components", _components_every_time)
    monkeypatch.setattr(group_schedule_module, "shortfall_written", lambda gd: None)
    ref = Guidance(sc)
    assert fast.mode == ref.mode and fast.schedule_report == ref.schedule_report
    assert getattr(fast, "order", None) == getattr(ref, "order", None)
    for a, b in zip(fast.paths, ref.paths, strict=True):
        assert a.points.tobytes() == b.points.tobytes() and a.times.tobytes() == b.times.tobytes()


def test_need_is_the_linalg_norm_formula():
    """The schedule's pair distances ``need`` from ``_norm`` are ``np.linalg.norm``'s (2-D and 3-D)."""
    for sc in (swarms.crossing_flows(60, seed=4), scenarios.random(7, 2, seed=2, dim=3)):
        gd = Guidance(sc)
        cs = sc.constraint_set()
        S, G = sc.start_positions(), sc.goal_positions()
        start_d = np.linalg.norm(S[:, None] - S[None], axis=-1)
        goal_d = np.linalg.norm(G[:, None] - G[None], axis=-1)
        ref = np.maximum(np.minimum(cs.bounds(sc.margin + gd.config.separation)[Spec.AGENTS],
                                    np.minimum(start_d, goal_d) - 0.1), cs.bounds(sc.margin + 0.05)[Spec.AGENTS])
        assert gd._need().tobytes() == ref.tobytes()


def test_delayed_rows_by_slices_are_the_gather():
    """The group schedule's placed paths written by two slices are the gather ``base[mem][:, idx[k]]``
    of the reference, for no delay, a delay, one past the grid's end and a member subset."""
    rng = np.random.default_rng(2)
    base = rng.normal(size=(9, 40, 2))
    for shift in (0, 1, 13, 39, 40, 57):
        for mem in (np.arange(9), np.array([0, 4, 5, 8])):
            idx = np.clip(np.arange(40) - shift, 0, None)
            ref = np.full_like(base, np.nan)
            ref[mem] = base[mem][:, idx]
            for layout in (np.ascontiguousarray, np.asfortranarray):  # the compiled copy, then the two slices
                got = layout(np.full_like(base, np.nan))
                group_schedule_module._delay_rows(got, base, mem, shift)
                assert np.ascontiguousarray(got).tobytes() == ref.tobytes(), (shift, mem, layout)
