"""The plan exchange of the DNMPC round (paper Assumption 4): the published plans and the
slot data an agent's FHOCP is given of the others.

:class:`Plan` is what an agent publishes after its solve; :class:`PlanExchange` (a part of
:class:`~dnmpc_gym.controllers.dnmpc._Coordinator`) turns the plans the others published
into the FHOCP's slots: positions shifted by the measured offset, and the keep-out and
keep-in bounds tightened by the tube of both agents (see :meth:`PlanExchange._slot_data`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dnmpc_gym.controllers.neighbourhood import Neighbourhood
from dnmpc_gym.controllers.ocp import FAR
from dnmpc_gym.controllers.tightening import DynamicsTube
from dnmpc_gym.dynamics import SmoothNumpyOps

__all__ = ["Plan", "PlanExchange"]


@dataclass
class Plan:
    """A published plan: absolute times ``(P+1,)`` from the solve time, positions ``(P+1, n)``,
    the inputs ``(K, m)`` and the states at the nodes ``(K+1, n_x)``."""

    times: np.ndarray
    positions: np.ndarray
    inputs: np.ndarray
    nodes: np.ndarray
    #: what the agents that see the plan derive from it (per-input gains, the tube at an age, the
    #: prediction at a round's times), computed once per plan (:class:`PlanExchange`); a plan is
    #: not changed after it is published
    derived: dict[Any, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __getstate__(self) -> dict:  # the derived terms are keyed by object ids of this process
        state = self.__dict__.copy()
        state["derived"] = {}
        return state

    def positions_at(self, t: np.ndarray) -> np.ndarray:
        """Linear interpolation; held constant after the end (the stop)."""
        t = np.asarray(t, dtype=float)
        # np.minimum(np.maximum(.)): np.clip's numbers without its Python overhead
        k = np.minimum(np.maximum(np.searchsorted(self.times, t, side="right") - 1, 0), len(self.times) - 2)
        t0, t1 = self.times[k], self.times[k + 1]
        w = np.minimum(np.maximum((t - t0) / (t1 - t0), 0.0), 1.0)[..., None]
        return self.positions[k] * (1.0 - w) + self.positions[k + 1] * w


class PlanExchange:
    """Who sees whom, the other agents' tubes and the FHOCP's slot data (a part of the
    coordinator: it uses its ``scenario``, ``cs``, ``ocps``, ``tightening``, ``w_norm``, ``K``
    and ``n``)."""

    def _neighbourhood(self, positions: np.ndarray) -> Neighbourhood:
        """Who sees whom at ``positions`` (one k-d tree per configuration, reused within a round)."""
        nb = self.__dict__.get("_nb")
        if nb is None or not (nb.positions is positions or np.array_equal(nb.positions, positions)):
            nb = self._nb = Neighbourhood(positions, self.cs.sensing_ranges, self._neighbour_lists)
        return nb

    def other_tube(self, j: int, age: float, plan: Plan | None = None) -> np.ndarray:
        """Agent j's tube at the constraint points ``s`` (metres, held after the applied interval):
        how far j's true position can be from a plan j published ``age`` seconds ago (corrected by
        the measured offset). A fixed tube: ``c_j(age + min(s, h))``; the dynamics tube: from the
        plan's own inputs (:meth:`~dnmpc_gym.controllers.tightening.DynamicsTube.other`)."""
        if age < 0:
            raise ValueError(f"the plan of {self.scenario.agent_names[j]} is from the future (age {age} s)")
        h = self.scenario.sampling_time
        if isinstance(self.tightening, DynamicsTube):
            dyn = self.scenario.agents[j].dynamics
            s = self.ocps[j].point_times
            key = ("tube", id(dyn), self.tightening, float(age), h, float(self.w_norm[j]), s.tobytes())
            tube = None if plan is None else plan.derived.get(key)
            if tube is None:
                # the smooth |v| of the FHOCPs, so this covers the tube j's own problem used
                gains = np.zeros(self.K) if plan is None else self._plan_rates(dyn, plan)[0]
                tube = self.tightening.other(s, gains, h, float(age), w=float(self.w_norm[j]))
                if plan is not None:
                    plan.derived[key] = tube
            return tube
        key = (j, round(float(age), 9))
        tube = self._other_tube.get(key)
        if tube is None:
            s = np.minimum(self.ocps[j].point_times, h)  # held after the applied interval
            tube = np.asarray(self.tightening(age + s, w=self.w_norm[j]), float)
            self._other_tube[key] = tube
        return tube

    @staticmethod
    def _plan_rates(dyn: Any, plan: Plan) -> tuple[np.ndarray, np.ndarray]:
        """The plan's per-input tube gains (1/s, the FHOCPs' smooth ``|v|``) and path accelerations
        (m/s^2) under the model ``dyn``, ``(K,)`` each: computed when first asked, kept on the plan."""
        key = ("rates", id(dyn))
        rates = plan.derived.get(key)
        if rates is None:
            u = plan.inputs
            K = len(u)
            try:  # all inputs at once (the shipped models' ops are elementwise: the same numbers)
                cols = [u[:, k] for k in range(u.shape[1])]
                gain, acc = dyn.tube_gain(cols, SmoothNumpyOps), dyn.path_acceleration(cols, SmoothNumpyOps)
                gain = np.broadcast_to(np.asarray(gain, dtype=float), (K,)).copy()
                acc = np.zeros(K) if acc is None else np.broadcast_to(np.asarray(acc, dtype=float), (K,)).copy()
            except (TypeError, ValueError):  # a model written for one input at a time
                gain = np.array([float(dyn.tube_gain(list(v), SmoothNumpyOps)) for v in u])
                acc = np.array([float(dyn.path_acceleration(list(v), SmoothNumpyOps) or 0.0) for v in u])
            rates = plan.derived[key] = (gain, acc)
        return rates

    def _plan_at(self, j: int, plan: Plan, times: np.ndarray, times_key: bytes | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
        """j's plan at a round's ``times`` (now, then an agent's constraint points): the
        interpolated positions ``(P+1, n)`` and the arc deviation per interval ``(P,)``
        (:meth:`_arc_deviation`), kept on the plan for the other agents with the same times
        (``times_key``: ``times.tobytes()``, if the caller has it)."""
        key = ("at", j, times.tobytes() if times_key is None else times_key)
        hit = plan.derived.get(key)
        if hit is None:
            hit = plan.derived[key] = (plan.positions_at(times), self._arc_deviation(j, plan, times))
        return hit

    def _arc_deviation(self, j: int, plan: Plan | None, times: np.ndarray) -> np.ndarray:
        """How far j's nominal motion can leave the linear interpolation of its published plan on
        each interval ``[times[m], times[m+1]]`` (m): ``dt^2 / 8`` times the path acceleration of
        the plan's input on the segment of the plan holding it (0 after the plan's end: the stop)."""
        if plan is None:
            return np.zeros(len(times) - 1)
        acc = self._plan_rates(self.scenario.agents[j].dynamics, plan)[1]
        mid = 0.5 * (times[1:] + times[:-1])
        seg = np.searchsorted(plan.times, mid, side="right") - 1
        inside = (seg >= 0) & (seg < len(plan.times) - 1)
        seg = np.minimum(np.maximum(seg, 0), len(plan.times) - 2)
        dt = plan.times[seg + 1] - plan.times[seg]
        k = np.minimum(np.maximum(((mid - plan.times[0]) // self.scenario.sampling_time).astype(int), 0), len(acc) - 1)
        return np.where(inside, dt * dt / 8.0 * acc[k], 0.0)

    def _tube_points(self, point_times: np.ndarray, tube: bool, tube_until: float | None) -> tuple[np.ndarray, bytes]:
        """The constraint points ``(P,)`` where the pair tube applies (all; none without ``tube``; those up to
        ``tube_until`` s) and their bytes, kept per point times (read only)."""
        cache = self.__dict__.setdefault("_tube_points_cache", {})
        key = (id(point_times), bool(tube), tube_until)
        hit = cache.get(key)
        if hit is None or hit[0] is not point_times:
            on = np.ones(len(point_times), dtype=bool) if tube_until is None else point_times <= tube_until + 1e-9
            if not tube:
                on[:] = False
            on.flags.writeable = False
            hit = cache[key] = (point_times, on, on.tobytes())
        return hit[1], hit[2]

    def _pair_margin(self, j: int, plan: Plan | None, times: np.ndarray, on: np.ndarray, t: float,
                     times_key: bytes | None = None) -> np.ndarray:
        """The tightening ``(P+1,)`` (m) of a row against j's plan at a round's ``times``: column 0 (now)
        j's arc deviation on the first interval, then at each constraint point eps, the arc deviation of
        both intervals and, where ``on``, j's tube (see :meth:`_slot_data`)."""
        if plan is None:
            age = 0.0
            arc = self._arc_deviation(j, plan, times)
        else:
            arc = self._plan_at(j, plan, times, times_key)[1]  # arc (P,): interval m ends at point m + 1
            age = t - float(plan.times[0])
        arc_at = arc + np.concatenate([arc[1:], [0.0]])  # both intervals at each point
        eps = self.scenario.margin
        margin = np.concatenate([[arc[0]], eps + arc_at + np.where(on, self.other_tube(j, age, plan), 0.0)])
        margin.flags.writeable = False  # kept on the plan
        return margin

    def _slot_data(self, i: int, positions: np.ndarray, t: float, published: list[Plan | None], tube: bool = True,
                   tube_until: float | None = None):
        """Slot positions ``(S, P+1, n)`` (now, then the constraint points), their keep-out and
        keep-in bounds ``(S, P+1)``, whether the unseen-agent guard applies, and the chosen agents.

        **The tube of a pair covers both agents.** Agent i's row against agent j at
        prediction time s (after t_k) is tightened by ``eps + c_i(s) + c_j(a_j, s)``:
        c_i(s) bounds i's true position from its own nominal prediction (made at t_k
        from its measured state; the FHOCP adds it, as a term of its inputs for the dynamics
        tube); j's published plan was made ``a_j`` seconds ago
        (``a_j = 0`` for agents earlier in the round robin or after a repass, ``a_j = h``
        for later ones and in the concurrent scheme; in the colouring scheme 0 for
        earlier colours, h for later ones) and is shifted here by j's measured
        offset. For dynamics whose right-hand side does not depend on the position (both
        shipped models) the shifted plan is the nominal solution from j's true position
        with the plan's other state components (e.g. heading), which are off by at most
        ``w_j a_j``; so j's true position is within ``c_j(a_j, s)`` of it
        (:meth:`other_tube`: for the dynamics tube ``w s + w int_a^{a+s} g(u_j) tau dtau``;
        a fixed tube ``c_j(a_j + s)``), as long as j applies that plan (it does when it falls back
        to it, and an agent earlier in the round has applied it). The bounds also hold j's
        arc's deviation from the plan's linear interpolation (:meth:`_arc_deviation`), and
        column 0 (now) is the untightened spec: the FHOCP's inter-sample rows keep the true
        pair apart over the first interval from there. So a row that holds keeps the true
        pair ``eps`` clear at the points and clear in between; the keep-in row likewise.
        Without ``tube``, the rows keep eps (the caller passes no own tube either);
        with ``tube_until`` (s), the tube applies at the constraint points up to that time only
        (the applied interval: the true specs over the next period), the later rows keep eps.
        The bounds come from :meth:`~dnmpc_gym.constraints.ConstraintSet.pair_bounds`. O(slots) given
        the round's :class:`~dnmpc_gym.controllers.neighbourhood.Neighbourhood` (a k-d tree).
        """
        ocp = self.ocps[i]
        S, P, n = ocp.slots, ocp.n_points, self.n
        nb = self._neighbourhood(positions)
        cand, _, neigh = nb.seen(i)  # neighbours first, then nearest
        if len(cand) > S and tube and tube_until is None:  # counted once per solve (not for fallback checks)
            self.slot_overflows += 1
        chosen = cand[:S]
        # the agents that do not see i (their problems do not hold i): the pair needs the guard too
        unseen = nb.n_unseen(i) > 0 or nb.n_unseen_by(i) > 0 or len(cand) > S
        on, on_key = self._tube_points(ocp.point_times, tube, tube_until)
        q = np.zeros((S, P + 1, n))
        q[:] = positions[i] + FAR  # parked far away: inactive
        b_out = np.zeros((S, P + 1))
        b_in = np.full((S, P + 1), 10 * FAR)
        times = np.concatenate([[t], t + ocp.point_times])  # now, then the constraint points
        # j's margin (below) depends on j's plan, these times and ``on`` only: every agent that sees j at
        # this round computes the same one, so it is kept on the plan with the same key
        times_key = times.tobytes()
        margin_key = ("margin", id(self), times_key, on_key)
        for s, j in enumerate(chosen):
            plan = published[j]
            if plan is None:
                q[s] = positions[j]  # no plan yet: standing where it is measured
                margin = self._pair_margin(j, None, times, on, t)
            else:
                pred, _ = self._plan_at(j, plan, times, times_key)
                q[s] = pred + (positions[j] - pred[0])  # shifted by the measured offset
                key = (margin_key, j, id(self.ocps[j].point_times))
                margin = plan.derived.get(key)
                if margin is None:
                    margin = plan.derived[key] = self._pair_margin(j, plan, times, on, t, times_key)
            out, keep_in = self.cs.pair_bounds(i, j, margin)
            b_out[s] = out
            if neigh[s]:
                b_in[s] = keep_in
        return q, b_out, b_in, unseen, chosen
