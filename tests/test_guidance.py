"""Guidance: collision-free reference paths, the schedule, the formation mode."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers import group_schedule as group_schedule_module
from dnmpc_gym.controllers import guidance as guidance_module
from dnmpc_gym.controllers import path_checks as path_checks_module
from dnmpc_gym.controllers.guidance import (
    Guidance,
    GuidanceConfig,
    _close_pairs,
    _close_pairs_strided,
    _sample_untimed,
    _segment_clear,
    _strided_reach,
    _TimedPath,
    shortest_path,
)

#: the schedules first at every size (large teams otherwise take the formation mode first)
SCHEDULES = GuidanceConfig(formation_first_above=None)
#: the formation first above 8 agents (the default: above 40)
FIRST_ABOVE_8 = GuidanceConfig(formation_first_above=8)


def test_segment_clear_hand_cases():
    c, r = np.array([[0.0, 0.0]]), np.array([1.0])
    a = np.array([[-2.0, 0.5], [-2.0, 1.5], [-2.0, 0.0]])
    b = np.array([[2.0, 0.5], [2.0, 1.5], [-1.5, 0.0]])
    np.testing.assert_array_equal(_segment_clear(a, b, c, r), [False, True, True])


def test_shortest_path_goes_round_an_obstacle_and_is_short():
    path = shortest_path(np.array([-5.0, 0.0]), np.array([5.0, 0.0]), np.array([[0.0, 0.0]]), np.array([2.0]),
                         np.zeros(2), 20.0, clearance=0.2)
    assert _segment_clear(path[:-1], path[1:], np.array([[0.0, 0.0]]), np.array([2.0])).all()
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    # segments keep r + clearance / 2 = 2.1 m: the geodesic round that disc is
    # 2 sqrt(5^2 - 2.1^2) + 2.1 (pi - 2 acos(2.1 / 5)) = 10.895 m
    geodesic = 2 * np.sqrt(25 - 2.1**2) + 2.1 * (np.pi - 2 * np.arccos(2.1 / 5))
    assert geodesic <= length < geodesic * 1.02


def test_paper_schedule_files_agents_through_the_gap():
    sc = scenarios.paper()
    g = Guidance(sc)
    assert g.mode == "individual"
    rep = g.schedule_report
    assert rep["connectivity_shortfall_m_s"] == 0.0
    # the agent in the middle of the neighbour chain (agent_0) passes between the other two
    order = rep["order"]
    assert order.index("agent_0") == 1
    t = np.arange(0.0, 8.0, 0.05)
    P = np.stack([g.reference(i, t)[0] for i in range(3)], axis=1)
    d = np.linalg.norm(P[:, :, None] - P[:, None, :], axis=-1)
    iu = np.triu_indices(3, 1)
    assert d[:, iu[0], iu[1]].min() > 1.0  # r_i + r_j
    for c in sc.constraint_set().obstacle_centres:
        assert np.linalg.norm(P - c, axis=-1).min() > 1.5  # r_i + r_O


@pytest.mark.parametrize("seed", [2, 9, 14])
def test_formation_mode_keeps_neighbours_connected(seed):
    n, L = 3 + seed % 4, 2 + seed % 3
    sc = scenarios.random(n, L, seed)
    g = Guidance(sc)
    assert g.mode == "formation"
    cs = sc.constraint_set()
    t = np.linspace(0.0, max(p.arrival for p in g.paths), 400)
    P = np.stack([g.reference(i, t)[0] for i in range(n)], axis=1)
    d = np.linalg.norm(P[:, :, None] - P[:, None, :], axis=-1)
    assert np.all(d[:, cs.neighbour_mask] < cs.sensing_ranges.min())
    np.testing.assert_allclose(P[-1], sc.goal_positions(), atol=1e-9)


def _dense_reference_path(start, goal, centres, radii, ws_c, ws_r, clearance, samples=24):
    """The roadmap search as it was: every pair's segment checked at once, a dense matrix, Dijkstra."""
    from dnmpc_gym.controllers.guidance import _sphere_points

    dirs = _sphere_points(2, samples, np.random.default_rng(0))
    pts = np.array([start, goal, *[c + dirs * (r + clearance) / np.cos(np.pi / samples)
                                   for c, r in zip(centres, radii, strict=True)]], dtype=object)
    pts = np.vstack([np.atleast_2d(p) for p in pts]).astype(float)
    ok = np.linalg.norm(pts - ws_c, axis=1) < ws_r - clearance / 2
    ok &= ~(np.linalg.norm(pts[:, None] - centres[None], axis=-1) < radii[None] + clearance / 2).any(axis=1)
    ok[:2] = True
    pts = pts[ok]
    n = len(pts)
    ii, jj = np.triu_indices(n, 1)
    clear = _segment_clear(pts[ii], pts[jj], centres, radii + clearance / 2)
    w = np.full((n, n), np.inf)
    w[ii[clear], jj[clear]] = w[jj[clear], ii[clear]] = np.linalg.norm(pts[ii] - pts[jj], axis=1)[clear]
    dist, pred, done = np.full(n, np.inf), np.full(n, -1), np.zeros(n, bool)
    dist[0] = 0.0
    for _ in range(n):
        u = int(np.argmin(np.where(done, np.inf, dist)))
        if not np.isfinite(dist[u]):
            break
        done[u] = True
        cand = dist[u] + w[u]
        better = (cand < dist) & ~done
        dist[better], pred[better] = cand[better], u
    path = [1]
    while path[-1] != 0:
        path.append(pred[path[-1]])
    return pts[path[::-1]]


def _obstacle_field(n_obstacles: int, seed: int):
    rng = np.random.default_rng(seed)
    ws_r = 3.0 * np.sqrt(n_obstacles) + 10.0
    centres, radii = [], []
    while len(centres) < n_obstacles:
        c, r = rng.uniform(-ws_r + 3, ws_r - 3, 2), rng.uniform(0.5, 1.2)
        if np.linalg.norm(c) > ws_r - 3 or any(np.linalg.norm(c - q) < r + s + 2.2 for q, s in zip(centres, radii, strict=True)):
            continue
        if min(np.linalg.norm(c - [-ws_r + 2, 0]), np.linalg.norm(c - [ws_r - 2, 0])) < r + 1.5:
            continue
        centres.append(c)
        radii.append(r)
    return np.array([-ws_r + 2, 0.0]), np.array([ws_r - 2, 0.0]), np.array(centres), np.array(radii) + 0.41, ws_r - 0.41


@pytest.mark.parametrize("n_obstacles,seed", [(3, 9), (8, 0), (8, 1), (12, 2), (16, 0)])
def test_lazy_roadmap_search_equals_the_dense_one(n_obstacles, seed):
    start, goal, centres, radii, ws_r = _obstacle_field(n_obstacles, seed)
    lazy = shortest_path(start, goal, centres, radii, np.zeros(2), ws_r, 0.25)
    dense = _dense_reference_path(start, goal, centres, radii, np.zeros(2), ws_r, 0.25)
    np.testing.assert_array_equal(lazy, dense)
    assert len(lazy) > 2  # the straight line is blocked: the roadmap was searched


def test_roadmap_memory_stays_small_with_many_obstacles():
    """60 obstacles: about 1,400 roadmap points; the dense search held ~(1,400^2 / 2) x 60 segment-obstacle
    pairs at once (several GB). The lazy one stays within a few chunks."""
    import tracemalloc

    start, goal, centres, radii, ws_r = _obstacle_field(60, 4)
    tracemalloc.start()
    try:
        path = shortest_path(start, goal, centres, radii, np.zeros(2), ws_r, 0.25)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20, f"peak {peak / 2**20:.1f} MiB"
    assert _segment_clear(path[:-1], path[1:], centres, radii).all()


@settings(max_examples=40, deadline=None)
@given(st.integers(2, 12), st.integers(5, 40), st.sampled_from([2, 3]), st.sampled_from([None, 1, 4, 9]),
       st.integers(0, 10_000))
def test_close_pairs_never_misses_a_close_pair(n, T, dim, lag, seed):
    """The hash grid's pair lists hold every pair that some two samples (at most ``lag`` samples
    apart in time) bring within ``reach``, by brute force over all sample pairs."""
    rng = np.random.default_rng(seed)
    paths = [rng.uniform(-5, 5, dim) + np.cumsum(rng.normal(scale=0.5, size=(T, dim)), axis=0) for _ in range(n)]
    got = _close_pairs(paths, 1.0, lag)
    apart = np.abs(np.arange(T)[:, None] - np.arange(T)[None])
    for i in range(n):
        assert got[i] == sorted(got[i]) and i not in got[i]
        for j in range(n):
            d = np.linalg.norm(paths[i][:, None] - paths[j][None], axis=-1)
            if lag is not None:
                d = np.where(apart <= lag, d, np.inf)
            if i != j and d.min() < 1.0:
                assert j in got[i], (i, j)


@settings(max_examples=150, deadline=None)
@given(st.integers(2, 10), st.integers(5, 60), st.sampled_from([2, 3]), st.integers(0, 30), st.integers(2, 7),
       st.integers(0, 10_000))
def test_strided_close_pairs_never_miss_a_close_pair(n, T, dim, lag, stride, seed):
    """From every ``stride``-th sample (the reach and the lag widened by the longest step), the pair
    lists still hold every pair that two samples at most ``lag`` apart bring within ``reach``
    (brute force over all sample pairs); paths that stand still part of the time included."""
    rng = np.random.default_rng(seed)
    if seed % 2:  # random walks that stand still part of the time
        steps = rng.normal(scale=0.4, size=(n, T, dim)) * (rng.uniform(size=(n, T, 1)) < 0.7)
        paths = [rng.uniform(-4, 4, dim) + np.cumsum(steps[k], axis=0) for k in range(n)]
    else:  # straight lines at one speed after a wait (every step as long as the longest: tight widening)
        t = np.arange(T)[:, None]
        paths = []
        for _ in range(n):
            u = rng.normal(size=dim)
            paths.append(rng.uniform(-2, 2, dim) + 0.3 * np.maximum(t - rng.integers(0, T), 0) * u / np.linalg.norm(u))
    got = _close_pairs_strided(paths, 1.0, lag, stride=stride)
    # the widened reach and lag themselves, by brute force over the kept samples (the hash grid
    # is generous, so this is the check that fails if the widening falls short)
    kept, wider, kept_lag = _strided_reach(paths, 1.0, lag, stride)
    apart = np.abs(np.arange(T)[:, None] - np.arange(T)[None])
    apart_kept = np.abs(np.arange(len(kept[0]))[:, None] - np.arange(len(kept[0]))[None])
    for i in range(n):
        assert i not in got[i]
        for j in range(n):
            d = np.where(apart <= lag, np.linalg.norm(paths[i][:, None] - paths[j][None], axis=-1), np.inf)
            if i != j and d.min() < 1.0:
                assert j in got[i], (i, j, stride)
                dk = np.where(apart_kept <= kept_lag, np.linalg.norm(kept[i][:, None] - kept[j][None], axis=-1), np.inf)
                assert dk.min() <= wider, (i, j, stride, dk.min(), wider)


def test_sampled_untimed_paths_equal_each_path_sampled_alone():
    """The two-vertex paths sampled all at once give each path's own ``position`` to the last bit
    (a held point, a segment, a polyline, a zero-length segment, times before and after the path)."""
    rng = np.random.default_rng(3)
    paths = [_TimedPath.at_speed(rng.uniform(-5, 5, (k, 2)), float(rng.uniform(0.5, 2.0)), 0.0) for k in (2, 3, 2, 5, 2)]
    paths.append(_TimedPath(np.array([0.0]), np.array([[1.0, 2.0]])))
    paths.append(_TimedPath.at_speed(np.array([[1.0, 1.0], [1.0, 1.0]]), 1.0, 0.0))
    times = np.arange(-0.5, 12.0, 0.05)
    got = _sample_untimed(paths, times)
    for p, row in zip(paths, got, strict=True):
        assert row.tobytes() == p.position(times).tobytes()


@pytest.mark.parametrize("make", [lambda: swarms.crossing_flows(40, seed=1), lambda: swarms.crossing_flows(45, seed=2, n_flows=3)])
def test_group_schedule_strided_pairs_change_nothing(make, monkeypatch):
    """The group schedule hashes its close pairs from every tenth sample; with every pair checked
    instead the order, delays and paths are the same to the last bit (a flow waits: the check decided)."""
    sc = make()
    fast = Guidance(sc, SCHEDULES)
    assert fast.schedule_report.get("groups", 0) >= 2 and max(fast.schedule_report["delays_s"]) > 0
    monkeypatch.setattr(group_schedule_module, "_close_pairs_strided",
                        lambda paths, reach, lag, stride=10: [[j for j in range(len(paths)) if j != i]
                                                              for i in range(len(paths))])
    full = Guidance(sc, SCHEDULES)
    assert fast.schedule_report == full.schedule_report and fast.order == full.order and fast.mode == full.mode
    for a, b in zip(fast.paths, full.paths, strict=True):
        assert a.points.tobytes() == b.points.tobytes() and a.times.tobytes() == b.times.tobytes()


@pytest.mark.parametrize("make", [lambda: swarms.crossing_flows(40, seed=3), lambda: swarms.crossing_flows(60, seed=0, n_flows=3),
                                  lambda: swarms.crossing_flows(24, seed=5, jitter=0.0)])
def test_group_schedule_compiled_chunk_check_is_the_loop_over_members(make, monkeypatch):
    """The group schedule checks a chunk of delays for every member in one compiled loop; the loop
    over the members with one ``_clear`` call each (the reference) gives the same order, delays and
    paths to the last bit (a flow waits, so the check decided)."""
    sc = make()
    fast = Guidance(sc, SCHEDULES)
    assert fast.schedule_report.get("groups", 0) >= 2 and max(fast.schedule_report["delays_s"]) > 0
    monkeypatch.setattr(group_schedule_module, "_COMPILED", False)
    ref = Guidance(sc, SCHEDULES)
    assert fast.schedule_report == ref.schedule_report and fast.order == ref.order and fast.mode == ref.mode
    for a, b in zip(fast.paths, ref.paths, strict=True):
        assert a.points.tobytes() == b.points.tobytes() and a.times.tobytes() == b.times.tobytes()


def test_group_schedule_chunk_check_by_hand():
    """Two agents crossing at right angles, one placed at delay 0 (through the crossing at t = 2 s):
    the other, checked for delays 0, 0.5, ..., 7.5 s, is clear only once its own crossing time is
    far enough from the first's (both loops give the same answer)."""
    dt, T = 0.05, 400
    t = np.arange(T) * dt
    a = np.stack([np.clip(t, 0, 8) * 1.0 - 2.0, np.zeros(T)], axis=1)  # along x, at (0, 0) at t = 2 s
    b = np.stack([np.zeros(T), np.clip(t, 0, 8) * 1.0 - 2.0], axis=1)  # along y, the same without delay
    base = [a, b]
    shifts = np.arange(16) * 10
    idx = np.clip(np.arange(T)[None, :] - shifts[:, None], 0, None)
    need = np.full((2, 2), 1.0)
    speeds = np.ones(2)
    placed = np.array([True, False])
    trajs = np.stack([a, np.zeros_like(b)])
    coarse = trajs[:, ::10].copy()
    starts = np.arange(0, coarse.shape[1], 4)
    box_lo, box_hi = np.minimum.reduceat(coarse, starts, axis=1), np.maximum.reduceat(coarse, starts, axis=1)
    close = [[1], [0]]
    got = group_schedule_module.chunk_clear(0, 16, np.array([1]), np.array([0, 1, 2]), np.array([1, 0]), placed,
                                            np.stack(base), idx, trajs, coarse, box_lo, box_hi, need, speeds, dt, 10, 4, 4)
    ref = group_schedule_module._chunk_clear_loop(0, 16, np.array([1]), close, placed, base, idx, trajs, coarse,
                                                  box_lo, box_hi, need, speeds, dt, {})
    # b delayed by s: |(t - 2, t - s - 2)| is least at t = 2 + s / 2, s / sqrt(2) (both at unit speed,
    # at right angles; before b starts they are at least sqrt(2) m apart): clear of 1 m from s = 1.5 s on
    want = shifts * dt / np.sqrt(2) >= 1.0
    assert got.tolist() == ref.tolist() == want.tolist()


@pytest.mark.parametrize("make", [lambda: scenarios.random(14, 3, seed=0), lambda: scenarios.random(6, 3, seed=4),
                                  scenarios.paper])
def test_schedule_pair_pruning_changes_nothing(make, monkeypatch):
    """The schedule checks only pairs whose paths can meet (hash grids in space and time); with
    every pair checked the order, delays and paths are the same to the last bit."""
    sc = make()
    # the schedule itself (not its shortcut to the formation mode, tested below)
    monkeypatch.setattr(Guidance, "_unavoidable_shortfall", lambda self, tries=8: (0.0, False))
    fast = Guidance(sc, SCHEDULES)
    every_pair = lambda paths, reach, lag=None: [[j for j in range(len(paths)) if j != i] for i in range(len(paths))]  # noqa: E731
    for module in (guidance_module, path_checks_module):  # the schedule's and the group schedule's pair lists
        monkeypatch.setattr(module, "_close_pairs", every_pair)
    full = Guidance(sc, SCHEDULES)
    assert max(fast.schedule_report["delays_s"]) > 0  # some agent waits: the pruned check decided it
    assert fast.schedule_report == full.schedule_report and fast.order == full.order and fast.mode == full.mode
    np.testing.assert_array_equal(fast.delays, full.delays)
    for a, b in zip(fast.paths, full.paths, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.times, b.times)


@pytest.mark.parametrize("make", [lambda: scenarios.random(30, 3, seed=0), lambda: scenarios.random(10, 1, seed=2),
                                  lambda: scenarios.random(5, 3, seed=2),
                                  lambda: swarms.obstacle_field(10, seed=1)])
def test_formation_shortcut_is_what_the_schedule_would_choose(make, monkeypatch):
    """When some neighbour pair breaks its link for every delay difference, no schedule keeps
    every link, and the guidance takes the formation mode without running the schedule: the
    same mode, paths and times to the last bit as running it (shortcut switched off)."""
    sc = make()
    fast = Guidance(sc, SCHEDULES)
    assert fast.schedule_report.get("schedule") == "skipped" and fast.schedule_report["connectivity_shortfall_m_s"] > 0
    monkeypatch.setattr(Guidance, "_unavoidable_shortfall", lambda self, tries=8: (0.0, False))
    full = Guidance(sc, SCHEDULES)
    assert "schedule" not in full.schedule_report
    assert full.mode == fast.mode == "formation"
    # the bound is a lower bound of what the schedule found
    assert full.schedule_report["connectivity_shortfall_m_s"] >= fast.schedule_report["connectivity_shortfall_m_s"]
    assert fast.turn == full.turn
    for a, b in zip(fast.paths, full.paths, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.times, b.times)


def test_a_pair_that_parts_round_an_obstacle_breaks_for_every_delay():
    """Hand case: two neighbours 2 m apart (d = 2.5 m, kept to d - eps - separation / 2 = 2.315 m
    by the schedule); a disc of radius 0.6 m centred 0.2 m above the lower one's line blocks it
    (inflated 0.6 + 0.4 + 0.01 + 0.125 = 1.135 m) but not the upper one's (1.8 m away); the lower
    one goes round below, past y = -0.8 - 1.26 m, over 3 m from the upper one's line y = 1: the
    link breaks whatever the delays."""
    from dnmpc_gym.scenario import AgentSpec, Obstacle, Scenario, Workspace

    agents = [AgentSpec(name=f"agent_{k}", start=[-8.0, y], goal=[8.0, y], radius=0.4, sensing_range=2.5,
                        input_bound=5.0, disturbance_bound=0.05, dynamics={"name": "single_integrator", "dim": 2},
                        Q=np.eye(2), R=0.05, P=2 * np.eye(2)) for k, y in enumerate([1.0, -1.0])]
    sc = Scenario(agents=agents, obstacles=[Obstacle([0.0, -0.8], 0.6)], workspace=Workspace([0.0, 0.0], 20.0),
                  margin=0.01, sampling_time=0.1, duration=40.0, goal_tolerance=0.1)
    g = Guidance(sc)
    assert g._blocked.tolist() == [False, True]
    lower = g.waypoints[1]
    assert lower[:, 1].min() < -0.8 - 0.6 - 0.4  # round the far (lower) side
    assert g._unavoidable_shortfall()[0] > 0
    # a lower bound: 0 where a schedule keeps every link (the paper's gap)
    assert Guidance(scenarios.paper())._unavoidable_shortfall() == (0.0, False)


def test_crossing_flows_take_turns_in_the_group_schedule():
    """Two flows cross at right angles: each flow starts with one delay (no link stretched), and
    the timed references keep every pair of agents r_i + r_j + eps + 0.05 apart, checked on a
    dense time grid independently of the schedule's own sampling."""
    sc = swarms.crossing_flows(30, seed=2)
    g = Guidance(sc)  # several groups in the open: the schedules first at every size
    flow = np.repeat([0, 1], [15, 15])
    assert g.schedule_report["groups"] == 2 and g.schedule_report["connectivity_shortfall_m_s"] == 0
    for f in (0, 1):
        assert np.unique(g.delays[flow == f]).size == 1  # a flow starts as one
    assert g.delays.max() > 0  # one flow waits for the other
    t = np.arange(0.0, max(p.arrival for p in g.paths) + 1.0, 0.01)
    P = np.stack([p.position(t) for p in g.paths], axis=1)
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    d[:, np.arange(30), np.arange(30)] = np.inf
    assert d.min() >= 2 * 0.4 + sc.margin + 0.05


def test_group_schedule_needs_two_groups():
    assert Guidance(scenarios.paper())._group_schedule() is None


def test_a_formation_that_swaps_sides_turns_on_the_way():
    """formation_swap ends turned half a turn: the straight blend would bring every agent to the
    centre, so the formation turns instead; the references reach the goals and keep every pair
    r_i + r_j + eps + 0.05 apart on a dense time grid."""
    sc = swarms.formation_swap(30, seed=3)
    g = Guidance(sc)
    assert g.mode == "formation"
    t = np.arange(0.0, max(p.arrival for p in g.paths) + 0.5, 0.01)
    P = np.stack([p.position(t) for p in g.paths], axis=1)
    np.testing.assert_allclose(P[0], sc.start_positions(), atol=1e-9)
    np.testing.assert_allclose(P[-1], sc.goal_positions(), atol=1e-9)
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    d[:, np.arange(30), np.arange(30)] = np.inf
    assert d.min() >= 2 * 0.4 + sc.margin + 0.05
    speed = np.linalg.norm(np.diff(P, axis=0), axis=-1) / 0.01
    assert speed.max() <= g.speeds.min() + 1e-6  # the rim is no faster than the formation speed bound


@pytest.mark.parametrize("make, config", [(lambda: swarms.formation_swap(20, seed=1), FIRST_ABOVE_8),
                                          (lambda: swarms.obstacle_field(30, seed=1), FIRST_ABOVE_8),
                                          (lambda: scenarios.random(30, 3, seed=0), FIRST_ABOVE_8),
                                          (lambda: scenarios.random(12, 3, seed=1), FIRST_ABOVE_8),
                                          (lambda: swarms.formation_swap(50, seed=2), None)])
def test_a_large_team_takes_the_formation_mode_first(make, config):
    """Above ``formation_first_above`` agents (40 by default) the formation mode is tried first:
    the paths are the formation mode's that the schedules reach (when they end there: the same
    draws, the same bits), without the agents' own roadmap paths; with the schedules first
    (random(12, 3, seed=1): an individual schedule) the mode may differ, and the formation first
    keeps every pair apart on a dense time grid and ends at the goals."""
    sc = make()
    g = Guidance(sc, config)
    assert g.mode == "formation" and g.schedule_report["schedule"] == "formation first"
    assert g.schedule_report["connectivity_shortfall_m_s"] is None
    blocked = np.flatnonzero(g._blocked)
    assert not any(int(i) in g._waypoints for i in blocked)  # no roadmap path was made
    ref = Guidance(sc, SCHEDULES)
    if ref.mode == "formation":
        assert ref.turn == g.turn and ref.shifted == g.shifted
        for a, b in zip(g.paths, ref.paths, strict=True):
            np.testing.assert_array_equal(a.points, b.points)
            np.testing.assert_array_equal(a.times, b.times)
    cs = sc.constraint_set()
    t = np.arange(0.0, max(p.arrival for p in g.paths) + 0.5, 0.02)
    P = np.stack([p.position(t) for p in g.paths], axis=1)
    np.testing.assert_allclose(P[-1], sc.goal_positions(), atol=1e-9)
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    d[:, np.arange(sc.n_agents), np.arange(sc.n_agents)] = np.inf
    assert (d >= cs.bounds(sc.margin)[Spec.AGENTS] - 1e-9).all()


def test_small_teams_run_the_schedules_first():
    """Up to 40 agents (the default ``formation_first_above``) nothing changes: the paper's gap
    schedule, random teams (one on individual paths) and a 30-agent obstacle field equal the
    schedules-first ones to the bit."""
    for sc in (scenarios.paper(), scenarios.random(8, 3, seed=1), scenarios.random(12, 3, seed=1),
               swarms.obstacle_field(30, seed=1)):
        a, b = Guidance(sc), Guidance(sc, SCHEDULES)
        assert a.schedule_report == b.schedule_report and a.mode == b.mode
        for p, q in zip(a.paths, b.paths, strict=True):
            np.testing.assert_array_equal(p.points, q.points)
            np.testing.assert_array_equal(p.times, q.times)


@pytest.mark.parametrize("lag", [None, 7])
def test_close_pairs_table_equals_the_sorted_pair_codes(lag, monkeypatch):
    """Up to ``_PAIR_MATRIX`` agents the close pairs are marked in an (N, N) table; the sorted pair
    codes (the path for more agents) give the same lists."""
    rng = np.random.default_rng(3)
    paths = [np.cumsum(rng.normal(scale=0.3, size=(60, 2)), axis=0) + rng.uniform(-6, 6, 2) for _ in range(40)]
    table = _close_pairs(paths, 1.0, lag=lag)
    monkeypatch.setattr(path_checks_module, "_PAIR_MATRIX", 0)
    codes = _close_pairs(paths, 1.0, lag=lag)
    assert table == codes
    assert sum(map(len, table)) > 0 and any(len(t) < 39 for t in table)


@pytest.mark.slow
def test_a_team_moved_to_formation_first_still_gets_home():
    """random(12, 3, seed=1) runs an individual schedule by default; taking the formation first
    (``formation_first_above=8``), the DNMPC brings every agent home in continuous time without a violation (the
    env's check) and every pair of agents keeps r_i + r_j at every sampling time."""
    from dnmpc_gym.controllers import DNMPC
    from dnmpc_gym.reproduce import run_closed_loop, summarise

    sc = scenarios.random(12, 3, seed=1)
    assert Guidance(sc).mode == "individual"  # the default keeps the schedules up to 40 agents
    ctrl = DNMPC(sc, guidance_config=FIRST_ABOVE_8)
    assert ctrl.guidance.mode == "formation" and ctrl.guidance.schedule_report["schedule"] == "formation first"
    run = run_closed_loop(sc, ctrl, full_duration=False)
    res = summarise(sc, run, ctrl)
    assert res["success"] and sum(res["violations"].values()) == 0
    P = np.asarray(run["positions"])  # (T+1, N, 2)
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    iu = np.triu_indices(sc.n_agents, 1)
    assert d[:, iu[0], iu[1]].min() > 0.8  # r_i + r_j


def _dense_neighbour_shortfall(g: Guidance, times: np.ndarray) -> np.ndarray:
    """The neighbour shortfall at every sample of every neighbour pair, no screen (the reference)."""
    sc, cs = g.scenario, g.scenario.constraint_set()
    ii, jj = np.nonzero(cs.neighbour_mask)
    P = np.stack([guidance_module._TimedPath.at_speed(g._waypoints_of(k), float(g.speeds[k]), 0.0).position(times)
                  for k in range(sc.n_agents)], axis=1)  # (T, N, n)
    dist = np.linalg.norm(P[:, ii] - P[:, jj], axis=-1)
    bound = cs.bounds(sc.margin + g.config.separation / 2)[Spec.NEIGHBOURS][ii]
    return np.maximum(dist - bound, 0.0)


@pytest.mark.parametrize("make", [lambda: scenarios.random(8, 3, seed=1), lambda: scenarios.random(6, 5, seed=2),
                                  lambda: swarms.crossing_flows(60, seed=1), lambda: swarms.obstacle_field(40, seed=2)])
def test_screened_neighbour_shortfall_equals_every_sample(make):
    """The speed-margin screen skips only pairs that never fall short: the same (T, E) numbers as
    every sample of every pair, bit for bit, on grids long and short (including pairs that do fall short)."""
    g = Guidance(make(), SCHEDULES)
    for times in (g._group_times(), np.arange(0.0, 3.7, g.config.delay_step / 2)):
        g._shortfall = None
        got = g._neighbour_shortfall(times)
        want = _dense_neighbour_shortfall(g, times)
        assert got.shape == want.shape
        np.testing.assert_array_equal(got, want)
    assert np.isfinite(got).all()


def test_neighbour_shortfall_screen_keeps_a_pair_that_falls_short_between_coarse_samples():
    """Two neighbours, one holding still and one running out and back past the keep-in bound, its
    farthest point (sample 15) between the screen's coarse samples (every tenth, where the pair stays
    inside the bound): the speed margin keeps the pair and its shortfall is exact."""
    sc = scenarios.random(2, 0, seed=0)
    cs = sc.constraint_set()
    assert cs.neighbour_mask[0, 1] or cs.neighbour_mask[1, 0]
    g = Guidance(sc, SCHEDULES)
    dt = g.config.delay_step / 2
    times = np.arange(0.0, 40 * dt, dt)
    bound = float(cs.bounds(sc.margin + g.config.separation / 2)[Spec.NEIGHBOURS].min())
    reach = bound + 0.2  # m, the farthest point of the out-and-back run
    p0 = sc.agents[0].position
    g._waypoints = {0: np.stack([p0, p0]), 1: np.stack([p0, p0 + [0.0, reach], p0])}
    g.speeds = np.array([g.speeds[0], reach / (15 * dt)])  # out in 15 samples, back in 15
    g._shortfall = None
    got = g._neighbour_shortfall(times)
    want = _dense_neighbour_shortfall(g, times)
    np.testing.assert_array_equal(got, want)
    assert got[15].max() == pytest.approx(0.2)  # it falls short at the peak by reach - bound
    assert (got[::10] == 0).all()  # and not at a coarse sample: only the margin keeps it
