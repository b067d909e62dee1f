"""The compiled step with the continuous check computes of the sub-step check only what is still read
(finiteness, the last sub-step's distances and positions): every output of every step, infos and violation
records included, equals the numpy reference (which runs the whole sub-step check) on episodes with
violations, resets and copies whose period is not finite."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import same_bits

from dnmpc_gym import scenarios
from dnmpc_gym.disturbances import Disturbance
from dnmpc_gym.envs import _accel, _ct_core, navigation_v0
from dnmpc_gym.envs._laststep import continuous_finite, last_substep_into
from dnmpc_gym.envs.engine import Engine


class _SometimesBroken(Disturbance):
    """A user model inside the ball that now and then returns NaN (or inf, ``bad``) for a whole period of a
    copy (drawn from the copy's own stream), or with ``partial`` in one component at one sub-step."""

    state_dependent = False

    def __init__(self, p: float, bad: float = np.nan, partial: bool = False) -> None:
        self.p, self.bad, self.partial = p, bad, partial

    def sample(self, rng, t, x, w_tilde, agent_names=()):
        n, d = np.shape(x)
        return rng.uniform(-0.5, 0.5, (n, d)) * np.asarray(w_tilde, dtype=float)[:, None] / np.sqrt(d)

    def sample_period(self, rng, times, x, w_tilde, agent_names=()):
        w = super().sample_period(rng, times, x, w_tilde, agent_names)
        if rng.random() < self.p:
            if self.partial:
                w[rng.integers(1, w.shape[0]), rng.integers(w.shape[1]), rng.integers(w.shape[2])] = self.bad
            else:
                w[...] = self.bad
        return w


def _geometry(venv) -> tuple:
    e = venv.engine
    g = e.geo
    return (g.clearance.copy(), g.first_substep.copy(), g.other.copy(), g.violation_time.copy(), g.finite.copy(),
            g.spec_rows.copy(), e.episode_violations.copy(), e.X.copy(), e.t.copy())


CASES = {
    "paper": ({"scenario": "paper"}, 30.0, None),
    "paper-no-term": ({"scenario": "paper", "terminate_on": None, "max_steps": 9}, 30.0, None),
    "random5-unicycles": ({"scenario": scenarios.random(5, 2, seed=1), "max_steps": 12}, 8.0, None),
    "random8-integrators": ({"scenario": scenarios.random(8, 2, seed=4, dynamics="single_integrator"),
                             "terminate_on": "agents", "max_steps": 10}, 8.0, None),
    "paper-broad-phase": ({"scenario": "paper", "terminate_on": None, "max_steps": 9}, 30.0, 2),
}


@pytest.mark.parametrize("bad", [np.nan, np.inf], ids=["nan", "inf"])
@pytest.mark.parametrize("case", sorted(CASES))
def test_every_output_equals_the_reference_with_violations_and_non_finite_copies(case, bad):
    kw, scale, pairs_from = CASES[case]
    runs = []
    for acc in ("numba", "numpy"):
        venv = navigation_v0.vector_env(num_envs=7, accelerator=acc, disturbance=_SometimesBroken(0.03, bad), **kw)
        if pairs_from is not None and acc == "numba":
            venv.engine.pair_control[0] = pairs_from  # the broad phase's per-copy path, even at N = 3
        assert venv.engine.continuous_time
        rng = np.random.default_rng(3)
        out = [venv.reset(seed=21), _geometry(venv)]
        for _ in range(25):
            acts = rng.uniform(-1, 1, (7, venv.num_agents, 2)) * scale
            out.append(venv.step(acts))
            out.append(_geometry(venv))
        runs.append(out)
    fast, ref = runs
    assert fast[0][0].shape == ref[0][0].shape
    for k, (x, y) in enumerate(zip(fast, ref, strict=True)):
        assert same_bits(x, y), f"entry {k} differs"
    steps = fast[2::2]
    numerr = sum(int(s[4]["final_info"]["numerical_error"].sum()) for s in steps if "final_info" in s[4])
    violated = sum(int(s[4]["violated"].sum()) + (int(s[4]["final_info"]["violated"].sum())
                                                  if "final_info" in s[4] else 0) for s in steps)
    assert numerr > 0 and violated > 0  # both paths of the check were exercised
    mixed = [o[4]["_final_info"] & o[4]["final_info"]["numerical_error"].any(axis=1) for o in steps
             if "final_info" in o[4]]
    assert any(0 < m.sum() < 7 for m in mixed)  # steps where some copies end non-finite and others go on


def test_parallel_env_violation_records_equal_the_reference():
    recs = []
    for acc in ("numba", "numpy"):
        env = navigation_v0.parallel_env(scenario="paper", accelerator=acc, disturbance=_SometimesBroken(0.03),
                                         terminate_on=None, max_steps=15)
        rng = np.random.default_rng(5)
        out = [env.reset(seed=8)]
        for _ in range(40):
            if not env.agents:
                out.append(env.reset())
            out.append(env.step({a: rng.uniform(-25, 25, 2) for a in env.agents}))
            out.append((env.state(), env.last_violations, env.episode_violations))
        recs.append(out)
    for x, y in zip(*recs, strict=True):
        assert same_bits(x, y)
    assert any(isinstance(o, tuple) and len(o) == 5 and any(i["numerical_error"] for i in o[4].values())
               for o in recs[0])
    records = [r[1] for r in recs[0] if isinstance(r, tuple) and len(r) == 3]
    assert any(any(v for v in r.values()) for r in records)  # violations were recorded


def test_an_ended_copy_stepped_again_takes_the_whole_sub_step_check():
    # without auto-reset a copy that ended non-finite starts its next period from a non-finite state: the
    # continuous check skips it and the sub-step check's answers stand, as on the reference path
    engines = [Engine(scenarios.paper(), num_envs=3, accelerator=a, autoreset=False, terminate_on=None,
                      disturbance=_SometimesBroken(0.2)) for a in ("numba", "numpy")]
    for e in engines:
        e.reset(seeds=[1, 2, 3])
    rng = np.random.default_rng(0)
    for k in range(12):
        U = np.ascontiguousarray(rng.uniform(-4, 4, engines[0].U.shape))
        outs = [e.step(U) for e in engines]
        assert same_bits(outs[0], outs[1]), f"step {k}"
        for key in ("clearance", "first_substep", "other", "violation_time", "observations", "finite"):
            assert same_bits(getattr(engines[0].geo, key), getattr(engines[1].geo, key)), f"step {k}: {key}"
    assert not engines[0].geo.finite.any()


@pytest.mark.parametrize("n, S, L1", [(1, 1, 0), (2, 10, 3), (3, 4, 1), (2, 1, 5)])
def test_last_substep_equals_the_sub_step_checks_positions_and_distances(n, S, L1):
    rng = np.random.default_rng(n * 100 + S)
    N, nx = 4, n + 1
    traj = rng.normal(0, 3, (2, S + 1, N * nx))
    cidx = (np.arange(N)[None, :] * nx + np.arange(n)[:, None]).astype(np.int64)
    targets = rng.normal(0, 3, (L1, n))
    M = N + L1
    offset = rng.normal(0, 1, (N, M))
    sign = np.ones(M)
    source = np.arange(M, dtype=np.int64)
    starts = np.array([0, N, N, M], dtype=np.int64)
    ends = np.array([N, N, M, M], dtype=np.int64)
    party = source.copy()
    D_ref, P_ref = np.empty((N, N + L1)), np.empty((n, N))
    _accel.period_check_into(traj[1], cidx, targets, offset, sign, source, starts, ends, party, D_ref, P_ref,
                             np.empty((S + 2, N, N + L1)), np.empty((4, N)), np.empty((4, N), np.int64),
                             np.empty((4, N), np.int64))
    D, P = np.full_like(D_ref, np.nan), np.full_like(P_ref, np.nan)
    last_substep_into(traj, 1, cidx, targets, D, P)
    assert D.tobytes() == D_ref.tobytes() and P.tobytes() == P_ref.tobytes()
    # hand-computed: agent 0 to agent 1 and to the first target at the period's end
    p = traj[1, S].reshape(N, nx)[:, :n]
    assert np.isclose(D[0, 1], np.linalg.norm(p[0] - p[1])) and (L1 == 0 or np.isclose(D[0, N],
                                                                                      np.linalg.norm(p[0] - targets[0])))


def test_continuous_finite_is_the_continuous_checks_own_test():
    rng = np.random.default_rng(2)
    traj, U, W = rng.normal(size=(3, 5, 6)), rng.normal(size=(3, 4)), rng.normal(size=(3, 4, 6))
    cases = 0
    for arr, where in [(traj, (1, 0, 2)), (traj, (1, 4, 5)), (U, (1, 3)), (W, (1, 3, 0)), (W, (1, 0, 5))]:
        for bad in (np.nan, np.inf, -np.inf):
            t, u, w = traj.copy(), U.copy(), W.copy()
            {id(traj): t, id(U): u, id(W): w}[id(arr)][where] = bad
            for j in range(3):
                assert continuous_finite(t, u, w, j) == _ct_core._finite(t, u, w, j) == (j != 1)
                cases += 1
    assert cases == 45


@pytest.mark.parametrize("partial", [False, True], ids=["whole-period", "one-entry"])
def test_non_finite_clearance_equals_the_reference(partial):
    runs = []
    for acc in ("numba", "numpy"):
        venv = navigation_v0.vector_env(num_envs=5, scenario="paper", accelerator=acc,
                                        disturbance=_SometimesBroken(0.2, partial=partial))
        rng = np.random.default_rng(1)
        venv.reset(seed=4)
        runs.append([venv.step(rng.uniform(-1, 1, (5, 3, 2)) * 20) for _ in range(10)])
    assert any("final_info" in o[4] and o[4]["final_info"]["numerical_error"].any() for o in runs[0])
    assert same_bits(*runs)
