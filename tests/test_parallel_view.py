"""The parallel env's step path: the dict-of-actions fast path, the trail buffer, the lazy ``last_actions``."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.actions import ActionChecker
from dnmpc_gym.envs.infos import keyed_dicts


def _checker(N: int, m: int, normalize: bool) -> ActionChecker:
    return ActionChecker(tuple(f"a{i}" for i in range(N)), [m] * N, np.linspace(1.0, 2.0, N), normalize)


@pytest.mark.parametrize("N", [1, 3])
@pytest.mark.parametrize("m", [2, 9])  # m >= 9: numpy's pairwise sums (the compiled kernel hands back)
@pytest.mark.parametrize("normalize", [False, True])
def test_rows_from_dict_equals_from_dict_bit_for_bit(N, m, normalize):
    ck = _checker(N, m, normalize)
    rng = np.random.default_rng(N * 100 + m)
    for dtype in (np.float32, np.float64, np.int64):
        for scale in (0.1, 1.0, 3.0, 1e200 if dtype is np.float64 else 1e30):  # inside, around, far outside
            acts = {a: (scale * rng.uniform(-1, 1, m)).astype(dtype) if dtype is not np.int64
                    else rng.integers(-3, 4, m) for a in ck.names}
            before = {a: v.copy() for a, v in acts.items()}
            with np.errstate(over="ignore"):
                u, p = ck.from_dict(acts, list(ck.names))
                U, q = ck.rows_from_dict(acts, list(ck.names))
            assert U.shape == (N, m) and U.dtype == np.float64 and isinstance(q, list)
            assert U.tobytes() == u.tobytes() and q == p.tolist()
            assert all(np.array_equal(acts[a], before[a]) for a in ck.names)  # the caller's arrays untouched
            U2, _ = ck.rows_from_dict(acts, list(ck.names))
            assert U2 is not U and not np.shares_memory(U, U2)  # a fresh array per call


@pytest.mark.parametrize("bad, message", [
    ({"a0": [np.nan, 0.0], "a1": [0.0, 0.0], "a2": [0.0, 0.0]}, r"action for a0 is not finite"),
    ({"a0": [0.0, 0.0], "a1": [0.0], "a2": [0.0, 0.0]}, r"action for a1 has shape \(1,\), expected \(2,\)"),
    ({"a0": [0.0, 0.0], "a1": [0.0, 0.0], "a2": "x"}, r"action for a2 is not a numeric array"),
    ({"a0": [0.0, 0.0], "a1": [0.0, 0.0]}, r"no action for alive agents \['a2'\]"),
    ({"a0": [0.0, 0.0], "a1": [0.0, 0.0], "a2": [0.0, 0.0], "b": [0.0, 0.0]}, r"not alive: \['b'\]"),
])
def test_rows_from_dict_raises_as_from_dict(bad, message):
    ck = _checker(3, 2, False)
    for fn in (ck.from_dict, ck.rows_from_dict):
        with pytest.raises(ValueError, match=message):
            fn(bad, list(ck.names))


def test_a_long_episode_keeps_every_sample_of_the_trail():
    """The trail buffer grows past its first size (256 rows) and restarts at a reset."""
    env = navigation_v0.parallel_env(scenario=scenarios.paper(), terminate_on=None, max_steps=600)
    env.reset(seed=3)
    seen = [env.positions()]
    acts = {a: np.zeros(2) for a in env.possible_agents}
    for _ in range(600):
        env.step(acts)
        seen.append(env.positions())
    assert not env.agents and len(env.trails) == 601
    assert all(np.array_equal(t, s) for t, s in zip(env.trails, seen, strict=True))
    env.reset()
    assert len(env.trails) == 1 and np.array_equal(env.trails[0], env.positions())


def test_last_actions_are_the_applied_actions_of_the_last_step():
    env = navigation_v0.parallel_env(scenario=scenarios.paper())
    env.reset(seed=0)
    assert env.last_actions == {}
    acts = {"agent_0": np.array([20.0, 0.0]), "agent_1": np.array([1.0, 2.0]), "agent_2": np.array([0.0, -1.0])}
    *_, infos = env.step(acts)
    la = env.last_actions
    assert list(la) == env.possible_agents and la is env.last_actions
    for a in env.possible_agents:
        assert la[a] is infos[a]["applied_action"]
    np.testing.assert_array_equal(la["agent_0"], [15.0, 0.0])
    env.reset()
    assert env.last_actions == {}


@pytest.mark.parametrize("copier", [copy.deepcopy, lambda e: pickle.loads(pickle.dumps(e))])
def test_a_copied_env_reads_its_own_engine(copier):
    """The step reads the engine through views of its arrays: a copy must read its own engine's arrays."""
    env = navigation_v0.parallel_env(scenario=scenarios.paper(), terminate_on=None)
    env.reset(seed=5)
    env.step({a: np.ones(2) for a in env.agents})
    twin = copier(env)
    ref = copier(env)
    acts = {"agent_0": np.array([3.0, -1.0]), "agent_1": np.array([-2.0, 0.5]), "agent_2": np.array([0.0, 4.0])}
    for _ in range(5):
        out = twin.step(acts)
    assert len(twin.trails) == 7 and len(env.trails) == 2  # the original is untouched
    assert not np.array_equal(twin.positions(), env.positions())
    for _ in range(5):
        expect = ref.step(acts)
    assert np.array_equal(twin.state(), ref.state())
    for a in env.possible_agents:
        assert np.array_equal(out[0][a], expect[0][a]) and out[1][a] == expect[1][a]
        assert np.array_equal(out[0][a], twin.engine.geo.observations[0, env.possible_agents.index(a)])
        for k in ("clearance", "violation_time", "applied_action"):
            assert np.array_equal(out[4][a][k], expect[4][a][k])


@pytest.mark.parametrize("names", [("a",), ("agent_0", "agent_1", "agent_2"),
                                   ("x'}; import os #", 'q"uote', "{brace}", "ünï"), tuple(f"r{i}" for i in range(40))])
def test_keyed_dicts_equal_dict_zip_for_any_names(names):
    """The compiled dict builders hold the names as values, never as source: any string works."""
    by_agent, same = keyed_dicts(names)
    values = [object() for _ in names]
    d = by_agent(values)
    assert d == dict(zip(names, values, strict=True)) and list(d) == list(names)
    assert all(d[a] is v for a, v in zip(names, values, strict=True))
    assert same(7) == dict.fromkeys(names, 7) and by_agent(values) is not d
