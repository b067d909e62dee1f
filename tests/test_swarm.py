"""Swarm scale: shared solvers, slot classes, the k-d tree neighbourhood, the colouring scheme,
the sub-quadratic pair check and the swarm scenario generators."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.constraints import SAFETY_SPECS, ConstraintSet, Spec
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.controllers.colouring import constraint_edges, greedy_colouring, is_proper
from dnmpc_gym.controllers.dnmpc import slot_classes
from dnmpc_gym.controllers.exchange import Plan
from dnmpc_gym.controllers.neighbourhood import Neighbourhood, neighbour_lists, packing_bound
from dnmpc_gym.controllers.ocp import AgentOCP
from dnmpc_gym.dynamics import SmoothNumpyOps
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.pair_check import all_pairs_agent_clearances, swept_agent_clearances
from dnmpc_gym.reproduce import run_closed_loop, summarise


def _closed_loop_actions(sc, ctrl, steps, seed=0):
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=seed)
    ctrl.reset()
    out = []
    for _ in range(steps):
        acts = ctrl.act(env.state(), env.t)
        out.append(np.concatenate([acts[a] for a in sc.agent_names]))
        env.step(acts)
    return np.array(out)


# -- build once, solve many ----------------------------------------------------------------
def test_shared_solver_gives_the_plans_of_per_agent_solvers_bit_for_bit():
    """Same expression graph, same options, one memory per agent: the same floating-point
    operations, so equal to the last bit (not only to a tolerance)."""
    sc = scenarios.random(5, 1, seed=11)
    shared = DNMPC(sc)
    alone = DNMPC(sc, share_solvers=False)
    a = _closed_loop_actions(sc, shared, 12)
    b = _closed_loop_actions(sc, alone, 12)
    assert shared.n_structures < alone.n_structures  # really shared vs really separate
    assert alone.n_structures >= sc.n_agents
    np.testing.assert_array_equal(a, b)
    for pa, pb in zip(shared.plans, alone.plans, strict=True):
        np.testing.assert_array_equal(pa.inputs, pb.inputs)


@pytest.mark.parametrize("cost, S, S_n, obstacle_slots, terminal", [
    ("track", 4, 4, None, "off"), ("track", 8, 3, None, "soft"), ("filter", 5, 0, None, "off"),
    ("track", 6, 2, 2, "hard")])
def test_mapped_slot_rows_are_the_unrolled_rows_to_the_last_bit(cost, S, S_n, obstacle_slots, terminal):
    """The slot rows written once (one slot's SX function, mapped over the slots) are the rows
    written out per slot and point: the same row kinds in the same order, the same values bit for
    bit at random inputs and parameters (keep-in rows in some slots or none, obstacle slots, a
    terminal set), and the same number of rows."""
    sc = scenarios.random(6, 3, seed=2)
    kw = dict(neighbour_slots=S_n, terminal_set=terminal, obstacle_slots=obstacle_slots,
              obstacle_tube=0.5 if obstacle_slots else None)
    mapped = AgentOCP(sc, 1, 6, 10, 2, S, cost, **kw)
    unrolled = AgentOCP(sc, 1, 6, 10, 2, S, cost, mapped_slots=False, **kw)
    assert mapped.structure is not unrolled.structure
    assert mapped.kinds == unrolled.kinds and mapped.n_g == unrolled.n_g
    assert sum(k[0] == Spec.AGENTS for k in mapped.kinds) == S * 21  # now and 20 constraint points per slot
    assert sum(k[0] == Spec.NEIGHBOURS for k in mapped.kinds) == S_n * 21
    rng = np.random.default_rng(0)
    for _ in range(10):
        U, p = rng.uniform(-4, 4, (6, 2)), rng.uniform(-3, 3, mapped.n_p)
        assert mapped.constraint_values(U, p).tobytes() == unrolled.constraint_values(U, p).tobytes()


def test_mapped_slot_rows_give_the_plans_of_the_unrolled_rows_bit_for_bit(monkeypatch):
    """A closed loop (every agent in a slot class with keep-in rows in some slots) plans the same
    inputs to the last bit with the mapped slot rows as with the rows written out per slot."""
    import dnmpc_gym.controllers.ocp as ocp_module

    sc = swarms.crossing_flows(12, seed=1)
    a = _closed_loop_actions(sc, DNMPC(sc), 15)
    init = ocp_module.AgentOCP.__init__
    monkeypatch.setattr(ocp_module.AgentOCP, "__init__", lambda self, *args, **kw: init(self, *args, **kw, mapped_slots=False))
    ctrl = DNMPC(sc)
    assert ctrl._shared and all("mapped_slots" in key[-1] for key in ctrl._shared)  # every FHOCP unrolled
    b = _closed_loop_actions(sc, ctrl, 15)
    assert a.tobytes() == b.tobytes()


def test_agents_of_one_structure_share_one_compiled_solver():
    sc = scenarios.random(12, 2, seed=3)
    ctrl = DNMPC(sc)
    by_class = {}
    for (_i, S), ocp in ctrl._ocp_table.items():
        by_class.setdefault(S, set()).add(id(ocp.solver))
        assert ocp.slots == S
    assert all(len(ids) == 1 for ids in by_class.values())
    assert ctrl.n_structures <= len(ctrl.slot_classes)  # per structure and class, not per agent
    assert len({id(o._in["p"]) if "_in" in o.__dict__ else id(o) for o in ctrl.ocps}) == sc.n_agents


def test_packing_bound_by_hand():
    # r = 0.4, d = 2.5 in the plane: ((2.5 + 0.4)^2 - 0.4^2) / 0.4^2 = 51.56 -> 51
    assert packing_bound(np.full(100, 0.4), np.full(100, 2.5), 2).tolist() == [51] * 100
    assert packing_bound(np.full(10, 0.4), np.full(10, 2.5), 2).tolist() == [9] * 10  # capped at N - 1
    # in 3-D: (2.9^3 - 0.4^3) / 0.4^3 = 380.1 -> 380
    assert packing_bound(np.full(500, 0.4), np.full(500, 2.5), 3)[0] == 380
    # the smallest *other* radius counts: agent 0 (r = 0.1) against agents of r = 0.5
    b = packing_bound(np.array([0.1, 0.5, 0.5, 0.5] + [0.5] * 200), np.full(204, 2.0), 2)
    assert b[0] == int(((2.0 + 0.5) ** 2 - 0.1**2) / 0.5**2) and b[1] == min(203, int(((2.0 + 0.1) ** 2 - 0.25) / 0.01))


def test_default_slots_hold_every_agent_in_range():
    sc = scenarios.random(30, 2, seed=7)
    ctrl = DNMPC(sc)
    cs = sc.constraint_set()
    start = Neighbourhood(sc.start_positions(), cs.sensing_ranges, neighbour_lists(cs.neighbour_mask))
    assert max(len(start.seen(i)[0]) for i in range(30)) == 5  # one agent sees 5 others at the start
    # the smallest class holds every start neighbourhood: one compiled structure at construction
    assert ctrl.slots == 29 and ctrl.slot_classes == [5, 8, 12, 16, 24, 29]
    assert ctrl.n_structures == 1 and {o.slots for o in ctrl.ocps} == {5}
    _closed_loop_actions(sc, ctrl, 3)
    assert ctrl.stats()["slot_overflows"] == 0


def test_slot_classes_by_hand():
    # doubling up to 8, then the powers of two and 1.5 times them
    assert slot_classes(51) == [4, 8, 12, 16, 24, 32, 48, 51]
    assert slot_classes(51, 5) == [5, 8, 12, 16, 24, 32, 48, 51]
    assert slot_classes(51, 2) == [4, 8, 12, 16, 24, 32, 48, 51]  # never below 4
    assert slot_classes(51, 8) == [8, 12, 16, 24, 32, 48, 51]
    assert slot_classes(51, 60) == [51]  # capped at slots
    assert slot_classes(9) == [4, 8, 9] and slot_classes(3) == [3] and slot_classes(16, 16) == [16]
    # teams of up to 9 agents (at most 8 slots) keep the classes of before
    assert slot_classes(7) == [4, 7] and slot_classes(7, 5) == [5, 7] and slot_classes(8) == [4, 8]


# -- the neighbourhood -----------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.integers(2, 40), st.integers(0, 10_000), st.floats(0.5, 4.0))
def test_neighbourhood_matches_all_pairs(n, seed, d):
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-5, 5, size=(n, 2))
    ranges = rng.uniform(0.5, 1.5, n) * d
    mask = rng.random((n, n)) < 0.1
    np.fill_diagonal(mask, False)
    nb = Neighbourhood(pos, ranges, neighbour_lists(mask))
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    for i in range(n):
        seen = (dist[i] < ranges[i]) | mask[i]
        seen[i] = False
        cand = np.flatnonzero(seen)
        expect = cand[np.lexsort((dist[i, cand], ~mask[i, cand]))]
        got, gd, gn = nb.seen(i)
        np.testing.assert_array_equal(got, expect)
        np.testing.assert_array_equal(gn, mask[i, expect])
        assert nb.n_unseen(i) == n - 1 - seen.sum()
        by = (dist[:, i] < ranges) | mask[:, i]
        by[i] = False
        np.testing.assert_array_equal(nb.seen_by(i), np.flatnonzero(by))
        assert nb.n_unseen_by(i) == n - 1 - by.sum()


# -- the colouring ---------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(st.integers(2, 60), st.integers(0, 10_000), st.floats(0.3, 3.0))
def test_colouring_never_puts_two_constrained_agents_in_one_colour(n, seed, d):
    """Constrained: one sees the other (in its sensing range, by brute force here) or is its neighbour."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-4, 4, size=(n, 2))
    ranges = rng.uniform(0.5, 1.5, n) * d
    mask = rng.random((n, n)) < 0.05
    np.fill_diagonal(mask, False)
    nb = Neighbourhood(pos, ranges, neighbour_lists(mask))
    colour = greedy_colouring(n, constraint_edges([nb.seen(i)[0] for i in range(n)]))
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    for i in range(n):
        for j in range(n):
            if i != j and (dist[i, j] < ranges[i] or mask[i, j]):
                assert colour[i] != colour[j], (i, j)
    degree = max(int(((dist[i] < ranges[i]) | mask[i] | (dist[:, i] < ranges) | mask[:, i]).sum()) - 1
                 for i in range(n))
    assert colour.max() <= degree  # greedy: at most max degree + 1 colours


def test_is_proper_detects_a_clash():
    edges = np.array([[0, 1], [1, 2]])
    assert is_proper(np.array([0, 1, 0]), edges) and not is_proper(np.array([0, 0, 1]), edges)


def test_colouring_scheme_parallel_equals_sequential_and_meets_the_specs():
    """Parallel solves inside a colour give exactly the sequential result in the same order
    (the agents of one colour see none of each other), and the closed loop violates nothing."""
    sc = scenarios.random(8, 1, seed=2).replace(duration=3.0)
    par = DNMPC(sc, scheme="colouring", workers=2)
    seq = DNMPC(sc, scheme="colouring", workers=1)
    np.testing.assert_array_equal(_closed_loop_actions(sc, par, 15), _closed_loop_actions(sc, seq, 15))
    assert par.last_colouring.max() >= 1  # more than one colour: some agents do constrain each other
    ctrl = DNMPC(sc, scheme="colouring", workers=2)
    res = summarise(sc, run_closed_loop(sc, ctrl, seed=1, full_duration=False, disturbance="ball"), ctrl)
    assert res["violations"] == {s.value: 0 for s in SAFETY_SPECS}
    assert ctrl.stats()["fallbacks"]["level_2"] == 0


def test_unknown_scheme_is_refused():
    with pytest.raises(ValueError, match="scheme must be one of"):
        DNMPC(scenarios.paper(), scheme="random_order")


# -- the pair check ----------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(st.integers(2, 60), st.integers(0, 10_000), st.floats(0.0, 2.0), st.sampled_from([2, 3]))
def test_swept_pair_check_equals_all_pairs(n, seed, spread, dim):
    rng = np.random.default_rng(seed)
    radii = rng.uniform(0.1, 0.6, n)
    starts = rng.uniform(-6, 6, size=(n, dim))
    steps = rng.normal(scale=spread / 10, size=(10, n, dim)).cumsum(axis=0)
    P = starts[None] + steps
    if n > 3:  # a collision and an exact tie now and then
        P[:, 1] = P[:, 0] + (radii[0] + radii[1]) * 0.5
    cs = ConstraintSet(radii, np.full(n, 3.0), np.zeros((n, n), bool), np.zeros((0, dim)), np.zeros(0),
                       np.zeros(dim), 100.0)
    ref = all_pairs_agent_clearances(cs, P, margin=0.01)
    got = swept_agent_clearances(P, radii, margin=0.01)
    np.testing.assert_array_equal(got[0], ref[0])
    np.testing.assert_array_equal(got[1], ref[1])
    np.testing.assert_array_equal(got[2], ref[2])


# -- swarm scenarios -----------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(swarms.SWARMS))
@pytest.mark.parametrize("n", [50, 137])
def test_swarm_scenarios_are_feasible_by_construction(name, n):
    sc = swarms.SWARMS[name](n, seed=4)  # validation passed, or this raised
    assert sc.n_agents == n and sc == swarms.SWARMS[name](n, seed=4)
    assert sc != swarms.SWARMS[name](n, seed=5)
    cs = sc.constraint_set()
    d = cs.sensing_ranges
    for which in (sc.start_positions(), sc.goal_positions()):
        dist = np.linalg.norm(which[:, None] - which[None], axis=-1)
        np.fill_diagonal(dist, np.inf)
        assert dist.min() > 2 * cs.radii.max() + 0.3  # 0.3 m between any two agents
        assert np.all(dist[cs.neighbour_mask] <= 0.75 * d[0])  # connectivity slack
        for k, o in enumerate(sc.obstacles):
            assert np.linalg.norm(which - o.centre, axis=1).min() >= o.radius + cs.radii.max() + 0.6, k
    assert all(len(v) >= 1 for v in sc.neighbour_sets.values())
    if name == "crossing_flows":  # flows are out of each other's sensing range at the start
        flow = np.repeat([0, 1], [n - n // 2, n // 2])
        s, g = sc.start_positions(), sc.goal_positions()
        cross = np.linalg.norm(s[flow == 0][:, None] - s[flow == 1][None], axis=-1)
        assert cross.min() >= d[0] + 0.3
        # a flow waiting at its start or standing at its goal is out of the other's corridor
        for f in (0, 1):
            u = (g[flow == f] - s[flow == f]).mean(axis=0)
            u /= np.linalg.norm(u)
            def lateral(p, u=u):  # distance to the line through the centre along u
                return np.abs(p[:, 0] * u[1] - p[:, 1] * u[0])

            half_width = lateral(s[flow == f]).max()
            for other in (s[flow != f], g[flow != f]):
                assert lateral(other).min() - half_width >= 2 * 0.4 + 0.3 - 1e-9
    if name == "obstacle_field":
        c = np.array([o.centre for o in sc.obstacles])
        r = np.array([o.radius for o in sc.obstacles])
        gap = np.linalg.norm(c[:, None] - c[None], axis=-1) - r[:, None] - r[None]
        np.fill_diagonal(gap, np.inf)
        assert len(sc.obstacles) == n // 4 and gap.min() >= 2 * 0.4 + 1.5 + 0.3 - 1e-9


def test_swarm_scenario_at_500_agents():
    sc = swarms.formation_swap(500, seed=1)
    assert sc.n_agents == 500 and len(set(sc.agent_names)) == 500


def test_swarm_errors_name_the_rule():
    with pytest.raises(ValueError, match=r"more than 0.75 d = 1.88 m"):
        swarms.formation_swap(20, spacing=1.9)
    with pytest.raises(ValueError, match=r"not more than 2 r \+ 0.3 = 1.10 m"):
        swarms.crossing_flows(20, spacing=1.2)


@pytest.mark.parametrize("n", [200, 500])
def test_random_scenarios_keep_their_formation_rule_at_scale(n):
    """At 500 agents the cluster grows from its rim (random anchors inside it found no room)."""
    sc = scenarios.random(n, 3, seed=5)
    s = sc.start_positions()
    dist = np.linalg.norm(s[:, None] - s[None], axis=-1)[np.triu_indices(n, 1)]
    assert dist.min() >= 2 * 0.4 + 0.3
    assert not np.any((dist > 0.75 * 2.5) & (dist < 2.5 + 0.3))
    assert sc.workspace.radius == pytest.approx(18 + 5 * (np.sqrt(n) - np.sqrt(10)) + 0.8 * 3)


def test_random_workspace_grows_linearly_to_ten_agents_then_with_the_root():
    assert scenarios.random(10, 2, seed=1).workspace.radius == pytest.approx(6 + 12 + 1.6)
    assert scenarios.random(4, 0, seed=1).workspace.radius == pytest.approx(6 + 4.8)
    assert scenarios.workspace_radius(11, 0) > scenarios.workspace_radius(10, 0)
    assert scenarios.workspace_radius(100, 3) == pytest.approx(18 + 5 * (10 - np.sqrt(10)) + 2.4)  # 54.6 m


def test_safety_filter_colouring_parallel_equals_sequential_without_violations():
    sc = scenarios.random(12, 1, seed=4)

    def run(workers):
        sf = SafetyFilter(sc, scheme="colouring", workers=workers)
        env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
        env.reset(seed=0)
        sf.reset()
        rng = np.random.default_rng(0)
        out = []
        for _ in range(15):
            acts = sf.filter(env.state(), env.t, {a: rng.uniform(-1, 1, 2) * 5 for a in env.agents})
            out.append(np.concatenate([acts[a] for a in sc.agent_names]))
            env.step(acts)
        return np.array(out), sum(env.episode_violations.values())

    (a, va), (b, vb) = run(1), run(2)
    np.testing.assert_array_equal(a, b)
    assert va == vb == 0


def test_retired_memories_of_a_shared_solver_are_bounded(monkeypatch):
    """Every reset retires each agent's solver memory; over a swarm that must not pile up."""
    from dnmpc_gym.controllers.ocp import AgentOCP

    monkeypatch.setattr(AgentOCP, "MAX_RETIRED_SHARED", 5)
    sc = scenarios.random(6, 1, seed=8)
    ctrl = DNMPC(sc)
    first = _closed_loop_actions(sc, ctrl, 3)
    solver = ctrl.ocps[0].solver
    for _ in range(4):
        _closed_loop_actions(sc, ctrl, 1)
    st = ctrl.ocps[0].structure
    assert st.solver is not solver  # rebuilt
    alive = sum(r[2] is st.solver for o in ctrl._ocp_table.values() for r in o._retired)
    assert alive <= 5 and st.n_retired <= 5
    np.testing.assert_array_equal(_closed_loop_actions(sc, ctrl, 3), first)  # fresh memories, same episode


def test_a_flow_waiting_for_its_turn_is_not_a_deadlock():
    """In crossing_flows one flow waits (its scheduled delay) while the other passes; the
    deadlock detection (no progress for 3 s) must not replan it, and nothing is violated."""
    sc = swarms.crossing_flows(12, seed=0)
    ctrl = DNMPC(sc)
    assert ctrl.guidance.delays.max() >= 4.0  # longer than the deadlock window
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=0)
    ctrl.reset()
    for _ in range(42):
        env.step(ctrl.act(env.state(), env.t))
    assert ctrl.deadlocks == 0 and ctrl.replans == []
    assert sum(env.episode_violations.values()) == 0
    waiting = ctrl.guidance.delays > 4.0
    pos = np.array([x[:2] for x in ctrl.split_state(env.state())])
    assert np.linalg.norm(pos[waiting] - sc.start_positions()[waiting], axis=1).max() < 0.5  # held at the start
    assert np.linalg.norm(pos[~waiting] - sc.start_positions()[~waiting], axis=1).min() > 2.0  # the other flow went


def test_agent_bounds_are_the_rows_of_bounds():
    """The O(L) per-agent static bounds the FHOCP and the certificate use are the rows of the
    (N, N) ``bounds`` to the bit; by hand: r_i = 0.4, r_O = 0.5, margin 0.01 -> 0.91 m, and
    the boundary r_D - r_i - margin."""
    cs = ConstraintSet(radii=[0.4, 0.3], sensing_ranges=[2.0, 2.0], neighbour_mask=[[False, True], [True, False]],
                       obstacle_centres=[[0.0, 0.0], [3.0, 0.0]], obstacle_radii=[0.5, 1.0],
                       workspace_centre=[0.0, 0.0], workspace_radius=10.0)
    obstacles, boundary = cs.agent_bounds(0, 0.01)
    np.testing.assert_allclose(obstacles, [0.91, 1.41])
    assert boundary == pytest.approx(9.59)
    sc = scenarios.random(12, 3, seed=7)
    cs = sc.constraint_set()
    for margin in (0.0, 0.01, 0.0137):
        b = cs.bounds(margin)
        for i in range(sc.n_agents):
            obstacles, boundary = cs.agent_bounds(i, margin)
            np.testing.assert_array_equal(obstacles, b[Spec.OBSTACLES][i])
            assert boundary == float(b[Spec.BOUNDARY][i])


def test_slot_data_cached_on_the_published_plans_equals_a_fresh_computation():
    """The per-plan terms (tube gains, path accelerations, the tube at an age, the prediction at a
    round's times) are kept on the Plan; asked again, at another time, or by another agent,
    the slot data equal those of fresh copies of the plans (empty caches) bit for bit, and the
    all-inputs-at-once rates equal the per-input loop of the model."""
    sc = scenarios.random(8, 3, seed=5353)
    sf = SafetyFilter(sc)
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=0)
    sf.reset()
    rng = np.random.default_rng(1)
    for _ in range(3):
        env.step(sf.filter(env.state(), env.t, {a: rng.uniform(-1, 1, 2) * sc.agent(a).input_bound
                                                for a in env.agents}))
    positions = np.array([x[:2] for x in sf.split_state(env.state())])
    h = sc.sampling_time
    for t in (env.t, env.t + 0.5 * h, env.t):  # a second time, then the first again (cache hits)
        for i in range(sc.n_agents):
            for kw in ({}, {"tube_until": h}, {"tube": False}):
                got = sf._slot_data(i, positions, t, sf.plans, **kw)
                fresh = [Plan(p.times, p.positions, p.inputs, p.nodes) for p in sf.plans]
                want = sf._slot_data(i, positions, t, fresh, **kw)
                for a, b in zip(got[:3], want[:3], strict=True):
                    np.testing.assert_array_equal(a, b)
    assert any(len(p.derived) for p in sf.plans)
    # the cache is keyed by object ids of this process: a pickled plan starts without it
    again = pickle.loads(pickle.dumps(sf.plans[0]))
    assert again.derived == {} and np.array_equal(again.inputs, sf.plans[0].inputs)
    for j, plan in enumerate(sf.plans):
        dyn = sc.agents[j].dynamics
        gain, acc = sf._plan_rates(dyn, plan)
        np.testing.assert_array_equal(gain, [float(dyn.tube_gain(list(u), SmoothNumpyOps)) for u in plan.inputs])
        np.testing.assert_array_equal(acc, [float(dyn.path_acceleration(list(u), SmoothNumpyOps)) for u in plan.inputs])
