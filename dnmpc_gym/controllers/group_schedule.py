"""The guidance's group schedule: each group of the neighbour graph (a flow, a pair) starts with
one delay.

Groups are placed greedily in a few priority orders, each with the shortest delay (multiples of
``_GROUP_DELAY_STEP`` s) that keeps its timed paths clear of the groups placed before, so no
neighbour link is stretched by the schedule (:func:`group_schedule`); its sample times
(:func:`group_times`) and the undelayed neighbour pairs' keep-in shortfall on them
(:func:`neighbour_shortfall`, shared with the formation-first bound of
:mod:`~dnmpc_gym.controllers.formation_first`). Functions of the
:class:`~dnmpc_gym.controllers.guidance.Guidance` they serve (its methods ``_group_schedule``,
``_group_times`` and ``_neighbour_shortfall``), moved out of
:mod:`~dnmpc_gym.controllers.guidance` unchanged.
"""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec, clearance_from_distance
from dnmpc_gym.controllers._group_kernel import chunk_clear, delay_rows, pair_coarse_far
from dnmpc_gym.controllers.path_checks import (
    _BLOCK,
    _STRIDE,
    _WINDOW,
    _clear,
    _close_pairs_strided,
    _norm,
    _sample_untimed,
)

#: start-delay granularity of the group schedule, seconds
_GROUP_DELAY_STEP = 0.5
#: delays checked by one compiled call within a chunk of 16 (the chunk's later part only if none is clear)
_SUB_CHUNK = 8
#: check a chunk of delays with the compiled loop (:func:`~dnmpc_gym.controllers._group_kernel.chunk_clear`);
#: ``False``: the loop over the members in Python (the reference, the same delays)
_COMPILED = True


def group_schedule(gd: Any):
    """The schedule by groups: each connected group of the neighbour graph (a flow, a pair)
    starts with one delay, so no neighbour link is stretched by the schedule; groups are
    placed greedily in a priority order, each with the shortest delay (multiples of
    ``_GROUP_DELAY_STEP`` s, up to the longer of ``max_delay`` and the longest path's travel
    time: a flow may wait for a whole other flow to pass) that keeps its timed paths
    ``need`` clear of the groups placed before. ``None`` with fewer than two groups.
    Draws from its own generator (the scenario's other guidance draws stay the same)."""
    sc = gd.scenario
    cs = sc.constraint_set()
    cfg = gd.config
    n_groups, label = gd._components()
    if n_groups < 2:
        return None
    rng = np.random.default_rng([cfg.seed, 7919])
    untimed = gd._untimed()
    dt = cfg.delay_step / 2
    longest = max(p.arrival for p in untimed)
    max_delay = max(cfg.max_delay, longest)
    times = gd._group_times()
    # Neighbours are in one group and start with one delay: the pair's distance at sample t is
    # the undelayed one at the delayed copy's sample idx[k, t]. So each neighbour pair's
    # shortfall per undelayed sample (T, E), once; each order gathers it (the same numbers).
    short0 = gd._neighbour_shortfall(times)
    written = shortfall_written(gd)
    if written is None or short0.base is not gd._shortfall and short0 is not gd._shortfall:
        written = None
        live = np.flatnonzero(short0.any(axis=0))  # the pairs that fall short at some sample
    else:  # the other columns are zero throughout: the same pairs
        live = written[short0[:, written].any(axis=0)]
    # the untimed paths' samples that the shortfall sampled (a prefix of its grid: the same numbers)
    # (N, T, n), contiguous: the shortfall's own array when its grid is this one (no copy)
    base_all = np.ascontiguousarray(gd._sampled[:, : len(times)] if gd._sampled is not None else np.stack(
        [p.position(times) for p in untimed]))
    base = list(base_all)  # (T, n) views, for the reference loop
    step_samples = int(round(_GROUP_DELAY_STEP / dt))
    shifts = np.arange(0, int(max_delay / _GROUP_DELAY_STEP) + 1) * step_samples
    idx = np.clip(np.arange(len(times))[None, :] - shifts[:, None], 0, None)  # (D, T)
    need = gd._need()
    close = _close_pairs_strided(base_all, float(need.max()), lag=int(shifts[-1]))
    members = [np.flatnonzero(label == g) for g in range(n_groups)]
    orders = [tuple(range(n_groups))] + [tuple(rng.permutation(n_groups)) for _ in range(cfg.max_orders - 1)]
    orders = list(dict.fromkeys(orders))  # a repeated order gives the same schedule (the first one wins ties)
    ii, jj = np.nonzero(cs.neighbour_mask)
    close_ptr = np.concatenate([[0], np.cumsum([len(c) for c in close])]).astype(np.intp)
    close_idx = np.fromiter(itertools.chain.from_iterable(close), dtype=np.intp, count=int(close_ptr[-1]))
    window_starts = np.arange(0, len(base[0][::_STRIDE]), _WINDOW)  # the windows of _window_boxes
    n_windows = len(range(0, len(base[0][::_STRIDE]), _WINDOW))
    # the placed agents' timed paths (rows of agents not yet placed in an order are never read:
    # one array for every order)
    trajs = np.zeros_like(base_all)
    best = None
    undelayed_sum = None  # np.sum(short0), once: every order whose pairs all start at once has it
    for order in orders:
        delays = np.zeros(sc.n_agents)
        shift_k = np.zeros(sc.n_agents, dtype=np.intp)  # each agent's delay index
        placed = np.zeros(sc.n_agents, dtype=bool)
        coarse_all = np.zeros((sc.n_agents, *base[0][::_STRIDE].shape))  # every _STRIDE-th sample of the placed paths
        box_lo = np.zeros((sc.n_agents, n_windows, base_all.shape[2]))  # their window boxes (_window_boxes)
        box_hi = np.zeros_like(box_lo)
        stuck = 0
        for g in order:
            k = 0  # no delay if none is clear (the FHOCP's constraints still hold)
            met: dict[int, tuple] = {}  # per member: the placed groups' agents it may meet (the same in every chunk)
            for lo in range(0, len(shifts), 16):
                n_rows = len(shifts[lo : lo + 16])
                if _COMPILED:  # every member in one compiled loop (the same delays), _SUB_CHUNK delays at a time:
                    # only the chunk's first clear delay is used, so the later part is not checked once the first
                    # part has one (each delay's verdict is its own: the box test over a part's delays leaves
                    # out only others that pass, as over the whole chunk's)
                    ok = np.zeros(n_rows, dtype=bool)
                    mem_i = members[g].astype(np.intp)
                    for s0 in range(0, n_rows, _SUB_CHUNK):
                        part = chunk_clear(lo + s0, min(_SUB_CHUNK, n_rows - s0), mem_i, close_ptr, close_idx, placed,
                                           base_all, idx, trajs, coarse_all, box_lo, box_hi, need, gd.speeds, dt, _STRIDE,
                                           _WINDOW, _BLOCK)
                        if part.any():
                            ok[s0:s0 + len(part)] = part
                            break
                else:
                    ok = _chunk_clear_loop(lo, n_rows, members[g], close, placed, base, idx, trajs, coarse_all,
                                           box_lo, box_hi, need, gd.speeds, dt, met)
                if ok.any():
                    k = lo + int(np.argmax(ok))
                    break
            else:
                stuck += 1
            mem = members[g]  # the group placed with delay k: its timed paths, coarse samples and window boxes
            delays[mem] = shifts[k] * dt
            shift_k[mem] = k
            if _COMPILED:
                _delay_rows(trajs, base_all, mem, int(shifts[k]))
                coarse_all[mem] = trajs[mem, ::_STRIDE]
            else:  # the gather (the reference)
                trajs[mem] = base_all[mem][:, idx[k]]
                coarse_all[mem] = trajs[mem][:, ::_STRIDE]
            placed[mem] = True
            box_lo[mem] = np.minimum.reduceat(coarse_all[mem], window_starts, axis=1)
            box_hi[mem] = np.maximum.reduceat(coarse_all[mem], window_starts, axis=1)
        # each pair's column at its delayed copy's samples (gathered by delay: whole rows, then columns)
        # (only the columns with a nonzero sample: a zero column stays zero in every gather)
        pair_k = shift_k[ii]
        if not pair_k[live].any():
            if undelayed_sum is None:  # +0.0 throughout (no column written) sums to +0.0 in any order
                undelayed_sum = np.sum(short0) if written is None or len(written) else 0.0
            broken = float(undelayed_sum * dt)
        else:
            shifted = np.zeros_like(short0)
            for k in np.unique(pair_k[live]).tolist():
                cols = live[pair_k[live] == k]
                shifted[:, cols] = short0[idx[k][:, None], cols[None]]
            broken = float(np.sum(shifted) * dt)
        makespan = max(delays[i] + untimed[i].arrival for i in range(sc.n_agents))
        key = (stuck, round(broken, 3), makespan)
        if best is None or key < best[0]:
            best = (key, order, delays.copy())
    (stuck, broken, makespan), order, delays = best
    agent_order = [int(i) for g in order for i in members[g]]
    names = sc.agent_names  # a tuple made per call: once, not once per agent
    report = {"order": [names[i] for i in agent_order], "delays_s": [float(d) for d in delays],
              "makespan_s": float(makespan), "connectivity_shortfall_m_s": broken, "unresolved": stuck,
              "groups": int(n_groups)}
    return agent_order, delays, report


def _delay_rows(trajs: np.ndarray, base_all: np.ndarray, mem: np.ndarray, shift: int) -> None:
    """``trajs[mem] = base_all[mem][:, idx]`` with ``idx = max(arange(T) - shift, 0)`` (the rows ``mem``
    delayed by ``shift`` samples: the start held for the first ``shift`` samples, then the path), by a
    compiled copy (or two slices) instead of a gather (the same numbers)."""
    if trajs.dtype == base_all.dtype == np.float64 and trajs.flags.c_contiguous and base_all.flags.c_contiguous:
        delay_rows(trajs, base_all, np.asarray(mem, dtype=np.intp), max(int(shift), 0))  # the same copies, compiled
        return
    T = base_all.shape[1]
    s = min(max(int(shift), 0), T)
    trajs[mem, :s] = base_all[mem, :1]
    trajs[mem, s:] = base_all[mem, : T - s]


def _chunk_clear_loop(lo: int, n_rows: int, members: np.ndarray, close: list[list[int]], placed: np.ndarray,
                      base: list[np.ndarray], idx: np.ndarray, trajs: np.ndarray, coarse_all: np.ndarray,
                      box_lo: np.ndarray, box_hi: np.ndarray, need: np.ndarray, speeds: np.ndarray, dt: float,
                      met: dict) -> np.ndarray:
    """:func:`~dnmpc_gym.controllers._group_kernel.chunk_clear` as the loop over the members with one
    :func:`~dnmpc_gym.controllers.path_checks._clear` call each (the reference; ``met`` caches each
    member's placed agents it may meet over the chunks of one group)."""
    ok = np.ones(n_rows, dtype=bool)
    for i in members.tolist():
        if i not in met:
            js = [j for j in close[i] if placed[j]]
            met[i] = (js, [trajs[j] for j in js], coarse_all[js] if js else None,
                      (speeds[i] + speeds[js]) * dt, (box_lo[js], box_hi[js]) if js else None)
        js, others, coarse, step, boxes = met[i]
        if not js:
            continue
        # the delayed copies' coarse samples, full rows only for the fine check; only the
        # delays every member before kept clear (each row's answer is its own)
        rows = np.flatnonzero(ok)
        ok[rows] = _clear(base[i][idx[lo + rows, ::_STRIDE]], others, coarse, need[i, js], step,
                          rows_of=lambda d, i=i, lo=lo, rows=rows: base[i][idx[lo + rows[d]]],
                          drop_far=True, boxes=boxes)
        if not ok.any():
            break
    return ok


def group_times(gd: Any) -> np.ndarray:
    """The group schedule's sample times (s): every ``delay_step / 2`` up to the longest path's
    time plus the longest delay (the longer of ``max_delay`` and that time) and 1 s."""
    cfg = gd.config
    longest = max(p.arrival for p in gd._untimed())
    return np.arange(0.0, longest + max(cfg.max_delay, longest) + 1.0, cfg.delay_step / 2)


def neighbour_shortfall(gd: Any, times: np.ndarray) -> np.ndarray:
    """Per sample of ``times`` (``0, dt, 2 dt, ...``, ``dt = delay_step / 2``) and neighbour pair
    (the neighbour mask's nonzeros in order), the undelayed paths' keep-in shortfall (m, ``>=
    0``) against ``d - eps - separation / 2``, ``(T, E)``. Computed once on the longest grid
    asked for: a shorter grid's samples are its first rows (the same times, the same numbers).

    Only the pairs that can fall short are computed sample by sample: a pair's distance moves
    at most ``(v_i + v_j) dt`` per sample (paths at their speeds, held at their ends), so it is
    at most its largest distance on every ``_STRIDE``-th sample (and the last) plus
    ``(_STRIDE // 2) (v_i + v_j) dt`` at every sample; a pair whose bound stays (with a margin
    for rounding) at or below ``d - eps - separation / 2`` has shortfall 0 at every sample
    (the same zeros as computed). The others are computed as before (the same numbers)."""
    if gd._shortfall is not None and len(gd._shortfall) >= len(times):
        return gd._shortfall[: len(times)]
    sc, cfg = gd.scenario, gd.config
    cs = sc.constraint_set()
    ii, jj = np.nonzero(cs.neighbour_mask)
    Q = _sample_untimed(gd._untimed(), times)  # (N, T, n)
    bound = cs.bounds(sc.margin + cfg.separation / 2)[Spec.NEIGHBOURS]
    T = len(times)
    gd._sampled = Q  # the untimed paths on the grid (the group schedule's samples)
    out = np.zeros((T, len(ii)))
    if not len(ii) or not T:
        gd._shortfall = out
        return out
    # the screen, per unordered pair (its largest coarse distance plus the speed margin)
    lo, hi = np.minimum(ii, jj), np.maximum(ii, jj)
    _, first, inv = np.unique(lo * (int(hi.max()) + 1) + hi, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    ua, ub = ii[first], jj[first]
    coarse = np.unique(np.concatenate([np.arange(0, T, _STRIDE), [T - 1]]))
    if Q.dtype == np.float64 and len(ua):  # _norm(Q[:, coarse][ua] - Q[:, coarse][ub]).max(axis=1), compiled
        far = pair_coarse_far(Q, coarse.astype(np.intp), ua.astype(np.intp), ub.astype(np.intp))  # (U,) m
    else:
        Qc = Q[:, coarse]  # (N, T', n)
        far = _norm(Qc[ua] - Qc[ub]).max(axis=1)  # (U,) m
    dt = float(times[1] - times[0]) if T > 1 else 0.0
    reach = far + (_STRIDE // 2) * (gd.speeds[ua] + gd.speeds[ub]) * dt
    # a pair listed both ways is screened against either end's bound (both columns exact if either may bind)
    lim = np.minimum(bound[ua], bound[ub])
    may = reach * (1 + 1e-9) + 1e-9 > lim  # (U,)
    cols = np.flatnonzero(may[inv])  # the neighbour pairs (columns) computed sample by sample
    if len(cols):
        m = np.flatnonzero(may)
        at = np.zeros(len(may), dtype=np.intp)
        at[m] = np.arange(len(m))
        dist = _norm(Q[ua[m]] - Q[ub[m]])  # (M, T): each unordered pair once (the same norms)
        vals = np.maximum(-clearance_from_distance(Spec.NEIGHBOURS, dist[at[inv[cols]]].T, bound[ii[cols]]), 0.0)
        # only the columns that are not +0.0 throughout (a nonzero, a NaN or a -0.0): the others hold
        # np.zeros's +0.0 already (the same array, without touching every row of it)
        keep = (vals != 0).any(axis=0) | np.signbit(vals).any(axis=0)
        written = cols[keep]
        out[:, written] = vals[:, keep]
    else:
        written = cols
    gd._shortfall = out
    #: the columns of ``_shortfall`` written (every other is +0.0 throughout), with the array they belong to
    gd._shortfall_written = (out, written)
    return out


def shortfall_written(gd: Any) -> np.ndarray | None:
    """The columns of ``gd._shortfall`` that :func:`neighbour_shortfall` wrote (increasing; every other
    column is +0.0 at every sample), or ``None`` if not known for the current array."""
    rec = getattr(gd, "_shortfall_written", None)
    return rec[1] if rec is not None and gd._shortfall is not None and rec[0] is gd._shortfall else None
