"""PettingZoo's own conformance tests on the paper scenario and on random scenarios (N = 2, 5, 10)."""

from __future__ import annotations

import functools
import types

import pytest
from pettingzoo.test import (
    api_test,
    max_cycles_test,
    parallel_api_test,
    parallel_seed_test,
    render_test,
    seed_test,
)

from dnmpc_gym.envs import navigation_v0

# Random actions break a spec within a few steps; terminate_on=None lets the episodes last so the tests
# exercise long rollouts (violations are still checked and reported in infos).
CASES = {
    "paper": {"scenario": "paper"},
    "random-n2": {"scenario": "random", "random_kwargs": {"n_agents": 2, "n_obstacles": 1}},
    "random-n5": {"scenario": "random", "random_kwargs": {"n_agents": 5, "n_obstacles": 3}},
    "random-n10": {"scenario": "random", "random_kwargs": {"n_agents": 10, "n_obstacles": 2}},
    "random-3d": {"scenario": "random", "random_kwargs": {"n_agents": 3, "n_obstacles": 2, "dim": 3}},
}


@pytest.fixture(params=sorted(CASES), ids=sorted(CASES))
def case(request):
    return {**CASES[request.param], "terminate_on": None}


def test_parallel_api(case):
    parallel_api_test(navigation_v0.parallel_env(**case), num_cycles=300)


def test_parallel_api_with_terminations():
    # the default: a violated spec ends the episode (random actions do that quickly)
    for seed in range(3):
        env = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 3})
        env.reset(seed=seed)
        parallel_api_test(env, num_cycles=50)


def test_parallel_seed(case):
    parallel_seed_test(functools.partial(navigation_v0.parallel_env, **case), num_cycles=300)


def test_aec_api(case):
    api_test(navigation_v0.env(**case), num_cycles=100)


def test_aec_seed(case):
    seed_test(functools.partial(navigation_v0.env, **case), num_cycles=50)


def test_max_cycles(case):
    module = types.SimpleNamespace(
        parallel_env=functools.partial(navigation_v0.parallel_env, **case),
        env=functools.partial(navigation_v0.env, **case),
    )
    max_cycles_test(module)


def test_render(case):
    render_test(functools.partial(navigation_v0.env, **case))


def test_raw_env_is_the_unwrapped_aec():
    from pettingzoo.utils.conversions import parallel_to_aec_wrapper
    from pettingzoo.utils.wrappers import OrderEnforcingWrapper

    raw = navigation_v0.raw_env(scenario="paper")
    assert isinstance(raw, parallel_to_aec_wrapper)
    raw.reset(seed=0)
    assert raw.possible_agents == ["agent_0", "agent_1", "agent_2"]
    wrapped = navigation_v0.env(scenario="paper")
    assert isinstance(wrapped, OrderEnforcingWrapper)
    assert isinstance(wrapped.unwrapped, navigation_v0.NavigationEnv)
    assert navigation_v0.parallel_env().metadata["name"] == "navigation_v0"
    assert navigation_v0.parallel_env().metadata["is_parallelizable"] is True


def test_spaces_are_cached_objects():
    env = navigation_v0.parallel_env(scenario="paper")
    assert env.observation_space("agent_0") is env.observation_space("agent_0")
    assert env.action_space("agent_1") is env.action_space("agent_1")
