"""The compiled step (one struct, three calls) against the numpy reference, the compiled action
projection against numpy's, and infos that stay as they were returned."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from conftest import tiny_scenario
from pettingzoo.test import parallel_api_test

from dnmpc_gym import AgentSpec, Scenario, SingleIntegrator, Workspace, scenarios
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.actions import ActionChecker, project_to_ball
from dnmpc_gym.envs.infos import INFO_KEYS


def _push(x, t, agent):
    """A state-dependent user disturbance (norm <= 0.05 sqrt(2) < w~ = 0.1 of the paper's agents)."""
    return 0.05 * np.array([np.sin(x[0] + t), np.cos(x[1]), 0.0])


def _mixed() -> Scenario:
    return Scenario(
        agents=[
            AgentSpec("u0", [0, 0, 0], [3, 0, 0], radius=0.3, dynamics="unicycle"),
            AgentSpec("s1", [0, 1], [3, 1], radius=0.3, dynamics=SingleIntegrator(2)),
            AgentSpec("u2", [1, 0.5, 1.0], [4, 0.5, 0], radius=0.3, dynamics="unicycle"),
        ],
        workspace=Workspace([0, 0], 10),
        disturbance="ball",
    )


CASES = {
    "paper-sinusoid": {"scenario": "paper"},
    "integrators-ball-2d": {"scenario": scenarios.random(4, 2, seed=3, dynamics="single_integrator")},
    "integrators-ball-1d": {"scenario": tiny_scenario([[0.0], [1.2], [2.4]], [[3.0], [4.2], [5.4]],
                                                      input_bound=8.0, disturbance="ball"), "max_steps": 15},
    "unicycles-ball": {"scenario": scenarios.random(5, 2, seed=1), "terminate_on": "agents"},
    "zero": {"scenario": "paper", "disturbance": "zero", "terminate_on": None, "max_steps": 12},
    "worst-case": {"scenario": "paper", "disturbance": "worst_case", "terminate_on": ["obstacles"]},
    "state-dependent": {"scenario": "paper", "disturbance": _push, "terminate_on": None, "max_steps": 9},
    "mixed-team": {"scenario": _mixed()},
}


def _eq(x, y) -> bool:
    if isinstance(x, dict):
        return x.keys() == y.keys() and all(_eq(x[k], y[k]) for k in x)
    if isinstance(x, (list, tuple)):
        return len(x) == len(y) and all(_eq(a, b) for a, b in zip(x, y, strict=True))
    if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
        x, y = np.asarray(x), np.asarray(y)
        return x.shape == y.shape and x.dtype == y.dtype and np.array_equal(x, y)
    return type(x) is type(y) and (x == y or (x != x and y != y))


def _run(kw: dict, accelerator: str, continuous: bool = True, steps: int = 60) -> list:
    env = navigation_v0.parallel_env(accelerator=accelerator, **kw)
    if not continuous:
        env.engine._continuous = None
    rng = np.random.default_rng(7)
    out = [env.reset(seed=5)]
    for _ in range(steps):
        if not env.agents:
            out.append(env.reset())
        acts = {a: rng.uniform(-1.3, 1.3, env.action_space(a).shape) * env.action_space(a).high for a in env.agents}
        out.append(env.step(acts))
        out.append((env.state(), env.last_violations, env.episode_violations, env.trails[-1]))
        g = env.engine.geo
        out.append((g.clearance.copy(), g.violation_time.copy(), g.first_substep.copy(), g.other.copy()))
    return out


@pytest.mark.parametrize("case", sorted(CASES))
def test_compiled_step_equals_numpy_reference_over_episodes(case):
    fast, ref = _run(CASES[case], "numba"), _run(CASES[case], "numpy")
    assert len(fast) == len(ref)
    for x, y in zip(fast, ref, strict=True):
        assert _eq(x, y)
    steps = [x for x in fast if isinstance(x, tuple) and len(x) == 5]
    assert any(any(i["action_projected"] for i in s[4].values()) for s in steps)  # projections happened


@pytest.mark.parametrize("case", ["paper-sinusoid", "mixed-team"])
def test_compiled_step_without_the_continuous_check_equals_numpy(case):
    fast, ref = _run(CASES[case], "numba", False, 30), _run(CASES[case], "numpy", False, 30)
    for x, y in zip(fast, ref, strict=True):
        assert _eq(x, y)


@pytest.mark.parametrize("m", [1, 2, 3, 5, 7, 8, 9])
@pytest.mark.parametrize("normalize", [False, True])
def test_compiled_projection_equals_numpy_bit_for_bit(m, normalize):
    rng = np.random.default_rng(m)
    N, B = 4, 300
    bounds = rng.uniform(0.1, 20.0, N)
    checker = ActionChecker(tuple(f"a{i}" for i in range(N)), [m] * N, bounds, normalize)
    raw = rng.normal(size=(B, N, m)) * rng.choice([1e-3, 0.3, 1.0, 5.0, 1e3], size=(B, N, 1))
    raw[0, 0] = 0.0
    if not normalize:
        raw[2, 2] = bounds[2] / np.sqrt(m)  # on the sphere
    U, proj = checker.from_array(raw, B)
    V = raw * bounds[:, None] if normalize else raw.copy()
    ref = project_to_ball(V, np.broadcast_to(bounds, (B, N)))
    assert np.array_equal(U.reshape(B, N, m), V) and np.array_equal(proj, ref)
    assert proj.any() and not proj.all()
    for b in range(0, B, 37):  # the parallel path, one copy at a time
        u, p = checker.from_dict({f"a{i}": raw[b, i] for i in range(N)}, list(checker.names))
        assert np.array_equal(u, V[b].reshape(-1)) and np.array_equal(p, ref[b])
    # squares that overflow: numpy's hypot path for the batch, the input ball's radius still reached
    raw[1, 1] = 1e200
    U, proj = checker.from_array(raw, B)
    V = raw * bounds[:, None] if normalize else raw.copy()
    ref = project_to_ball(V, np.broadcast_to(bounds, (B, N)))
    assert np.array_equal(U.reshape(B, N, m), V) and np.array_equal(proj, ref)
    assert proj[1, 1] and np.isclose(np.linalg.norm(U.reshape(B, N, m)[1, 1]), bounds[1], rtol=1e-12)


@pytest.mark.parametrize("accelerator", ["numba", "numpy"])
def test_bad_actions_raise_naming_the_agent_and_change_nothing(accelerator):
    env = navigation_v0.parallel_env(accelerator=accelerator)
    env.reset(seed=0)
    env.step({a: np.zeros(2) for a in env.agents})
    before = (env.state().copy(), copy.deepcopy(env.engine.geo))
    for bad, msg in [(np.nan, "agent_1 is not finite"), (np.inf, "agent_1 is not finite")]:
        acts = {a: np.zeros(2) for a in env.agents}
        acts["agent_1"] = np.array([0.1, bad])
        with pytest.raises(ValueError, match=msg):
            env.step(acts)
    with pytest.raises(ValueError, match=r"action for agent_2 has shape \(3,\), expected \(2,\)"):
        env.step({"agent_0": np.zeros(2), "agent_1": np.zeros(2), "agent_2": np.zeros(3)})
    assert np.array_equal(env.state(), before[0])
    assert np.array_equal(env.engine.geo.observations, before[1].observations)
    venv = navigation_v0.vector_env(num_envs=3, accelerator=accelerator)
    venv.reset(seed=0)
    state = venv.state().copy()
    acts = np.zeros((3, 3, 2))
    acts[2, 0, 1] = -np.inf
    with pytest.raises(ValueError, match=r"action for copy 2, agent_0 is not finite"):
        venv.step(acts)
    assert np.array_equal(venv.state(), state)


@pytest.mark.parametrize("accelerator", ["numba", "numpy"])
def test_returned_observations_and_infos_are_never_changed_later(accelerator):
    env = navigation_v0.parallel_env(accelerator=accelerator, terminate_on=None, max_steps=6)
    rng = np.random.default_rng(3)
    kept = [env.reset(seed=1)]
    snapshot = [copy.deepcopy(kept[0])]
    for _ in range(12):
        if not env.agents:
            kept.append(env.reset())
        else:
            acts = {a: rng.uniform(-8, 8, 2) for a in env.agents}
            kept.append(env.step(acts))
        snapshot.append(copy.deepcopy(kept[-1]))
        for k, s in zip(kept, snapshot, strict=True):
            assert _eq(k, s)
    obs, infos = kept[-1][0], kept[-1][-1]
    geo = env.engine.geo
    for a in env.possible_agents:
        assert not np.shares_memory(obs[a], geo.observations)
        for key in ("clearance", "violated", "violation_time", "applied_action"):
            assert not any(np.shares_memory(infos[a][key], v) for v in vars(geo).values()
                           if isinstance(v, np.ndarray))
        assert list(infos[a]) == list(INFO_KEYS)


def test_the_parallel_api_holds_on_the_compiled_path():
    parallel_api_test(navigation_v0.parallel_env(scenario=scenarios.random(4, 2, seed=3,
                                                                          dynamics="single_integrator")),
                      num_cycles=40)


def test_compiled_angle_wrap_equals_python_modulo_bit_for_bit():
    """The kernels' wrap skips ``fmod`` where its result is exact; it must equal ``(x + pi) % 2 pi - pi``."""
    from dnmpc_gym.envs._accel import _wrap

    two_pi = 2 * np.pi
    edge = [0.0, -0.0, np.pi, -np.pi, two_pi, -two_pi, np.nextafter(np.pi, 0), np.nextafter(-np.pi, 0),
            np.nextafter(np.pi, 4), np.nextafter(-np.pi, -4), 3 * np.pi, -3 * np.pi, 1e-300, -1e-300, 1e-17,
            -1e-17, np.pi - 1e-16, -np.pi - 1e-16, 1e300, -1e300, np.inf, -np.inf, np.nan]
    rng = np.random.default_rng(0)
    xs = np.concatenate([edge, rng.uniform(-10, 10, 2000), rng.normal(0, 1e3, 200),
                         np.pi + rng.normal(0, 1e-15, 200), -np.pi + rng.normal(0, 1e-15, 200)])
    for x in xs.tolist():
        ref = (x + np.pi) % two_pi - np.pi
        got = _wrap(x)
        assert (got == ref and np.signbit(got) == np.signbit(ref)) or (got != got and ref != ref), x
