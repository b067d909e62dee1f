"""Guidance: collision-free reference paths, the schedule, the formation mode."""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.controllers.guidance import Guidance, _segment_clear, shortest_path


def test_segment_clear_hand_cases():
    c, r = np.array([[0.0, 0.0]]), np.array([1.0])
    a = np.array([[-2.0, 0.5], [-2.0, 1.5], [-2.0, 0.0]])
    b = np.array([[2.0, 0.5], [2.0, 1.5], [-1.5, 0.0]])
    np.testing.assert_array_equal(_segment_clear(a, b, c, r), [False, True, True])


def test_shortest_path_goes_round_an_obstacle_and_is_short():
    path = shortest_path(np.array([-5.0, 0.0]), np.array([5.0, 0.0]), np.array([[0.0, 0.0]]), np.array([2.0]),
                         np.zeros(2), 20.0, clearance=0.2)
    assert _segment_clear(path[:-1], path[1:], np.array([[0.0, 0.0]]), np.array([2.0])).all()
    length = np.linalg.norm(np.diff(path, axis=0), axis=1).sum()
    # segments keep r + clearance / 2 = 2.1 m: the geodesic round that disc is
    # 2 sqrt(5^2 - 2.1^2) + 2.1 (pi - 2 acos(2.1 / 5)) = 10.895 m
    geodesic = 2 * np.sqrt(25 - 2.1**2) + 2.1 * (np.pi - 2 * np.arccos(2.1 / 5))
    assert geodesic <= length < geodesic * 1.02


def test_paper_schedule_files_agents_through_the_gap():
    sc = scenarios.paper()
    g = Guidance(sc)
    assert g.mode == "individual"
    rep = g.schedule_report
    assert rep["connectivity_shortfall_m_s"] == 0.0
    # the agent in the middle of the neighbour chain (agent_0) passes between the other two
    order = rep["order"]
    assert order.index("agent_0") == 1
    t = np.arange(0.0, 8.0, 0.05)
    P = np.stack([g.reference(i, t)[0] for i in range(3)], axis=1)
    d = np.linalg.norm(P[:, :, None] - P[:, None, :], axis=-1)
    iu = np.triu_indices(3, 1)
    assert d[:, iu[0], iu[1]].min() > 1.0  # r_i + r_j
    for c in sc.constraint_set().obstacle_centres:
        assert np.linalg.norm(P - c, axis=-1).min() > 1.5  # r_i + r_O


@pytest.mark.parametrize("seed", [2, 9, 14])
def test_formation_mode_keeps_neighbours_connected(seed):
    n, L = 3 + seed % 4, 2 + seed % 3
    sc = scenarios.random(n, L, seed)
    g = Guidance(sc)
    assert g.mode == "formation"
    cs = sc.constraint_set()
    t = np.linspace(0.0, max(p.arrival for p in g.paths), 400)
    P = np.stack([g.reference(i, t)[0] for i in range(n)], axis=1)
    d = np.linalg.norm(P[:, :, None] - P[:, None, :], axis=-1)
    assert np.all(d[:, cs.neighbour_mask] < cs.sensing_ranges.min())
    np.testing.assert_allclose(P[-1], sc.goal_positions(), atol=1e-9)
