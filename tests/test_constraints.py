"""The four safety specs, by hand, through ConstraintSet and the env's PeriodChecker."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import tiny_scenario
from hypothesis import given, settings
from hypothesis import strategies as st

from dnmpc_gym import SAFETY_SPECS, Spec, scenarios
from dnmpc_gym.constraints import SIGN, row
from dnmpc_gym.envs.checks import PeriodChecker

EPS = 1e-6


@pytest.fixture(scope="module")
def geometry():
    """Two agents (r = 0.5, d = 2), an obstacle B((4, 0), 1), workspace B(0, 10)."""
    return tiny_scenario([(0.0, 0.0), (1.5, 0.0)], obstacles=[((4.0, 0.0), 1.0)], workspace=((0.0, 0.0), 10.0))


def _clear(cs, positions):
    out = cs.clearances(np.asarray(positions, dtype=float))
    return {spec.value: (c, o) for spec, (c, o) in out.items()}


@pytest.mark.parametrize("delta,holds", [(+EPS, True), (-EPS, False), (0.0, False)])
def test_agent_agent_limit(geometry, delta, holds):
    cs = geometry.constraint_set()
    sep = 1.0 + delta  # r_0 + r_1 = 1.0; the spec is strict
    c, other = _clear(cs, [(0.0, 0.0), (sep, 0.0)])["agents"]
    np.testing.assert_allclose(c, [delta, delta], atol=1e-12)
    assert bool(np.all(c > 0)) is holds
    assert other.tolist() == [1, 0]


@pytest.mark.parametrize("delta,holds", [(-EPS, True), (+EPS, False), (0.0, False)])
def test_connectivity_limit(geometry, delta, holds):
    cs = geometry.constraint_set()
    sep = 2.0 + delta  # d = 2.0, strict: ||x_i - x_j|| < d
    c, _ = _clear(cs, [(0.0, 0.0), (sep, 0.0)])["neighbours"]
    np.testing.assert_allclose(c, [-delta, -delta], atol=1e-12)
    assert bool(np.all(c > 0)) is holds


@pytest.mark.parametrize("delta,holds", [(+EPS, True), (-EPS, False), (0.0, False)])
def test_obstacle_limit(geometry, delta, holds):
    cs = geometry.constraint_set()
    x = 4.0 - (1.5 + delta)  # r_i + r_O = 1.5 from the centre (4, 0)
    c, other = _clear(cs, [(x - 1.5, 0.0), (x, 0.0)])["obstacles"]
    assert c[1] == pytest.approx(delta, abs=1e-12)
    assert bool(c[1] > 0) is holds
    assert other[1] == 0 and cs.other_name(Spec.OBSTACLES, 0) == "obstacle_0"


@pytest.mark.parametrize("delta,holds", [(-EPS, True), (+EPS, False), (0.0, False)])
def test_boundary_limit(geometry, delta, holds):
    cs = geometry.constraint_set()
    y = 9.5 + delta  # r_D - r_i = 9.5
    c, other = _clear(cs, [(0.0, y - 1.5), (0.0, y)])["boundary"]
    assert c[1] == pytest.approx(-delta, abs=1e-12)
    assert bool(c[1] > 0) is holds
    assert other.tolist() == [-1, -1]


def test_violations_name_the_parties(geometry):
    cs = geometry.constraint_set()
    found = cs.violations(np.array([(2.2, 0.0), (2.9, 0.0)]))  # agents touch, agent_1 in the obstacle
    got = {(v.agent, v.spec.value, v.other) for v in found}
    assert got == {
        ("agent_0", "agents", "agent_1"),
        ("agent_1", "agents", "agent_0"),
        ("agent_1", "obstacles", "obstacle_0"),
    }
    assert found[0].clearance == min(v.clearance for v in found)  # worst first


def test_no_obstacles_and_no_neighbour_give_inf():
    sc = tiny_scenario([(0.0, 0.0), (1.5, 0.0), (3.0, 0.0)], neighbours={"agent_0": ["agent_1"],
                       "agent_1": ["agent_0"], "agent_2": ["agent_1"]})
    cs = sc.constraint_set()
    out = cs.clearances(sc.start_positions())
    assert np.all(np.isinf(out[Spec.OBSTACLES][0])) and np.all(out[Spec.OBSTACLES][1] == -1)
    assert np.all(np.isfinite(out[Spec.NEIGHBOURS][0]))


def test_bounds_with_margin_and_per_step_tightening(geometry):
    cs = geometry.constraint_set()
    b = cs.bounds(0.01)
    np.testing.assert_allclose(b[Spec.AGENTS][0, 1], 1.01)
    np.testing.assert_allclose(b[Spec.NEIGHBOURS], [1.99, 1.99])
    np.testing.assert_allclose(b[Spec.OBSTACLES], [[1.51], [1.51]])
    np.testing.assert_allclose(b[Spec.BOUNDARY], [9.49, 9.49])
    tight = cs.bounds(np.array([0.0, 0.1, 0.2]))  # (K,): one margin per prediction step
    assert tight[Spec.AGENTS].shape == (3, 2, 2) and tight[Spec.NEIGHBOURS].shape == (3, 2)
    assert tight[Spec.OBSTACLES].shape == (3, 2, 1) and tight[Spec.BOUNDARY].shape == (3, 2)
    np.testing.assert_allclose(tight[Spec.NEIGHBOURS][:, 0], [2.0, 1.9, 1.8])
    np.testing.assert_allclose(tight[Spec.AGENTS][:, 0, 1], [1.0, 1.1, 1.2])


@pytest.mark.parametrize("spec", SAFETY_SPECS)
def test_squared_rows_have_the_sign_of_the_clearance(spec):
    rng = np.random.default_rng(0)
    bound = 1.3
    for _ in range(50):
        delta = rng.normal(size=2) * 2.0
        dist = float(np.linalg.norm(delta))
        assert np.sign(row(spec, delta, bound)) == np.sign(SIGN[spec] * (dist - bound))


# -- the env's vectorised checker agrees with ConstraintSet -------------------------
def _compare(sc, positions):
    cs = sc.constraint_set()
    chk = PeriodChecker(cs)
    C, _ = chk.clearances(positions)
    C_min = C.min(axis=0)
    clear = chk.per_spec(C_min)
    other = chk.others(C_min)
    ref = cs.clearances(positions)
    for k, spec in enumerate(SAFETY_SPECS):
        ref_c, ref_o = ref[spec]
        np.testing.assert_allclose(clear[k], ref_c.min(axis=0), rtol=0, atol=1e-12)
        # the other party of the period minimum: where that minimum is attained
        s_min = np.argmin(ref_c, axis=0)
        expect = ref_o[s_min, np.arange(sc.n_agents)]
        finite = np.isfinite(clear[k])
        assert np.array_equal(other[k][finite], expect[finite]) or spec is Spec.BOUNDARY
    # the fast path of one period gives the same minima
    clear_fast, C_min_fast, D_last, _ = chk.period(np.moveaxis(positions, -1, 0))
    np.testing.assert_allclose(clear_fast, clear, rtol=0, atol=1e-12)
    np.testing.assert_allclose(D_last[:, : sc.n_agents], cs.distances(positions[-1])["pairs"], atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), substeps=st.integers(1, 12))
def test_period_checker_matches_constraint_set(seed, substeps):
    sc = scenarios.random(4, 3, seed=seed % 50)
    rng = np.random.default_rng(seed)
    start = sc.start_positions()
    positions = start + np.cumsum(rng.normal(scale=0.8, size=(substeps, *start.shape)), axis=0)
    _compare(sc, positions)


def test_period_checker_matches_in_3d():
    sc = scenarios.random(3, 2, seed=4, dim=3)
    rng = np.random.default_rng(1)
    positions = sc.start_positions() + rng.normal(scale=2.0, size=(6, 3, 3))
    _compare(sc, positions)


def test_period_checker_first_violations():
    # agent_1 dips into the obstacle at sub-steps 2 and 3 of 5, deepest at 3.
    sc = tiny_scenario([(0.0, 0.0), (1.5, 0.0)], obstacles=[((4.0, 0.0), 1.0)])
    xs = np.array([2.0, 2.4, 2.6, 2.7, 2.2])
    positions = np.stack([np.stack([xs - 1.5, np.zeros(5)], axis=1), np.stack([xs, np.zeros(5)], axis=1)], axis=1)
    chk = PeriodChecker(sc.constraint_set())
    clear, _, _, D2 = chk.period(np.moveaxis(positions, -1, 0))
    s_first, party = chk.first_violations(D2, clear)
    k = SAFETY_SPECS.index(Spec.OBSTACLES)
    assert clear[k, 1] == pytest.approx(1.3 - 1.5)  # deepest at x = 2.7: 1.3 m from the centre
    assert s_first[k, 1] == 2 and party[k, 1] == 0
    assert s_first[k, 0] == -1
    viols, counts = chk.violations(clear, s_first, party, t0=1.0, dt=0.01, agent_names=sc.agent_names)
    assert counts == [0, 0, 1, 0]
    (v,) = viols["agent_1"]
    assert v["spec"] == "obstacles" and v["other"] == "obstacle_0"
    assert v["time"] == pytest.approx(1.03) and v["clearance"] == pytest.approx(clear[k, 1])


# -- the constraint set as data: built from arrays, every bound derived from it --------------


def _arrays_set(**over):
    """Two agents r = (0.5, 0.3), d = (2.0, 1.5), agent_0 -> agent_1 neighbours only one way,
    one obstacle B((4, 0), 1), workspace B(0, 10)."""
    from dnmpc_gym.constraints import ConstraintSet

    kw = dict(radii=[0.5, 0.3], sensing_ranges=[2.0, 1.5], neighbour_mask=[[False, True], [False, False]],
              obstacle_centres=[[4.0, 0.0]], obstacle_radii=[1.0], workspace_centre=[0.0, 0.0],
              workspace_radius=10.0, agent_names=["a", "b"])
    kw.update(over)
    return ConstraintSet(**kw)


def test_constraint_set_from_plain_arrays_by_hand():
    from dnmpc_gym.constraints import tighten

    cs = _arrays_set()
    b = cs.bounds(0.1)
    assert b[Spec.AGENTS][0, 1] == pytest.approx(0.5 + 0.3 + 0.1)
    assert b[Spec.NEIGHBOURS].tolist() == pytest.approx([1.9, 1.4])
    assert b[Spec.OBSTACLES][:, 0].tolist() == pytest.approx([1.6, 1.4])
    assert b[Spec.BOUNDARY].tolist() == pytest.approx([9.4, 9.6])
    # one pair, a tube per point: keep-out grows, keep-in shrinks; b is not a's neighbour's neighbour
    out, keep_in = cs.pair_bounds(0, 1, np.array([0.0, 0.05]))
    assert out.tolist() == pytest.approx([0.8, 0.85]) and keep_in.tolist() == pytest.approx([2.0, 1.95])
    out, keep_in = cs.pair_bounds(1, 0, 0.05)
    assert out == pytest.approx(0.85) and keep_in == np.inf
    obst, bnd = cs.disc_bounds(2.0)
    assert obst.tolist() == [3.0] and bnd == 8.0
    assert cs.band_width(0, 1) == pytest.approx(1.2) and cs.band_width(1, 0) == pytest.approx(0.7)
    assert tighten(Spec.AGENTS, 1.0, 0.25) == 1.25 and tighten(Spec.BOUNDARY, 1.0, 0.25) == 0.75
    c, other = cs.clearances(np.array([[0.0, 0.0], [0.9, 0.0]]))[Spec.AGENTS]
    assert c.tolist() == pytest.approx([0.1, 0.1]) and other.tolist() == [1, 0]
    assert cs.violations(np.array([[0.0, 0.0], [0.7, 0.0]]))[0].agent in ("a", "b")


@pytest.mark.parametrize(
    "field,value,message",
    [("sensing_ranges", [2.0], "sensing_ranges must have shape"),
     ("radii", [0.5, np.nan], "radii must be finite"),
     ("obstacle_radii", [1.0, 2.0], "obstacle_centres must have shape"),
     ("neighbour_mask", [[True]], "neighbour_mask must have shape"),
     ("agent_names", ["a"], "agent_names")],
)
def test_constraint_set_refuses_malformed_arrays(field, value, message):
    with pytest.raises(ValueError, match=message):
        _arrays_set(**{field: value})


def test_scenario_constraint_set_is_cached_and_matches_the_scenario():
    sc = scenarios.paper()
    cs = sc.constraint_set()
    assert sc.constraint_set() is cs
    assert cs.agent_names == sc.agent_names
    assert cs.radii.tolist() == [a.radius for a in sc.agents]
    assert cs.neighbour_mask[0].tolist() == [n in sc.neighbour_sets[sc.agent_names[0]] for n in sc.agent_names]
    with pytest.raises(ValueError):
        cs.radii[0] = 1.0  # read-only: the one geometry cannot drift


def test_constraints_module_does_not_import_the_scenario():
    import ast

    import dnmpc_gym.constraints as mod

    tree = ast.parse(open(mod.__file__).read())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not {m for m in imported if m and m.startswith("dnmpc_gym")}, imported
