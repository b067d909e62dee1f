"""A non-finite state ends its copy with the named ``numerical_error`` flag, at whichever sub-step it appears.

A user disturbance subclass returns NaN, +inf or -inf in one component of one agent at one sub-step of
one period (drawn per period: state-independent, or per sub-step: state-dependent). The copy must end in
that very step with ``numerical_error`` (every agent terminated, the penalty as reward, finite
observations), never go on silently with NaN; the other copies go on; the compiled path equals the
numpy reference bit for bit (clearances included, NaN where the reference has NaN), and copy b of the
engine equals ``parallel_env`` seeded with ``seed + b``.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import same_bits

from dnmpc_gym import scenarios
from dnmpc_gym.disturbances import Disturbance
from dnmpc_gym.envs import navigation_v0

PERIOD = 3  # the injection happens in the fourth step (period index 3)


class _BadAt(Disturbance):
    """Bounded noise, and ``bad`` at sub-step ``substep`` of period ``PERIOD`` in agent ``agent``'s component
    ``comp``, in the copies whose own stream draws below ``p`` there."""

    def __init__(self, bad: float, substep: int, agent: int, comp: int, dependent: bool, h: float, S: int,
                 p: float = 1.0) -> None:
        self.bad, self.substep, self.agent, self.comp, self.p = bad, substep, agent, comp, p
        self.state_dependent = dependent
        self.h, self.S = h, S

    def _noise(self, rng, x, w_tilde):
        n, d = np.shape(x)
        return rng.uniform(-0.5, 0.5, (n, d)) * np.asarray(w_tilde, dtype=float)[:, None] / np.sqrt(d)

    def _slot(self, t: float) -> tuple[int, int]:
        k = int(np.floor(t / self.h + 1e-9))
        return k, int(round((t - k * self.h) / (self.h / self.S)))

    def sample(self, rng, t, x, w_tilde, agent_names=()):
        w = self._noise(rng, x, w_tilde)
        k, s = self._slot(t)
        if k == PERIOD and s == self.substep and rng.random() < self.p:  # (the copy's own stream decides)
            w[self.agent, self.comp] = self.bad
        return w


SCENARIOS = {"paper": lambda: scenarios.paper(),
             "random4-integrators": lambda: scenarios.random(4, 1, seed=2, dynamics="single_integrator")}
CASES = [(bad, s, dep) for bad in (np.nan, np.inf, -np.inf) for s, dep in ((0, False), (4, True), (9, False),
                                                                           (9, True))]


@pytest.mark.parametrize("scn", sorted(SCENARIOS))
@pytest.mark.parametrize("bad, substep, dependent", CASES,
                         ids=[f"{b}-s{s}-{'dep' if d else 'period'}" for b, s, d in CASES])
def test_a_non_finite_substep_ends_the_copy_with_numerical_error(scn, bad, substep, dependent):
    sc = SCENARIOS[scn]()
    h, S = sc.sampling_time, 10
    agent, comp = sc.n_agents - 1, (2 if sc.dynamics[0].state_dim > 2 else 1)  # the heading where there is one
    runs = {}
    for acc in ("numba", "numpy"):
        env = navigation_v0.parallel_env(scenario=sc, accelerator=acc, terminate_on=None, max_steps=50,
                                         disturbance=_BadAt(bad, substep, agent, comp, dependent, h, S))
        out = [env.reset(seed=11)]
        act = {a: np.array([0.3, 0.1]) for a in env.agents}
        for k in range(PERIOD + 1):
            obs, rew, term, trunc, infos = env.step(act)
            out.append((obs, rew, term, trunc, infos, env.state()))
            ended = any(i["numerical_error"] for i in infos.values())
            assert ended == (k == PERIOD), f"{acc}: step {k}"  # this step, not later, not earlier
        assert all(term.values()) and env.agents == []
        assert all(r == -env.violation_penalty for r in rew.values())
        assert all(np.isfinite(o).all() for o in obs.values())
        assert all(np.isnan(i["mpc_cost"]) for i in infos.values())
        assert not np.isfinite(env.state()).all()  # the state is reported as it is
        runs[acc] = out
        env.reset(seed=12)  # a reset recovers
        _, _, term, _, infos = env.step(act)
        assert not any(i["numerical_error"] for i in infos.values()) and np.isfinite(env.state()).all()
    assert same_bits(runs["numba"], runs["numpy"])


@pytest.mark.parametrize("bad, substep, dependent", [(np.nan, 3, False), (np.inf, 7, True), (-np.inf, 0, True)])
def test_the_broken_copies_end_and_the_others_go_on(bad, substep, dependent):
    sc = scenarios.paper()
    B = 6
    res = {}
    for acc in ("numba", "numpy"):
        dist = _BadAt(bad, substep, 1, 0, dependent, sc.sampling_time, 10, p=0.5)
        venv = navigation_v0.vector_env(num_envs=B, scenario=sc, accelerator=acc, terminate_on=None, disturbance=dist)
        out = [venv.reset(seed=40)]
        acts = np.tile([0.3, 0.1], (B, sc.n_agents, 1))
        for _ in range(PERIOD + 2):
            out.append(venv.step(acts))
        res[acc] = out
        broken = out[PERIOD + 1][4]["final_info"]["numerical_error"][:, 0] if "final_info" in out[PERIOD + 1][4] \
            else np.zeros(B, bool)
        assert 0 < broken.sum() < B  # some copies broke, some did not
        obs, _, term, _, infos = out[PERIOD + 1]
        assert np.array_equal(term.all(axis=1), broken) and np.isfinite(obs).all()
        assert np.array_equal(infos["_final_info"], broken)
        assert np.isfinite(venv.state()).all()  # the broken copies auto-reset
        for k in range(1, PERIOD + 1):  # no copy ended before
            assert not out[k][2].any()
    assert same_bits(res["numba"], res["numpy"])
    # copy b equals parallel_env seeded with 40 + b, its ending step included
    for b in range(B):
        env = navigation_v0.parallel_env(scenario=sc, terminate_on=None,
                                         disturbance=_BadAt(bad, substep, 1, 0, dependent, sc.sampling_time, 10,
                                                            p=0.5))
        obs0, _ = env.reset(seed=40 + b)
        assert np.array_equal(np.stack([obs0[a] for a in env.possible_agents]), res["numba"][0][0][b])
        for k in range(PERIOD + 1):
            obs, rew, term, _, infos = env.step({a: np.array([0.3, 0.1]) for a in env.agents})
            vo = res["numba"][k + 1]
            assert np.array_equal([rew[a] for a in env.possible_agents], vo[1][b])
            assert np.array_equal([term[a] for a in env.possible_agents], vo[2][b])
            if not env.agents:
                assert k == PERIOD and infos["agent_0"]["numerical_error"]
                break


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_sub_step_check_equals_the_reference_on_non_finite_periods(seed):
    # random layouts (keep-out and keep-in columns, columns with nothing to check), NaN/+inf/-inf anywhere
    from dnmpc_gym.envs import _accel
    from dnmpc_gym.envs.checks import period_check

    rng = np.random.default_rng(seed)
    cases = 0
    for _ in range(40):
        N, n, S, L1 = int(rng.integers(1, 6)), int(rng.integers(2, 4)), int(rng.integers(1, 11)), int(rng.integers(0, 4))
        nx = n + 1
        T, M = N + L1, 2 * N + L1
        traj = rng.normal(0, 3, (S + 1, N * nx))
        for _ in range(int(rng.integers(0, 4))):
            traj[rng.integers(0, S + 1), rng.integers(0, N * nx)] = rng.choice([np.nan, np.inf, -np.inf])
        cidx = (np.arange(N)[None, :] * nx + np.arange(n)[:, None]).astype(np.int64)
        targets = rng.normal(0, 3, (L1, n))
        source = np.concatenate([np.arange(N), np.arange(N), N + np.arange(L1)]).astype(np.int64)
        sign = np.where(rng.random(M) < 0.3, -1.0, 1.0)
        offset = rng.normal(0, 2, (N, M))
        offset[rng.random((N, M)) < 0.2] = np.inf
        starts = np.array([0, N, 2 * N, M], dtype=np.int64)
        ends = np.array([N, 2 * N, M - 1, M], dtype=np.int64) if L1 else np.array([N, 2 * N, 2 * N, M], np.int64)
        party = source.copy()
        ref = period_check(traj, cidx, targets, offset, sign, source, starts, ends, party)
        D, P = np.empty((N, T)), np.empty((n, N))
        got = _accel.period_check(traj, cidx, targets, offset, sign, source, starts, ends, party, D, P)
        for k, (x, y) in enumerate(zip((*got, D, P), ref, strict=True)):
            if k < 4:  # clearances (one positive NaN), sub-steps, parties, finiteness: bit for bit
                assert same_bits(np.asarray(x), np.asarray(y)), f"output {k}"
            else:  # the scratch distances and positions the observations read (NaN payloads may differ)
                assert np.array_equal(x, y, equal_nan=True), f"output {k}"
        cases += not ref[3]
    assert cases > 10  # non-finite periods were checked
