"""Agent colours of the renderer: one per agent, distinct at swarm size."""

import matplotlib
import numpy as np
import pytest

from dnmpc_gym.envs._raster import agent_colours


@pytest.mark.parametrize("n", [3, 10, 15, 20, 21, 100, 500])
def test_agent_colours_are_distinct_rgba(n):
    c = agent_colours(n)
    assert c.shape == (n, 4)
    assert np.all((c >= 0.0) & (c <= 1.0))
    assert len({tuple(np.round(row, 9)) for row in c}) == n


def test_small_teams_keep_tab10():
    tab10 = matplotlib.colormaps["tab10"]
    np.testing.assert_array_equal(agent_colours(3), np.array([tab10(k) for k in range(3)]))


def test_nearby_indices_differ_at_swarm_size():
    c = agent_colours(100)[:, :3]
    # consecutive agents (often neighbours in a formation) are far apart in colour
    assert np.min(np.linalg.norm(np.diff(c, axis=0), axis=1)) > 0.1
