"""The vector env's compiled outputs (one kernel call per step) and the engine's compiled draws: fresh
arrays that stay as returned, the same numbers as the numpy reference, and the sinusoid's kept values
never reused for another period start."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import same_bits

from dnmpc_gym import scenarios
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.engine import Engine


def _arrays(x):
    if isinstance(x, dict):
        for v in x.values():
            yield from _arrays(v)
    elif isinstance(x, (tuple, list)):
        for v in x:
            yield from _arrays(v)
    else:
        yield x


def test_returned_vector_outputs_are_fresh_and_never_change_later():
    venv = navigation_v0.vector_env(num_envs=5, scenario="paper", max_steps=4)
    assert venv._fast is not None  # the compiled outputs are in use
    rng = np.random.default_rng(0)
    hi = venv.single_action_space.high
    kept = [venv.reset(seed=2)]
    frozen = [copy.deepcopy(kept[0])]
    ended = 0
    for _ in range(14):
        kept.append(venv.step(rng.uniform(-1.4, 1.4, (5, 3, 2)) * hi))
        frozen.append(copy.deepcopy(kept[-1]))
        ended += int("final_obs" in kept[-1][4])
        for k, f in zip(kept, frozen, strict=True):
            assert same_bits(k, f)
    assert ended >= 2  # steps with copies that ended and were reset
    obs, rew, term, trunc, infos = kept[-1]
    assert obs.dtype == np.float32 and obs.shape == (5, 3, venv.single_observation_space.shape[0])
    assert rew.dtype == np.float64 and term.dtype == bool and trunc.shape == (5, 3)
    eng = venv.engine
    held = [v for v in vars(eng.geo).values() if isinstance(v, np.ndarray)] + [eng.X, eng.U, eng._out["rewards"]]
    for a in _arrays(kept[-1]):
        assert a.flags.c_contiguous
        assert not any(np.shares_memory(a, h) for h in held)


@pytest.mark.parametrize("kw", [{"scenario": "paper"},
                                {"scenario": "paper", "terminate_on": None, "max_steps": 2},
                                {"scenario": "random", "random_kwargs": {"n_agents": 3, "n_obstacles": 1},
                                 "max_steps": 5}],
                         ids=["paper", "paper-all-truncated", "random-per-copy"])
def test_compiled_outputs_equal_the_reference_as_copies_end(kw):
    # inputs far outside the ball (projected): copies end on violations, or all of them at max_steps
    runs = []
    for acc in ("numba", "numpy"):
        venv = navigation_v0.vector_env(num_envs=6, accelerator=acc, **kw)
        rng = np.random.default_rng(4)
        out = [venv.reset(seed=9)]
        for _ in range(12):
            out.append(venv.step(rng.uniform(-30, 30, (6, venv.num_agents, 2))))
        runs.append(out)
    assert same_bits(runs[0], runs[1])
    ended = [o[4]["_final_obs"].sum() for o in runs[0][1:] if "final_obs" in o[4]]
    assert (max(ended) == 6) if kw.get("terminate_on", "any") is None else (0 < min(ended) < 6)


def test_sinusoid_values_are_kept_per_period_start_only():
    """Copies with the same step count but other start times (a caller that sets ``t``, as the policy
    forecast does) draw their own values: the same as the numpy engine's."""
    sc = scenarios.paper()
    a, b = Engine(sc, 4, accelerator="numba", terminate_on=None), Engine(sc, 4, accelerator="numpy",
                                                                            terminate_on=None)
    for e in (a, b):
        e.reset(seeds=[0, 1, 2, 3])
    rng = np.random.default_rng(1)
    for k in range(6):
        for e in (a, b):
            e.steps[:] = 7  # one slot of the kept values ...
            e.t[:] = [0.7, 0.7 + 1e-3 * k, 3.1, 0.7]  # ... for several period starts
        U = rng.uniform(-0.5, 0.5, a.U.shape)
        a.step(U)
        b.step(U)
        assert np.array_equal(a.W, b.W) and np.array_equal(a.X, b.X)
    assert not np.array_equal(a.W[0], a.W[2])
