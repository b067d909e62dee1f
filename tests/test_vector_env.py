"""vector_env: copy b equals parallel_env seeded s + b (bit for bit, with auto-resets), numpy == numba,
fixed info keys/shapes, bad input, non-finite states, seeds, normalised actions, copies' RNG streams."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest
from conftest import ACCELERATORS

from dnmpc_gym import scenarios
from dnmpc_gym.disturbances import Disturbance
from dnmpc_gym.envs import _accel, navigation_v0
from dnmpc_gym.envs.checks import period_check as period_check_numpy
from dnmpc_gym.envs.infos import INFO_KEYS

CASES = {
    "paper": {"scenario": "paper"},
    "paper-no-term": {"scenario": "paper", "terminate_on": None, "max_steps": 7},
    "random": {"scenario": "random", "random_kwargs": {"n_agents": 3, "n_obstacles": 1}, "max_steps": 9},
    "random-3d": {"scenario": "random", "random_kwargs": {"n_agents": 4, "n_obstacles": 2, "dim": 3},
                  "terminate_on": "agents", "max_steps": 8},
    "random10-ball": {"scenario": scenarios.random(10, 2, seed=0), "terminate_on": None, "max_steps": 5},
}


def _actions(rng, venv, scale):
    """Random actions (B, N, m): a third of them outside the input ball (projected)."""
    hi = venv.single_action_space.high
    shape = (venv.num_envs, venv.num_agents, hi.size)
    return rng.uniform(-1, 1, shape) * hi * scale


def _eq(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and a.dtype == b.dtype and np.array_equal(a, b)


@pytest.mark.parametrize("case", sorted(CASES))
def test_copy_b_equals_parallel_env_with_seed_s_plus_b(case):
    kw = CASES[case]
    B, seed, steps = 3, 11, 40
    venv = navigation_v0.vector_env(num_envs=B, **kw)
    envs = [navigation_v0.parallel_env(**kw) for _ in range(B)]
    obs, infos = venv.reset(seed=seed)
    names = venv.possible_agents
    ref = [e.reset(seed=seed + b) for b, e in enumerate(envs)]
    for b in range(B):
        assert _eq(obs[b], np.stack([ref[b][0][a] for a in names]))
        for k in INFO_KEYS:
            assert _eq(infos[k][b], np.array([ref[b][1][a][k] for a in names])), k
    rng = np.random.default_rng(0)
    resets = 0
    for _ in range(steps):
        acts = _actions(rng, venv, 1.4)
        obs, rew, term, trunc, infos = venv.step(acts)
        for b, e in enumerate(envs):
            o, r, te, tr, inf = e.step({a: acts[b, i] for i, a in enumerate(names)})
            assert _eq(rew[b], np.array([r[a] for a in names]))
            assert _eq(term[b], np.array([te[a] for a in names])) and _eq(trunc[b], np.array([tr[a] for a in names]))
            if te[names[0]] or tr[names[0]]:
                resets += 1
                assert infos["_final_obs"][b] and infos["_final_info"][b]
                assert _eq(infos["final_obs"][b], np.stack([o[a] for a in names]))
                for k in INFO_KEYS:
                    assert _eq(infos["final_info"][k][b], np.array([inf[a][k] for a in names])), k
                o, inf = e.reset()  # unseeded: the copy's own stream continues, as the auto-reset does
            else:
                assert "_final_obs" not in infos or not infos["_final_obs"][b]
            assert _eq(obs[b], np.stack([o[a] for a in names]))
            for k in INFO_KEYS:
                assert _eq(infos[k][b], np.array([inf[a][k] for a in names])), k
            assert _eq(venv.state()[b], e.state())
        if case == "random":
            for b, e in enumerate(envs):
                assert venv.engine.scenarios[b] == e.scenario
    assert resets >= 3  # the comparison went through auto-resets


@pytest.mark.parametrize(
    "kw",
    [
        {"scenario": "paper"},
        {"scenario": scenarios.random(5, 3, seed=2), "terminate_on": None},
        {"scenario": scenarios.random(4, 2, seed=1, dim=3), "terminate_on": None},
        {"scenario": scenarios.random(3, 0, seed=5)},
        {"scenario": "random", "random_kwargs": {"n_agents": 4, "n_obstacles": 2}, "max_steps": 6},
    ],
    ids=["paper", "random5", "random3d", "no-obstacles", "random-per-copy"],
)
def test_numpy_and_numba_engines_are_bit_identical(kw):
    runs = []
    for acc in ("numba", "numpy"):
        venv = navigation_v0.vector_env(num_envs=4, accelerator=acc, **kw)
        rng = np.random.default_rng(1)
        out = [venv.reset(seed=3)]
        for _ in range(20):
            out.append(venv.step(_actions(rng, venv, 1.5)))  # includes projected actions
            out.append(venv.state())
        runs.append(out)
    viol = 0
    for x, y in zip(*runs, strict=True):
        _assert_same(x, y)
        if isinstance(x, tuple) and len(x) == 5:
            viol += int(x[4]["violated"].sum())
    assert viol > 0 or kw.get("terminate_on", "any") == "any"


def _assert_same(x, y):
    if isinstance(x, dict):
        assert x.keys() == y.keys()
        for k in x:
            _assert_same(x[k], y[k])
    elif isinstance(x, (tuple, list)):
        assert len(x) == len(y)
        for a, b in zip(x, y, strict=True):
            _assert_same(a, b)
    else:
        assert _eq(x, y)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_period_check_numpy_equals_numba(accelerator):
    sc = scenarios.random(5, 3, seed=4)
    venv = navigation_v0.vector_env(num_envs=1, scenario=sc, accelerator=accelerator)
    eng = venv.engine
    lay = sc.constraint_set().layout()
    cidx = eng._team_args[0]
    rng = np.random.default_rng(2)
    for _ in range(20):
        traj = np.repeat(eng.params.start[0][None], 11, axis=0) + np.cumsum(rng.normal(0, 0.4, (11, eng.nxt)), 0)
        ref = period_check_numpy(traj, cidx, lay.targets, lay.offset, lay.sign, lay.source, lay.starts, lay.ends,
                                 lay.party)
        T = sc.n_agents + len(sc.obstacles) + 1
        D_last, P = np.empty((sc.n_agents, T)), np.empty((2, sc.n_agents))
        got = _accel.period_check(traj, cidx, lay.targets, lay.offset, lay.sign, lay.source, lay.starts, lay.ends,
                                  lay.party, D_last, P)
        for a, b in zip(ref[:4], got, strict=True):
            assert _eq(np.asarray(a), np.asarray(b))
        assert _eq(ref[4], D_last) and _eq(ref[5], P)
        # against ConstraintSet.clearances at the checked sub-steps, by spec
        pos = traj[1:, cidx].transpose(0, 2, 1)
        cl = sc.constraint_set().clearances(pos)
        for k, (c, _) in enumerate(cl.values()):
            np.testing.assert_allclose(ref[0][k], c.min(axis=0), atol=1e-12)


def test_spaces_state_and_info_shapes():
    venv = navigation_v0.vector_env(num_envs=5, scenario="paper", terminate_on=None)
    obs, infos = venv.reset(seed=0)
    B, N = 5, 3
    W = venv.single_observation_space.shape[0]
    assert obs.shape == (B, N, W) and obs.dtype == np.float32
    assert venv.observation_space.shape == (B, N, W) and venv.action_space.shape == (B, N, 2)
    assert venv.state().shape == (B, venv.state_dim) == (B, 10)
    shapes = {k: (np.asarray(v).shape, np.asarray(v).dtype) for k, v in infos.items()}
    assert set(infos) == set(INFO_KEYS)
    for _ in range(3):
        obs, rew, term, trunc, infos = venv.step(np.zeros((B, N, 2)))
        assert rew.shape == term.shape == trunc.shape == (B, N)
        assert {k: (np.asarray(v).shape, np.asarray(v).dtype) for k, v in infos.items()} == shapes
    assert shapes["clearance"][0] == (B, N, 4) and shapes["violated"] == ((B, N, 4), np.dtype(bool))
    assert venv.metadata["autoreset_mode"].name == "SAME_STEP"


def test_parallel_infos_same_keys_numbers_and_arrays_only():
    env = navigation_v0.parallel_env(scenario=scenarios.random(3, 1, seed=0), terminate_on=None)
    _, infos0 = env.reset(seed=0)
    _, _, _, _, infos1 = env.step({a: env.action_space(a).sample() for a in env.agents})
    for i0, i1 in zip(infos0.values(), infos1.values(), strict=True):
        assert list(i0) == list(i1) == list(INFO_KEYS)
        for k in i0:
            assert isinstance(i0[k], (bool, float, np.ndarray)) and type(i0[k]) is type(i1[k]), k
            assert np.shape(i0[k]) == np.shape(i1[k])


def test_bad_actions_name_the_copy_and_the_agent():
    venv = navigation_v0.vector_env(num_envs=3, scenario="paper")
    venv.reset(seed=0)
    acts = np.zeros((3, 3, 2))
    acts[2, 1, 0] = np.nan
    with pytest.raises(ValueError, match=r"action for copy 2, agent_1 is not finite"):
        venv.step(acts)
    with pytest.raises(ValueError, match=r"actions have shape \(3, 2\), expected \(3, 3, 2\)"):
        venv.step(np.zeros((3, 2)))
    acts = np.zeros((3, 3, 2))
    acts[1, 0] = [30.0, 0.0]
    _, _, _, _, infos = venv.step(acts)
    assert infos["action_projected"][1, 0] and infos["action_projected"].sum() == 1
    np.testing.assert_allclose(infos["applied_action"][1, 0], [15.0, 0.0])


class _NaNAfter(Disturbance):
    """A broken user model: NaN from t = 0.25 s on."""

    state_dependent = False

    def sample(self, rng, t, x, w_tilde, agent_names=()):
        return np.full_like(x, np.nan if t >= 0.25 else 0.0)


@pytest.mark.parametrize("accelerator", ACCELERATORS)
def test_non_finite_state_ends_the_copy_with_numerical_error(accelerator):
    env = navigation_v0.parallel_env(scenario="paper", disturbance=_NaNAfter(), terminate_on=None,
                                     accelerator=accelerator)
    env.reset(seed=0)
    zero = {a: np.array([1.0, 0.0]) for a in env.agents}
    for _ in range(2):
        _, _, term, _, infos = env.step(zero)
        assert not any(term.values()) and not infos["agent_0"]["numerical_error"]
    obs, rew, term, _, infos = env.step(zero)
    assert all(term.values()) and env.agents == []
    assert all(i["numerical_error"] for i in infos.values())
    assert rew["agent_0"] == -env.violation_penalty and np.isnan(infos["agent_0"]["mpc_cost"])
    assert all(np.isfinite(o).all() for o in obs.values())
    venv = navigation_v0.vector_env(num_envs=2, scenario="paper", disturbance=_NaNAfter(), terminate_on=None,
                                    accelerator=accelerator)
    venv.reset(seed=0)
    for _ in range(3):
        obs, rew, term, _, infos = venv.step(np.tile([1.0, 0.0], (2, 3, 1)))
    assert term.all() and infos["final_info"]["numerical_error"].all() and np.isfinite(obs).all()
    assert np.isfinite(venv.state()).all()  # auto-reset to the start


def test_numpy_integer_seeds_and_bad_seeds_leave_the_env_unchanged():
    env = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 3})
    a = env.reset(seed=np.int64(3))
    b = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 3}).reset(seed=3)
    assert _eq(a[0]["agent_0"], b[0]["agent_0"])
    env.step({ag: np.zeros(2) for ag in env.agents})
    before = (env.state().copy(), env.scenario, list(env.agents), env.engine.rngs[0].bit_generator.state)
    for bad in ("3", 1.5, -1, True):
        with pytest.raises((TypeError, ValueError), match=r"seed must be"):
            env.reset(seed=bad)
    assert _eq(env.state(), before[0]) and env.scenario is before[1] and env.agents == before[2]
    assert env.engine.rngs[0].bit_generator.state == before[3]
    venv = navigation_v0.vector_env(num_envs=2, scenario="paper")
    venv.reset(seed=np.uint8(4))
    with pytest.raises(ValueError, match=r"seed must be a non-negative integer, got -2"):
        venv.reset(seed=-2)


def test_normalized_actions_map_the_box_onto_the_input_ball():
    env = navigation_v0.parallel_env(scenario="paper", normalize_actions=True, terminate_on=None)
    env.reset(seed=0)
    sp = env.action_space("agent_0")
    assert np.all(sp.low == -1.0) and np.all(sp.high == 1.0)
    acts = {"agent_0": np.array([1.0, 0.0]), "agent_1": np.array([0.3, -0.4]), "agent_2": np.array([1.0, 1.0])}
    _, _, _, _, infos = env.step(acts)
    np.testing.assert_allclose(infos["agent_0"]["applied_action"], [15.0, 0.0])
    np.testing.assert_allclose(infos["agent_1"]["applied_action"], [4.5, -6.0])
    assert not infos["agent_1"]["action_projected"] and infos["agent_2"]["action_projected"]
    np.testing.assert_allclose(infos["agent_2"]["applied_action"], [15 / np.sqrt(2)] * 2)
    venv = navigation_v0.vector_env(num_envs=2, scenario="paper", normalize_actions=True)
    venv.reset(seed=0)
    _, _, _, _, vinf = venv.step(np.stack([np.stack([acts[a] for a in venv.possible_agents])] * 2))
    np.testing.assert_array_equal(vinf["applied_action"][1, 2], infos["agent_2"]["applied_action"])


def test_observations_are_clipped_into_honest_bounds_far_away():
    venv = navigation_v0.vector_env(num_envs=2, scenario="paper", terminate_on=None, max_steps=50)
    obs, _ = venv.reset(seed=0)
    sp = venv.single_observation_space
    assert np.all(sp.high[:2] == 10.0) and np.all(sp.low[2:4] == -1.0)  # r_D = 10, cos/sin
    assert np.all(sp.high < 50)  # no blanket +-50 bound
    for _ in range(30):
        obs, *_ = venv.step(np.tile([15.0, 0.0], (2, 3, 1)))  # straight out of the workspace
    assert all(sp.contains(o) for o in obs.reshape(-1, sp.shape[0]))
    assert obs[0, 0, 0] == sp.high[0]  # clipped


def test_pickled_copies_draw_their_own_streams_unless_seeded():
    sc = scenarios.random(3, 1, seed=2)  # "ball" disturbance
    venv = navigation_v0.vector_env(num_envs=2, scenario=sc, terminate_on=None)
    venv.reset()
    clones = [pickle.loads(pickle.dumps(venv)), copy.deepcopy(venv)]
    steps = [c.step(np.zeros((2, 3, 2)))[0] for c in (venv, *clones)]
    assert not _eq(steps[0], steps[1]) and not _eq(steps[1], steps[2])
    for c in (venv, *clones):
        c.reset(seed=5)
    steps = [c.step(np.zeros((2, 3, 2)))[0] for c in (venv, *clones)]
    assert _eq(steps[0], steps[1]) and _eq(steps[1], steps[2])
    # parallel env with random scenarios (what SuperSuit's copies do): different scenarios unless seeded
    env = navigation_v0.parallel_env(scenario="random", random_kwargs={"n_agents": 3})
    copies = [pickle.loads(pickle.dumps(env)) for _ in range(3)]
    for c in copies:
        c.reset()
    assert len({repr(c.scenario.to_dict()) for c in copies}) == 3


def test_memory_of_a_large_engine_is_counted():
    venv = navigation_v0.vector_env(num_envs=64, scenario=scenarios.random(10, 2, seed=0))
    nbytes = venv.engine.memory_bytes()
    assert nbytes >= venv.engine.traj.nbytes + venv.engine.geo.observations.nbytes
    assert nbytes / 64 < 200e6 / 4096  # per copy: under the 200 MB budget for 4096 copies


@pytest.mark.parametrize("d", [1, 2, 3, 4, 5, 9])
def test_compiled_ball_draws_equal_numpy_generators(d):
    from dnmpc_gym.disturbances import UniformBall
    from dnmpc_gym.envs import _pcg

    B, S, N = 9, 10, 4
    rngs = [np.random.default_rng(100 + b) for b in range(B)]
    ref = [np.random.default_rng(100 + b) for b in range(B)]
    st = np.zeros((B, 4), np.uint64)
    _pcg.load_states(rngs, np.arange(B), st)
    wt = np.random.default_rng(1).uniform(0.01, 0.3, (B, N))
    for _ in range(30):  # enough draws to take the ziggurat's rare branches too
        out = np.empty((B, S, N * d))
        _pcg.ball_period(st, wt, np.empty((B, S, N, d)), np.empty((B, S, N)), out)
        expect = [UniformBall().sample_period(ref[b], np.zeros(S), np.zeros((N, d)), wt[b]) for b in range(B)]
        assert _eq(out, np.stack(expect).reshape(B, S, -1))
    _pcg.store_states(rngs, np.arange(B), st)
    assert [r.integers(2**31) for r in rngs] == [r.integers(2**31) for r in ref]  # the streams continue alike


def _push(x, t, agent):
    """A state-dependent user disturbance (norm <= 0.05 sqrt(2) < w~ = 0.1 of the paper's agents)."""
    return 0.05 * np.array([np.sin(x[0] + t), np.cos(x[1]), 0.0])


def test_state_dependent_callable_disturbance_batched():
    runs = []
    for acc in ("numba", "numpy"):
        venv = navigation_v0.vector_env(num_envs=3, scenario="paper", disturbance=_push, terminate_on=None,
                                        accelerator=acc)
        rng = np.random.default_rng(4)
        out = [venv.reset(seed=2)]
        for _ in range(8):
            out.append(venv.step(_actions(rng, venv, 0.5)))
        runs.append(out)
    _assert_same(runs[0], runs[1])
    env = navigation_v0.parallel_env(scenario="paper", disturbance=_push, terminate_on=None)
    env.reset(seed=3)  # copy 1 of the vector env (seed 2 + 1)
    rng = np.random.default_rng(4)
    for k in range(8):
        acts = _actions(rng, venv, 0.5)
        obs, *_ = env.step({a: acts[1, i] for i, a in enumerate(env.possible_agents)})
        assert _eq(runs[0][k + 1][0][1], np.stack([obs[a] for a in env.possible_agents]))
    # the disturbance did act: the state differs from the undisturbed run
    calm = navigation_v0.parallel_env(scenario="paper", disturbance="zero", terminate_on=None)
    calm.reset(seed=3)
    rng = np.random.default_rng(4)
    for _ in range(8):
        acts = _actions(rng, venv, 0.5)
        calm.step({a: acts[1, i] for i, a in enumerate(calm.possible_agents)})
    assert not np.allclose(calm.state(), env.state())


def test_reset_template_equals_computed_reset_and_follows_a_changed_scenario():
    """Resets copy the first reset's rows while every copy has the same scenario; after ``set_scenario``
    they are computed again: every row equal to the numpy engine's, which computes each reset."""
    from dnmpc_gym.envs.engine import Engine

    sc, other = scenarios.random(4, 2, seed=11), scenarios.random(4, 2, seed=12)
    engines = [Engine(sc, 3, accelerator=acc) for acc in ("numba", "numpy")]
    for eng in engines:
        eng.reset(seeds=[5, 6, 7])
    rng = np.random.default_rng(0)
    for step in range(40):
        if step == 20:
            assert engines[0]._reset_template[0].tolist() == [True, True]  # the template was in use
            for eng in engines:
                eng.set_scenario(1, other)
        U = rng.uniform(-1.0, 1.0, (3, engines[0].nut))
        outs = [eng.step(U) for eng in engines]
        done = np.flatnonzero(outs[0]["terminated"] | outs[0]["truncated"])
        idx = done if done.size else np.array([step % 3])
        for eng in engines:
            eng.reset(idx)
        a, b = engines
        for name in ("clearance", "first_substep", "other", "violation_time", "observations", "errors",
                     "position_error", "heading_error", "spec_rows", "spec_violated", "cost", "mpc_cost"):
            assert np.array_equal(getattr(a.geo, name), getattr(b.geo, name)), (step, name)
        assert np.array_equal(a.X, b.X) and np.array_equal(a.t, b.t) and np.array_equal(a.steps, b.steps)
        assert np.array_equal(a._out["arrived"], b._out["arrived"])
    assert engines[0]._reset_template[0].tolist() == [False, False]  # per-copy scenarios: computed resets
