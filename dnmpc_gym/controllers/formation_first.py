"""The guidance's formation-first shortcuts: take the formation mode without running the schedules.

When some neighbour pair breaks its link for every delay difference, no schedule keeps every
link (:func:`unavoidable_shortfall`, a lower bound on every schedule's connectivity shortfall),
and the guidance takes the formation mode at once, as running the schedules and then the
formation test would (:func:`formation_without_schedule`; also a large team's formation first).
Functions of the :class:`~dnmpc_gym.controllers.guidance.Guidance` they serve (its methods
``_unavoidable_shortfall`` and ``_formation_without_schedule``), moved out of
:mod:`~dnmpc_gym.controllers.guidance` unchanged.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec, clearance_from_distance
from dnmpc_gym.controllers.group_schedule import _GROUP_DELAY_STEP, shortfall_written
from dnmpc_gym.controllers.path_checks import _norm, _pair_norms, _TimedPath


def unavoidable_shortfall(gd: Any, tries: int = 8) -> tuple[float, bool]:
    """A lower bound (m s) on the connectivity shortfall of every schedule :meth:`_schedule`
    can return, whatever the order and the delays (0 if none was found), and whether the
    group schedule (:meth:`_group_schedule`) breaks a link in every order too.

    A neighbour pair's shortfall under delays ``s_i, s_j`` (samples) sums the same
    non-negative terms as the one with both delays less ``min(s_i, s_j)``, plus terms of its
    own: so over the first ``T - max delay`` samples the shortfall at the delay difference
    alone is a lower bound. A pair whose shortfall is positive for every delay difference
    (paths that part round an obstacle, say) breaks a link in every schedule. Sampled as the
    schedule samples (the same floating-point operations, on fewer samples: the horizon
    from the straight lines, which paths never beat, and every delay up to ``max_delay``),
    so a positive bound means the schedule's shortfall is positive too. Tried on up to
    ``2 tries`` neighbour pairs of which one agent's straight segment is blocked and the
    other's is not (their paths differ) or both are, then on those with the largest shortfall without
    delays; the first pair that breaks for every delay difference gives the bound.

    Neighbours are in one group, so the group schedule delays both alike: their shortfall
    there holds the undelayed terms on the samples that no delay pushes past its horizon
    (at least those before ``(longest path's time + 1) / dt`` less one group delay step,
    the straight lines bounding the longest path's time from below); a positive undelayed
    term of the pair there breaks the group schedule as well."""
    sc = gd.scenario
    cs = sc.constraint_set()
    cfg = gd.config
    ii, jj = np.nonzero(cs.neighbour_mask)
    if not len(ii):
        return 0.0, False
    blocked = gd._blocked
    straight = np.linalg.norm(sc.goal_positions() - sc.start_positions(), axis=1) / gd.speeds  # s, at most
    dt = cfg.delay_step / 2
    max_delay = min(float(straight.sum()) + 2.0, cfg.max_delay)
    times = np.arange(0.0, float(straight.max()) + max_delay + 1.0, dt)  # a prefix of the schedule's
    shifts = np.arange(0, int(cfg.max_delay / cfg.delay_step) + 1) * 2  # every delay it may try
    tt = np.arange(max(len(times) - 1 - int(shifts[-1]), 0))  # one sample spare for rounding
    if not len(tt):
        return 0.0, False
    # the group schedule's samples that stay inside its horizon under every delay (see above)
    longest = float(straight.max())
    group_max = max(cfg.max_delay, longest)
    group_step = int(round(_GROUP_DELAY_STEP / dt))
    group_t = (len(np.arange(0.0, longest + group_max + 1.0, dt))
               - int(group_max / _GROUP_DELAY_STEP) * group_step - group_step - 2)
    lagged = np.clip(tt[None, :] - shifts[:, None], 0, None)  # (D, T'): the delayed one's samples
    bound = cs.bounds(sc.margin + cfg.separation / 2)[Spec.NEIGHBOURS]
    base: dict[int, np.ndarray] = {}

    def sampled(k: int) -> np.ndarray:
        if k not in base:
            base[k] = _TimedPath.at_speed(gd._waypoints_of(k), float(gd.speeds[k]), 0.0).position(times)
        return base[k]

    def pair_bound(i: int, j: int) -> tuple[float, bool]:
        worst, group = np.inf, False
        for late in (i, j):  # the late one waits Delta >= 0 samples, the other starts at once
            if late == i:
                diff = sampled(i)[lagged] - sampled(j)[tt][None]
            else:
                diff = sampled(i)[tt][None] - sampled(j)[lagged]
            sf = np.maximum(-clearance_from_distance(Spec.NEIGHBOURS, _norm(diff), bound[i]), 0.0)
            worst = min(worst, float(sf.sum(axis=1).min()) * dt)
            group = bool(np.any(sf[0, : max(group_t, 0)] > 0))  # row 0: no delay difference
            if worst <= 0:
                break
        return worst, group

    def undelayed(e: np.ndarray) -> np.ndarray:  # the pairs' shortfall without delays (E',)
        ends = np.unique(np.concatenate([ii[e], jj[e]]))  # the agents of these pairs, sampled once
        at = np.zeros(int(ends.max()) + 1, dtype=np.intp)  # e is never empty (pairs exist)
        at[ends] = np.arange(len(ends))
        S = np.stack([sampled(int(k))[tt] for k in ends.tolist()], axis=1)  # (T', A, n)
        dist = _pair_norms(S, at[ii[e]], at[jj[e]])  # (T', E'): the same distances
        return np.maximum(-clearance_from_distance(Spec.NEIGHBOURS, dist, bound[ii[e]]), 0.0).sum(axis=0)

    # the pairs one of whose straight segments is blocked, then those with both blocked (round
    # different obstacles or sides), if they break without delays
    first = np.concatenate([np.flatnonzero(blocked[ii] != blocked[jj]),
                            np.flatnonzero(blocked[ii] & blocked[jj])])[: 2 * tries]
    for e in first.tolist():
        if undelayed(np.array([e]))[0] > 0:
            lb, group = pair_bound(int(ii[e]), int(jj[e]))
            if lb > 0:
                return lb, group
    # then the pairs that break most without delays (every path needed)
    if gd._n_groups() >= 2:  # the group schedule runs next, on a longer grid: sampled once, shared
        gd._neighbour_shortfall(gd._group_times())
    short = gd._neighbour_shortfall(times)
    if shortfall_written(gd) is not None and not len(shortfall_written(gd)) and (
            short.base is gd._shortfall or short is gd._shortfall):
        short0 = np.zeros(short.shape[1])  # +0.0 throughout: its column sums (the same numbers)
    else:
        short0 = short[: len(tt)].sum(axis=0)  # = undelayed(every pair)
    tried = set(first.tolist())
    for e in [e for e in np.argsort(-short0, kind="stable").tolist() if e not in tried][:tries]:
        if short0[e] <= 0:
            break
        lb, group = pair_bound(int(ii[e]), int(jj[e]))
        if lb > 0:
            return lb, group
    return 0.0, False


def formation_without_schedule(gd: Any, rng: np.random.Generator, bound: float | None) -> bool:
    """Take the formation mode at once when no schedule can keep every neighbour link
    (:meth:`_unavoidable_shortfall`), as :meth:`_schedule` followed by the formation test
    would (the same draws of ``rng``); ``False`` (and ``rng`` as it was) when that is not
    certain or no formation fits. ``bound``: :meth:`_unavoidable_shortfall`, positive, or
    ``None`` for a large team's formation first (``formation_first_above``, no bound
    computed: the report's shortfall is ``None``)."""
    sc = gd.scenario
    N = sc.n_agents
    state = rng.bit_generator.state
    if N > 4:  # the schedule's priority orders
        for _ in range(gd.config.max_orders - 1):
            rng.permutation(N)
    formation = gd._formation_paths(rng)
    if formation is None:
        rng.bit_generator.state = state
        gd.turn = 0.0
        return False
    gd.mode = "formation"
    gd.paths = formation
    gd.order = list(range(N))
    gd.schedule_report = {
        "order": list(sc.agent_names), "delays_s": [float(p.delay) for p in formation],
        "makespan_s": float(max(p.arrival for p in formation)),
        "connectivity_shortfall_m_s": bound, "unresolved": 0,
        "schedule": "skipped" if bound is not None else "formation first", "mode": "formation",
    }
    return True
