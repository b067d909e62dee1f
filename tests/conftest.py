"""Shared helpers: tiny hand-built scenarios with explicit positions."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest

from dnmpc_gym import AgentSpec, Obstacle, Scenario, SingleIntegrator, Workspace
from dnmpc_gym.envs import _accel

#: the env's geometry paths available here (numpy always; numba when importable).
ACCELERATORS = ["numpy"] + (["numba"] if _accel.HAVE_NUMBA else [])


def tiny_scenario(
    starts: Sequence[Sequence[float]],
    goals: Sequence[Sequence[float]] | None = None,
    *,
    obstacles: Sequence[tuple[Sequence[float], float]] = (),
    workspace: tuple[Sequence[float], float] | None = None,
    radius: float = 0.5,
    sensing_range: float = 2.0,
    input_bound: float = 100.0,
    neighbours: dict[str, list[str]] | None = None,
    **kwargs: Any,
) -> Scenario:
    """Single integrators at explicit positions (goals default to the starts)."""
    dim = len(starts[0])
    goals = starts if goals is None else goals
    agents = [
        AgentSpec(
            name=f"agent_{i}",
            start=s,
            goal=g,
            radius=radius,
            sensing_range=sensing_range,
            input_bound=input_bound,
            dynamics=SingleIntegrator(dim),
            Q=1.0,
            R=0.1,
        )
        for i, (s, g) in enumerate(zip(starts, goals, strict=True))
    ]
    ws = workspace if workspace is not None else (np.zeros(dim), 20.0)
    return Scenario(
        agents=agents,
        obstacles=[Obstacle(c, r) for c, r in obstacles],
        workspace=Workspace(*ws),
        neighbours=neighbours,
        **kwargs,
    )


def make_env(scenario: Scenario, **kwargs: Any):
    from dnmpc_gym.envs import navigation_v0

    kwargs.setdefault("disturbance", "zero")
    return navigation_v0.parallel_env(scenario=scenario, **kwargs)


def velocity_to(env, targets: dict[str, Sequence[float]]) -> dict[str, np.ndarray]:
    """Constant velocities that take each single integrator to ``targets`` in one period."""
    P = env.positions()
    out = {}
    for i, a in enumerate(env.possible_agents):
        goal = np.asarray(targets.get(a, P[i]), dtype=float)
        out[a] = (goal - P[i]) / env.h
    return out


@pytest.fixture(params=ACCELERATORS)
def accelerator(request) -> str:
    return request.param


def same_bits(x, y) -> bool:
    """``x`` and ``y`` equal to the bit (dicts, tuples, lists and arrays; shapes, dtypes and NaN payloads too)."""
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(same_bits(x[k], y[k]) for k in x)
    if isinstance(x, (tuple, list)):
        return len(x) == len(y) and all(same_bits(a, b) for a, b in zip(x, y, strict=True))
    x, y = np.asarray(x), np.asarray(y)
    return x.shape == y.shape and x.dtype == y.dtype and x.tobytes() == y.tobytes()
