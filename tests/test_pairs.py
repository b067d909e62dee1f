"""The engine's broad phase (envs/_pairs.py): candidate pairs from a uniform grid, and the step computed over
them equal to the all-pairs step bit for bit (clearances, violations, times, parties, observations)."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import tiny_scenario

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.envs import _accel, _pairs
from dnmpc_gym.envs._params import scenario_params
from dnmpc_gym.envs.engine import Engine

GEO_KEYS = ("clearance", "first_substep", "other", "violation_time", "observations", "errors", "position_error",
            "heading_error", "mpc_cost", "cost", "spec_rows", "spec_violated", "finite")
OUT_KEYS = ("rewards", "violated", "arrived", "success", "numerical_error", "terminated", "truncated")


def _two_agents(gap: float, move: float, S: int = 4) -> np.ndarray:
    """Sub-step states ``(1, S + 1, 6)`` of two unicycles on the x axis ``gap`` metres apart, each moving
    ``move`` metres towards the other over the period (evenly over the sub-steps)."""
    traj = np.zeros((1, S + 1, 6))
    lam = np.linspace(0.0, 1.0, S + 1)
    traj[0, :, 0] = lam * move
    traj[0, :, 3] = gap - lam * move
    traj[0, :, 5] = np.pi
    return traj


def _candidates(traj: np.ndarray, reach: float, extra: tuple[float, float] = (0.0, 0.0),
                neighbours: bool = False) -> list[list[int]]:
    cidx = np.array([[0, 3], [1, 4]], dtype=np.int64)
    nb_idx = np.array([[1], [0]], dtype=np.int64)
    nvalid = np.full((2, 1), 1.0 if neighbours else 0.0)
    mask = np.array([[False, neighbours], [neighbours, False]])
    ptr, lst = _pairs.candidates(traj, 0, cidx, reach, np.array(extra), nb_idx, nvalid, mask)
    return [lst[ptr[i]:ptr[i + 1]].tolist() for i in range(2)]


def test_a_far_pair_becomes_a_candidate_exactly_when_it_can_come_within_reach():
    # reach 3 m, each agent moves 0.25 m towards the other: the balls (centre the start, radius 0.25 m)
    # come within 3 m of each other iff the gap is <= 3 + 0.25 + 0.25 = 3.5 m (1e-6 m of padding)
    assert _candidates(_two_agents(3.4999, 0.25), 3.0) == [[1], [0]]
    assert _candidates(_two_agents(3.5, 0.25), 3.0) == [[1], [0]]
    assert _candidates(_two_agents(3.5001, 0.25), 3.0) == [[], []]
    # a non-candidate stays more than the reach apart: 3.5001 - 2 * 0.25 > 3
    # the continuous check's motion bound between sub-steps widens the balls: v dt = 0.05 m each
    assert _candidates(_two_agents(3.55, 0.25), 3.0, extra=(0.05, 0.05)) == [[1], [0]]
    assert _candidates(_two_agents(3.6001, 0.25), 3.0, extra=(0.05, 0.05)) == [[], []]
    # standing still: the balls are points
    assert _candidates(_two_agents(3.0, 0.0), 3.0) == [[1], [0]]
    assert _candidates(_two_agents(3.0001, 0.0), 3.0) == [[], []]
    # a connectivity pair is a candidate at any distance (and only once)
    assert _candidates(_two_agents(50.0, 0.0), 3.0, neighbours=True) == [[1], [0]]
    assert _candidates(_two_agents(1.0, 0.0), 3.0, neighbours=True) == [[1], [0]]


def test_candidate_lists_are_the_pairs_within_reach_sorted_and_symmetric():
    rng = np.random.default_rng(4)
    N, S = 300, 5
    start = rng.uniform(-20, 20, (N, 2))
    traj = np.zeros((1, S + 1, 3 * N))
    steps = rng.normal(scale=0.05, size=(S, N, 2)).cumsum(axis=0)
    for s in range(S + 1):
        p = start + (steps[s - 1] if s else 0.0)
        traj[0, s, 0::3] = p[:, 0]
        traj[0, s, 1::3] = p[:, 1]
    cidx = np.stack([np.arange(N) * 3, np.arange(N) * 3 + 1]).astype(np.int64)
    reach = 2.0
    ptr, lst = _pairs.candidates(traj, 0, cidx, reach, np.zeros(N), np.zeros((N, N - 1), np.int64),
                                 np.zeros((N, N - 1)), np.zeros((N, N), bool))
    pos = traj[0, :, :].reshape(S + 1, N, 3)[:, :, :2]
    rho = np.sqrt(((pos[1:] - pos[0]) ** 2).sum(-1)).max(axis=0)
    d0 = np.linalg.norm(pos[0][:, None] - pos[0][None], axis=-1)
    want = (d0 <= reach + rho[:, None] + rho[None] + 1e-6) & ~np.eye(N, dtype=bool)
    got = np.zeros((N, N), bool)
    for i in range(N):
        row = lst[ptr[i]:ptr[i + 1]]
        assert np.all(np.diff(row) > 0)
        got[i, row] = True
    assert np.array_equal(got, want) and np.array_equal(got, got.T)
    # every pair that comes within the reach at a sub-step is a candidate
    dmin = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1).min(axis=0)
    assert not np.any((dmin <= reach) & ~got & ~np.eye(N, dtype=bool))


def test_agents_with_no_other_near_take_every_agent_and_the_check_equals_all_pairs():
    rng = np.random.default_rng(13)
    sc = swarms.formation_swap(70, seed=13)
    lay = sc.constraint_set().layout()
    N, S = 70, 6
    reach = 3.125
    # agents in clusters of one to three, clusters 0 to 6 m apart: many agents have no other within reach
    centres = rng.uniform(-25, 25, (N, 2))
    for i in range(1, N):
        if rng.uniform() < 0.5:
            centres[i] = centres[i - 1] + rng.normal(scale=0.6, size=2)
    traj = np.zeros((1, S + 1, 3 * N))
    walk = np.concatenate([np.zeros((1, N, 2)), rng.normal(scale=0.08, size=(S, N, 2)).cumsum(axis=0)])
    traj[0, :, 0::3] = centres[None, :, 0] + walk[..., 0]
    traj[0, :, 1::3] = centres[None, :, 1] + walk[..., 1]
    cidx = np.stack([np.arange(N) * 3, np.arange(N) * 3 + 1]).astype(np.int64)
    params = scenario_params(sc, None)  # the team's connectivity pairs (candidates at any distance)
    omin = params["agent_offset_min"]
    outs = []
    for use_pairs in (True, False):
        D_last, P = np.zeros((N, N + 1)), np.zeros((2, N))
        clear, first, who = np.zeros((4, N)), np.zeros((4, N), np.int64), np.zeros((4, N), np.int64)
        if use_pairs:
            ok, ptr, lst = _pairs.check_pairs(traj, 0, cidx, lay.targets, lay.offset, lay.sign, lay.source,
                                              lay.starts, lay.ends, lay.party, params["nb_idx"], params["nvalid"],
                                              params["mask"], reach, omin, np.zeros(N), 0.0, D_last, P, clear,
                                              first, who)
            assert ok
        else:
            _accel.period_check_into(traj[0], cidx, lay.targets, lay.offset, lay.sign, lay.source, lay.starts,
                                     lay.ends, lay.party, D_last, P, np.empty((S + 2, N, N + 1)), clear, first, who)
        outs.append((clear, first, who, P, D_last))
    (c1, f1, w1, P1, D1), (c0, f0, w0, P0, D0) = outs
    assert c1.tobytes() == c0.tobytes() and f1.tobytes() == f0.tobytes() and w1.tobytes() == w0.tobytes()
    assert P1.tobytes() == P0.tobytes()
    deg = np.diff(ptr)
    full = deg == N - 1
    assert 5 <= full.sum() < N  # some agents took every agent, the others only their near ones
    for i in range(N):  # the lists stay symmetric, and the distances at the end agree for every candidate
        row = lst[ptr[i]:ptr[i + 1]]
        assert np.all(np.diff(row) > 0) and set(np.flatnonzero(full)) - {i} <= set(row.tolist())
        assert D1[i, row].tobytes() == D0[i, row].tobytes()


def _engines(sc, num_envs=2, **kw) -> tuple[Engine, Engine]:
    pairs = Engine(sc, num_envs=num_envs, accelerator="numba", **kw)
    full = Engine(sc, num_envs=num_envs, accelerator="numba", **kw)
    pairs.pair_control[0] = 2  # the broad phase at any N
    full.pair_control[0] = 2**62  # all pairs at any N
    return pairs, full


def _assert_same(a: Engine, b: Engine, oa: dict, ob: dict, k: int) -> None:
    for key in GEO_KEYS:
        x, y = getattr(a.geo, key), getattr(b.geo, key)
        assert x.tobytes() == y.tobytes(), f"step {k}: {key} differs"
    for key in OUT_KEYS:
        assert oa[key].tobytes() == ob[key].tobytes(), f"step {k}: {key} differs"
    assert a.X.tobytes() == b.X.tobytes() and np.array_equal(a.episode_violations, b.episode_violations)


SWARM_CASES = {
    "formation_swap-50": lambda: swarms.formation_swap(50, seed=2),
    "crossing_flows-120": lambda: swarms.crossing_flows(120, seed=3),
    "obstacle_field-80": lambda: swarms.obstacle_field(80, seed=4),
    "formation_swap-200": lambda: swarms.formation_swap(200, seed=5),
    # single integrators spreading out: agents with no other within the reach (they take every agent)
    "integrators-random-64": lambda: scenarios.random(64, 3, seed=6, dynamics="single_integrator"),
    "integrators-3d-random-60": lambda: scenarios.random(60, 4, seed=7, dim=3, dynamics="single_integrator"),
    "integrators-1d-line-45": lambda: tiny_scenario([[1.5 * i] for i in range(45)],
                                                    [[1.5 * i + 3.0] for i in range(45)], input_bound=8.0,
                                                    workspace=([33.0], 60.0), disturbance="ball"),
}


@pytest.mark.parametrize("case", sorted(SWARM_CASES))
def test_the_broad_phase_equals_all_pairs_bit_for_bit_over_whole_episodes(case):
    sc = SWARM_CASES[case]()
    # two copies, random inputs up to the bound (collisions happen, and are decided over the candidates),
    # episodes truncated at 40 steps and autoreset: whole episodes and the resets between them
    a, b = _engines(sc, terminate_on=None, max_steps=40, autoreset=True)
    a.reset(seeds=[11, 12])
    b.reset(seeds=[11, 12])
    _assert_same(a, b, a._out, b._out, -1)
    rng = np.random.default_rng(7)
    bound = np.concatenate([np.full(d.input_dim, ag.input_bound) for ag, d in zip(sc.agents, sc.dynamics,
                                                                                 strict=True)])
    violations = 0
    for k in range(85):
        U = np.ascontiguousarray(rng.uniform(-1, 1, a.U.shape) * bound / np.sqrt(2))
        oa, ob = a.step(U), b.step(U)
        _assert_same(a, b, oa, ob, k)
        violations += int(oa["violated"].sum())
    assert violations > 0  # the violation paths were exercised


def test_the_broad_phase_equals_all_pairs_with_episodes_ending_on_violations():
    sc = swarms.formation_swap(100, seed=8)
    a, b = _engines(sc, num_envs=3, autoreset=True)  # terminate on any violation
    a.reset(seeds=[1, 2, 3])
    b.reset(seeds=[1, 2, 3])
    rng = np.random.default_rng(9)
    ended = 0
    for k in range(60):
        U = np.ascontiguousarray(rng.uniform(-5, 5, a.U.shape))
        oa, ob = a.step(U), b.step(U)
        _assert_same(a, b, oa, ob, k)
        ended += int(oa["terminated"].sum())
    assert ended > 0


def test_the_broad_phase_equals_the_numpy_reference():
    sc = swarms.crossing_flows(70, seed=10)
    a = Engine(sc, accelerator="numba", terminate_on=None)
    a.pair_control[0] = 2
    ref = Engine(sc, accelerator="numpy", terminate_on=None)
    a.reset(seeds=[5])
    ref.reset(seeds=[5])
    rng = np.random.default_rng(11)
    for k in range(12):
        U = np.ascontiguousarray(rng.uniform(-5, 5, a.U.shape))
        oa, ob = a.step(U), ref.step(U)
        _assert_same(a, ref, oa, ob, k)


def test_a_non_finite_copy_takes_all_pairs_and_is_reported():
    sc = swarms.formation_swap(80, seed=12)
    a, b = _engines(sc, terminate_on=None)
    a.reset(seeds=[1, 2])
    b.reset(seeds=[1, 2])
    U = np.zeros(a.U.shape)
    U[1, 0] = np.inf  # copy 1's first agent: a non-finite input
    oa, ob = a.step(U), b.step(U)
    assert list(oa["numerical_error"]) == [False, True]
    _assert_same(a, b, oa, ob, 0)


def test_small_teams_keep_the_all_pairs_path_by_default():
    assert Engine(swarms.formation_swap(10, seed=0)).pair_control[0] == _pairs.PAIRS_FROM_N
    assert 10 < _pairs.PAIRS_FROM_N <= 100


def _flows(seed: int):
    return swarms.crossing_flows(60, seed=seed)


def test_the_broad_phase_equals_all_pairs_with_a_scenario_per_copy():
    # each copy draws its own scenario at every reset: the reach and offsets are per copy
    a, b = _engines(_flows(0), num_envs=3, scenario_factory=_flows, autoreset=True, max_steps=25, terminate_on=None)
    a.reset(seeds=[1, 2, 3])
    b.reset(seeds=[1, 2, 3])
    assert not np.array_equal(a.params.start[0], a.params.start[1])
    rng = np.random.default_rng(14)
    for k in range(60):
        U = np.ascontiguousarray(rng.uniform(-3.5, 3.5, a.U.shape))
        oa, ob = a.step(U), b.step(U)
        _assert_same(a, b, oa, ob, k)
