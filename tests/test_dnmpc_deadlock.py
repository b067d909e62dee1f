"""Deadlocks as a handled case: detection, and a way out that keeps the constraints.

Two ways out, each in a hand-made scene where the myopic FHOCP stalls:

* an agent whose straight way to its goal runs through an agent standing at its own goal
  (exactly head-on: no asymmetry to slide off) is given a path round the standing agent;
* a unicycle facing its goal's heading with a pure lateral offset just outside the goal
  tolerance (the short horizon's quadratic cost does not pay for turning) is parked:
  its reference heading points along the line to the goal.

Without the way out (the ``slow`` tests) each stays stuck; with it each arrives, and
the env reports no violation.
"""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import AgentSpec, Scenario, Workspace
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.reproduce import run_closed_loop, summarise

KW = dict(radius=0.4, sensing_range=2.5, input_bound=5.0, disturbance_bound=0.05, dynamics="unicycle",
          Q=np.diag([1.0, 1.0, 0.1]), R=0.05, P=np.diag([2.0, 2.0, 0.2]))


def _scene(agents: list[AgentSpec], duration: float) -> Scenario:
    return Scenario(agents=agents, obstacles=[], workspace=Workspace([0.0, 0.0], 10.0), duration=duration,
                    goal_tolerance=0.1, disturbance="none", margin=0.01)


def _head_on(duration: float) -> Scenario:
    """agent_0 stands at its goal (0, 0); agent_1 starts 1.5 m east of it, its goal 2 m west of it."""
    return _scene([AgentSpec("agent_0", [0.0, 0.0, np.pi], [0.0, 0.0, np.pi], **KW),
                   AgentSpec("agent_1", [1.5, 0.0, np.pi], [-2.0, 0.0, np.pi], **KW)], duration)


def _lateral(duration: float) -> Scenario:
    """agent_0 0.15 m to the side of its goal, facing the goal's heading; agent_1 stands apart."""
    return _scene([AgentSpec("agent_0", [0.0, 0.15, 0.0], [0.0, 0.0, 0.0], **KW),
                   AgentSpec("agent_1", [0.0, -1.5, 0.0], [0.0, -1.5, 0.0], **KW)], duration)


def _run(sc: Scenario, ctrl: DNMPC) -> dict:
    return summarise(sc, run_closed_loop(sc, ctrl, seed=0, full_duration=False), ctrl)


def test_an_agent_held_by_a_standing_agent_goes_round_it():
    sc = _head_on(15.0)
    ctrl = DNMPC(sc)
    res = _run(sc, ctrl)
    assert res["success"], res["final_position_error"]
    assert sum(res["violations"].values()) == 0
    first = ctrl.stats()["replans"][0]
    assert first["stalled"] == ["agent_1"] and first["detours"] == ["agent_1"]
    # the detour leaves the line through agent_0 by more than its radius
    path = ctrl.guidance.paths[1].points
    assert np.abs(path[:, 1]).max() > sc.agents[0].radius


def test_the_way_out_leaves_the_clearance_band_of_the_discs_that_hold_an_agent():
    """An agent pressed against a disc (or squeezed between two) starts inside the roadmap's
    clearance band, where every segment from it is blocked: the detour starts from the nearest
    point outside the bands, along the outward normal (or, between two, along the perpendicular
    toward the goal)."""
    sc = _head_on(15.0)
    ctrl = DNMPC(sc)
    clear = ctrl.config.guidance_config.clearance
    ws = 9.0
    centres, radii = np.array([[0.0, 0.0]]), np.array([0.81])
    # pressed against one disc from the east: straight out east, just past the band
    p = ctrl._way_out(np.array([0.82, 0.0]), np.array([-2.0, 0.0]), centres, radii, ws)
    assert p[1] == pytest.approx(0.0) and 0.81 + clear <= p[0] <= 0.81 + clear + 0.06
    # squeezed between two discs 1.64 m apart, the goal to the north-west: out to the north
    two = np.array([[-0.82, 0.0], [0.82, 0.0]])
    p = ctrl._way_out(np.array([0.0, 0.0]), np.array([-2.0, 3.0]), two, np.array([0.81, 0.81]), ws)
    assert p[0] == pytest.approx(0.0, abs=1e-12) and p[1] > 0
    assert np.all(np.linalg.norm(p - two, axis=1) >= 0.81 + clear)
    # already outside every band: the start itself
    x = np.array([3.0, 0.0])
    assert ctrl._way_out(x, np.array([-2.0, 0.0]), centres, radii, ws) is x
    # the standing agent at the goal of the stalled one is left out of its discs
    c, r = ctrl._standing_discs(1, np.array([0.1, 0.0]), np.array([True, True]),
                                [np.zeros(3), np.array([1.5, 0.0, np.pi])])
    assert len(r) == 0
    c, r = ctrl._standing_discs(1, sc.agents[1].goal_position, np.array([True, True]),
                                [np.zeros(3), np.array([1.5, 0.0, np.pi])])
    assert np.allclose(c, [[0.0, 0.0]]) and r[0] == pytest.approx(0.81)


@pytest.mark.slow
def test_without_the_detour_the_head_on_agent_stays_stuck(monkeypatch):
    sc = _head_on(10.0)
    ctrl = DNMPC(sc)
    monkeypatch.setattr(ctrl, "_detour_standing", lambda *a, **k: [])
    res = _run(sc, ctrl)
    assert not res["success"] and res["final_position_error"]["agent_1"] > 2.0
    assert ctrl.stats()["deadlocks"] >= 2  # detected, but the obstacle-only replan does not help


def test_a_unicycle_with_a_lateral_offset_is_parked_and_arrives():
    sc = _lateral(10.0)
    ctrl = DNMPC(sc)
    res = _run(sc, ctrl)
    assert res["success"] and sum(res["violations"].values()) == 0
    assert ctrl.stats()["replans"][0]["parked"] == ["agent_0"] and ctrl.stats()["parked_steps"] > 0


@pytest.mark.slow
def test_without_parking_the_lateral_offset_stays():
    sc = _lateral(8.0)
    ctrl = DNMPC(sc, parking_radius=0.0)
    res = _run(sc, ctrl)
    assert not res["success"] and res["final_position_error"]["agent_0"] > 0.14


def test_parking_radius_is_validated():
    with pytest.raises(ValueError, match="parking_radius"):
        DNMPC(_lateral(5.0), parking_radius=float("nan"))
