"""The formation moved sideways round an obstacle (the guidance's formation mode)."""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.formation_shift import shift_round_obstacles
from dnmpc_gym.controllers.guidance import Guidance


def _pair_passing(y_obstacle: float = 0.3):
    """Two agents 1 m apart across the way, driven along x through a disc at (0, y_obstacle)."""
    x = np.arange(-5.0, 5.0 + 1e-9, 0.1)
    times = (x + 5.0) / 1.0  # 1 m/s
    pts = np.stack([np.stack([x, np.full_like(x, 0.5)], -1), np.stack([x, np.full_like(x, -0.5)], -1)])
    centres = np.array([[0.0, y_obstacle]])
    return times, pts, centres, np.full((2, 1), 1.0), np.full((2, 1), 0.8)


def test_the_shift_keeps_the_formation_and_clears_the_band():
    times, pts, centres, band, keep_out = _pair_passing()
    # without the shift both references cross the disc of radius 1 round (0, 0.3)
    assert (np.linalg.norm(pts - centres[0], axis=-1) < 1.0).any(axis=1).all()
    out = shift_round_obstacles(times, pts, centres, band, keep_out, speed=1.0)
    assert out is not None
    t2, p2 = out
    # a translation: the pair's offset is the same at every sample
    np.testing.assert_allclose(p2[0] - p2[1], pts[0] - pts[1], atol=1e-12)
    # every sample keeps the band; the ends are where they were
    assert np.linalg.norm(p2 - centres[0], axis=-1).min() >= 1.0 - 1e-12
    np.testing.assert_array_equal(p2[:, [0, -1]], pts[:, [0, -1]])
    # time runs forward and no reference is faster than the formation speed (1 m/s)
    dt = np.diff(t2)
    assert np.all(dt > 0)
    assert np.max(np.linalg.norm(np.diff(p2, axis=1), axis=2) / dt) <= 1.0 + 1e-9
    # the segments between the samples keep the agents' obstacle bound (0.8 m) too
    s = np.linspace(0.0, 1.0, 11)[:, None, None, None]
    seg = p2[:, :-1][None] * (1 - s) + p2[:, 1:][None] * s
    assert np.linalg.norm(seg - centres[0], axis=-1).min() >= 0.8


def test_no_shift_when_the_goal_formation_is_in_the_band():
    times, pts, centres, band, keep_out = _pair_passing()
    pts = pts.copy()
    pts[:, -1] = [[0.0, 0.5], [0.0, -0.5]]  # the last sample inside the disc: nothing to shift to
    assert shift_round_obstacles(times, pts, centres, band, keep_out, speed=1.0) is None


def test_nothing_to_shift_returns_the_references_as_they_are():
    times, pts, centres, band, keep_out = _pair_passing(y_obstacle=5.0)
    t2, p2 = shift_round_obstacles(times, pts, centres, band, keep_out, speed=1.0)
    assert t2 is times and p2 is pts


@pytest.mark.parametrize("seed", [5353, 11, 12])
def test_formation_references_keep_every_pair_apart_and_every_link(seed):
    """random(10, 3, seed) with an obstacle next to the goal formation: the agents sent round it one
    by one came 0.05 m apart (5353; 11: 0.07 m) and stretched a link to 3.3 m (d = 2.5 m), and
    the DNMPC fell into the recovery problem and 25 deadlocks; the shifted formation keeps them."""
    sc = scenarios.random(10, 3, seed=seed)
    g = Guidance(sc)
    assert g.mode == "formation" and g.shifted
    cs = sc.constraint_set()
    b = cs.bounds(sc.margin)
    t = np.arange(0.0, max(p.arrival for p in g.paths) + 0.05, 0.05)
    P = np.stack([p.position(t) for p in g.paths], axis=1)  # (T, N, 2)
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    iu = np.triu_indices(sc.n_agents, 1)
    assert np.all(d[:, iu[0], iu[1]] >= b[Spec.AGENTS][iu])  # r_i + r_j + eps
    assert np.all(d[:, cs.neighbour_mask] <= b[Spec.NEIGHBOURS][np.nonzero(cs.neighbour_mask)[0]])  # d - eps
    gap = np.linalg.norm(P[:, :, None] - cs.obstacle_centres[None, None], axis=-1)
    assert np.all(gap >= b[Spec.OBSTACLES][None])  # r_i + r_O + eps
    np.testing.assert_allclose(P[-1], sc.goal_positions(), atol=1e-9)


@pytest.mark.slow
def test_the_dnmpc_brings_the_whole_team_of_seed_5353_home():
    """The whole episode of random(10, 3, seed=5353), which fell into the recovery problem (296
    agent-steps), 25 deadlocks and left 4 agents short before the formation was shifted."""
    from dnmpc_gym.controllers import DNMPC
    from dnmpc_gym.reproduce import run_closed_loop, summarise

    sc = scenarios.random(10, 3, seed=5353)
    ctrl = DNMPC(sc)
    run = run_closed_loop(sc, ctrl, full_duration=False)
    res = summarise(sc, run, ctrl)
    st = ctrl.stats()
    assert res["success"] and sum(res["violations"].values()) == 0
    assert st["recoveries"] == 0 and st["deadlocks"] == 0 and st["uncertified_inputs"] == 0
    P = np.asarray(run["positions"])  # (T+1, N, 2) at the sampling times
    d = np.linalg.norm(P[:, :, None] - P[:, None], axis=-1)
    iu = np.triu_indices(sc.n_agents, 1)
    assert d[:, iu[0], iu[1]].min() > 0.8  # r_i + r_j


def _inside_bands_dense(pts: np.ndarray, centres: np.ndarray, band: np.ndarray, tree=None) -> np.ndarray:
    """Every point against every obstacle (what the k-d tree replaced): ``(N, K)``."""
    d = np.linalg.norm(pts[:, :, None] - centres[None, None], axis=-1)  # (N, K, L)
    return (d < band[:, None]).any(axis=2)


@pytest.mark.parametrize("n, seed", [(2, 0), (2, 1), (3, 2)])
def test_inside_bands_equals_every_point_against_every_obstacle(n, seed):
    """The k-d tree's pairs decide what the dense check decides, points on a band's rim included
    (a point exactly at distance ``band`` is outside: ``<``, not ``<=``)."""
    from dnmpc_gym.controllers.formation_shift import inside_bands

    rng = np.random.default_rng(seed)
    N, K, L = 7, 40, 9
    pts = rng.uniform(-5, 5, (N, K, n))
    centres = rng.uniform(-5, 5, (L, n))
    band = rng.uniform(0.2, 2.0, (N, L))
    # some points exactly on a rim, some just inside
    u = rng.normal(size=(N, n))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts[:, 0] = centres[0] + band[:, :1] * u
    pts[:, 1] = centres[1] + np.nextafter(band[:, 1:2], 0) * u
    got = inside_bands(pts, centres, band)
    np.testing.assert_array_equal(got, _inside_bands_dense(pts, centres, band))
    assert got.any() and not got.all()
    assert inside_bands(pts, centres[:0], band[:, :0]).sum() == 0


@pytest.mark.parametrize("make", [lambda: swarms.obstacle_field(30, seed=2), lambda: swarms.obstacle_field(40, seed=0),
                                  lambda: scenarios.random(10, 3, seed=5353)])
def test_formation_paths_with_the_kd_tree_are_the_dense_checks_paths(make, monkeypatch):
    """The formation mode's references (shifted round obstacles) are the same to the last bit with
    the dense point-in-band checks."""
    import dnmpc_gym.controllers.formation_shift as fs
    import dnmpc_gym.controllers.guidance as guidance_module

    sc = make()
    fast = Guidance(sc)
    assert fast.mode == "formation"
    monkeypatch.setattr(fs, "inside_bands", _inside_bands_dense)
    monkeypatch.setattr(guidance_module, "inside_bands", _inside_bands_dense)
    dense = Guidance(sc)
    assert fast.shifted == dense.shifted
    assert fast.shifted or sc.n_agents == 40  # a formation shifted round an obstacle (and one that needs none)
    for a, b in zip(fast.paths, dense.paths, strict=True):
        np.testing.assert_array_equal(a.points, b.points)
        np.testing.assert_array_equal(a.times, b.times)
