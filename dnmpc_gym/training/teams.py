"""Random teams: a random scenario whose team size N and obstacle count L are drawn from the seed too."""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym import scenarios

__all__ = ["random_team"]


def random_team(seed: int, n_agents: tuple[int, int] = (3, 6), n_obstacles: tuple[int, int] = (1, 4),
                **kwargs: Any) -> Any:
    """A random scenario whose N and L are drawn from ``seed`` too (uniform on the inclusive ranges).

    The held-out scenarios of the random presets: ``random_team(seed)`` for
    evaluation seeds disjoint from training's (training draws its scenario
    seeds from the copies' generators).
    """
    rng = np.random.default_rng([int(seed), 7919])
    N = int(rng.integers(n_agents[0], n_agents[1] + 1))
    L = int(rng.integers(n_obstacles[0], n_obstacles[1] + 1))
    return scenarios.random(N, L, seed=int(seed), **kwargs)
