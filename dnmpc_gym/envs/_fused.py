"""The engine's compiled step in three calls, on one struct that holds every array of the engine.

A numba call costs about 0.2 us per array argument (type dispatch and
unboxing), so five kernels with 6 to 40 arguments each cost more per step
than the geometry of three agents. :class:`EngineState` is a numba
``StructRef`` whose fields are tuples of the engine's own arrays (the same
memory: the kernels write into the arrays the engine and the env views
read); a kernel then takes one argument, and :func:`~dnmpc_gym.envs._accel.entry` calls its
compiled entry point directly (no type dispatch). A step is

1. :func:`advance_kernel`: the period's start time and state, the held
   inputs, and the disturbances of every copy (zero, the paper sinusoid, or
   the ``"ball"`` draws from the copies' raw PCG64 states);
2. the team's RK4 (:func:`dnmpc_gym.envs._integrate.rk4_state_kernel`,
   generated from the models' ``rhs``);
3. :func:`geometry_kernel`: the spec check at the sub-steps, observations,
   errors and running cost (:func:`~dnmpc_gym.envs._accel.post_kernel`), the
   continuous-time check (the batch loop of
   :mod:`dnmpc_gym.envs.continuous`, called with its own argument list) and
   times, rewards, terminations (:func:`~dnmpc_gym.envs._accel.finish_kernel`).

:func:`reset_kernel` resets a set of copies. The kernels call the same
compiled functions as the separate calls did, so the results are unchanged
bit for bit. Cached on disk, each entry keyed on every source file the kernel links
(:mod:`dnmpc_gym._jit`: numba itself checks only the kernel's own file for changes).
"""

from __future__ import annotations

import math
import types as pytypes
from typing import Any

import numpy as np
from numba import types
from numba.experimental import structref

from dnmpc_gym._jit import njit_cached
from dnmpc_gym.envs import _accel, _ct_loops, _draws, _pairs, _pcg
from dnmpc_gym.envs._accel import entry

__all__ = ["EngineState", "new_state", "entry", "advance_kernel", "geometry_kernel", "reset_kernel", "reset_template",
           "DRAW_ZERO", "DRAW_SINUSOID", "DRAW_BALL", "DRAW_GIVEN"]

#: what :func:`advance_kernel` does with the disturbances
DRAW_ZERO, DRAW_SINUSOID, DRAW_BALL, DRAW_GIVEN = 0, 1, 2, 3


@structref.register
class EngineStateType(types.StructRef):
    def preprocess_fields(self, fields):
        return tuple((name, types.unliteral(typ)) for name, typ in fields)


class EngineState(structref.StructRefProxy):
    """The engine's arrays as one numba object (opaque on the Python side; built by :func:`new_state`).

    Fields (tuples, in this order):

    * ``team``: ``cidx, sign, source, starts, ends, party`` (the clearance layout);
    * ``obsl``: the observation layout's kernel arguments;
    * ``par``: ``offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc, start,
      w_tilde, goal_tolerance, max_steps`` (per copy);
    * ``geo``: ``X, clearance, first_substep, other, observations, errors, position_error,
      heading_error, F, finite``;
    * ``fin``: ``steps, t, episode_violations, violation_time, mpc_cost, rewards, violated,
      arrived, success, numerical_error, terminated, truncated, vt_sub``;
    * ``dyn``: ``traj, U, W, t0, offsets_t, all`` (``all``: the copy indices); ``grp``: ``gx, gu, gn`` (RK4 groups);
    * ``sc``: ``h, dt, penalty, terminating, frequency``;
    * ``ct``: the continuous check's arguments and scratch; ``rng``: PCG64 states and buffers, then the
      sinusoid's values per period start (:func:`~dnmpc_gym.envs._draws.sinusoid_kept`);
    * ``info``: ``cost, spec_rows, spec_violated`` (see :class:`~dnmpc_gym.envs._params.StepGeometry`);
    * ``scr``: the scratch arrays of :func:`~dnmpc_gym.envs._accel.post_rows`;
    * ``tpl``: ``flags`` (valid, allowed) and one copy's rows right after a reset (:func:`reset_kernel`);
    * ``brd``: the broad phase (:mod:`dnmpc_gym.envs._pairs`): ``from_n`` ``(1,)`` (used for ``N >=
      from_n[0]``), ``pair_reach`` ``(B,)`` (metres), ``agent_offset_min`` ``(B, N)``.
    """


_FIELDS = ["team", "obsl", "par", "geo", "fin", "dyn", "grp", "sc", "ct", "rng", "info", "scr", "tpl", "brd"]
structref.define_constructor(EngineState, EngineStateType, _FIELDS)
structref.define_boxing(EngineStateType, EngineState)


def _jit(fn, name: str | None = None):  # pragma: no cover - depends on the environment
    """:func:`~dnmpc_gym._jit.njit_cached` (its cache keyed on every file the kernel links), named ``name``."""
    if name is not None:
        fn = pytypes.FunctionType(fn.__code__, fn.__globals__, name)
        fn.__qualname__ = name
    return njit_cached(fn)


def _new_state(team, obsl, par, geo, fin, dyn, grp, sc, ct, rng, info, scr, tpl, brd):  # pragma: no cover - jitted
    return EngineState(team, obsl, par, geo, fin, dyn, grp, sc, ct, rng, info, scr, tpl, brd)


def _info_rows(b, clear, vt, spec_rows, spec_violated):  # pragma: no cover - jitted
    """Copy ``b``'s clearances and violation times per agent into the infos' block."""
    for k in range(4):
        for i in range(clear.shape[2]):
            c = clear[b, k, i]
            spec_rows[b, 0, i, k] = c
            spec_rows[b, 1, i, k] = vt[b, k, i]
            spec_violated[b, i, k] = c <= 0.0


def _advance(st, U_in, kind):  # pragma: no cover - jitted
    """Start the period of every copy: ``t0 = t``, ``traj[:, 0] = X``, ``U = U_in``, the disturbances."""
    traj, U, W, t0, offsets_t, _all = st.dyn
    X = st.geo[0]
    t = st.fin[1]
    w_tilde = st.par[10]
    B = X.shape[0]
    for b in range(B):
        t0[b] = t[b]
        for c in range(X.shape[1]):
            traj[b, 0, c] = X[b, c]
        for c in range(U.shape[1]):
            U[b, c] = U_in[b, c]
    if kind == 0:
        W[...] = 0.0
    elif kind == 1:
        _draws.sinusoid_kept(t0, offsets_t, st.sc[4], w_tilde, X.shape[1] // w_tilde.shape[1], W, st.fin[0], st.rng[3],
                  st.rng[4])
    elif kind == 2:
        pcg, g, u = st.rng[0], st.rng[1], st.rng[2]
        _pcg._ball_low_dim(pcg, w_tilde, g, u, W)


def _geometry(st, use_ct):  # pragma: no cover - jitted
    """Check, observe, cost, decide in continuous time and finish every copy after the RK4."""
    cidx, sign, source, starts, ends, party = st.team
    xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi = st.obsl
    offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc, _start, _w, goal_tol, max_steps = st.par
    X, clear, sfirst, who, obs, err, perr, herr, F, finite = st.geo
    steps, t, ep_viol, vt, mpc, rewards, violated, arrived, success, numerr, terminated, truncated, vt_sub = st.fin
    traj, U, W, t0, _off, idx = st.dyn
    h, dt, penalty, terminating, _freq = st.sc
    D_last, P, D2, order, key, z = st.scr
    model, nx, nu, csign, csource, cblock, cstarts, cends, cparty, tol, ttol, tfirst, whomin, cscr = st.ct
    from_n, reach, omin = st.brd
    pairs = (from_n[0], use_ct, model, nx, nu, dt, reach, omin)
    if use_ct and cidx.shape[1] >= from_n[0]:  # copy after copy: the check takes the copy's candidates
        for j in range(idx.shape[0]):
            used, ptr, lst = _accel.post_rows(
                idx[j:j + 1], traj[j:j + 1], U[j:j + 1], cidx, sign, source, starts, ends, party,
                xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
                offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
                X, clear, sfirst, who, obs, err, perr, herr, F, finite, D_last, P, D2, order, key, z, W[j:j + 1], pairs)
            vt[idx[j]] = np.nan  # rows the check leaves (copies with a non-finite entry) stay nan
            _CT_PAIRS(idx[j:j + 1], traj[j:j + 1], U[j:j + 1], W[j:j + 1], dt, model, nx, nu, targets, offset, csign,
                      csource, cblock, cstarts, cends, cparty, tol, ttol, t0, clear, tfirst, who, whomin, vt, sfirst,
                      cscr, ptr if used else lst[:0], lst)
    else:
        _accel.post_rows(idx, traj, U, cidx, sign, source, starts, ends, party,
                         xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
                         offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
                         X, clear, sfirst, who, obs, err, perr, herr, F, finite, D_last, P, D2, order, key, z, W, pairs)
    if use_ct:
        if cidx.shape[1] < from_n[0]:
            vt[...] = np.nan  # rows the check leaves (copies with a non-finite entry) stay nan
            _CT_BATCH(idx, traj, U, W, dt, model, nx, nu, targets, offset, csign, csource, cblock, cstarts, cends,
                      cparty, tol, ttol, t0, clear, tfirst, who, whomin, vt, sfirst, cscr)
        _accel.finish_kernel(t0, h, dt, penalty, terminating, goal_tol, max_steps, F, clear, sfirst, finite, perr,
                             obs, steps, t, ep_viol, vt_sub, mpc, rewards, violated, arrived, success, numerr,
                             terminated, truncated)
        for b in range(finite.shape[0]):
            if not finite[b]:  # the sub-step times where the check gave none
                for k in range(4):
                    for i in range(vt.shape[2]):
                        if math.isnan(vt[b, k, i]):
                            vt[b, k, i] = vt_sub[b, k, i]
    else:
        _accel.finish_kernel(t0, h, dt, penalty, terminating, goal_tol, max_steps, F, clear, sfirst, finite, perr,
                             obs, steps, t, ep_viol, vt, mpc, rewards, violated, arrived, success, numerr,
                             terminated, truncated)
    cost, spec_rows, spec_violated = st.info
    for b in range(finite.shape[0]):  # (_info_rows written out: a call per copy costs reference counts)
        for k in range(4):
            for i in range(clear.shape[2]):
                c = clear[b, k, i]
                spec_rows[b, 0, i, k] = c
                spec_rows[b, 1, i, k] = vt[b, k, i]
                spec_violated[b, i, k] = c <= 0.0
        for i in range(cost.shape[1]):
            cost[b, i] = 1.0 if violated[b, i] else 0.0


def _row1(a, tpl, b, store):  # pragma: no cover - jitted
    """Row ``b`` of a ``(B, n)`` array into ``tpl`` ``(n,)`` (``store``) or back (element loops: no views)."""
    if store:
        for c in range(tpl.shape[0]):
            tpl[c] = a[b, c]
    else:
        for c in range(tpl.shape[0]):
            a[b, c] = tpl[c]


def _row2(a, tpl, b, store):  # pragma: no cover - jitted
    """:func:`_row1` for ``(B, n, m)``."""
    for r in range(tpl.shape[0]):
        if store:
            for c in range(tpl.shape[1]):
                tpl[r, c] = a[b, r, c]
        else:
            for c in range(tpl.shape[1]):
                a[b, r, c] = tpl[r, c]


def _row3(a, tpl, b, store):  # pragma: no cover - jitted
    """:func:`_row1` for ``(B, n, m, p)``."""
    for r in range(tpl.shape[0]):
        for q in range(tpl.shape[1]):
            if store:
                for c in range(tpl.shape[2]):
                    tpl[r, q, c] = a[b, r, q, c]
            else:
                for c in range(tpl.shape[2]):
                    a[b, r, q, c] = tpl[r, q, c]


def _tpl_copy(st, idx, store):  # pragma: no cover - jitted
    """Copy the rows a reset writes from copy ``idx[0]`` into the template (``store``) or back into every copy
    of ``idx`` (the struct's fields unpacked once: each array taken out of it costs a reference count)."""
    X, clear, sfirst, who, obs, err, perr, herr, F, finite = st.geo
    vt, mpc = st.fin[3], st.fin[4]
    violated, arrived = st.fin[6], st.fin[7]
    cost, spec_rows, spec_violated = st.info
    (_flags, tX, tclear, tsfirst, twho, tobs, terr, tperr, therr, tF, tfinite, tvt, tmpc, tviolated, tarrived,
     tcost, tspec_rows, tspec_violated) = st.tpl
    for j in range(idx.shape[0] if not store else 1):
        b = idx[j]
        _row1(X, tX, b, store)
        _row2(clear, tclear, b, store)
        _row2(sfirst, tsfirst, b, store)
        _row2(who, twho, b, store)
        _row2(obs, tobs, b, store)
        _row2(err, terr, b, store)
        _row1(perr, tperr, b, store)
        _row1(herr, therr, b, store)
        _row1(F, tF, b, store)
        if store:
            tfinite[0] = finite[b]
        else:
            finite[b] = tfinite[0]
        _row2(vt, tvt, b, store)
        _row1(mpc, tmpc, b, store)
        _row1(violated, tviolated, b, store)
        _row1(arrived, tarrived, b, store)
        _row1(cost, tcost, b, store)
        _row3(spec_rows, tspec_rows, b, store)
        _row2(spec_violated, tspec_violated, b, store)


def _reset(st, idx):  # pragma: no cover - jitted
    """Reset the copies ``idx``: time and counters zero, the check and observations of the start state.

    The result depends only on the copy's parameters: while every copy has the same (``tpl`` flags
    ``allowed``: no per-copy scenarios), the first reset computes it and keeps it as the template
    (flag ``valid``), later resets copy it (the same numbers, without the check and observations)."""
    flags = st.tpl[0]
    if flags[0] and flags[1]:
        steps, t, ep_viol = st.fin[0], st.fin[1], st.fin[2]
        for j in range(idx.shape[0]):
            b = idx[j]
            t[b] = 0.0
            steps[b] = 0
            for k in range(ep_viol.shape[1]):
                ep_viol[b, k] = 0
        _tpl_copy(st, idx, False)
        return
    _reset_compute(st, idx)
    if flags[1] and idx.shape[0] > 0:
        _tpl_copy(st, idx, True)
        flags[0] = True


def _reset_compute(st, idx):  # pragma: no cover - jitted
    """:func:`_reset` computed: the spec check and the observations of every start state ``idx``."""
    cidx, sign, source, starts, ends, party = st.team
    xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi = st.obsl
    offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc, start, _w, _gt, _ms = st.par
    X, clear, sfirst, who, obs, err, perr, herr, F, finite = st.geo
    steps, t, ep_viol, vt, mpc, _r, violated, arrived = st.fin[:8]
    goal_tol = st.par[11]
    cost, spec_rows, spec_violated = st.info
    U = st.dyn[1]
    J = idx.shape[0]
    tr = np.empty((J, 2, start.shape[1]))
    for j in range(J):
        b = idx[j]
        t[b] = 0.0
        steps[b] = 0
        for k in range(ep_viol.shape[1]):
            ep_viol[b, k] = 0
        for c in range(start.shape[1]):
            tr[j, 0, c] = start[b, c]
            tr[j, 1, c] = start[b, c]
    U0 = np.zeros((J, U.shape[1]))
    D_last, P, D2, order, key, z = st.scr
    from_n, reach, omin = st.brd
    _accel.post_rows(idx, tr, U0, cidx, sign, source, starts, ends, party,
                     xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
                     offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
                     X, clear, sfirst, who, obs, err, perr, herr, F, finite, D_last, P, D2, order, key, z,
                     np.zeros((J, 1, tr.shape[2])), (from_n[0], False, st.ct[0], 0, 0, 0.0, reach, omin))
    for j in range(J):
        b = idx[j]
        for k in range(4):
            for i in range(vt.shape[2]):
                # a start that violates a spec (validation forbids it): at time 0
                vt[b, k, i] = 0.0 if sfirst[b, k, i] > 0 else np.inf
        _info_rows(b, clear, vt, spec_rows, spec_violated)
        for i in range(mpc.shape[1]):
            mpc[b, i] = 0.0
            bad = False
            for k in range(4):
                if spec_violated[b, i, k]:
                    bad = True
            violated[b, i] = bad
            cost[b, i] = 1.0 if bad else 0.0
            arrived[b, i] = perr[b, i] <= goal_tol[b]


_ct_loops._fast()
_CT_BATCH = _ct_loops._FAST_BATCH[0]
_CT_PAIRS = _ct_loops._FAST_BATCH[1]
_info_rows = _jit(_info_rows)
_row1 = _jit(_row1)
_row2 = _jit(_row2)
_row3 = _jit(_row3)
_tpl_copy = _jit(_tpl_copy)
_reset_compute = _jit(_reset_compute)
new_state = _jit(_new_state)
advance_kernel = _jit(_advance, "advance_kernel")
geometry_kernel = _jit(_geometry, "geometry_kernel")
reset_kernel = _jit(_reset, "reset_kernel")


def _ct_fields(checker: Any, B: int, N: int, S: int, M: int, n: int, L1: int) -> tuple:
    """The continuous check's batch-loop arguments (its checker's own, in its order), scratch outputs and
    scratch (``S`` sub-steps, ``M`` columns, ``n`` position dimensions, ``L1`` targets)."""
    scratch = (_ct_loops._scratch(S, N, M, n, L1),)  # the batch loop's, kept between steps
    if checker is None or checker.padded:
        i1 = np.zeros(1, np.int64)
        return (i1, 0, 0, np.zeros(1), i1, i1, i1, i1, i1, 0.0, 0.0, np.zeros((1, 1, 1)),
                np.zeros((1, 1, 1), np.int64), *scratch)
    a = checker._args  # (model, nx, nu, -, -, sign, source, block, starts, ends, party, tol, ttol)
    return (a[0], int(a[1]), int(a[2]), *a[5:11], float(a[11]), float(a[12]), np.empty((B, 4, N)),
            np.empty((B, 4, N), np.int64), *scratch)


def reset_template(engine: Any, allowed: bool) -> tuple[np.ndarray, ...]:
    """The ``tpl`` field of an engine: flags ``[valid, allowed]`` and one zero row of every array a reset
    writes, in :func:`_tpl_copy`'s order."""
    e, g = engine, engine.geo
    flags = np.array([False, bool(allowed)])
    return (flags, *(np.zeros_like(a[0]) for a in (
        e.X, g.clearance, g.first_substep, g.other, g.observations, g.errors, g.position_error, g.heading_error,
        e._F, g.finite[:, None], g.violation_time, g.mpc_cost, e._out["violated"], e._out["arrived"], g.cost,
        g.spec_rows, g.spec_violated)))


def pair_fields(engine: Any) -> tuple:
    """The ``brd`` field of an engine (:class:`EngineState`): its ``pair_control`` ``(1,)`` (made here if it has
    none: :data:`~dnmpc_gym.envs._pairs.PAIRS_FROM_N`, or never where the layout is not the standard one), the
    copies' ``pair_reach`` and ``agent_offset_min``."""
    e, pt = engine, engine.params
    ctl = getattr(e, "pair_control", None)
    if ctl is None:
        lay_ok = e.N > 1 and bool(np.array_equal(e._team_args[2][: 2 * e.N], np.tile(np.arange(e.N), 2)))
        ctl = e.pair_control = np.array([_pairs.PAIRS_FROM_N if lay_ok else 2**62], dtype=np.int64)
    return ctl, pt.pair_reach, pt.agent_offset_min


def state_for(engine: Any) -> EngineState:
    """The :class:`EngineState` of an :class:`~dnmpc_gym.envs.engine.Engine` (its arrays, not copies)."""
    from dnmpc_gym.envs._integrate import groups

    e = engine
    g, pt, o = e.geo, e.params, e._out
    dist = e.disturbance
    if e._draw_kind == DRAW_BALL:
        pcg = (e.streams.st, *e._ball_buffers())
    else:
        pcg = (e.streams.st, np.zeros((1, 1, 1, 1)), np.zeros((1, 1, 1)))
    C = 256 if e._draw_kind == DRAW_SINUSOID else 1  # the sinusoid's values per period start (_draws.sinusoid_kept)
    pcg = (*pcg, np.full(C, np.nan), np.zeros((C, e.S)))
    fields = (
        tuple(e._team_args),
        tuple(e.obs_layout.kernel_args),
        (*pt.kernel_args(), pt.start, pt.w_tilde, pt.goal_tolerance, pt.max_steps),
        (e.X, g.clearance, g.first_substep, g.other, g.observations, g.errors, g.position_error, g.heading_error,
         e._F, g.finite),
        (e.steps, e.t, e.episode_violations, g.violation_time, g.mpc_cost, o["rewards"], o["violated"],
         o["arrived"], o["success"], o["numerical_error"], o["terminated"], o["truncated"], e._vt_sub),
        (e.traj, e.U, e.W, e._t0, e._offsets_t, e._all),
        groups(e.team),
        (e.h, e.dt, e.violation_penalty, e._terminating, float(getattr(dist, "frequency", 0.0))),
        _ct_fields(e._continuous, e.B, e.N, e.S, pt.offset.shape[2], pt.targets.shape[2], pt.targets.shape[1]),
        pcg,
        (g.cost, g.spec_rows, g.spec_violated),
        _accel.post_scratch(e.S, e.obs_layout.position_dim, e.N, pt.targets.shape[1], pt.Wc.shape[2]),
        e._reset_template,
        pair_fields(e),
    )
    for part in fields:
        for a in part:
            if isinstance(a, np.ndarray) and not a.flags.c_contiguous:  # pragma: no cover - a programming error
                raise TypeError(f"engine array of shape {a.shape} is not C-contiguous")
    return new_state(*fields)
