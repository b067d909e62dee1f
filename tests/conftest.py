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


#: wall-time fields of the filter's infos: left out when two runs' records are compared for identity.
TIMING_KEYS = {"solve_ms", "filter_ms"}


def records_equal(a: Any, b: Any) -> bool:
    """Two nested records (dicts, lists, arrays, numbers) equal bit for bit, wall-time keys left out."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(records_equal(a[k], b[k]) for k in a if k not in TIMING_KEYS)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(records_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, (np.ndarray, np.generic, float)) or isinstance(b, (np.ndarray, np.generic, float)):
        x, y = np.asarray(a), np.asarray(b)
        return x.shape == y.shape and np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
    return a == b


def greedy_unicycle_policy(obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """A plain callable ``obs -> actions``: straight at the goal from the observation (unicycles); the filter
    must correct it near obstacles and other agents."""
    out = {}
    for a, o in obs.items():
        delta = -np.asarray(o[4:6], float)
        alpha = (np.arctan2(delta[1], delta[0]) - np.arctan2(o[3], o[2]) + np.pi) % (2 * np.pi) - np.pi
        out[a] = np.clip(np.array([1.2 * np.linalg.norm(delta) * np.cos(alpha), 3.0 * alpha]), -2.0, 2.0)
    return out


def record_calls(module: Any, name: str, build: Any, monkeypatch: Any, skip: Sequence[str] = ("tree",)) -> list:
    """The calls of ``module.name`` made while ``build()`` runs, as (args, kwargs) with the arrays copied
    (keyword arguments named in ``skip`` left out); the real function still runs."""
    calls = []
    real = getattr(module, name)

    def record(*args, **kwargs):
        calls.append(([np.array(a, copy=True) if isinstance(a, np.ndarray) else a for a in args],
                      {k: (np.array(v, copy=True) if isinstance(v, np.ndarray) else v) for k, v in kwargs.items()
                       if k not in skip}))
        return real(*args, **kwargs)

    monkeypatch.setattr(module, name, record)
    build()
    return calls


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
