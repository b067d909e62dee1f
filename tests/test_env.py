"""navigation_v0: specs through the env, sub-step checks, actions, rewards, terminations, seeding, rendering."""

from __future__ import annotations

import importlib.util

import matplotlib
import numpy as np
import pytest
from conftest import ACCELERATORS, make_env, tiny_scenario, velocity_to
from gymnasium.utils.env_checker import data_equivalence

from dnmpc_gym import AgentSpec, Scenario, SingleIntegrator, Workspace, scenarios
from dnmpc_gym.envs import _accel, navigation_v0
from dnmpc_gym.envs.rendering import Renderer, backend_is_interactive, record_episode, save_video

EPS = 1e-6
FAR = [(0.0, 8.0), (1.5, 8.0)]  # goals away from the action, so nobody "arrives"


# -- the four specs through the env: just inside and just outside ------------------
def _one_step(accelerator, starts, targets, **kw):
    goals = kw.pop("goals", FAR)
    env = make_env(tiny_scenario(starts, goals, **kw), accelerator=accelerator)
    env.reset(seed=0)
    obs, rew, term, trunc, infos = env.step(velocity_to(env, targets))
    return env, rew, term, infos


@pytest.mark.parametrize("delta", [+EPS, -EPS])
def test_agent_agent_limit_through_env(accelerator, delta):
    env, rew, term, infos = _one_step(accelerator, [(0, 0), (1.5, 0)], {"agent_1": (1.0 + delta, 0.0)})
    np.testing.assert_allclose(env.positions()[1], [1.0 + delta, 0.0], atol=1e-12)
    c = infos["agent_1"]["clearance"][0]
    assert c == pytest.approx(delta, abs=1e-9)
    if delta > 0:
        assert env.last_violations.get("agent_1", []) == [] and not any(term.values())
        assert infos["agent_1"]["cost"] == 0.0
    else:
        for me, other in (("agent_0", "agent_1"), ("agent_1", "agent_0")):
            (v,) = env.last_violations.get(me, [])
            assert (v["spec"], v["other"]) == ("agents", other)
            # continuous time: the gap closes at 5.00001 m/s and reaches r_1 + r_2 at t = 0.1 * 0.5 / (0.5 + 1e-6)
            t_contact = 0.1 * 0.5 / (0.5 - delta)
            assert v["time"] == pytest.approx(t_contact, abs=1e-8)
            assert v["clearance"] == pytest.approx(delta, abs=1e-9)
            assert infos[me]["cost"] == 1.0
        assert all(term.values()) and env.agents == []
        assert env.episode_violations["agents"] == 2


@pytest.mark.parametrize("delta", [-EPS, +EPS])
def test_connectivity_limit_through_env(accelerator, delta):
    env, rew, term, infos = _one_step(accelerator, [(0, 0), (1.5, 0)], {"agent_1": (2.0 + delta, 0.0)})
    c = infos["agent_0"]["clearance"][1]
    assert c == pytest.approx(-delta, abs=1e-9)
    if delta < 0:
        assert not any(term.values()) and env.last_violations.get("agent_0", []) == []
    else:
        assert [v["spec"] for v in env.last_violations.get("agent_0", [])] == ["neighbours"]
        assert env.last_violations.get("agent_0", [])[0]["other"] == "agent_1"
        assert all(term.values())


@pytest.mark.parametrize("delta", [+EPS, -EPS])
def test_obstacle_limit_through_env(accelerator, delta):
    # both agents move right together; agent_1 ends r_i + r_O + delta from the obstacle's centre
    x1 = 4.0 - 1.5 - delta
    env, rew, term, infos = _one_step(
        accelerator, [(0, 0), (1.5, 0)], {"agent_0": (x1 - 1.5, 0.0), "agent_1": (x1, 0.0)},
        obstacles=[((4.0, 0.0), 1.0)], goals=[(0.0, 6.0), (1.5, 6.0)],
    )
    assert infos["agent_1"]["clearance"][2] == pytest.approx(delta, abs=1e-9)
    assert infos["agent_0"]["clearance"][1] == pytest.approx(0.5, abs=1e-9)
    if delta > 0:
        assert not any(term.values())
    else:
        (v,) = env.last_violations.get("agent_1", [])
        assert (v["spec"], v["other"]) == ("obstacles", "obstacle_0") and all(term.values())
        assert env.last_violations.get("agent_0", []) == []


@pytest.mark.parametrize("delta", [-EPS, +EPS])
def test_boundary_limit_through_env(accelerator, delta):
    y1 = 4.5 + delta  # r_D - r_i = 4.5 in B(0, 5)
    env, rew, term, infos = _one_step(
        accelerator, [(0, 1.0), (0, 2.5)], {"agent_0": (0.0, y1 - 1.5), "agent_1": (0.0, y1)},
        workspace=((0.0, 0.0), 5.0), goals=[(-1.0, 0.0), (0.5, 0.0)],
    )
    assert infos["agent_1"]["clearance"][3] == pytest.approx(-delta, abs=1e-9)
    if delta < 0:
        assert not any(term.values())
    else:
        (v,) = env.last_violations.get("agent_1", [])
        assert (v["spec"], v["other"]) == ("boundary", None) and all(term.values())


# -- crossing a limit between two control samples -----------------------------------
def _corner_env(accelerator, substeps):
    """agent_0 crosses the top of B((0, 0), 1) at 60 m/s along y = 1.4: the samples at t = 0 and
    t = h are 3.3 m from the centre, the sub-step at t = h/2 is 1.4 m (< r_i + r_O = 1.5)."""
    sc = tiny_scenario(
        [(-3.0, 1.4), (0.0, 5.0)], [(3.0, 1.4), (2.0, 5.0)], obstacles=[((0.0, 0.0), 1.0)], sensing_range=10.0
    )
    env = make_env(sc, substeps=substeps, accelerator=accelerator)
    env.reset(seed=0)
    return env


def test_substeps_catch_a_crossing_between_samples(accelerator):
    env = _corner_env(accelerator, substeps=10)
    _, _, term, _, infos = env.step({"agent_0": np.array([60.0, 0.0]), "agent_1": np.zeros(2)})
    np.testing.assert_allclose(env.positions()[0], [3.0, 1.4], atol=1e-12)
    # both samples are clear ...
    ends = np.array([[-3.0, 1.4], [0.0, 5.0]]), env.positions()
    assert all(not env.constraints.violations(p) for p in ends)
    # ... the check catches the middle, from the first contact: x^2 + 1.4^2 = 1.5^2 at x = -sqrt(0.29)
    (v,) = env.last_violations.get("agent_0", [])
    assert (v["spec"], v["other"]) == ("obstacles", "obstacle_0")
    assert v["time"] == pytest.approx((3.0 - np.sqrt(0.29)) / 60.0, abs=1e-8)
    assert v["clearance"] == pytest.approx(1.4 - 1.5, abs=1e-9)
    assert infos["agent_0"]["clearance"][2] == pytest.approx(-0.1, abs=1e-9)
    assert all(term.values())


def test_substeps_1_still_catches_the_crossing_in_continuous_time(accelerator):
    # one sub-step: both samples 3.3 m from the centre, yet the continuous check finds the pass at 1.4 m
    env = _corner_env(accelerator, substeps=1)
    _, _, term, _, infos = env.step({"agent_0": np.array([60.0, 0.0]), "agent_1": np.zeros(2)})
    (v,) = env.last_violations.get("agent_0", [])
    assert (v["spec"], v["other"]) == ("obstacles", "obstacle_0") and all(term.values())
    assert infos["agent_0"]["clearance"][2] == pytest.approx(1.4 - 1.5, abs=1e-9)
    assert v["time"] == pytest.approx((3.0 - np.sqrt(0.29)) / 60.0, abs=1e-8)


def test_head_on_pass_between_samples_is_caught(accelerator):
    sc = tiny_scenario([(-2.0, 0.0), (2.0, 0.2)], [(2.0, 3.0), (-2.0, 3.0)], sensing_range=10.0)
    env = make_env(sc, accelerator=accelerator)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({"agent_0": np.array([40.0, 0.0]), "agent_1": np.array([-40.0, 0.0])})
    (v,) = env.last_violations.get("agent_0", [])
    # first contact when the 80 m/s closing gap leaves sqrt(1 - 0.2^2) m along x; deepest (0.2 m) at t = 0.05 s
    assert v["spec"] == "agents" and v["other"] == "agent_1"
    assert v["time"] == pytest.approx((4.0 - np.sqrt(0.96)) / 80.0, abs=1e-8)
    assert v["clearance"] == pytest.approx(0.2 - 1.0, abs=1e-9)


def test_crossing_in_3d(accelerator):
    sc = tiny_scenario(
        [(-3.0, 0.0, 1.4), (0.0, 5.0, 0.0)], [(3.0, 0.0, 1.4), (1.0, 5.0, 0.0)],
        obstacles=[((0.0, 0.0, 0.0), 1.0)], sensing_range=10.0,
    )
    env = make_env(sc, accelerator=accelerator)
    env.reset(seed=0)
    _, _, _, _, infos = env.step({"agent_0": np.array([60.0, 0.0, 0.0]), "agent_1": np.zeros(3)})
    (v,) = env.last_violations.get("agent_0", [])
    assert v["spec"] == "obstacles" and v["time"] == pytest.approx((3.0 - np.sqrt(0.29)) / 60.0, abs=1e-8)
    assert v["clearance"] == pytest.approx(1.4 - 1.5, abs=1e-9)


# -- actions ------------------------------------------------------------------------
@pytest.fixture
def paper_env(accelerator):
    env = navigation_v0.parallel_env(scenario="paper", terminate_on=None, accelerator=accelerator)
    env.reset(seed=0)
    return env


def test_action_outside_the_ball_is_projected_and_flagged(paper_env):
    acts = {"agent_0": np.array([20.0, 0.0]), "agent_1": np.array([10.0, 10.0]), "agent_2": np.array([15.0, 15.0])}
    _, _, _, _, infos = paper_env.step(acts)
    assert infos["agent_0"]["action_projected"] is True
    np.testing.assert_allclose(infos["agent_0"]["applied_action"], [15.0, 0.0])
    # inside the ball (norm 14.1 < 15): applied as given
    assert infos["agent_1"]["action_projected"] is False
    np.testing.assert_allclose(infos["agent_1"]["applied_action"], [10.0, 10.0])
    # inside the Box but outside the ball: projected radially
    assert infos["agent_2"]["action_projected"] is True
    np.testing.assert_allclose(infos["agent_2"]["applied_action"], [15 / np.sqrt(2)] * 2)
    assert np.linalg.norm(infos["agent_2"]["applied_action"]) == pytest.approx(15.0)
    np.testing.assert_allclose(paper_env.last_actions["agent_2"], infos["agent_2"]["applied_action"])


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
def test_huge_finite_action_is_projected(paper_env):
    acts = {"agent_0": np.array([1e200, 1e200]), "agent_1": np.zeros(2), "agent_2": np.zeros(2)}
    _, _, _, _, infos = paper_env.step(acts)
    assert infos["agent_0"]["action_projected"]
    np.testing.assert_allclose(infos["agent_0"]["applied_action"], [15 / np.sqrt(2)] * 2)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_action_raises_naming_the_agent(paper_env, bad):
    acts = {"agent_0": np.zeros(2), "agent_1": np.array([1.0, bad]), "agent_2": np.zeros(2)}
    with pytest.raises(ValueError, match=r"action for agent_1 is not finite"):
        paper_env.step(acts)


@pytest.mark.parametrize("bad,shape", [(np.zeros(3), r"\(3,\)"), (np.zeros((1, 2)), r"\(1, 2\)"), (1.0, r"\(\)")])
def test_wrong_shape_raises_naming_the_agent(paper_env, bad, shape):
    acts = {"agent_0": np.zeros(2), "agent_1": np.zeros(2), "agent_2": bad}
    with pytest.raises(ValueError, match=rf"action for agent_2 has shape {shape}, expected \(2,\)"):
        paper_env.step(acts)


def test_non_numeric_action_raises(paper_env):
    acts = {"agent_0": "fast", "agent_1": np.zeros(2), "agent_2": np.zeros(2)}
    with pytest.raises(ValueError, match=r"action for agent_0 is not a numeric array: 'fast'"):
        paper_env.step(acts)


def test_missing_and_extra_agents_raise(paper_env):
    with pytest.raises(ValueError, match=r"no action for alive agents \['agent_2'\]"):
        paper_env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})
    with pytest.raises(ValueError, match=r"actions given for agents that are not alive: \['ghost'\]"):
        paper_env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2), "agent_2": np.zeros(2), "ghost": 0})


def test_lists_and_float32_are_accepted(paper_env):
    acts = {"agent_0": [1.0, 0.0], "agent_1": np.array([1, 0], dtype=np.float32), "agent_2": (1, 0)}
    _, _, _, _, infos = paper_env.step(acts)
    assert all(not i["action_projected"] for i in infos.values())


# -- reward, terminations, truncation ---------------------------------------------
def _si_agent(name, start, goal, Q, R):
    return AgentSpec(name, start, goal, radius=0.5, sensing_range=2.0, input_bound=10.0,
                     dynamics=SingleIntegrator(2), Q=Q, R=R)


def test_reward_is_minus_running_cost_times_h(accelerator):
    agents = [
        _si_agent("agent_0", (0.0, 0.0), (1.0, 2.0), np.diag([2.0, 3.0]), np.diag([0.5, 0.25])),
        _si_agent("agent_1", (1.5, 0.0), (2.5, 2.0), 1.0, 0.1),
    ]
    env = make_env(Scenario(agents=agents, workspace=Workspace([0, 0], 20)), accelerator=accelerator)
    env.reset(seed=0)
    _, rew, _, _, _ = env.step({"agent_0": np.array([3.0, 4.0]), "agent_1": np.array([0.0, 1.0])})
    # e = x - x_des at the start of the period, the applied input u, h = 0.1 s
    F0 = 2 * 1 + 3 * 4 + 0.5 * 9 + 0.25 * 16  # e = (-1, -2), u = (3, 4)
    F1 = (1 + 4) + 0.1 * 1  # e = (-1, -2), Q = I; u = (0, 1), R = 0.1 I
    assert rew["agent_0"] == pytest.approx(-F0 * 0.1, rel=1e-12)
    assert rew["agent_1"] == pytest.approx(-F1 * 0.1, rel=1e-12)
    # the next reward uses the new state: agent_0 moved by u h
    _, rew, _, _, _ = env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2)})
    e = np.array([0.3 - 1.0, 0.4 - 2.0])
    assert rew["agent_0"] == pytest.approx(-(2 * e[0] ** 2 + 3 * e[1] ** 2) * 0.1, rel=1e-9)


def test_reward_wraps_the_heading_error():
    sc = scenarios.paper()
    agents = [a.__class__(**{**a.to_dict(), "start": [*a.start[:2], 3.0], "goal": [*a.goal[:2], -3.0]})
              for a in sc.agents]
    env = navigation_v0.parallel_env(scenario=sc.replace(agents=agents, neighbours=sc.neighbours), disturbance="zero")
    env.reset(seed=0)
    _, rew, _, _, infos = env.step({a: np.zeros(2) for a in env.agents})
    e = np.array([-12.0, 0.0, 6.0 - 2 * np.pi])
    Q = np.asarray(sc.agents[0].Q)
    assert rew["agent_0"] == pytest.approx(-(e @ Q @ e) * 0.1, rel=1e-12)
    assert infos["agent_0"]["heading_error"] == pytest.approx(2 * np.pi - 6.0)


def test_violation_penalty(accelerator):
    env, rew, term, infos = _one_step(accelerator, [(0, 0), (1.5, 0)], {"agent_1": (0.9, 0.0)})
    assert env.last_violations.get("agent_1", [])
    base = make_env(tiny_scenario([(0, 0), (1.5, 0)], FAR), violation_penalty=0.0, accelerator=accelerator)
    base.reset(seed=0)
    _, rew0, _, _, _ = base.step(velocity_to(base, {"agent_1": (0.9, 0.0)}))
    assert rew["agent_1"] == pytest.approx(rew0["agent_1"] - 100.0)


def test_terminate_on_subsets(accelerator):
    sc = tiny_scenario([(0, 0), (1.5, 0)], FAR)
    env = make_env(sc, terminate_on="agents", accelerator=accelerator)
    env.reset(seed=0)
    _, _, term, _, infos = env.step(velocity_to(env, {"agent_1": (2.5, 0.0)}))  # breaks connectivity only
    assert env.last_violations.get("agent_0", [])[0]["spec"] == "neighbours" and not any(term.values())
    _, _, term, _, _ = env.step(velocity_to(env, {"agent_1": (0.5, 0.0)}))  # now they touch
    assert all(term.values())
    with pytest.raises(ValueError, match=r"terminate_on must be 'any', 'none', None or a subset of"):
        make_env(sc, terminate_on=["speed"])


def test_success_ends_the_episode(accelerator):
    sc = tiny_scenario([(0, 0), (1.5, 0)], [(0.5, 0.0), (2.0, 0.0)])
    env = make_env(sc, accelerator=accelerator)
    _, infos = env.reset(seed=0)
    assert not infos["agent_0"]["arrived"] and infos["agent_0"]["position_error"] == pytest.approx(0.5)
    # agent_0 stops 0.09 m short (within the 0.1 m tolerance), agent_1 0.11 m short: not yet
    _, _, term, _, infos = env.step(velocity_to(env, {"agent_0": (0.41, 0.0), "agent_1": (1.89, 0.0)}))
    assert infos["agent_0"]["arrived"] and not infos["agent_1"]["arrived"] and not any(term.values())
    assert infos["agent_0"]["success"] is False
    _, _, term, trunc, infos = env.step(velocity_to(env, {"agent_1": (1.95, 0.0)}))
    assert all(term.values()) and not any(trunc.values())
    assert all(i["success"] and i["arrived"] for i in infos.values())
    assert env.agents == []
    with pytest.raises(RuntimeError, match=r"finished episode; call reset\(\) first"):
        env.step({})


def test_truncation_at_max_steps(accelerator):
    env = make_env(tiny_scenario([(0, 0), (1.5, 0)], FAR), max_steps=3, accelerator=accelerator)
    env.reset(seed=0)
    zero = {a: np.zeros(2) for a in env.possible_agents}
    for k in range(1, 4):
        _, _, term, trunc, infos = env.step(zero)
        assert not any(term.values())
        assert all(trunc.values()) is (k == 3)
        assert infos["agent_0"]["time"] == pytest.approx(0.1 * k)
    assert env.agents == [] and env.steps == 3


def test_default_max_steps_is_duration_over_h():
    assert navigation_v0.parallel_env(scenario="paper").max_steps == 100
    assert navigation_v0.parallel_env(scenario="paper", max_cycles=7).max_steps == 7


# -- seeding ------------------------------------------------------------------------
def _rollout(env, seed, steps=15):
    obs, _ = env.reset(seed=seed)
    out = [obs, env.state()]
    for _ in range(steps):
        if not env.agents:
            break
        acts = {a: env.action_space(a).sample() * 0.3 for a in env.agents}
        out.append(env.step(acts))
        out.append(env.state())
    return out


def test_random_scenarios_are_seeded_by_reset():
    env = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 4}, terminate_on=None)
    env.reset(seed=11)
    first = env.scenario
    env.reset(seed=11)
    assert env.scenario == first
    env.reset(seed=12)
    assert env.scenario != first
    other = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 4}, terminate_on=None)
    assert data_equivalence(_rollout(env, 5), _rollout(other, 5))


def test_ball_disturbance_is_seeded(accelerator):
    sc = scenarios.random(3, 1, seed=2)  # disturbance "ball"
    a = navigation_v0.parallel_env(scenario=sc, terminate_on=None, accelerator=accelerator)
    b = navigation_v0.parallel_env(scenario=sc, terminate_on=None, accelerator=accelerator)
    ra, rb = _rollout(a, 3), _rollout(b, 3)
    assert data_equivalence(ra, rb)
    assert data_equivalence(_rollout(a, 3), ra)  # same env, same seed: same again
    zero = {ag: np.zeros(2) for ag in a.possible_agents}
    a.reset(seed=3)
    a.step(zero)
    b.reset(seed=4)
    b.step(zero)
    assert not np.array_equal(a.state(), b.state())  # the disturbance moved them differently


@pytest.mark.skipif(not _accel.HAVE_NUMBA, reason="numba not installed")
@pytest.mark.parametrize(
    "make",
    [
        lambda: scenarios.paper(),
        lambda: scenarios.random(5, 3, seed=2),
        lambda: scenarios.random(10, 2, seed=0),
        lambda: scenarios.random(4, 2, seed=1, dim=3),
        lambda: scenarios.random(3, 0, seed=5),
        lambda: Scenario(
            agents=[
                AgentSpec("u0", [0, 0, 0], [3, 0, 0], radius=0.3, dynamics="unicycle"),
                AgentSpec("s1", [0, 1], [3, 1], radius=0.3, dynamics=SingleIntegrator(2)),
                AgentSpec("u2", [1, 0.5, 1.0], [4, 0.5, 0], radius=0.3, dynamics="unicycle"),
            ],
            workspace=Workspace([0, 0], 10),
            disturbance="ball",
        ),
    ],
    ids=["paper", "random5", "random10", "random3d", "no-obstacles", "mixed-dynamics"],
)
@pytest.mark.parametrize("terminate_on", ["any", None])
def test_numba_and_numpy_paths_are_identical(make, terminate_on):
    sc = make()
    runs = []
    for acc in ("numba", "numpy"):
        env = navigation_v0.parallel_env(scenario=sc, terminate_on=terminate_on, accelerator=acc)
        out = []
        for seed in (0, 1):
            out += _rollout(env, seed, steps=25)
        runs.append(out)
    assert len(runs[0]) == len(runs[1])
    for x, y in zip(*runs, strict=True):
        assert data_equivalence(x, y)  # exact equality of every array, float and dict


def test_accelerator_argument():
    assert navigation_v0.parallel_env(accelerator="numpy").accelerator == "numpy"
    expect = "numba" if _accel.HAVE_NUMBA else "numpy"
    assert navigation_v0.parallel_env().accelerator == expect
    with pytest.raises(ValueError, match=r"accelerator must be 'auto', 'numba' or 'numpy'"):
        navigation_v0.parallel_env(accelerator="gpu")


# -- observations, state, infos ----------------------------------------------------
def test_observation_layout_by_hand(accelerator):
    sc = tiny_scenario(
        [(0.0, 0.0), (1.9, 0.0), (0.0, 1.2)], [(0.0, 5.0), (1.9, 5.0), (0.0, 6.2)],
        obstacles=[((0.0, -3.0), 1.0)], workspace=((0.0, 0.0), 10.0),
        neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"], "agent_2": ["agent_0"]},
    )
    env = make_env(sc, accelerator=accelerator)
    obs, _ = env.reset(seed=0)
    assert env.observation_space("agent_0").shape == (2 + 2 + 2 * 4 + 2 + 3 + 1,)
    o = obs["agent_0"]
    assert o.dtype == np.float32 and o in env.observation_space("agent_0")
    expect0 = [
        0, 0,            # own position relative to the workspace centre
        0, -5,           # goal error
        0, 1.2, 0, 1,    # nearest other: agent_2 (not in N_0), present
        1.9, 0, 1, 1,    # then agent_1 (in N_0), present
        0.1, 0,          # connectivity slack d - ||x_0 - x_1|| for N_0 = [agent_1], padded
        0, -3, 1.5,      # obstacle: relative centre, clearance 3 - 0.5 - 1
        9.5,             # boundary slack r_D - r_0 - ||x_0 - x_D||
    ]
    np.testing.assert_allclose(o, expect0, atol=1e-6)
    o1 = obs["agent_1"]
    np.testing.assert_allclose(o1[4:12], [-1.9, 0, 1, 1, 0, 0, 0, 0], atol=1e-6)  # agent_2 is 2.25 m away: empty
    np.testing.assert_allclose(o1[12:14], [0.1, 0.0], atol=1e-6)


def test_unicycle_observation_has_heading_features(paper_env):
    obs, *_ = paper_env.step({a: np.array([0.0, 5.0]) for a in paper_env.agents})  # turn 0.5 rad
    o = obs["agent_0"]
    # x - x_D with x_D = (0, 3.5); the paper's disturbance w~ sin(2t) [1, 1, 1] moves it by ~1 mm
    np.testing.assert_allclose(o[:2], [-6.0, 0.0], atol=3e-3)
    np.testing.assert_allclose(o[2:4], [np.cos(0.5), np.sin(0.5)], atol=3e-3)
    assert o[4:7] == pytest.approx(paper_env.scenario.dynamics[0].state_error(
        paper_env.agent_states()[0], paper_env.scenario.agents[0].goal), abs=1e-6)


def test_observations_stay_in_their_space_far_away(accelerator):
    env = make_env(tiny_scenario([(0, 0), (1.5, 0)], FAR, input_bound=1e4), terminate_on=None,
                   accelerator=accelerator)
    env.reset(seed=0)
    for _ in range(3):
        obs, *_ = env.step({"agent_0": np.array([1e4, 0.0]), "agent_1": np.zeros(2)})
    assert all(o in env.observation_space(a) for a, o in obs.items())
    assert obs["agent_0"][0] == env.observation_space("agent_0").high[0]  # clipped


def test_state_is_global_and_wrapped(paper_env):
    s = paper_env.state()
    assert s.shape == paper_env.state_space.shape == (10,) and s[-1] == 0.0
    paper_env.step({a: np.array([0.0, 15.0]) for a in paper_env.agents})
    paper_env.step({a: np.array([0.0, 15.0]) for a in paper_env.agents})
    paper_env.step({a: np.array([0.0, 15.0]) for a in paper_env.agents})  # 4.5 rad
    s = paper_env.state()
    assert -np.pi <= s[2] < np.pi and s[-1] == pytest.approx(0.3)


def test_infos_have_the_documented_keys(paper_env):
    _, _, _, _, infos = paper_env.step({a: np.zeros(2) for a in paper_env.agents})
    keys = {"time", "position_error", "arrived", "clearance", "violated", "violation_time", "cost", "mpc_cost",
            "action_projected", "applied_action", "success", "heading_error", "numerical_error"}
    for info in infos.values():
        assert keys == set(info)
        assert info["clearance"].shape == (4,) and info["violated"].shape == (4,)
    assert infos["agent_0"]["clearance"][0] == pytest.approx(1.2 - 1.0, abs=0.02)
    assert infos["agent_1"]["clearance"][1] == pytest.approx(0.8, abs=0.02)


def test_reset_with_another_scenario_rebuilds_changed_spaces():
    env = navigation_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    space = env.action_space("agent_0")
    env.reset(seed=0, options={"scenario": scenarios.paper(seed=1)})  # same bounds: same, seeded object
    assert env.action_space("agent_0") is space
    faster = scenarios.paper()
    faster = faster.replace(agents=[a.__class__(**{**a.to_dict(), "input_bound": 20.0}) for a in faster.agents],
                            neighbours=faster.neighbours)
    env.reset(seed=0, options={"scenario": faster})
    assert env.action_space("agent_0") is not space and env.action_space("agent_0").high[0] == 20.0


def test_constructor_validation():
    with pytest.raises(ValueError, match=r"render_mode must be None or one of"):
        navigation_v0.parallel_env(render_mode="ansi")
    with pytest.raises(ValueError, match=r"max_steps=5 and max_cycles=6 disagree"):
        navigation_v0.parallel_env(max_steps=5, max_cycles=6)
    with pytest.raises(ValueError, match=r"max_steps must be a positive integer"):
        navigation_v0.parallel_env(max_steps=0)
    with pytest.raises(ValueError, match=r"substeps must be a positive integer"):
        navigation_v0.parallel_env(substeps=0)


def test_three_d_single_integrators(accelerator):
    sc = scenarios.random(4, 2, seed=1, dim=3)
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None, accelerator=accelerator)
    obs, _ = env.reset(seed=0)
    assert obs["agent_0"].shape == (3 + 3 + 3 * 5 + 3 + 2 * 4 + 1,)
    assert env.action_space("agent_0").shape == (3,)
    for _ in range(10):
        obs, rew, *_ = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert env.positions().shape == (4, 3) and len(env.trails) == 11
    assert all(np.isfinite(r) for r in rew.values())


# -- rendering ----------------------------------------------------------------------
def test_rgb_array_frames():
    env = navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    env.reset(seed=0)
    f0 = env.render()
    assert f0.dtype == np.uint8 and f0.ndim == 3 and f0.shape[2] == 3
    assert f0.shape[0] % 16 == 0 and f0.shape[1] % 16 == 0
    env.step({a: np.array([10.0, 0.0]) for a in env.agents})
    f1 = env.render()
    assert f1.shape == f0.shape and not np.array_equal(f0, f1)
    # overlays are drawn on top
    env.render_overlays = {
        "plans": {"agent_0": env.positions()[0] + np.linspace(0, 2, 7)[:, None] * np.array([1.0, 0.1])},
        "arrows": [(env.positions()[1], np.array([1.5, 0.5]), "magenta", "u_RL")],
        "text": "overlay",
    }
    f2 = env.render()
    assert (np.abs(f2.astype(int) - f1.astype(int)).sum(axis=2) > 0).sum() > 50
    env.render_overlays = {}
    np.testing.assert_array_equal(env.render(), f1)  # the background is restored exactly
    env.close()


def test_render_3d_and_violations():
    env = navigation_v0.parallel_env(scenario=scenarios.random(3, 1, seed=3, dim=3), render_mode="rgb_array",
                                     terminate_on=None)
    env.reset(seed=0)
    for _ in range(3):
        env.step({a: env.action_space(a).sample() for a in env.agents})
    frame = env.render()
    assert frame.ndim == 3 and frame.dtype == np.uint8


def test_renderer_follows_new_random_scenarios():
    env = navigation_v0.parallel_env(scenario="random", render_mode="rgb_array", random_kwargs={"n_agents": 3})
    env.reset(seed=1)
    env.render()
    env.reset(seed=2)
    env.render()
    assert env._renderer.scenario is env.scenario


def test_human_mode_without_a_display_is_a_no_op():
    assert not backend_is_interactive()
    env = navigation_v0.parallel_env(scenario="paper", render_mode="human")
    env.reset(seed=0)
    assert env.render() is None
    env.close()


def test_render_without_mode_warns_and_returns_none():
    env = navigation_v0.parallel_env(scenario="paper")
    env.reset(seed=0)
    with pytest.warns(UserWarning, match=r"render\(\) called without a render_mode"):
        assert env.render() is None


def test_the_renderer_leaves_the_global_backend_alone():
    before = matplotlib.get_backend()
    r = Renderer(scenarios.paper())
    r.close()
    assert matplotlib.get_backend() == before


def test_save_video_gif_round_trip(tmp_path):
    iio = pytest.importorskip("imageio.v3")
    env = navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    rec = record_episode(env, path=tmp_path / "ep.gif", seed=0, max_steps=4)
    assert rec["steps"] <= 4 and len(rec["frames"]) == rec["steps"] + 1
    frames = iio.imread(tmp_path / "ep.gif", index=None)
    assert frames.shape[0] == len(rec["frames"]) and frames.shape[1:3] == rec["frames"][0].shape[:2]
    assert set(rec["returns"]) == set(env.possible_agents)


def test_record_episode_with_a_policy():
    env = navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    rec = record_episode(env, lambda obs, e: {a: np.array([2.0, 0.0]) for a in e.agents}, seed=0, max_steps=3)
    assert rec["steps"] == 3 and rec["path"] is None
    with pytest.raises(ValueError, match=r"needs an env made with render_mode='rgb_array'"):
        record_episode(navigation_v0.parallel_env(scenario="paper"))


@pytest.mark.skipif(
    importlib.util.find_spec("imageio_ffmpeg") is not None or importlib.util.find_spec("av") is not None,
    reason="an MP4 encoder is installed",
)
def test_save_video_mp4_without_encoder_says_use_gif(tmp_path):
    frame = np.zeros((32, 32, 3), dtype=np.uint8)
    with pytest.raises(RuntimeError, match=r"pip install imageio-ffmpeg .*or save a \.gif instead"):
        save_video([frame, frame], tmp_path / "ep.mp4")


def test_save_video_checks_its_input(tmp_path):
    frame = np.zeros((32, 32, 3), dtype=np.uint8)
    with pytest.raises(ValueError, match=r"writes \.gif or \.mp4"):
        save_video([frame], tmp_path / "ep.avi")
    with pytest.raises(ValueError, match=r"at least one frame"):
        save_video([], tmp_path / "ep.gif")
    with pytest.raises(ValueError, match=r"frame 1 has shape \(16, 32, 3\)"):
        save_video([frame, frame[:16]], tmp_path / "ep.gif")
    with pytest.raises(ValueError, match=r"frame 0 has dtype float64, expected uint8"):
        save_video([frame.astype(float)], tmp_path / "ep.gif")


def test_accelerators_list_is_consistent():
    assert "numpy" in ACCELERATORS


@pytest.mark.filterwarnings("ignore:.*non-interactive.*:UserWarning")
def test_human_mode_draws_into_a_pyplot_figure_when_interactive(monkeypatch):
    # Agg stands in for an interactive backend: the window code path runs, nothing is shown.
    import matplotlib.pyplot as plt

    from dnmpc_gym.envs import rendering

    monkeypatch.setattr(rendering, "backend_is_interactive", lambda: True)
    env = navigation_v0.parallel_env(scenario="paper", render_mode="human")
    env.metadata = {**env.metadata, "render_fps": 1000}
    env.reset(seed=0)  # renders
    env.step({a: np.array([5.0, 0.0]) for a in env.agents})  # renders again
    number = env._renderer.fig.number
    assert plt.fignum_exists(number)
    assert env.render() is None
    env.close()
    assert not plt.fignum_exists(number)


def test_env_pickles_and_deep_copies_mid_episode(accelerator):
    import copy
    import pickle

    env = navigation_v0.parallel_env(scenario=scenarios.random(3, 1, seed=2), render_mode="rgb_array",
                                     terminate_on=None, accelerator=accelerator)
    env.reset(seed=0)
    env.step({a: env.action_space(a).sample() for a in env.agents})
    env.render()
    acts = {a: np.array([0.5, -0.2]) for a in env.agents}
    for clone in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        # the state is copied ...
        np.testing.assert_array_equal(clone.state(), env.state())
        assert clone.render().shape == env.render().shape
        # ... the RNG stream is not: a copy draws its own ("ball") disturbances
        assert not np.array_equal(clone.step(acts)[0]["agent_0"], copy.deepcopy(env).step(acts)[0]["agent_0"])
        # a seeded reset makes copies equal again
        other = copy.deepcopy(env)
        clone.reset(seed=7)
        other.reset(seed=7)
        assert data_equivalence(clone.step(acts), other.step(acts))
