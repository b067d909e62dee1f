"""The FHOCP's row selection at swarm scale: obstacle slots (rows only for the obstacles that can
bind over the horizon) and keep-in rows only in the neighbours' slots."""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.controllers.dnmpc import AUTO_NEIGHBOUR_ROWS, AUTO_OBSTACLE_ROWS
from dnmpc_gym.controllers.neighbourhood import INPUT_ROW_SLACK, ReachableObstacles
from dnmpc_gym.controllers.ocp import (
    FAR,
    AgentOCP,
    constraint_point_times,
)
from dnmpc_gym.controllers.row_selection import (
    obstacle_reach_margin,
    own_tube_bound,
    smooth_gain_bound,
)
from dnmpc_gym.dynamics import SMOOTH, SingleIntegrator, Unicycle
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.scenario import AgentSpec, Obstacle, Scenario, Workspace


# -- the geometry, by hand -------------------------------------------------------------------
def test_reachable_obstacles_select_and_bound_by_hand():
    # four obstacles 1 m apart on a line, reach 0.2 + 1.0 = 1.2 m: a point next to the second
    # one reaches three of them (0, 1, 2 are within 1.2 m of x = 1), never four (the ends are
    # 3 m apart, more than 2 * 1.2)
    c = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    r = ReachableObstacles(c, np.full(4, 0.2), 1.0)
    assert r.bound() == 3
    np.testing.assert_array_equal(r.select([1.0, 0.0]), [0, 1, 2])
    np.testing.assert_array_equal(r.select([1.5, 0.0]), [1, 2])  # 0 and 3 are 1.5 m away
    np.testing.assert_array_equal(r.select([1.5, 1.2]), [])  # sqrt(0.25 + 1.44) = 1.3 m > 1.2
    assert ReachableObstacles(np.zeros((0, 2)), np.zeros(0), 1.0).bound() == 0


def test_reachable_bound_is_never_below_the_count_at_any_point():
    rng = np.random.default_rng(0)
    c = rng.uniform(-10, 10, size=(60, 2))
    bounds = rng.uniform(0.8, 1.4, size=60)
    r = ReachableObstacles(c, bounds, 2.0)
    pts = rng.uniform(-13, 13, size=(20_000, 2))
    pts = np.vstack([pts, c])  # the centres themselves, where counts peak
    d = np.linalg.norm(pts[:, None] - c[None], axis=2)
    most = int(np.max(np.sum(d <= r.reach[None], axis=1)))
    b = r.bound()
    assert most <= b <= most + 3  # an upper bound, and a tight one


def test_obstacle_reach_margin_by_hand():
    # unicycle, u~ = 5, h = 0.1, K = 6 (T = 0.6 s), 10 + 2 points: the longest interval is 0.05 s;
    # v = sqrt(25 + slack), the smooth |v| |omega| at a corner (25 + SMOOTH^2)
    times = constraint_point_times(0.1, 6, 10, 2)
    assert len(times) == 20 and times[-1] == pytest.approx(0.6)
    v = np.sqrt(25.0 + INPUT_ROW_SLACK)
    a = 25.0 + SMOOTH**2
    m = obstacle_reach_margin(Unicycle(), 5.0, times, 0.07)
    assert m == pytest.approx(v * 0.6 + 0.07 + 0.05**2 * a / 4 + v * 0.05)
    # the single integrator: no path acceleration, |u| <= u~
    m = obstacle_reach_margin(SingleIntegrator(2), 2.0, times, 0.0)
    assert m == pytest.approx(np.sqrt(4 + INPUT_ROW_SLACK) * 0.65)
    # the own tube: c0 + c1 * g t^2 / 2 at its largest, g the smooth |v| at the bound
    c = np.vstack([0.05 * times, np.full(20, 0.05)])
    g = smooth_gain_bound(Unicycle(), 5.0)
    assert g == pytest.approx(np.sqrt(25 + SMOOTH**2))
    assert own_tube_bound(c, times, g) == pytest.approx(0.05 * 0.6 + 0.05 * g * 0.18)


def _one_obstacle(distance: float, dynamics: str = "unicycle") -> Scenario:
    """agent_0 at the origin heading +x (agent_1 next to it), one obstacle (radius 0.5)
    ``distance`` m ahead, and nine more far away."""
    dim = 2
    start = [0.0, 0.0, 0.0] if dynamics == "unicycle" else [0.0, 0.0]
    goal = [-3.0, 0.0, 0.0] if dynamics == "unicycle" else [-3.0, 0.0]
    agents = [AgentSpec(name=f"agent_{k}", start=[start[0], start[1] - 1.5 * k, *start[2:]],
                        goal=[goal[0], goal[1] - 1.5 * k, *goal[2:]], radius=0.4, sensing_range=2.5, input_bound=5.0,
                        disturbance_bound=0.05, dynamics=dynamics)
              for k in range(2)]  # agent_1 1.5 m to the right (its slot is parked in the checks below)
    obstacles = [Obstacle([distance, 0.0], 0.5)] + [Obstacle([30.0 + 3 * k, 30.0], 0.5) for k in range(9)]
    return Scenario(agents=agents, obstacles=obstacles, workspace=Workspace([0.0] * dim, 80.0), margin=0.01,
                    neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"]}, sampling_time=0.1, duration=10.0,
                    goal_tolerance=0.1,
                    disturbance="ball", name=f"one-obstacle-{distance}")


@pytest.mark.parametrize("dynamics", ["unicycle", "single_integrator"])
def test_a_dropped_obstacle_row_holds_for_every_plan_and_the_bound_is_not_vacuous(dynamics):
    """The obstacle just beyond the reach is dropped; driving straight at it at the input bound
    (the plan that closes in fastest) keeps its rows positive in the every-row FHOCP, and only
    a little: the reach is not far more than needed. Just inside the reach it is kept."""
    probe = DNMPC(_one_obstacle(100.0, dynamics), obstacle_rows="reachable", guidance=False)
    ocp = probe.ocps[0]
    beta = float(ocp.obstacle_bounds[0])  # 0.4 + 0.5 + eps
    reach = float(ocp.reachable.reach[0])
    assert beta == pytest.approx(0.91)
    for gap, kept in ((reach + 1e-3, False), (reach - 1e-3, True)):
        sc = _one_obstacle(gap, dynamics)
        sel = DNMPC(sc, obstacle_rows="reachable", guidance=False)
        full = DNMPC(sc, obstacle_rows="all", guidance=False)
        x0 = np.asarray(sc.agents[0].start, float)
        assert (0 in sel.ocps[0].reachable.select(x0[:2])) is kept
        o = full.ocps[0]
        S, P = o.slots, o.n_points
        q = np.tile(x0[:2] + FAR, (S, P + 1, 1))
        p = o.params(x0, np.tile(x0, (o.K + 1, 1)), q, np.zeros((S, P + 1)), np.full((S, P + 1), 10 * FAR),
                     full.c[0], 1e3)
        ahead = np.zeros((o.K, o.nu))
        ahead[:, 0] = 5.0  # full speed at the obstacle
        g = o.constraint_values(ahead, p)
        rows = np.array([r for r, k in enumerate(o.kinds) if k[0] == Spec.OBSTACLES and k[2] == 0])
        if not kept:
            assert np.all(g[rows] > 0)  # the dropped rows hold
            # at the last point: |x_T - o| = gap - 5 * 0.6 exceeds the row's bound by less than 0.4 m
            clearance = (gap - 3.0) - beta
            assert 0 < clearance - 0.075 < 0.4


def test_dropped_obstacle_rows_hold_for_random_plans_in_the_input_ball():
    """obstacle_field: for random states and random plans in the input ball (on its sphere
    too), every obstacle row the slot FHOCP leaves out is positive in the every-row FHOCP, and
    the kept ones have the same values in both."""
    sc = swarms.obstacle_field(24, n_obstacles=30, seed=3)
    sel = DNMPC(sc, obstacle_rows="reachable")
    full = DNMPC(sc, obstacle_rows="all")
    assert sel.obstacle_slots is not None and sel.obstacle_slots < len(sc.obstacles)
    rng = np.random.default_rng(1)
    centres = sc.constraint_set().obstacle_centres
    lo, hi = centres.min(axis=0) - 3, centres.max(axis=0) + 3
    checked = 0
    for trial in range(40):
        i = int(rng.integers(sc.n_agents))
        o_sel, o_full = sel._ocp_for(i, 4), full._ocp_for(i, 4)
        x0 = np.array([*rng.uniform(lo, hi), rng.uniform(-np.pi, np.pi)])
        S, P = o_full.slots, o_full.n_points
        q = np.tile(x0[:2] + FAR, (S, P + 1, 1))
        args = (np.tile(x0, (o_full.K + 1, 1)), q, np.zeros((S, P + 1)), np.full((S, P + 1), 10 * FAR))
        p_full = o_full.params(x0, *args, full.c[i], 1e3)
        p_sel = o_sel.params(x0, *args, sel.c[i], 1e3)
        ids = o_sel.obstacle_slot_ids
        u = rng.normal(size=(o_full.K, 2))
        u *= 5.0 * (rng.uniform(0.5, 1.0) if trial % 2 else 1.0) / np.linalg.norm(u, axis=1, keepdims=True)
        g_full, g_sel = o_full.constraint_values(u, p_full), o_sel.constraint_values(u, p_sel)
        obst_full = [(r, k) for r, k in enumerate(o_full.kinds) if k[0] == Spec.OBSTACLES]
        obst_sel = {(k[1], k[2]): r for r, k in enumerate(o_sel.kinds) if k[0] == Spec.OBSTACLES}
        for r, (_, pt, l_i) in obst_full:
            if l_i in ids:
                s = int(np.flatnonzero(ids == l_i)[0])
                assert g_sel[obst_sel[(pt, s)]] == pytest.approx(g_full[r], rel=1e-9, abs=1e-9)
            else:
                assert g_full[r] > 0
                checked += 1
    assert checked > 1000


def test_more_reachable_obstacles_than_slots_raises_naming_the_agent():
    sc = swarms.obstacle_field(24, n_obstacles=30, seed=3)
    ctrl = DNMPC(sc, obstacle_rows="reachable")
    o = ctrl.ocps[0]
    c = o.reachable.centres
    d = np.linalg.norm(c[:, None] - c[None], axis=2) + np.eye(len(c)) * 1e9
    k, m = np.unravel_index(np.argmin(d), d.shape)
    crowded = (c[k] + c[m]) / 2  # between the two nearest obstacles: both in reach
    n_reach = len(o.reachable.select(crowded))
    assert n_reach >= 2
    small = AgentOCP(sc, 0, o.K, slots=o.slots, obstacle_slots=n_reach - 1, obstacle_tube=o.obstacle_tube)
    with pytest.raises(RuntimeError, match=r"agent_0 at .* has \d+ obstacles within reach .* obstacle slots"):
        small.obstacle_params(np.array([*crowded, 0.0]))


def test_slots_keep_their_obstacle_while_it_stays_in_reach():
    c = np.array([[0.0, 0.0], [3.0, 0.0], [6.0, 0.0]])
    sc = Scenario(
        agents=[AgentSpec(name=f"agent_{k}", start=[-3.0, 2.0 + 1.5 * k, 0.0], goal=[9.0, 2.0 + 1.5 * k, 0.0],
                          radius=0.4, sensing_range=2.5, input_bound=5.0, disturbance_bound=0.05) for k in range(2)],
        obstacles=[Obstacle(ci, 0.5) for ci in c], workspace=Workspace([0.0, 0.0], 40.0), margin=0.01,
        neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"]}, sampling_time=0.1, duration=10.0,
                    goal_tolerance=0.1, disturbance="ball")
    o = DNMPC(sc, obstacle_rows="reachable").ocps[0]
    reach = float(o.reachable.reach[0])
    assert 3.0 < reach < 6.0  # so a point sees two neighbouring obstacles, not all three
    seen = []
    for x in np.linspace(-3.0, 9.0, 49):
        o.obstacle_params(np.array([x, 0.5, 0.0]))
        seen.append(o.obstacle_slot_ids.copy())
    for a, b in zip(seen, seen[1:], strict=False):
        for s in range(len(a)):
            if a[s] >= 0 and a[s] in b:
                assert b[s] == a[s]  # an obstacle in reach at both calls keeps its slot
    o.reset_obstacle_slots()
    assert np.all(o.obstacle_slot_ids == -1)


# -- the closed loop -------------------------------------------------------------------------
def _actions(sc, ctrl, steps):
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=0)
    ctrl.reset()
    out = []
    for _ in range(steps):
        acts = ctrl.act(env.state(), env.t)
        out.append(np.concatenate([acts[a] for a in sc.agent_names]))
        env.step(acts)
    return np.array(out), sum(env.episode_violations.values())


def test_row_selection_gives_the_plans_of_every_row():
    """Left-out rows are inactive, so the plans agree to the solver's tolerance (not bit for
    bit: the QPs have fewer rows)."""
    sc = swarms.obstacle_field(16, n_obstacles=12, seed=2)
    sel = DNMPC(sc)  # auto: 12 obstacles > 8, 16 agents > 8
    full = DNMPC(sc, obstacle_rows="all", neighbour_rows="all")
    assert sel.obstacle_slots is not None and sel.neighbour_slots is not None
    assert full.obstacle_slots is None and full.neighbour_slots is None
    assert max(o.n_g for o in sel.ocps) < min(o.n_g for o in full.ocps)
    a, va = _actions(sc, sel, 10)
    b, vb = _actions(sc, full, 10)
    assert va == vb == 0
    np.testing.assert_allclose(a, b, atol=1e-4)


def test_auto_keeps_every_row_on_the_paper_and_random_teams():
    for sc in (scenarios.paper(), scenarios.random(8, 4, seed=7)):
        assert len(sc.obstacles) <= AUTO_OBSTACLE_ROWS and sc.n_agents <= AUTO_NEIGHBOUR_ROWS
        ctrl = DNMPC(sc)
        assert ctrl.obstacle_slots is None and ctrl.neighbour_slots is None
        assert ctrl.stats()["obstacle_slots"] is None


def test_keep_in_rows_only_in_the_neighbour_slots():
    sc = swarms.formation_swap(19, seed=1)
    ctrl = DNMPC(sc, neighbour_rows="neighbours")
    most = max(len(v) for v in sc.neighbours.values())
    assert ctrl.neighbour_slots == most
    for o in ctrl.ocps:
        n_in = sum(k[0] == Spec.NEIGHBOURS for k in o.kinds)
        assert n_in == min(most, o.slots) * (o.n_points + 1)
    # a keep-in bound in a slot without a row is refused, naming agent and slot
    o = ctrl.ocps[0]
    S, P = o.slots, o.n_points
    x0 = np.asarray(sc.agents[0].start, float)
    b_in = np.full((S, P + 1), 10 * FAR)
    b_in[S - 1] = 2.4
    with pytest.raises(ValueError, match=rf"agent_0's FHOCP: slot {S - 1} has a keep-in bound 2.400 m"):
        o.params(x0, np.tile(x0, (o.K + 1, 1)), np.zeros((S, P + 1, 2)), np.zeros((S, P + 1)), b_in,
                 ctrl.c[0], 1.0)


def test_bad_row_options_are_refused():
    with pytest.raises(ValueError, match="obstacle_rows must be one of"):
        DNMPC("paper", obstacle_rows="some")
    with pytest.raises(ValueError, match="neighbour_rows must be one of"):
        DNMPC("paper", neighbour_rows="near")
