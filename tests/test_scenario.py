"""Scenario model: every validation error with its message, presets, JSON round trips."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from conftest import tiny_scenario

from dnmpc_gym import (
    AgentSpec,
    Obstacle,
    Scenario,
    ScenarioError,
    SingleIntegrator,
    Workspace,
    scenarios,
)
from dnmpc_gym.scenarios import make_scenario


def _agent(name="agent_0", start=(0.0, 0.0), goal=None, **kw):
    kw.setdefault("dynamics", SingleIntegrator(2))
    return AgentSpec(name=name, start=start, goal=start if goal is None else goal, **kw)


def _pair(**kw):
    """Two single integrators 1.5 m apart (neighbours), workspace B(0, 20)."""
    return dict(
        agents=[_agent("agent_0", (0.0, 0.0)), _agent("agent_1", (1.5, 0.0))],
        workspace=Workspace([0.0, 0.0], 20.0),
        **kw,
    )


# -- shapes and numbers ----------------------------------------------------
def test_needs_two_agents():
    with pytest.raises(ScenarioError, match=r"needs N >= 2 agents, got 1"):
        Scenario(agents=[_agent()], workspace=Workspace([0, 0], 5))


def test_needs_a_workspace():
    with pytest.raises(ScenarioError, match=r"needs a workspace ball"):
        Scenario(agents=[_agent("a", (0, 0)), _agent("b", (1.5, 0))])


def test_agent_names_unique():
    with pytest.raises(ScenarioError, match=r"agent names must be unique, repeated: \['a'\]"):
        Scenario(agents=[_agent("a", (0, 0)), _agent("a", (1.5, 0))], workspace=Workspace([0, 0], 5))


def test_position_dimensions_must_agree():
    agents = [_agent("a", (0, 0)), AgentSpec("b", (1.5, 0, 0), (1.5, 0, 0), dynamics=SingleIntegrator(3))]
    with pytest.raises(ScenarioError, match=r"all agents must share one position dimension, got \[2, 3\]"):
        Scenario(agents=agents, workspace=Workspace([0, 0], 5))


def test_workspace_dimension():
    with pytest.raises(ScenarioError, match=r"workspace centre has 3 coordinates, agents move in R\^2"):
        Scenario(**{**_pair(), "workspace": Workspace([0, 0, 0], 20)})


def test_obstacle_dimension():
    with pytest.raises(ScenarioError, match=r"obstacle_0 centre has 3 coordinates, agents move in R\^2"):
        Scenario(**_pair(obstacles=[Obstacle([5, 5, 5], 1.0)]))


def test_state_length_checked():
    with pytest.raises(ScenarioError, match=r"agent_0 start must have length 3, got shape \(2,\)"):
        AgentSpec("agent_0", [0.0, 0.0], [1.0, 0.0, 0.0], dynamics="unicycle")
    with pytest.raises(ScenarioError, match=r"agent_0 goal must have length 2"):
        AgentSpec("agent_0", [0.0, 0.0], [1.0, 0.0, 0.0], dynamics=SingleIntegrator(2))


def test_sampling_time_shorter_than_duration():
    with pytest.raises(ScenarioError, match=r"sampling time h = 2.0 s must be shorter than the duration 1.0 s"):
        Scenario(**_pair(sampling_time=2.0, duration=1.0))


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_states_rejected(bad):
    with pytest.raises(ScenarioError, match=r"agent_0 start must be finite"):
        _agent(start=(0.0, bad), goal=(0.0, 0.0))
    with pytest.raises(ScenarioError, match=r"agent_0 goal must be finite"):
        _agent(start=(0.0, 0.0), goal=(bad, 0.0))
    with pytest.raises(ScenarioError, match=r"obstacle centre must be finite"):
        Obstacle([bad, 0.0], 1.0)
    with pytest.raises(ScenarioError, match=r"workspace centre must be finite"):
        Workspace([0.0, bad], 1.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_numbers_rejected(bad):
    with pytest.raises(ScenarioError, match=r"agent_0 radius r_i must be finite and positive"):
        _agent(radius=bad)
    with pytest.raises(ScenarioError, match=r"agent_0 sensing range d_i must be finite and positive"):
        _agent(sensing_range=bad)
    with pytest.raises(ScenarioError, match=r"agent_0 input bound u~_i must be finite and positive"):
        _agent(input_bound=bad)
    with pytest.raises(ScenarioError, match=r"agent_0 disturbance bound w~_i must be finite and non-negative"):
        _agent(disturbance_bound=bad)
    with pytest.raises(ScenarioError, match=r"obstacle radius r_O must be finite and positive"):
        Obstacle([0, 0], bad)
    with pytest.raises(ScenarioError, match=r"workspace radius r_D must be finite and positive"):
        Workspace([0, 0], bad)
    with pytest.raises(ScenarioError, match=r"margin eps must be finite and positive"):
        Scenario(**_pair(margin=bad))
    with pytest.raises(ScenarioError, match=r"agent_0 Q must be finite"):
        _agent(Q=np.diag([1.0, bad]))


@pytest.mark.parametrize("value", [0.0, -0.5])
def test_non_positive_radii_rejected(value):
    with pytest.raises(ScenarioError, match=rf"agent_0 radius r_i must be finite and positive, got {value}"):
        _agent(radius=value)
    with pytest.raises(ScenarioError, match=r"obstacle radius r_O must be finite and positive"):
        Obstacle([0, 0], value)
    with pytest.raises(ScenarioError, match=r"workspace radius r_D must be finite and positive"):
        Workspace([0, 0], value)
    with pytest.raises(ScenarioError, match=r"agent_0 sensing range d_i must be finite and positive"):
        _agent(sensing_range=value)
    with pytest.raises(ScenarioError, match=r"agent_0 input bound u~_i must be finite and positive"):
        _agent(input_bound=value)
    with pytest.raises(ScenarioError, match=r"sampling time h must be finite and positive"):
        Scenario(**_pair(sampling_time=value))
    with pytest.raises(ScenarioError, match=r"goal tolerance must be finite and positive"):
        Scenario(**_pair(goal_tolerance=value))


def test_disturbance_bound_may_be_zero_not_negative():
    assert _agent(disturbance_bound=0.0).disturbance_bound == 0.0
    with pytest.raises(ScenarioError, match=r"disturbance bound w~_i must be finite and non-negative, got -0.1"):
        _agent(disturbance_bound=-0.1)


def test_cost_weights_checked():
    with pytest.raises(ScenarioError, match=r"agent_0 Q must be symmetric"):
        _agent(Q=[[1.0, 0.5], [0.0, 1.0]])
    with pytest.raises(ScenarioError, match=r"agent_0 R must be positive definite, smallest eigenvalue -1"):
        _agent(R=np.diag([1.0, -1.0]))
    with pytest.raises(ScenarioError, match=r"agent_0 P must be 2x2, got shape \(3, 3\)"):
        _agent(P=np.eye(3))


def test_unknown_dynamics():
    with pytest.raises(ValueError, match=r"unknown dynamics 'bicycle'; known models"):
        AgentSpec("agent_0", [0, 0, 0], [0, 0, 0], dynamics="bicycle")


# -- neighbours ------------------------------------------------------------
def test_neighbour_sets_name_unknown_agents():
    with pytest.raises(ScenarioError, match=r"neighbour sets name unknown agents \['ghost'\]"):
        Scenario(**_pair(neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"], "ghost": ["agent_0"]}))


def test_neighbour_must_be_an_agent():
    with pytest.raises(ScenarioError, match=r"agent_0's neighbour 'agent_9' is not an agent"):
        Scenario(**_pair(neighbours={"agent_0": ["agent_9"], "agent_1": ["agent_0"]}))


def test_agent_cannot_be_its_own_neighbour():
    with pytest.raises(ScenarioError, match=r"agent_0 cannot be its own neighbour"):
        Scenario(**_pair(neighbours={"agent_0": ["agent_0"], "agent_1": ["agent_0"]}))


def test_given_neighbour_must_be_in_range_at_start():
    sc = dict(
        agents=[_agent("agent_0", (0, 0)), _agent("agent_1", (1.5, 0)), _agent("agent_2", (3.0, 0))],
        workspace=Workspace([0, 0], 20),
        neighbours={"agent_0": ["agent_2"], "agent_1": ["agent_0"], "agent_2": ["agent_1"]},
    )
    with pytest.raises(
        ScenarioError,
        match=r"agent_0 and its neighbour agent_2 start 3.00 m apart, not less than agent_0's sensing range "
        r"d = 2.00 m \(connectivity fails at t = 0\)",
    ):
        Scenario(**sc)


def test_every_agent_needs_a_neighbour_default_sets():
    agents = [_agent("agent_0", (0, 0)), _agent("agent_1", (1.5, 0)), _agent("agent_2", (8.0, 0))]
    with pytest.raises(ScenarioError, match=r"agent_2 has no neighbour \(Assumption 3"):
        Scenario(agents=agents, workspace=Workspace([0, 0], 20))


def test_every_agent_needs_a_neighbour_given_sets():
    with pytest.raises(ScenarioError, match=r"agent_0, agent_1 have no neighbour \(Assumption 3"):
        Scenario(**_pair(neighbours={}))


def test_default_neighbours_are_the_agents_in_range_at_start():
    sc = tiny_scenario([(0, 0), (1.5, 0), (3.0, 0)])
    assert sc.neighbour_sets == {
        "agent_0": ("agent_1",),
        "agent_1": ("agent_0", "agent_2"),
        "agent_2": ("agent_1",),
    }


# -- geometry at the start and the goals ------------------------------------
def test_start_collision_between_agents():
    with pytest.raises(
        ScenarioError,
        match=r"agent_0 and agent_1 start 0.80 m apart, not more than r_i \+ r_j = 1.00 m "
        r"\(Def. 1, agent-agent collision\)",
    ):
        tiny_scenario([(0, 0), (0.8, 0)])


def test_touching_agents_are_a_collision():
    # The spec is strict: ||x_i - x_j|| > r_i + r_j.
    with pytest.raises(ScenarioError, match=r"start 1.00 m apart, not more than r_i \+ r_j = 1.00 m"):
        tiny_scenario([(0, 0), (1.0, 0)])


def test_goal_collision_between_agents():
    with pytest.raises(ScenarioError, match=r"agent_0 and agent_1 goal 0.50 m apart, not more than r_i \+ r_j = 1.00 m"):
        tiny_scenario([(0, 0), (1.5, 0)], goals=[(5, 0), (5.5, 0)])


def test_start_inside_an_obstacle():
    with pytest.raises(
        ScenarioError,
        match=r"agent_1's start is 1.20 m from obstacle_0, not more than r_i \+ r_O = 1.50 m "
        r"\(Def. 1, obstacle collision\)",
    ):
        tiny_scenario([(0, 0), (1.5, 0)], obstacles=[((2.7, 0), 1.0)])


def test_goal_inside_an_obstacle():
    with pytest.raises(ScenarioError, match=r"agent_0's goal is 0.00 m from obstacle_0"):
        tiny_scenario([(0, 0), (1.5, 0)], goals=[(5, 5), (6.5, 5)], obstacles=[((5, 5), 1.0)])


def test_start_outside_the_workspace():
    with pytest.raises(
        ScenarioError,
        match=r"agent_1's start is 4.60 m from the workspace centre, not less than r_D - r_i = 4.50 m "
        r"\(Def. 1, boundary\)",
    ):
        tiny_scenario([(3.1, 0), (4.6, 0)], workspace=((0, 0), 5.0))


def test_goal_outside_the_workspace():
    with pytest.raises(ScenarioError, match=r"agent_0's goal is 9.00 m from the workspace centre"):
        tiny_scenario([(0, 0), (1.5, 0)], goals=[(9, 0), (7.5, 0)], workspace=((0, 0), 5.0))


def test_infeasible_goals_neighbours_too_far():
    with pytest.raises(
        ScenarioError,
        match=r"goals of agent_0 and its neighbour agent_1 are 3.00 m apart, not less than d = 2.00 m "
        r"\(Def. 4: infeasible desired configuration\)",
    ):
        tiny_scenario([(0, 0), (1.5, 0)], goals=[(5, 0), (8, 0)])


def test_assumption_2_agents_refused():
    # d_i <= r_i + r_j: an agent could touch another before seeing it.
    agents = [
        _agent("agent_0", (0, 0), sensing_range=0.8, radius=0.5),
        _agent("agent_1", (0, 1.5), radius=0.3),
        _agent("agent_2", (0.7, 0), radius=0.1),  # agent_0's neighbour
    ]
    with pytest.raises(
        ScenarioError,
        match=r"agent_0's sensing range d = 0.80 m is not more than r_i \+ r_j = 0.80 m with agent_1 "
        r"\(Assumption 2\): it could touch agent_1 before seeing it",
    ):
        Scenario(agents=agents, workspace=Workspace([0, 0], 20))


def test_assumption_2_obstacles_warns():
    with pytest.warns(UserWarning) as record:
        sc = tiny_scenario([(0, 0), (1.5, 0)], obstacles=[((8, 0), 2.0)])
    assert len(sc.obstacles) == 1
    messages = [str(w.message) for w in record]
    assert any(
        re.search(
            r"agent_0's sensing range d = 2.00 m is not more than r_i \+ r_O = 2.50 m for obstacle_0 "
            r"\(Assumption 2\); accepted because obstacles are known to every agent a priori",
            m,
        )
        for m in messages
    )
    # The warning points at the caller's line, not into the dataclass machinery.
    assert all(w.filename.endswith("conftest.py") for w in record)


def test_the_paper_scenario_is_valid_and_documented():
    sc = scenarios.paper()
    assert sc.n_agents == 3 and len(sc.obstacles) == 2
    assert sc.neighbour_sets == {"agent_0": ("agent_1", "agent_2"), "agent_1": ("agent_0",), "agent_2": ("agent_0",)}
    np.testing.assert_allclose(sc.workspace.centre, [0.0, 3.5])
    assert sc.workspace.radius == 10.0
    np.testing.assert_allclose(sc.start_positions(), [[-6, 3.5], [-6, 2.3], [-6, 4.7]])
    np.testing.assert_allclose(sc.goal_positions(), [[6, 3.5], [6, 2.3], [6, 4.7]])
    for a in sc.agents:
        assert (a.radius, a.sensing_range, a.input_bound, a.disturbance_bound) == (0.5, 2.0, 15.0, 0.1)
        np.testing.assert_allclose(a.R, 0.005 * np.eye(2))
        assert np.allclose(a.Q, a.Q.T) and np.linalg.eigvalsh(a.Q).min() > 0
    assert sc.margin == 0.01 and sc.sampling_time == 0.1 and sc.duration == 10.0


@pytest.mark.parametrize("n_agents,n_obstacles,dim", [(2, 0, 2), (5, 3, 2), (10, 2, 2), (4, 2, 3)])
def test_random_scenarios_are_feasible_and_seeded(n_agents, n_obstacles, dim):
    a = scenarios.random(n_agents, n_obstacles, seed=7, dim=dim)
    b = scenarios.random(n_agents, n_obstacles, seed=7, dim=dim)
    c = scenarios.random(n_agents, n_obstacles, seed=8, dim=dim)
    assert a == b and a != c
    assert a.n_agents == n_agents and len(a.obstacles) == n_obstacles and a.position_dim == dim
    # Validated at construction; check the geometry once more independently.
    cs = a.constraint_set()
    for pos in (a.start_positions(), a.goal_positions()):
        assert not cs.violations(pos)


def test_random_rejects_bad_arguments():
    with pytest.raises(ScenarioError, match=r"random scenarios need n_agents >= 2, got 1"):
        scenarios.random(1)
    with pytest.raises(ScenarioError, match=r"the unicycle moves in 2-D, got dim=3"):
        scenarios.random(3, dim=3, dynamics="unicycle")


def test_make_scenario():
    assert make_scenario("paper") == scenarios.paper()
    assert make_scenario("random", seed=3) == scenarios.random(seed=3)
    with pytest.raises(ValueError, match=r"unknown scenario 'nowhere'"):
        make_scenario("nowhere")


# -- serialisation -----------------------------------------------------------
@pytest.mark.parametrize(
    "make",
    [scenarios.paper, lambda: scenarios.random(5, 3, seed=1), lambda: scenarios.random(3, 1, seed=2, dim=3)],
    ids=["paper", "random-2d", "random-3d"],
)
def test_json_round_trip(tmp_path, make):
    sc = make()
    path = sc.save(tmp_path / "scenario.json")
    data = json.loads(path.read_text())
    assert data["name"] == sc.name and len(data["agents"]) == sc.n_agents
    back = Scenario.load(path)
    assert back == sc and hash(back) == hash(sc)
    assert back.neighbour_sets == sc.neighbour_sets
    for a, b in zip(back.agents, sc.agents, strict=True):
        np.testing.assert_array_equal(a.Q, b.Q)
        assert a.dynamics == b.dynamics
    assert make_scenario(str(path)) == sc


def test_replace_revalidates():
    sc = tiny_scenario([(0, 0), (1.5, 0)])
    assert sc.replace(margin=0.05).margin == 0.05
    with pytest.raises(ScenarioError, match=re.escape("margin eps must be finite and positive")):
        sc.replace(margin=0.0)
