"""The controller's certificate is made when first read; what the build checks is the eager certificate's.

The build checks the tightened set's feasibility with :func:`tightened_set_feasible` (every band and
boundary bound at once) instead of building the report; the report (``ctrl.certificate``) is
:func:`certificate`'s dict, made on first read. Compared here with the eager certificate on feasible
and empty tightened sets (a band empty at a late step, a band empty at once, a boundary bound
below zero), every scheme and several tightenings.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers import DNMPC, EmptyTightenedSetError, SafetyFilter
from dnmpc_gym.controllers.tightening import (
    _tightened_bounds,
    certificate,
    describe_empty,
    tightened_set_feasible,
)

TIGHTENINGS = ["dynamics", "lipschitz:L=1", "lipschitz:L=10.7354,w=0.1", "constant:c=0.02", "constant:c=0.45",
               "constant:c=2.0", "none"]
SCHEMES = ["round_robin", "colouring", "concurrent"]


def _scenarios():
    return [scenarios.paper(), scenarios.random(3, 2, seed=4), scenarios.random(6, 3, seed=9),
            scenarios.random(4, 2, seed=2, dim=3), swarms.crossing_flows(24, seed=1), swarms.formation_swap(20, seed=2),
            swarms.obstacle_field(20, seed=0)]


@pytest.mark.parametrize("scheme", SCHEMES)
def test_bounds_at_once_are_the_reports(scheme):
    """Every boundary bound and every neighbour band's lower and upper bound and emptiness computed at
    once are the report's numbers, bit for bit, on every scenario and tightening."""
    for sc in _scenarios():
        for tight in TIGHTENINGS:
            cert = certificate(sc, tight, 0.6, scheme=scheme)
            boundary, (ii, jj), lower, upper = _tightened_bounds(sc, tight, 0.6, None, None, scheme)
            names = sc.agent_names
            e = 0
            for i, agent in enumerate(cert["agents"]):
                for k, step in enumerate(agent["steps"]):
                    assert step["boundary_bound"] == boundary[i, k] and type(step["boundary_bound"]) is float
                for n, _ in enumerate(agent["steps"][0]["neighbour_band"]):
                    assert ii[e + n] == i
                    for k, step in enumerate(agent["steps"]):
                        band = step["neighbour_band"][n]
                        assert band["neighbour"] == names[jj[e + n]]
                        assert (band["lower"], band["upper"], band["empty"]) == (
                            lower[e + n, k], upper[e + n, k], bool(lower[e + n, k] >= upper[e + n, k])), (sc.name, tight)
                e += len(agent["steps"][0]["neighbour_band"])
            assert e == len(ii)


@pytest.mark.parametrize("scheme", SCHEMES)
def test_feasibility_is_the_certificates(scheme):
    """``tightened_set_feasible`` is ``certificate(...)["feasible"]`` on every scenario and tightening,
    and both outcomes occur (the check can fail)."""
    seen = set()
    for sc in _scenarios():
        for tight in TIGHTENINGS:
            cert = certificate(sc, tight, 0.6, scheme=scheme)
            fast = tightened_set_feasible(sc, tight, 0.6, scheme=scheme)
            assert fast == cert["feasible"], (sc.name, tight, scheme)
            seen.add(fast)
    assert seen == {True, False}


def test_feasibility_sees_a_band_empty_at_one_step_only():
    """A band that closes at the last step alone (the paper's Lipschitz tube at ``L = 10.7354``: empty
    from step 4) is found; one step less of horizon it is feasible in both."""
    sc = scenarios.paper()
    tight = "lipschitz:L=10.7354,w=0.1"
    cert = certificate(sc, tight, 0.6)
    first = min(e["step"] for e in cert["empty_steps"])
    assert not tightened_set_feasible(sc, tight, 0.6)
    short = (first - 1) * sc.sampling_time
    assert tightened_set_feasible(sc, tight, short) == certificate(sc, tight, short)["feasible"] is True


@pytest.mark.parametrize("make", [scenarios.paper, lambda: swarms.crossing_flows(30, seed=3),
                                  lambda: scenarios.random(5, 2, seed=1)])
@pytest.mark.parametrize("cls", [DNMPC, SafetyFilter])
def test_controller_certificate_is_made_on_first_read_and_equals_the_eager_one(make, cls):
    """The controller builds without the report; its ``certificate`` is then the eager dict (every key,
    value and order, so its JSON too), read twice the same object; ``tube_validity`` is its entry."""
    sc = make()
    ctrl = cls(sc)
    assert ctrl.__dict__["_certificate"] is None
    eager = certificate(sc, ctrl.tightening, ctrl.config.horizon, sc.sampling_time, ctrl.disturbance,
                        scheme=ctrl.config.scheme)
    got = ctrl.certificate
    assert got == eager and repr(got) == repr(eager) and ctrl.certificate is got
    assert ctrl.tube_validity == got["tube_validity"]
    clone = copy.deepcopy(ctrl.__dict__["_certificate"])
    assert clone == eager


def test_empty_set_refused_with_the_eager_message():
    """An empty tightened set is refused with the message of the eager certificate; with
    ``allow_empty_tightened_set`` the controller builds and reports it."""
    sc = scenarios.paper()
    tight = "lipschitz:L=10.7354,w=0.1"
    with pytest.raises(EmptyTightenedSetError) as err:
        DNMPC(sc, tightening=tight)
    eager = certificate(sc, tight, 0.6, sc.sampling_time, None)
    assert str(err.value) == describe_empty(eager)
    ctrl = DNMPC(sc, tightening=tight, allow_empty_tightened_set=True)
    assert ctrl.certificate == eager and not ctrl.certificate["feasible"]


def test_certificate_can_be_set():
    """``ctrl.certificate`` stays assignable (then read back as set)."""
    ctrl = DNMPC(scenarios.paper())
    mark = {"feasible": True, "note": np.float64(1.0)}
    ctrl.certificate = mark
    assert ctrl.certificate is mark

