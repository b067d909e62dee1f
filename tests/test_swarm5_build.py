"""The DNMPC build's per-agent set-up done for every agent at once gives the per-agent numbers.

The agents each agent sees at the start (which set the slot classes built at construction) are
counted for every agent at once; compared with :meth:`Neighbourhood.seen` agent by agent.
"""

from __future__ import annotations

import numpy as np
import pytest

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers.dnmpc import DNMPC, _seen_counts
from dnmpc_gym.controllers.neighbourhood import Neighbourhood, neighbour_lists


@pytest.mark.parametrize("make", [scenarios.paper, lambda: scenarios.random(8, 3, seed=5), lambda: scenarios.random(6, 2, seed=1, dim=3),
                                  lambda: swarms.crossing_flows(200, seed=0), lambda: swarms.formation_swap(120, seed=3),
                                  lambda: swarms.obstacle_field(150, seed=2)])
def test_start_counts_at_once_are_the_neighbourhoods(make):
    """The build's count of the agents each agent sees at the start, for every agent at once, is the
    length of :meth:`Neighbourhood.seen` (the reference) for every agent, and the slot classes follow."""
    sc = make()
    cs = sc.constraint_set()
    nb = Neighbourhood(sc.start_positions(), cs.sensing_ranges, neighbour_lists(cs.neighbour_mask))
    ref = [len(nb.seen(i)[0]) for i in range(sc.n_agents)]
    assert _seen_counts(sc.start_positions(), cs.sensing_ranges, cs.neighbour_mask) == ref
    # positions where ranges just reach: the distances decide (moved to a sensing range exactly)
    p = sc.start_positions().copy()
    p[1] = p[0] + np.eye(sc.position_dim)[0] * cs.sensing_ranges[0]
    nb = Neighbourhood(p, cs.sensing_ranges, neighbour_lists(cs.neighbour_mask))
    assert _seen_counts(p, cs.sensing_ranges, cs.neighbour_mask) == [len(nb.seen(i)[0]) for i in range(sc.n_agents)]


@pytest.mark.parametrize("make", [scenarios.paper, lambda: swarms.crossing_flows(40, seed=2),
                                  lambda: scenarios.random(5, 2, seed=3)])
def test_per_agent_arrays_made_once_are_each_agents_own(make):
    """The own tubes ``c`` and the warm starts made once per w (per input size and bound) are each agent's
    own arrays, equal to the ones made agent by agent (``_own_tube_param``; the small first input)."""
    ctrl = DNMPC(make())
    for i, (o, a) in enumerate(zip(ctrl.ocps, ctrl.scenario.agents, strict=True)):
        assert ctrl.c[i].tobytes() == ctrl._own_tube_param(i, o.point_times).tobytes()
        want = np.tile(np.eye(a.dynamics.input_dim)[0] * 1e-2 * a.input_bound, (ctrl.K, 1))
        assert ctrl.warm[i].tobytes() == want.tobytes()
    assert len({id(c) for c in ctrl.c}) == len(ctrl.c) and len({id(w) for w in ctrl.warm}) == len(ctrl.warm)
