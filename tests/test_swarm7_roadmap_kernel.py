"""The roadmap's planar search compiled (``_roadmap_kernel``) gives the numpy code's distances,
predecessors and paths to the last bit.

``roadmap.COMPILED = False`` runs the numpy search (kept in the module: the reference, and the code in
3-D). Compared on the ``shortest_path`` calls of guidance builds, on constructed roadmaps (obstacles
touching segments: radii at a segment's distance exactly and one ulp off; equal-length detours on
both sides of an obstacle), and shown to fail on a broken search.
"""

from __future__ import annotations

import numpy as np
import pytest

import dnmpc_gym.controllers.guidance as guidance_module
import dnmpc_gym.controllers.roadmap as roadmap
from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers.guidance import Guidance
from dnmpc_gym.controllers.roadmap import _roadmap_search, shortest_path


def _reference(fn, *args, **kwargs):
    old = roadmap.COMPILED
    roadmap.COMPILED = False
    try:
        return fn(*args, **kwargs)
    finally:
        roadmap.COMPILED = old


def _same_search(*args, **kwargs) -> None:
    ref = _reference(_roadmap_search, *args, **kwargs)
    new = _roadmap_search(*args, **kwargs)
    for r, x in zip(ref, new, strict=True):
        assert r.dtype == x.dtype and r.tobytes() == x.tobytes(), "the compiled search differs from the numpy code"


def _path_calls(make, monkeypatch) -> list:
    calls = []
    real = guidance_module.shortest_path

    def record(*args, **kwargs):
        rng = args[8] if len(args) > 8 else kwargs.get("rng")
        state = None if rng is None else rng.bit_generator.state
        calls.append((args[:8], state))
        return real(*args, **kwargs)

    monkeypatch.setattr(guidance_module, "shortest_path", record)
    Guidance(make())
    return calls


@pytest.mark.parametrize("make", [lambda: swarms.obstacle_field(200, seed=5), lambda: scenarios.random(8, 3, seed=2),
                                  lambda: scenarios.random(60, 3, seed=1), lambda: scenarios.paper()])
def test_the_guidances_paths_are_the_numpy_searchs(make, monkeypatch):
    calls = _path_calls(make, monkeypatch)
    assert calls, "the guidance made no roadmap path"
    searched = 0
    for args, state in calls:
        def rng(state=state):
            r = np.random.default_rng(0)
            if state is not None:
                r.bit_generator.state = state
            return r
        ref = _reference(shortest_path, *args, rng=rng())
        new = shortest_path(*args, rng=rng())
        assert ref.tobytes() == new.tobytes() and ref.shape == new.shape
        searched += len(ref) > 2
    assert searched, "every path was the straight segment (no search compared)"


def test_constructed_roadmaps_touching_and_tied():
    rng = np.random.default_rng(3)
    for trial in range(60):
        L = int(rng.integers(0, 7))
        centres = rng.uniform(-3, 3, (L, 2))
        radii = rng.uniform(0.2, 1.0, L)
        if trial % 3 == 0 and L:  # symmetric: one obstacle on the straight line, equal ways round
            centres[0] = 0.0
        M = int(rng.integers(2, 60))
        pts = rng.uniform(-5, 5, (M, 2))
        if trial % 3 == 0:
            pts[0], pts[1] = [-4.0, 0.0], [4.0, 0.0]
            pts[2:] = np.round(pts[2:])  # a grid: many equal lengths
            pts[2:, 1] = np.abs(pts[2:, 1]) * rng.choice([-1, 1], M - 2)
        if L and trial % 2:  # an obstacle touching one segment exactly, or an ulp off
            a, b = pts[int(rng.integers(M))], pts[int(rng.integers(M))]
            d = b - a
            t = np.clip(np.dot(centres[0] - a, d) / max(np.dot(d, d), 1e-12), 0, 1)
            gap = np.sqrt(np.sum((a + t * d - centres[0]) ** 2))
            radii[0] = [gap, np.nextafter(gap, 0), np.nextafter(gap, np.inf)][trial % 3]
        for a_star in (True, False):
            _same_search(pts, centres, radii, 0, 1, a_star=a_star)
        length = _reference(_roadmap_search, pts, centres, radii, 0, 1, a_star=True)[0][1]
        _same_search(pts, centres, radii, 0, 1, bound=length)
        _same_search(pts, centres, radii, 0, 1, bound=length * 0.5)
        _same_search(pts, centres, radii, int(rng.integers(M)), int(rng.integers(M)))


def test_shortest_path_rings_and_3d_unchanged():
    """The rings made at once are the per-obstacle rings; 3-D (numpy search both ways) unchanged."""
    rng = np.random.default_rng(9)
    for n in (2, 3):
        for _ in range(10):
            L = int(rng.integers(1, 6))
            centres = rng.uniform(-3, 3, (L, n))
            radii = rng.uniform(0.3, 1.0, L)
            start, goal = np.full(n, -4.0), np.full(n, 4.0)
            ref = _reference(shortest_path, start, goal, centres, radii, np.zeros(n), 10.0, 0.25, 24,
                             np.random.default_rng(1))
            new = shortest_path(start, goal, centres, radii, np.zeros(n), 10.0, 0.25, 24, np.random.default_rng(1))
            assert ref.tobytes() == new.tobytes()


def test_a_broken_search_is_caught(monkeypatch):
    pts = np.array([[-4.0, 0.0], [4.0, 0.0], [0.0, 2.0], [0.0, -2.0], [0.0, 2.5]])
    centres, radii = np.zeros((1, 2)), np.array([1.0])
    _same_search(pts, centres, radii, 0, 1)
    real = roadmap.roadmap_search_2d

    def broken(pts, centres, radii, source, target, a_star, bound, dist, pred):  # the radii an ulp smaller
        real(pts, centres, np.nextafter(radii, 0), source, target, a_star, bound, dist, pred)
        dist[2] = np.nextafter(dist[2], np.inf)

    monkeypatch.setattr(roadmap, "roadmap_search_2d", broken)
    with pytest.raises(AssertionError):
        _same_search(pts, centres, radii, 0, 1)
