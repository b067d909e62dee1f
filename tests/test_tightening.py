"""The tube of an agent pair covers both agents; the certificate; tubes that must be refused.

The worst case of issue 9: every agent pushed toward its nearest neighbour with
``||w|| = w~`` (no heading component). The closed loop is re-integrated here with
an independent RK4 at 200 points per control period (the env's law: the push is
held over each of its 10 sub-steps), and every spec is checked on that dense
trajectory with the geometry written out by hand from the scenario's fields.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.controllers.tightening import (
    InvalidTighteningError,
    Tightening,
    certificate,
    make_tightening,
)
from dnmpc_gym.disturbances import Disturbance
from dnmpc_gym.envs import navigation_v0

H = 0.1  # the paper's sampling time, s


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper()


# -- the certificate, by hand ----------------------------------------------------------------------


def test_certificate_pair_band_holds_both_tubes_by_hand(paper):
    """Paper scenario, c(s) = 0.1 (e^s - 1): agent_0 solves first, so its neighbours' plans are one
    period old (c_j(h + min(s, h)) = c(0.2)); agent_1 sees agent_0's fresh plan (c(min(s, h)) = c(0.1))."""
    c = lambda s: 0.1 * np.expm1(s)  # noqa: E731
    cert = certificate(paper, "lipschitz:L=1,w=0.1", 0.6)
    assert cert["feasible"] and cert["scheme"] == "round_robin"
    for k, step in enumerate(cert["agents"][0]["steps"], start=1):
        for band in step["neighbour_band"]:
            m = 0.01 + c(k * H) + c(2 * H)
            assert band["c_other"] == pytest.approx(c(2 * H), abs=1e-12)
            assert band["lower"] == pytest.approx(0.5 + 0.5 + m, abs=1e-12)
            assert band["upper"] == pytest.approx(2.0 - m, abs=1e-12)
    for k, step in enumerate(cert["agents"][1]["steps"], start=1):
        (band,) = step["neighbour_band"]
        assert band["neighbour"] == "agent_0" and band["c_other"] == pytest.approx(c(H), abs=1e-12)
        assert band["lower"] == pytest.approx(1.01 + c(k * H) + c(H), abs=1e-12)
    # concurrent: every plan is one period old
    conc = certificate(paper, "lipschitz:L=1,w=0.1", 0.6, scheme="concurrent")
    assert conc["agents"][1]["steps"][0]["neighbour_band"][0]["c_other"] == pytest.approx(c(2 * H), abs=1e-12)
    # the goals (neighbours 1.2 m apart) stay inside the tightened set at step K
    assert cert["goal_outside_tightened_set"] == []
    assert cert["agents"][0]["largest_feasible_pair_c"] == pytest.approx((1.99 - 1.01) / 2)


@pytest.mark.parametrize("make, scheme", [(scenarios.paper, "round_robin"), (scenarios.paper, "concurrent"),
                                          (lambda: scenarios.random(6, 2, seed=3), "round_robin"),
                                          (lambda: scenarios.random(8, 3, seed=1), "colouring")])
def test_certificate_bands_are_the_per_step_pair_bounds_to_the_last_bit(make, scheme):
    """The certificate computes each neighbour's band over the K steps at once; every entry is
    ``cs.pair_bounds(i, j, eps + c + c_j)`` of that step's numbers, bit for bit, and ``empty`` is
    ``lower >= upper`` (the dynamics tube and a fixed tube)."""
    sc = make()
    cs = sc.constraint_set()
    for tube in ("dynamics", "lipschitz:L=1,w=0.1"):
        cert = certificate(sc, tube, 0.6, scheme=scheme)
        index = {a.name: k for k, a in enumerate(sc.agents)}
        checked = 0
        for i, agent in enumerate(cert["agents"]):
            for step in agent["steps"]:
                for band in step["neighbour_band"]:
                    j = index[band["neighbour"]]
                    lo, hi = cs.pair_bounds(i, j, sc.margin + step["c"] + band["c_other"])
                    assert (band["lower"], band["upper"]) == (float(lo), float(hi))
                    assert band["empty"] is (float(lo) >= float(hi))
                    checked += 1
        assert checked > 0


def test_certificate_flags_goals_outside_the_pair_tube(paper):
    """A constant tube of 0.1 m per agent: lower bound 1.01 + 0.2 = 1.21 m > the 1.2 m between the goals."""
    cert = certificate(paper, "constant:c=0.1", 0.6)
    assert cert["feasible"]  # bands [1.21, 1.79] are not empty ...
    assert {"agent": "agent_0", "neighbour": "agent_1"} in cert["goal_outside_tightened_set"]  # ... but miss the goals


@pytest.mark.parametrize(
    "spec,field",
    [("constant:c=-0.6", "c (m)"), ("constant:c=nan", "c (m)"), ("lipschitz:L=0", "L (1/s)"),
     ("lipschitz:L=1,w=-1", "w (m/s)"), ("lipschitz:L=inf", "L (1/s)"), ("constant:c=abc", "'c' needs a number"),
     ("constant:size=1", "no parameter ['size']")],
)
def test_bad_tightenings_are_refused_by_name(paper, spec, field):
    with pytest.raises(InvalidTighteningError, match=__import__("re").escape(field)):
        make_tightening(spec)
    with pytest.raises(InvalidTighteningError):
        DNMPC(paper, tightening=spec)


def test_certificate_refuses_a_tube_subclass_that_returns_nan(paper):
    class Broken(Tightening):
        def __call__(self, s, w=None):
            return np.where(np.asarray(s) > 0.3, np.nan, 0.01)

        def to_dict(self):
            return {"model": "broken"}

    with pytest.raises(InvalidTighteningError, match=r"agent_0 a tube c = .*nan.* m"):
        certificate(paper, Broken(), 0.6)


# -- the FHOCP's pair rows, by hand ------------------------------------------------------------------


def _plan_points(K: int = 6) -> np.ndarray:
    """A plan's point times after its start: 10 in the first period, 2 in each later one."""
    return np.concatenate([H / 10 * np.arange(0, 11)] + [k * H + H / 2 * np.arange(1, 3) for k in range(1, K)])


def test_slot_bounds_add_the_other_agents_tube_for_the_age_of_its_plan(paper):
    """The dynamics tube of the other agent's plan by hand (a dense quadrature of
    w s' + w int_a^(a+s') |v(sigma)| sigma dsigma, s' = min(s, h)), plus its arc's deviation from the
    plan's chords (dt^2 / 8 |v omega| of the segment holding each interval), with the FHOCPs'
    smooth |a| = sqrt(a^2 + 0.1^2) (so the bound covers the tube the other agent's own problem
    used), and column 0 (now):
    the untightened spec plus the first interval's deviation."""
    ctrl = DNMPC(paper)
    env = navigation_v0.parallel_env(scenario=paper, disturbance="zero")
    env.reset(seed=0)
    ctrl.act(env.state(), env.t)  # every agent publishes a plan at t = 0
    positions = np.array([a.start[:2] for a in paper.agents])
    w = np.sqrt(3) * 0.1  # the paper sinusoid's norm bound
    s = ctrl.ocps[0].point_times
    grid = _plan_points()
    sm = lambda a: np.hypot(a, 0.1)  # noqa: E731 - the FHOCPs' smooth |a| (dynamics.SMOOTH = 0.1)
    for t, age in ((0.0, 0.0), (H, H)):  # plans of this period, or of the one before
        q, b_out, b_in, _, chosen = ctrl._slot_data(0, positions, t, ctrl.plans)
        assert [paper.agent_names[j] for j in chosen] == ["agent_1", "agent_2"]
        assert b_out.shape == (2, len(s) + 1) and q.shape == (2, len(s) + 1, 2)
        for k, j in enumerate(chosen):
            u = ctrl.plans[j].inputs
            speed = lambda sig, u=u: sm(u[min(int(sig // H), 5), 0])  # noqa: E731
            other = []
            for sk in np.minimum(s, H):
                sig = age + (np.arange(2000) + 0.5) / 2000 * sk
                other.append(w * sk + w * float(np.sum([speed(x) * x for x in sig])) * sk / 2000)
            ends = np.concatenate([[0.0], s]) + age  # i's intervals, in the plan's own time
            arc = []
            for a, b in zip(ends[:-1], ends[1:], strict=True):
                mid = 0.5 * (a + b)
                if mid > grid[-1]:  # after the plan's end: the stop
                    arc.append(0.0)
                    continue
                seg = int(np.searchsorted(grid, mid) - 1)
                dt = grid[seg + 1] - grid[seg]
                v, om = u[min(int(mid // H), 5)]
                arc.append(dt**2 / 8 * sm(v) * sm(om))
            arc = np.array(arc)
            at = arc + np.concatenate([arc[1:], [0.0]])
            np.testing.assert_allclose(b_out[k, 0], 1.0 + arc[0], atol=1e-12)
            np.testing.assert_allclose(b_out[k, 1:], 1.0 + 0.01 + np.array(other) + at, atol=1e-6)
            np.testing.assert_allclose(b_in[k, 1:], 2.0 - 0.01 - np.array(other) - at, atol=1e-6)
            np.testing.assert_allclose(q[k, 0], positions[j], atol=1e-12)  # column 0: the measured position
    # the tube-free variant (a fallback check) keeps eps (and the arcs) only
    _, b_free, _, _, _ = ctrl._slot_data(0, positions, H, ctrl.plans, tube=False)
    _, b_tube, _, _, _ = ctrl._slot_data(0, positions, H, ctrl.plans)
    for k, j in enumerate(chosen):
        np.testing.assert_allclose(b_tube[k, 1:] - b_free[k, 1:], ctrl.other_tube(j, H, ctrl.plans[j]), atol=1e-12)
    assert np.all(b_free[:, 1:] >= 1.01) and np.all(b_free[:, 0] >= 1.0)


def test_the_model_tube_by_hand_and_fixed_tubes_that_do_not_cover_the_unicycle(paper):
    """Unicycle at constant speed v: the heading is off by at most w t, so the position by
    w s + w v s^2 / 2. lipschitz:L=1 covers that only for v <= 2 (e^s - 1 - s) / s^2 ~ 1.00 m/s
    (at s = 0.01 s), against u~ = 15: the DNMPC warns with the numbers."""
    from dnmpc_gym.controllers.tightening import DynamicsTube, TubeValidityWarning, tube_validity

    w, v = 0.2, 3.0
    s = np.array([0.05, 0.1, 0.35, 0.6])
    np.testing.assert_allclose(DynamicsTube().own(s, np.full(6, v), H, w=w), w * s + w * v * s**2 / 2, atol=1e-12)
    # plan made 0.1 s ago: heading off by w * 0.1 now, so w s' + w v ((0.1 + s')^2 - 0.1^2) / 2, held after h
    s1 = np.minimum(s, H)
    np.testing.assert_allclose(DynamicsTube().other(s, np.full(6, v), H, H, w=w),
                               w * s1 + w * v * ((H + s1) ** 2 - H**2) / 2, atol=1e-12)
    val = tube_validity(paper, "lipschitz:L=1", 0.6)
    assert not val[0]["valid"] and val[0]["gain_at_input_bound"] == 15.0
    assert val[0]["largest_valid_gain"] == pytest.approx(2 * (np.expm1(0.01) - 0.01) / 0.01**2, rel=1e-9)
    assert all(v["valid"] for v in tube_validity(paper, "dynamics", 0.6))
    with pytest.warns(TubeValidityWarning, match=r"agent_0's unicycle .* holds only for a tube gain up to 1"):
        DNMPC(paper, tightening="lipschitz:L=1")
    # the single integrator's model tube is w s: lipschitz:L=1 covers it, a constant tube does not
    sc = scenarios.random(3, n_obstacles=1, seed=1, dynamics="single_integrator")
    assert all(v["valid"] for v in tube_validity(sc, "lipschitz:L=1", 0.6))
    assert not any(v["valid"] for v in tube_validity(sc, "constant:c=0.001", 0.6))


# -- the worst case: a push toward the nearest agent -------------------------------------------------


def _toward_nearest(x: np.ndarray, w: float) -> np.ndarray:
    """``w (p_j - p_i) / |p_j - p_i|`` toward the nearest other agent j, zero heading component."""
    p = x[:, :2]
    d = p[None, :, :] - p[:, None, :]
    n = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(n, np.inf)
    j = np.argmin(n, axis=1)
    out = np.zeros_like(x)
    idx = np.arange(len(x))
    out[:, :2] = w * d[idx, j] / n[idx, j][:, None]
    return out


def _turn_toward_nearest(x: np.ndarray, w: float, split: float = 1.0) -> np.ndarray:
    """A push this package does not ship: ``split`` of the norm on the heading rate, turning each
    agent toward its nearest other agent, the rest sideways toward it (perpendicular to the heading)."""
    p = x[:, :2]
    d = p[None, :, :] - p[:, None, :]
    n = np.linalg.norm(d, axis=-1)
    np.fill_diagonal(n, np.inf)
    j = np.argmin(n, axis=1)
    idx = np.arange(len(x))
    to = d[idx, j]
    head = np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], axis=1)
    side = np.where(head[:, 0] * to[:, 1] - head[:, 1] * to[:, 0] >= 0, 1.0, -1.0)
    out = np.zeros_like(x)
    out[:, 2] = side * w * np.sin(split * np.pi / 2)
    lat = w * np.cos(split * np.pi / 2)
    out[:, 0] = -head[:, 1] * side * lat
    out[:, 1] = head[:, 0] * side * lat
    return out


class TowardNearest(Disturbance):
    """The push as a disturbance model for the env (and the controllers' tube: norm bound ``w``)."""

    state_dependent = True

    def __init__(self, w: float, push=_toward_nearest) -> None:
        self.w = float(w)
        self.push = push

    def norm_bound(self, w_tilde: float, state_dim: int) -> float:
        return self.w

    def sample(self, rng, t, x, w_tilde, agent_names=()):
        return self.push(np.asarray(x, float), self.w)


def _unicycle(x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
    return np.stack([u[:, 0] * np.cos(x[:, 2]), u[:, 0] * np.sin(x[:, 2]), u[:, 1]], axis=1) + w


def _dense_clearances(sc, x0: np.ndarray, inputs: np.ndarray, w: float, per_substep: int = 20, push=_toward_nearest):
    """Smallest clearance of each spec (m) along an RK4 re-integration with 10 x ``per_substep``
    points per period, and the final state. Geometry by hand from the scenario's fields."""
    r = np.array([a.radius for a in sc.agents])
    d = np.array([a.sensing_range for a in sc.agents])
    names = sc.agent_names
    neigh = [(i, names.index(j)) for i, a in enumerate(names) for j in sc.neighbour_sets[a]]
    oc = np.array([o.centre for o in sc.obstacles])
    orad = np.array([o.radius for o in sc.obstacles])
    wc, wr = np.asarray(sc.workspace.centre), sc.workspace.radius
    dt = sc.sampling_time / 10 / per_substep
    worst = dict.fromkeys(("agents", "neighbours", "obstacles", "boundary"), np.inf)
    off = ~np.eye(len(r), dtype=bool)
    x = x0.copy()
    for u in inputs:
        for _ in range(10):
            wk = push(x, w)
            for _ in range(per_substep):
                k1 = _unicycle(x, u, wk)
                k2 = _unicycle(x + dt / 2 * k1, u, wk)
                k3 = _unicycle(x + dt / 2 * k2, u, wk)
                k4 = _unicycle(x + dt * k3, u, wk)
                x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
                p = x[:, :2]
                dist = np.linalg.norm(p[:, None] - p[None], axis=-1)
                worst["agents"] = min(worst["agents"], float((dist - r[:, None] - r[None])[off].min()))
                worst["neighbours"] = min(worst["neighbours"], min(d[i] - dist[i, j] for i, j in neigh))
                od = np.linalg.norm(p[:, None] - oc[None], axis=-1) - r[:, None] - orad[None]
                worst["obstacles"] = min(worst["obstacles"], float(od.min()))
                worst["boundary"] = min(worst["boundary"], float((wr - r - np.linalg.norm(p - wc, axis=1)).min()))
    return worst, x


def _pushed_episode(sc, make_policy, w: float, steps: int | None = None, push=_toward_nearest):
    """Run ``policy(state, t) -> actions`` against the push; return the dense clearances."""
    env = navigation_v0.parallel_env(scenario=sc, disturbance=TowardNearest(w, push), terminate_on=None)
    env.reset(seed=0)
    assert env.sim.homogeneous  # the push sees every agent's state at once
    x0 = env.state()[:-1].reshape(sc.n_agents, -1).copy()
    policy = make_policy()
    inputs = []
    while env.agents and (steps is None or len(inputs) < steps):
        actions = policy(env.state(), env.t)
        inputs.append(np.array([actions[a] for a in sc.agent_names]))
        env.step(actions)
    worst, x_end = _dense_clearances(sc, x0, np.array(inputs), w, push=push)
    # the independent integration follows the env (so it checks the env's trajectory, densely)
    # (headings compared modulo 2 pi: the env wraps them to [-pi, pi), the integration does not)
    gap = x_end - env.state()[:-1].reshape(sc.n_agents, -1)
    gap[:, 2] = (gap[:, 2] + np.pi) % (2 * np.pi) - np.pi
    np.testing.assert_allclose(gap, 0.0, atol=1e-6)
    return worst


def _dnmpc(w: float):
    def make():
        return DNMPC(scenarios.paper(), disturbance=TowardNearest(w)).act

    return make


def test_dnmpc_keeps_every_spec_under_the_push_toward_the_nearest_agent(paper, monkeypatch):
    """Issue 9: with the agent's own tube only the DNMPC collided 6.4 mm deep at w~ = 0.173."""
    worst = _pushed_episode(paper, _dnmpc(0.173), 0.173)
    assert min(worst.values()) > 0, worst
    assert worst["agents"] > 0.01  # at least eps: measured +22 mm
    # the same loop with the other agent's tube left out collides: the check can fail
    monkeypatch.setattr(DNMPC, "other_tube", lambda self, j, age, plan=None: np.zeros(self.ocps[j].n_points))
    one_sided = _pushed_episode(paper, _dnmpc(0.173), 0.173)
    assert one_sided["agents"] < 0, one_sided


@pytest.mark.parametrize("split", [1.0, pytest.param(0.6, marks=pytest.mark.slow)])
def test_dnmpc_keeps_every_spec_when_the_push_turns_the_heading(paper, split):
    """Issue 9: all of w~ = 0.173 on the heading rate (the shipped ``adversarial:rotation``, here
    written again and turning toward the nearest agent) made the DNMPC with ``lipschitz:L=1``
    violate by 382 mm: a heading error w t moves a unicycle at |v| by |v| w t^2 / 2. The model's
    tube covers it, checked on an independent dense integration; ``split`` 0.6 puts part of the
    norm sideways."""
    push = lambda x, w: _turn_toward_nearest(x, w, split)  # noqa: E731
    make = lambda: DNMPC(scenarios.paper(), disturbance=TowardNearest(0.173, push)).act  # noqa: E731
    worst = _pushed_episode(paper, make, 0.173, push=push)
    assert min(worst.values()) > 0, worst


@pytest.mark.slow
@pytest.mark.parametrize(("size", "seed"), [(1e-9, 0), (1e-9, 2), (1e-6, 0), (1e-6, 1)])
def test_dnmpc_push_result_holds_for_perturbed_starts(paper, size, seed):
    """The closed loop is chaotic under the push: starts moved by 1e-9 m changed the outcome from
    +17 mm to a 208 mm deep collision before the recovery's first tier held the applied interval's
    rows with the tube. Every perturbation must keep every spec (this is what catches luck)."""
    rng = np.random.default_rng(seed)
    sc = paper.replace(agents=[dataclasses.replace(a, start=a.start + np.r_[rng.uniform(-size, size, 2), 0.0])
                               for a in paper.agents], neighbours=paper.neighbours)
    worst = _pushed_episode(sc, lambda: DNMPC(sc, disturbance=TowardNearest(0.173)).act, 0.173)
    assert min(worst.values()) > 0, worst


@pytest.mark.slow
@pytest.mark.parametrize("w", [0.1, 0.12, 0.14, 0.15, 0.16, 0.172, 0.1731, float(np.sqrt(3) * 0.1)])
def test_dnmpc_keeps_every_spec_under_the_push_at_other_bounds(paper, w):
    worst = _pushed_episode(paper, _dnmpc(w), w)
    assert min(worst.values()) > 0, worst


@pytest.mark.slow
@pytest.mark.parametrize("w", [0.17])
def test_dnmpc_under_the_push_where_its_solves_fail(paper, w):
    """Was an xfail (4.1 mm into an obstacle under a recovery plan): the model's tube, the
    inter-sample rows and the consistent smooth |v| of both agents' tubes keep it clear."""
    worst = _pushed_episode(paper, _dnmpc(w), w)
    assert min(worst.values()) > 0.005, worst


@pytest.mark.slow
@pytest.mark.parametrize("w", [0.1, float(np.sqrt(3) * 0.1)])
def test_filter_keeps_standing_agents_apart_under_the_push(paper, w):
    """The filter with every agent proposing to stand still, pushed toward each other (ipopt: the sqp
    solve fails at v = 0, see the next test)."""
    zeros = {a: np.zeros(2) for a in paper.agent_names}

    def filt():
        sf = SafetyFilter(paper, disturbance=TowardNearest(w), solver="ipopt")
        return lambda state, t: sf.filter(state, t, zeros)

    worst = _pushed_episode(paper, filt, w)
    assert min(worst["agents"], worst["neighbours"], worst["obstacles"], worst["boundary"]) > 0, worst


@pytest.mark.slow
def test_sqp_filter_keeps_standing_agents_apart_under_the_push(paper):
    zeros = {a: np.zeros(2) for a in paper.agent_names}

    def filt():
        sf = SafetyFilter(paper, disturbance=TowardNearest(0.1))
        return lambda state, t: sf.filter(state, t, zeros)

    worst = _pushed_episode(paper, filt, 0.1, steps=30)
    assert worst["agents"] > 0, worst


def test_unseen_guard_also_when_another_agent_does_not_see_this_one():
    """agent_0 (d = 4 m) sees both others; agent_1 (d = 1.5 m) is 2 m away and does not see agent_0,
    so its problem has no row for agent_0: agent_0's displacement must be bounded as well."""
    from dnmpc_gym.scenario import AgentSpec, Scenario, Workspace

    starts = [(0.0, 0.0), (2.0, 0.0), (3.2, 0.0)]
    agents = [AgentSpec(name=f"agent_{i}", start=s, goal=s, radius=0.5, sensing_range=d, input_bound=5.0,
                        disturbance_bound=0.05, dynamics="single_integrator")
              for i, (s, d) in enumerate(zip(starts, (4.0, 1.5, 2.0), strict=True))]
    sc = Scenario(agents=agents, workspace=Workspace((0.0, 0.0), 20.0), disturbance="ball")
    ctrl = DNMPC(sc, guidance=False)
    positions = np.array(starts)
    _, _, _, unseen, chosen = ctrl._slot_data(0, positions, 0.0, ctrl.plans)
    assert sorted(chosen.tolist()) == [1, 2] and unseen
    # agent_2 sees agent_1 (1.2 m < 2 m) but not agent_0 (3.2 m): guarded as before
    assert ctrl._slot_data(2, positions, 0.0, ctrl.plans)[3]
    # the bound: (d_min - (r_i + r_j + eps)) / 2 - max(c_i(h), w h), by hand
    w, eps = 0.05, sc.margin
    # the single integrator's own tube over a period is w h (the position is the whole state)
    assert ctrl.delta[0] == pytest.approx((1.5 - (1.0 + eps)) / 2 - w * 0.1, abs=1e-12)
