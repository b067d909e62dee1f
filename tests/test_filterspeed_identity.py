"""The fast paths of PPO + the safety filter take the decisions of their definitions, bit for bit.

Each fast path (the actor's direct layer calls, the vectorised body-frame rotation, the residual
policy on one array, the pair margins kept per round on the published plans) is compared with
its definition written out here as it was before (the per-vector rotation, the module calls, the
per-slot margin of ``_slot_data``): per step, the proposed and applied actions, the intervention
flags and every filter info, with ``np.array_equal``; and the episode's metrics.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
torch = pytest.importorskip("torch")

from conftest import greedy_unicycle_policy, records_equal  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

from dnmpc_gym import scenarios  # noqa: E402
from dnmpc_gym.controllers import exchange  # noqa: E402
from dnmpc_gym.controllers.ocp import FAR  # noqa: E402
from dnmpc_gym.envs import navigation_v0  # noqa: E402
from dnmpc_gym.envs.actions import action_box  # noqa: E402
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper  # noqa: E402
from dnmpc_gym.rollout import rollout  # noqa: E402
from dnmpc_gym.training import fast_actor, mixed_shapes, policies  # noqa: E402
from dnmpc_gym.training.mixed_shapes import ObservationPadding  # noqa: E402
from dnmpc_gym.training.normalization import ObservationNormalizer  # noqa: E402
from dnmpc_gym.training.policies import SB3Policy  # noqa: E402
from dnmpc_gym.training.residual import PotentialFieldPrior, residual_action  # noqa: E402

PAD = ObservationPadding(n_max=6, l_max=4, own_width=7, position_dim=2, time_feature=True, ego_frame=True)


class _Padded(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(-np.inf, np.inf, (PAD.width,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(PAD.width, np.float32), {}

    def step(self, action):
        return np.zeros(PAD.width, np.float32), 0.0, True, False, {}


def _residual_policy(seed: int = 0) -> SB3Policy:
    """A residual PPO policy on the random preset's padding, weights moved off the initialisation."""
    torch.manual_seed(seed)
    model = PPO("MlpPolicy", _Padded(), seed=seed, device="cpu", policy_kwargs={"net_arch": [64, 64]})
    with torch.no_grad():
        for p in model.policy.parameters():
            p.add_(0.1 * torch.randn_like(p))
    rng = np.random.default_rng(seed)
    vecnorm = ObservationNormalizer(rng.normal(0.0, 0.2, PAD.width), rng.uniform(0.5, 2.0, PAD.width), 10.0, 1e-8,
                                    True)
    prior = PotentialFieldPrior(PAD, {"v_max": 1.5, "action_limit": 2.0})
    return SB3Policy.from_model(model, vecnorm=vecnorm, action_limit=2.0, padding=PAD, prior=prior)


# -- the definitions, as they were --------------------------------------------------------------
def _to_ego_definition(self: ObservationPadding, out: np.ndarray) -> None:
    c, s = out[:, 2].astype(np.float64), out[:, 3].astype(np.float64)

    def rot(col: int) -> None:
        x, y = out[:, col].astype(np.float64), out[:, col + 1].astype(np.float64)
        out[:, col], out[:, col + 1] = c * x + s * y, -s * x + c * y

    rest = (self.own - 7) // 2
    rot(0)
    rot(4 + rest)
    Km, n = self.n_max - 1, self.n
    for k in range(Km):
        rot(self.own + k * (n + 2))
    d = self.own + Km * (n + 2) + Km
    for k in range(self.l_max):
        rot(d + k * (n + 1))
    ob = out[:, d : d + self.l_max * (n + 1)].reshape(len(out), self.l_max, n + 1)
    order = np.argsort(ob[:, :, n], axis=1, kind="stable")
    out[:, d : d + self.l_max * (n + 1)] = np.take_along_axis(ob, order[:, :, None], axis=1).reshape(len(out), -1)


def _policy_definition(self: SB3Policy, observations, env):
    agents = [a for a in env.unwrapped.possible_agents if a in observations and a in env.agents]
    padded = self.padding.pad_dict({a: observations[a] for a in agents}, env)
    obs = np.stack([padded[a] for a in agents]).astype(np.float32)
    res, _ = self.model.predict(self.vecnorm.normalize_obs(obs), deterministic=True)  # SB3's own predict
    high = np.stack([action_box(env, a, self.action_limit) for a in agents])
    act = residual_action(self.prior, obs, np.clip(np.asarray(res, float), -1.0, 1.0), high)
    return {a: act[k] for k, a in enumerate(agents)}


def _slot_data_definition(self, i, positions, t, published, tube=True, tube_until=None):
    ocp = self.ocps[i]
    S, P, n = ocp.slots, ocp.n_points, self.n
    nb = self._neighbourhood(positions)
    cand, _, neigh = nb.seen(i)
    if len(cand) > S and tube and tube_until is None:
        self.slot_overflows += 1
    chosen = cand[:S]
    unseen = nb.n_unseen(i) > 0 or nb.n_unseen_by(i) > 0 or len(cand) > S
    on = np.ones(P, dtype=bool) if tube_until is None else ocp.point_times <= tube_until + 1e-9
    if not tube:
        on[:] = False
    q = np.zeros((S, P + 1, n))
    q[:] = positions[i] + FAR
    b_out = np.zeros((S, P + 1))
    b_in = np.full((S, P + 1), 10 * FAR)
    times = np.concatenate([[t], t + ocp.point_times])
    eps = self.scenario.margin
    for s, j in enumerate(chosen):
        plan = published[j]
        if plan is None:
            q[s] = positions[j]
            age = 0.0
            arc = self._arc_deviation(j, plan, times)
        else:
            pred, arc = self._plan_at(j, plan, times)
            q[s] = pred + (positions[j] - pred[0])
            age = t - float(plan.times[0])
        arc_at = arc + np.concatenate([arc[1:], [0.0]])
        margin = np.concatenate([[arc[0]], eps + arc_at + np.where(on, self.other_tube(j, age, plan), 0.0)])
        out, keep_in = self.cs.pair_bounds(i, j, margin)
        b_out[s] = out
        if neigh[s]:
            b_in[s] = keep_in
    return q, b_out, b_in, unseen, chosen


def _definitions(monkeypatch) -> None:
    monkeypatch.setattr(mixed_shapes.ObservationPadding, "_to_ego", _to_ego_definition)
    monkeypatch.setattr(policies.SB3Policy, "__call__", _policy_definition)
    monkeypatch.setattr(exchange.PlanExchange, "_slot_data", _slot_data_definition)
    monkeypatch.setattr(fast_actor, "_direct_layers", lambda policy: None)


# -- the pieces -----------------------------------------------------------------------------------
def test_vectorised_rotation_equals_the_per_vector_definition() -> None:
    rng = np.random.default_rng(4)
    for M in (1, 3, 6):
        out = rng.normal(0.0, 3.0, (M, PAD.width)).astype(np.float32)
        th = rng.uniform(-np.pi, np.pi, M)
        out[:, 2], out[:, 3] = np.cos(th), np.sin(th)
        ref = out.copy()
        _to_ego_definition(PAD, ref)
        PAD._to_ego(out)
        assert np.array_equal(out, ref)
        assert not np.array_equal(ref[:, :2], out[:, :2] * 0)  # rotated values compared, not zeros


def test_direct_actor_layers_are_used_and_hooks_send_it_back_to_the_modules() -> None:
    policy = _residual_policy()
    actor = policy.actor
    assert actor._layers is not None and [k for k, _ in actor._layers] == ["linear", "tanh", "linear", "tanh",
                                                                          "linear"]
    obs = np.random.default_rng(1).normal(0.0, 2.0, (6, PAD.width)).astype(np.float32)
    ref, _ = policy.model.predict(obs, deterministic=True)
    assert np.array_equal(actor.predict(obs)[0], ref)
    calls = []
    handle = policy.model.policy.action_net.register_forward_hook(lambda m, i, o: calls.append(1))
    try:
        assert np.array_equal(actor.predict(obs)[0], ref)
        assert calls == [1]  # called as a module: the hook ran
    finally:
        handle.remove()
    actor.predict(obs)
    assert calls == [1]


def test_residual_policy_on_one_array_equals_the_dict_composition() -> None:
    policy = _residual_policy(2)
    for seed in (555000, 555001):
        from dnmpc_gym.training.presets import random_team

        env = navigation_v0.parallel_env(scenario=random_team(seed), disturbance="ball")
        obs, _ = env.reset(seed=seed)
        for _ in range(25):
            if not env.agents:
                break
            got, ref = policy(obs, env), _policy_definition(policy, obs, env)
            assert list(got) == list(ref)
            assert all(np.array_equal(got[a], ref[a]) for a in got)
            obs, *_ = env.step(got)


# -- whole episodes behind the filter -------------------------------------------------------------
def _episode(scenario, disturbance, policy, seed, steps):
    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=scenario, disturbance=disturbance), policy=policy)
    record = []
    driver = policy if isinstance(policy, SB3Policy) else (lambda obs, env: policy(obs))  # the rollout's protocol
    ep = rollout(env, driver, seed=seed, max_steps=steps,
                 on_step=lambda e, rec, infos: record.append({a: infos[a]["safety_filter"] for a in sorted(infos)}))
    return ep, record, env.episode_stats()


@pytest.mark.parametrize("case", ["residual_ball", "callable_paper"])
def test_filtered_episode_takes_the_decisions_of_the_definitions(monkeypatch, case) -> None:
    from dnmpc_gym.training.presets import random_team

    if case == "residual_ball":
        args = (random_team(555003), "ball")  # a team of 4 whose filter holds first inputs (held solves)
        make = lambda: _residual_policy(3)  # noqa: E731
    else:
        args = (scenarios.paper(), "paper")
        make = lambda: greedy_unicycle_policy  # noqa: E731
    fast, fast_rec, fast_stats = _episode(*args, make(), seed=7, steps=45)
    with monkeypatch.context() as m:
        _definitions(m)
        ref, ref_rec, ref_stats = _episode(*args, make(), seed=7, steps=45)
    assert fast.length == ref.length == 45
    assert np.array_equal(fast.actions, ref.actions) and np.array_equal(fast.applied, ref.applied)
    assert np.array_equal(fast.interventions, ref.interventions)
    assert np.array_equal(fast.states, ref.states) and np.array_equal(fast.mpc_cost, ref.mpc_cost)
    assert records_equal(fast_rec, ref_rec)
    counts = [k for k in fast_stats if "ms" not in k and not k.endswith("_s")]  # not the wall times
    assert records_equal({k: fast_stats[k] for k in counts}, {k: ref_stats[k] for k in counts})
    assert np.ptp(fast.actions) > 0.1  # moving agents compared


def test_slot_data_with_kept_margins_equals_the_definition() -> None:
    """Every agent's slot data against the plans of a filtered round, in the order the round and its check ask
    for them (the tube everywhere, then until h, then none), at the round's time and one period later."""
    from dnmpc_gym.training.presets import random_team

    env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=random_team(555001), disturbance="ball"),
                              policy=greedy_unicycle_policy)
    rollout(env, lambda obs, e: greedy_unicycle_policy(obs), seed=3, max_steps=12)
    sf = env.filter
    h = sf.scenario.sampling_time
    states = sf.split_state(env.unwrapped.state())
    positions = np.array([x[: sf.n] for x in states])
    t = float(env.unwrapped.t)
    compared = 0
    for when in (t, t + h):
        for kw in ({}, {"tube_until": h}, {"tube": False}):
            for i in range(sf.scenario.n_agents):
                got = sf._slot_data(i, positions, when, sf.plans, **kw)
                ref = _slot_data_definition(sf, i, positions, when, sf.plans, **kw)
                for a, b in zip(got[:3], ref[:3], strict=True):
                    assert np.array_equal(a, b)
                assert got[3] == ref[3] and np.array_equal(got[4], ref[4])
                compared += len(got[4])
    assert compared >= 12  # slots with published plans compared
