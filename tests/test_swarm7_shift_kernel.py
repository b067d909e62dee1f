"""The formation shift's compiled paths (``_shift_kernel``) give the numpy code's numbers to the last bit.

``formation_shift.COMPILED = False`` runs the numpy code (kept in the module: the reference, and the
code of the 3-D runs): the plane's runs of the shift, the band flags and the shifted references'
steps are compared with it on the calls DNMPC builds make, on constructed cases made to tie and to
touch (points exactly on a band, one ulp either side; symmetric formations whose directions tie),
and each comparison is shown to fail on a broken compiled path.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import record_calls

import dnmpc_gym.controllers.formation_shift as fs
import dnmpc_gym.controllers.guidance as guidance_module
from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers.formation_shift import inside_bands, shift_round_obstacles
from dnmpc_gym.controllers.guidance import Guidance


def _reference(fn, *args, **kwargs):
    old = fs.COMPILED
    fs.COMPILED = False
    try:
        return fn(*args, **kwargs)
    finally:
        fs.COMPILED = old


def _same(ref, new) -> bool:
    if ref is None or new is None:
        return ref is None and new is None
    return len(ref) == len(new) and all(np.array_equal(r, x) and r.dtype == x.dtype for r, x in zip(ref, new, strict=True))


def _check(args, kwargs) -> bool:
    """The compiled and the numpy shift agree (returned: whether it shifted anything)."""
    ref = _reference(shift_round_obstacles, *args, **kwargs)
    new = shift_round_obstacles(*args, **kwargs)
    assert _same(ref, new), "the compiled shift differs from the numpy code"
    return ref is not None and not np.array_equal(ref[1], args[1])


def _calls(make, monkeypatch) -> list:
    """The ``shift_round_obstacles`` calls of the guidance's build of ``make()`` (inputs copied)."""
    return record_calls(guidance_module, "shift_round_obstacles", lambda: Guidance(make()), monkeypatch)


@pytest.mark.parametrize("make", [lambda: swarms.obstacle_field(200, seed=5), lambda: swarms.obstacle_field(200, seed=4),
                                  lambda: swarms.obstacle_field(100, seed=2)])
def test_the_builds_calls_are_the_numpy_codes(make, monkeypatch):
    calls = _calls(make, monkeypatch)
    assert calls, "the build made no shift (the case tests nothing)"
    rng = np.random.default_rng(7)
    shifted = 0
    for args, kwargs in calls:
        shifted += _check(args, kwargs)
        times, pts, centres, band, keep_out, speed = args
        # neighbours of the call: obstacles moved (toward the formation's way), bands scaled, other
        # ramps, smoothing and direction counts
        for _ in range(4):
            scale = rng.uniform(0.8, 1.4)
            shifted += _check([times, pts, centres + rng.normal(0, 0.4, centres.shape), band * scale, keep_out * scale,
                               speed], {"ramp": int(rng.integers(1, 14)), "smooth": float(rng.uniform(0.0, 6.0)),
                                        "directions": int(rng.choice([8, 24, 48, 64]))})
    assert shifted, "nothing was shifted (only the early returns were compared)"


def test_constructed_planar_ties_and_touching_bands():
    """A line of agents straight at a row of obstacles (mirror-symmetric: the two sides tie), obstacles
    exactly on the way, keep-outs equal to the bands, a max shift that some samples need exactly."""
    rng = np.random.default_rng(11)
    x = np.arange(-6.0, 6.0 + 1e-9, 0.1)
    times = x + 6.0
    shifted = 0
    for trial in range(40):
        N = int(rng.integers(1, 9))
        offs = np.zeros((N, 2))
        offs[:, 1] = (np.arange(N) - (N - 1) / 2) * rng.choice([0.5, 1.0])  # symmetric about the way
        if trial % 3 == 2:
            offs += rng.normal(0, 0.3, offs.shape)
        pts = np.zeros((N, len(x), 2))
        pts[..., 0] = x
        pts += offs[:, None]
        L = int(rng.integers(1, 5))
        centres = np.zeros((L, 2))
        centres[:, 0] = rng.choice([-2.0, 0.0, 1.0, 2.5], L)
        centres[:, 1] = 0.0 if trial % 2 == 0 else rng.normal(0, 0.8, L)
        band = np.full((N, L), rng.choice([0.4, 0.5, 0.8])) if trial % 4 else rng.uniform(0.3, 1.2, (N, L))
        keep = band if trial % 5 == 0 else 0.8 * band
        kw = {"ramp": int(rng.integers(1, 12)), "directions": int(rng.choice([4, 8, 48]))}
        if trial % 6 == 1:
            kw["max_shift"] = float(rng.choice([0.5, 1.0, 2.0]))
        shifted += _check([times, pts, centres, band, keep, 1.0], kw)
    assert shifted > 10


def test_inside_bands_compiled_is_the_numpy_codes_on_band_edges():
    """Points whose distance from an obstacle is its band exactly (the norm's own value) and one ulp
    either side: the compiled flags are the numpy code's (strictly inside), whatever the box prunes."""
    rng = np.random.default_rng(5)
    for n in (1, 2, 3, 4):
        for _ in range(30):
            N, K, L = int(rng.integers(1, 12)), int(rng.integers(1, 40)), int(rng.integers(1, 9))
            scale = 10.0 ** rng.uniform(-2, 2)
            pts = rng.normal(size=(N, K, n)) * scale
            centres = rng.normal(size=(L, n)) * scale
            band = rng.uniform(0.0, 1.0, (N, L)) * scale
            d = fs._norm(pts[:, :, None, :] - centres)  # (N, K, L)
            for _ in range(5):  # some bands at a point's distance, an ulp below or above it
                i, k, ol = int(rng.integers(N)), int(rng.integers(K)), int(rng.integers(L))
                band[i, ol] = [d[i, k, ol], np.nextafter(d[i, k, ol], 0), np.nextafter(d[i, k, ol], np.inf)][_ % 3]
            want = _reference(inside_bands, pts, centres, band)
            assert np.array_equal(inside_bands(pts, centres, band), want)
            assert np.array_equal(want, (d < band[:, None, :]).any(axis=2))
    assert not inside_bands(np.zeros((3, 4, 2)), np.zeros((0, 2)), np.zeros((3, 0))).any()


def test_shifted_steps_are_numpys():
    rng = np.random.default_rng(2)
    for n in (1, 2, 3, 7):
        pts = rng.normal(size=(9, 30, n)) * 10.0 ** rng.uniform(-3, 3)
        V = rng.normal(size=(30, n))
        shifted = np.empty_like(pts)
        moved_sq = np.empty(29)
        fs.shifted_and_moved(pts, V, shifted, moved_sq)
        want = pts + V[None]
        assert np.array_equal(shifted, want)
        assert np.array_equal(np.sqrt(moved_sq), np.max(np.linalg.norm(np.diff(want, axis=1), axis=2), axis=0))


def test_the_comparisons_catch_a_broken_compiled_path(monkeypatch):
    """A compiled result changed a little is told apart: a shift 1e-12 m off, one band flag lost."""
    args, kwargs = _calls(lambda: swarms.obstacle_field(100, seed=0), monkeypatch)[0]
    assert _check(args, kwargs)
    real_run = fs.run_shifts

    def nudged(*a):
        ok = real_run(*a)
        a[-1][1] += 1e-12
        return ok

    monkeypatch.setattr(fs, "run_shifts", nudged)
    with pytest.raises(AssertionError):
        _check(args, kwargs)
    monkeypatch.setattr(fs, "run_shifts", real_run)
    real_flags = fs.inside_bands_flags

    def lossy(pts, centres, band, out):
        real_flags(pts, centres, band, out)
        out[np.unravel_index(int(np.argmax(out)), out.shape)] = False

    monkeypatch.setattr(fs, "inside_bands_flags", lossy)
    times, pts, centres, band, keep_out, speed = args
    assert not np.array_equal(inside_bands(pts, centres, band), _reference(inside_bands, pts, centres, band))


def test_guidance_with_the_compiled_paths_is_the_numpy_codes():
    """Whole guidances (paths, times, mode, shift) on shifted and unshifted builds."""
    for make in (lambda: swarms.obstacle_field(120, seed=4), lambda: scenarios.random(8, 3, seed=3),
                 lambda: scenarios.random(60, 3, seed=1)):
        sc = make()
        ref, new = _reference(Guidance, sc), Guidance(sc)
        assert (ref.mode, ref.shifted, ref.turn) == (new.mode, new.shifted, new.turn)
        for p, q in zip(ref.paths, new.paths, strict=True):
            assert p.times.tobytes() == q.times.tobytes() and p.points.tobytes() == q.points.tobytes()


def _ref_largest_need_ratio(offs, need):
    """``guidance._largest_need_ratio`` before the shared trees (a tree per row per pass)."""
    from scipy.spatial import cKDTree

    if offs.shape[1] < 2:
        return 0.0
    best = 0.0
    for row in offs:
        _, nn = cKDTree(row).query(row, k=2)
        i, j = np.arange(len(row)), nn[:, 1]
        best = max(best, float(np.max(need[i, j] / fs._norm(row[i] - row[j]))))
    if best <= 0.0:
        return best
    reach = float(need.max()) / best
    for row in offs:
        ij = cKDTree(row).query_pairs(reach * (1 + 1e-9) + 1e-12, output_type="ndarray")
        if len(ij):
            best = max(best, float(np.max(need[ij[:, 0], ij[:, 1]] / fs._norm(row[ij[:, 0]] - row[ij[:, 1]]))))
    return best


def test_need_ratio_with_shared_trees_is_the_references():
    rng = np.random.default_rng(8)
    for _ in range(20):
        M, N = int(rng.integers(1, 8)), int(rng.integers(2, 40))
        offs = rng.normal(size=(M, N, 2)) * rng.uniform(0.5, 5)
        need = rng.uniform(0.2, 1.0, (N, N))
        need = (need + need.T) / 2
        trees = guidance_module._row_trees(offs)
        want = _ref_largest_need_ratio(offs, need)
        assert _reference(guidance_module._largest_need_ratio, offs, need, trees) == want  # the shared trees
        assert guidance_module._largest_need_ratio(offs, need, trees) == want  # every pair, compiled
        assert guidance_module._largest_need_ratio(offs, need) == want
        offs[0, 1] = offs[0, 0]  # two agents at one point: an infinite ratio both ways
        assert guidance_module._largest_need_ratio(offs, need) == _ref_largest_need_ratio(offs, need) == np.inf
    # trees that are not the rows' (one point moved away): the closest pair is missed, told apart
    grid = np.stack(np.meshgrid(np.arange(6.0), np.arange(5.0)), -1).reshape(1, -1, 2)
    grid[0, 1] = grid[0, 0] + [0.1, 0.0]
    need = np.full((30, 30), 0.5)
    moved = grid.copy()
    moved[0, 1] += 100.0
    ratio = guidance_module._largest_need_ratio
    assert _reference(ratio, grid, need, guidance_module._row_trees(grid)) == pytest.approx(5.0) == ratio(grid, need)
    assert _reference(ratio, grid, need, guidance_module._row_trees(moved)) < 1.0
    # the compiled maximum over every pair: a pair's ratio changed is told apart
    real = guidance_module.largest_need_ratio
    try:
        guidance_module.largest_need_ratio = lambda o, nd: real(o[:, 2:], nd[2:, 2:])  # the closest pair left out
        assert ratio(grid, need) < 1.0
    finally:
        guidance_module.largest_need_ratio = real
