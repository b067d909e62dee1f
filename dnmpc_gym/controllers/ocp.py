"""The per-agent finite-horizon optimal control problem (paper eq. (5)), built once with CasADi.

One :class:`AgentOCP` per agent is built at construction and solved at every
sampling time with new parameters (CasADi's ``direct_multiple_shooting``
habit: build the NLP once, call it many times). The decision variables are
the piecewise-constant inputs ``u_0 .. u_{K-1}`` (single shooting: the nominal
states are RK4 expressions of them, from the shared dynamics model).

Constraint points. The first control interval, the one that is applied, is
checked at ``points_first`` sub-points (default: the environment's 10
sub-steps, so the controller sees what the environment checks); later
intervals at ``points_later`` sub-points. At each point the *tightened* rows
of :mod:`dnmpc_gym.constraints` hold: obstacles and boundary (constants of the
scenario) and, per slot, the other agent's keep-out row and, for neighbours,
the keep-in row, against that agent's published prediction at the same time.

Between the points. A row that holds at two neighbouring points holds in
between too: the nominal arc stays within ``dt^2 / 8 max|p''|`` of its chord
(:meth:`~dnmpc_gym.dynamics.Dynamics.path_acceleration`), a keep-out row
subtracts ``l^2 / 4`` (``l`` the chord of the relative position) of both its
intervals from the squared distance, which keeps the whole chord outside
(``|(1-a)A + aB|^2 = (1-a)|A|^2 + a|B|^2 - a(1-a)|A - B|^2``), and the tube is
convex on each control interval. The first interval starts at "now" with a row
at the untightened spec, so the true clearance stays positive over it.

Parameters (``p``): current state, reference states at the K + 1 interval
nodes, the slots' positions now and predicted at each point and their keep-out
/ keep-in bounds (tightened for the pair by the coordinator except for the
agent's own tube, from :meth:`~dnmpc_gym.constraints.ConstraintSet.pair_bounds`),
the agent's own tube ``c`` at each point (``c[0] + c[1] * int g(u) tau dtau``,
applied to every row with :func:`~dnmpc_gym.constraints.tighten`), the unseen-agent displacement bound,
the agent's own constants (its obstacle and boundary bounds, input bound u~
and the weights Q, R, P), and (for the safety filter) the proposed first input
and the reference of the later inputs (the proposer's own tail; zero: a stop).

Slot rows written once: the rows of one slot (its keep-out and keep-in rows at every point) are
one SX function, called for every slot at once (``Function.map``, evaluated on SX), so the
Python that builds the FHOCP does not grow with the slot count; the rows are put back in the
order of the rows written out per slot and point (``mapped_slots=False``, the reference): the same
expression graph, the same plans to the last bit.

Build once, solve many: everything agent-specific is a parameter, so agents
with the same dynamics, horizon, constraint points, slot count and options
share one compiled solver. Pass the same ``shared`` dict to their
:class:`AgentOCP` constructors: the first builds the NLP and the solver
(:class:`FHOCPStructure`), the others reuse it. Each agent keeps its own solver
*memory* (a CasADi buffer: qpOASES' hot-start state, about 0.1 MB), its own
multipliers and bounds, so a shared solver gives bit-for-bit the plans of
per-agent solvers (same expression graph, same options, separate memories).

Costs: ``"track"`` is the paper's ``sum F(e_k, u_k) h + V(e_K)``;
``"filter"`` is ``||u_0 - u_RL||^2 + reg * sum_{k>=1} ||u_k - u_k^ref||^2`` (the
safety filter of :mod:`dnmpc_gym.controllers.safety_filter`; ``u^ref`` is the
``u_tail`` parameter, zero unless set with :meth:`AgentOCP.with_tail_reference`).
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from dnmpc_gym.constraints import Spec, tighten
from dnmpc_gym.controllers.neighbourhood import ReachableObstacles
from dnmpc_gym.controllers.row_selection import (
    obstacle_reach_margin,
    own_tube_bound,
    smooth_gain_bound,
)
from dnmpc_gym.dynamics import SmoothCasadiOps
from dnmpc_gym.scenario import Scenario

__all__ = ["AgentOCP", "FHOCPStructure", "SolveResult", "FAR", "quiet_stdout", "structure_key",
           "constraint_point_times", "obstacle_reach_margin", "own_tube_bound", "smooth_gain_bound"]


class quiet_stdout:  # noqa: N801 - used like contextlib helpers
    """Silence C-level stdout for a block (qpOASES prints its errors and banner with
    printf whatever ``printLevel`` says: casadi/casadi#3522). Costs a few microseconds."""

    _libc = None
    _devnull = -1  # one descriptor of os.devnull, opened on first use and kept

    def __enter__(self):
        import ctypes
        import os
        import sys

        if quiet_stdout._libc is None:
            quiet_stdout._libc = ctypes.CDLL(None)
            quiet_stdout._devnull = os.open(os.devnull, os.O_WRONLY)
        sys.stdout.flush()
        self._saved = os.dup(1)
        os.dup2(quiet_stdout._devnull, 1)
        return self

    def __exit__(self, *exc):
        import os

        quiet_stdout._libc.fflush(None)
        os.dup2(self._saved, 1)
        os.close(self._saved)
        return False

#: held while a shared solver hands out a memory or is rebuilt (the coordinators may solve
#: agents of one structure in parallel threads)
_SHARED_LOCK = threading.Lock()

#: distance (m) at which unused slots are parked; their rows are then inactive.
FAR = 1.0e3


@dataclass
class SolveResult:
    """One solve: inputs ``(K, m)``, success flag, solver status, time (ms), iterations."""

    inputs: np.ndarray
    success: bool
    status: str
    solve_ms: float
    iterations: int
    lam_g: np.ndarray | None = None


@dataclass
class FHOCPStructure:
    """What agents of one structure share: the NLP, the compiled solver and helper functions."""

    solver: Any
    plugin: str
    opts: dict[str, Any]
    g_fun: Any
    traj_fun: Any
    kinds: list
    keep: np.ndarray
    point_times: np.ndarray
    n_g: int
    n_p: int
    n_slack: int
    build_s: float
    #: the own tube at the constraint points, ``tube_fun(vec(U), vec(c)) -> (P,)`` metres
    tube_fun: Any = None
    #: retired memories of the current solver, over all agents sharing it (see AgentOCP.reset_memory)
    n_retired: int = 0


def structure_key(scenario: Scenario, index: int, **options: Any) -> tuple:
    """The key under which agent ``index``'s FHOCP is shared: its dynamics, the scenario's
    obstacle and workspace centres, the sampling time and every :class:`AgentOCP` option."""
    cs = scenario.constraint_set()
    dyn = scenario.agents[index].dynamics
    return (
        repr(sorted(dyn.to_dict().items())),
        scenario.sampling_time,
        scenario.margin,
        cs.obstacle_centres.tobytes(),
        cs.workspace_centre.tobytes(),
        repr(sorted((k, repr(v)) for k, v in options.items())),
    )


def constraint_point_times(h: float, K: int, points_first: int, points_later: int) -> np.ndarray:
    """The FHOCP's constraint points (s after now): ``points_first`` in the applied interval,
    ``points_later`` in each later one, each interval's last point at its end."""
    return np.concatenate(
        [h / points_first * np.arange(1, points_first + 1)]
        + [k * h + h / points_later * np.arange(1, points_later + 1) for k in range(1, K)]
    )


class AgentOCP:
    """The FHOCP of one agent.

    Args:
        scenario: the scenario; ``index`` selects the agent.
        horizon_steps: K = T_p / h.
        points_first, points_later: constraint points per interval.
        slots: how many other agents (in range or neighbours) the problem holds.
        cost: ``"track"`` (DNMPC) or ``"filter"`` (safety filter).
        terminal_set: ``"off"``, ``"soft"`` or ``"hard"``; V(e_K) <= eps_omega.
        eps_omega: terminal level.
        solver: ``"sqp"`` (CasADi sqpmethod + qpOASES) or ``"ipopt"``.
        solver_options: extra options merged into the solver's.
        filter_regularisation: weight of the later inputs in the filter cost.
        shared: a dict of compiled structures (see the module docstring); ``None``
            builds a solver for this agent alone.
        obstacle_slots: ``None`` (default): a row for every obstacle of the scenario at every
            point, the centres compiled in as constants. A number ``S_o``: rows for ``S_o``
            obstacle *slots* (centres and bounds are parameters), filled by :meth:`params` with
            the obstacles that can bind over the horizon from the agent's position now (the
            others provably hold, see :func:`obstacle_reach_margin`); unused slots are parked
            ``FAR`` away. ``S_o`` must be at least
            :meth:`~dnmpc_gym.controllers.neighbourhood.ReachableObstacles.bound` (a position
            with more reachable obstacles raises).
        obstacle_tube: with ``obstacle_slots``, the largest own tube (m, :func:`own_tube_bound`)
            of any ``c`` passed to :meth:`params` (a larger one raises): it sets the reach.
        mapped_slots: build the slot rows from one slot's SX function mapped over the slots (the
            default) or write them out per slot and point (``False``: the reference, the same rows
            and plans bit for bit, slower to build at many slots).
        neighbour_slots: ``None`` (default): a keep-in (connectivity) row for every slot. A number
            ``S_n <= slots``: keep-in rows for the first ``S_n`` slots only (the coordinator fills
            the slots neighbours first, and an agent has at most ``S_n`` neighbours); the other
            slots' keep-in bound must be inactive (``>= 10 FAR``, a slot without a neighbour: the
            row ``b^2 - |d|^2`` then holds for every plan), else :meth:`params` raises.
    """

    def __init__(
        self,
        scenario: Scenario,
        index: int,
        horizon_steps: int,
        points_first: int = 10,
        points_later: int = 2,
        slots: int = 2,
        cost: str = "track",
        terminal_set: str = "off",
        eps_omega: float = 0.0035,
        terminal_penalty: float = 100.0,
        solver: str = "sqp",
        solver_options: dict[str, Any] | None = None,
        filter_regularisation: float = 1e-3,
        max_iter: int = 30,
        shared: dict | None = None,
        obstacle_slots: int | None = None,
        obstacle_tube: float | None = None,
        neighbour_slots: int | None = None,
        mapped_slots: bool = True,
    ) -> None:
        if terminal_set not in ("off", "soft", "hard"):
            raise ValueError(f"terminal_set must be 'off', 'soft' or 'hard', got {terminal_set!r}")
        if cost not in ("track", "filter"):
            raise ValueError(f"cost must be 'track' or 'filter', got {cost!r}")
        self.scenario = scenario
        self.index = index
        agent = scenario.agents[index]
        self.agent = agent
        dyn = self.dyn = agent.dynamics
        nx, nu, n = dyn.state_dim, dyn.input_dim, dyn.position_dim
        self.K = K = int(horizon_steps)
        h = scenario.sampling_time
        self.slots = S = int(slots)
        #: slots with a keep-in row (None: all)
        self.neighbour_slots = None if neighbour_slots is None else int(neighbour_slots)
        if self.neighbour_slots is not None and not 0 <= self.neighbour_slots <= S:
            raise ValueError(f"{agent.name}'s FHOCP: neighbour_slots must be between 0 and slots = {S}, "
                             f"got {neighbour_slots!r}")
        cs = scenario.constraint_set()
        eps = scenario.margin
        self.point_times = constraint_point_times(h, K, points_first, points_later)
        self.n_points = len(self.point_times)
        self.n_first = points_first

        self.nu, self.nx, self.n = nu, nx, n
        self.solver_name = solver
        b_obstacles, b_boundary = cs.agent_bounds(index, eps)  # O(L): no (N, N) array per agent
        L = len(cs.obstacle_radii)
        #: obstacle slots (None: a row for every obstacle, see the class docstring)
        self.obstacle_slots = None if obstacle_slots is None else int(obstacle_slots)
        self.obstacle_bounds = np.asarray(b_obstacles, float).reshape(L)
        if self.obstacle_slots is not None:
            if self.obstacle_slots < 1:
                raise ValueError(f"{agent.name}'s FHOCP: obstacle_slots must be a positive integer or None, "
                                 f"got {obstacle_slots!r}")
            margin = obstacle_reach_margin(dyn, agent.input_bound, self.point_times,
                                           0.0 if obstacle_tube is None else float(obstacle_tube))
            if margin is None:
                raise ValueError(f"{agent.name}'s FHOCP: obstacle_slots needs a speed bound of the model "
                                 f"{dyn!r} (see neighbourhood.position_speed_bound); use obstacle_slots=None")
            #: the own tube bound (m) the reach was computed with, and the tube gain bound (1/s)
            self.obstacle_tube = 0.0 if obstacle_tube is None else float(obstacle_tube)
            self._gain_bound = smooth_gain_bound(dyn, agent.input_bound)
            #: which obstacles can bind from a position (see :func:`obstacle_reach_margin`)
            self.reachable = ReachableObstacles(cs.obstacle_centres.reshape(L, n), self.obstacle_bounds, margin)
            #: the obstacle held by each slot (-1: parked), kept while it stays within reach
            self.obstacle_slot_ids = np.full(self.obstacle_slots, -1, dtype=np.intp)
            self._obstacle_cache: tuple[bytes, np.ndarray] | None = None
        #: this agent's constants in ``p``: obstacle bounds (L,; none with obstacle slots), boundary
        #: bound, u~, vec Q, R, P
        self.constants = np.concatenate([
            self.obstacle_bounds if self.obstacle_slots is None else np.zeros(0), [b_boundary],
            [agent.input_bound], np.asarray(agent.Q, float).reshape(-1, order="F"),
            np.asarray(agent.R, float).reshape(-1, order="F"), np.asarray(agent.P, float).reshape(-1, order="F"),
        ])
        options = dict(K=K, points_first=points_first, points_later=points_later, slots=S, cost=cost,
                       terminal_set=terminal_set, eps_omega=eps_omega, terminal_penalty=terminal_penalty,
                       solver=solver, solver_options=solver_options or {},
                       filter_regularisation=filter_regularisation, max_iter=max_iter)
        if self.obstacle_slots is not None:  # a key of its own (and None keeps the keys of before)
            options["obstacle_slots"] = self.obstacle_slots
        if self.neighbour_slots is not None:
            options["neighbour_slots"] = self.neighbour_slots
        if not mapped_slots:  # the reference build: a key of its own (the default keeps the keys of before)
            options["mapped_slots"] = False
        key = structure_key(scenario, index, **options)
        st = None if shared is None else shared.get(key)
        #: seconds this constructor spent building the solver (0 when it reused a shared one)
        self.build_s = 0.0
        if st is None:
            st = self._build(**options)
            self.build_s = st.build_s
            if shared is not None:
                shared[key] = st
        self.structure = st
        self._plugin, self._opts = st.plugin, st.opts
        self.g_fun, self.traj_fun = st.g_fun, st.traj_fun
        self.kinds = st.kinds
        #: rows that must hold for an input sequence to be applied (all but the terminal set)
        self._keep = st.keep
        self.n_g, self.n_p, self.n_slack = st.n_g, st.n_p, st.n_slack
        #: silence qpOASES' printf output during solves (set False to debug the QP solver)
        self.quiet = solver == "sqp"
        ub = agent.input_bound
        self.lbx = np.concatenate([np.full(nu * K, -ub), np.zeros(self.n_slack)])
        self.ubx = np.concatenate([np.full(nu * K, ub), np.full(self.n_slack, np.inf)])
        self.lbg = np.zeros(self.n_g)
        self.ubg = np.full(self.n_g, np.inf)
        self._lam = None
        self._retired: list[Any] = []

    def _build(self, K, points_first, points_later, slots, cost, terminal_set, eps_omega, terminal_penalty,
               solver, solver_options, filter_regularisation, max_iter, obstacle_slots=None,
               neighbour_slots=None, mapped_slots=True) -> FHOCPStructure:
        """Build the NLP (agent constants as parameters) and its solver."""
        t0 = time.perf_counter()
        dyn, cs = self.dyn, self.scenario.constraint_set()
        nx, nu, n, S, P = self.nx, self.nu, self.n, slots, self.n_points
        h = self.scenario.sampling_time
        L = len(cs.obstacle_radii)
        U = ca.SX.sym("u", nu, K)
        x0 = ca.SX.sym("x0", nx)
        ref = ca.SX.sym("ref", nx, K + 1)
        Pq = P + 1  # "now" (column 0) and the constraint points
        q = ca.SX.sym("q", n, S * Pq)  # slot s, point p (0 = now) at column s * (P + 1) + p
        b_out = ca.SX.sym("b_out", S, Pq)  # slot s's keep-out bound at point p (0: now, untightened), metres
        S_n = S if neighbour_slots is None else int(neighbour_slots)  # slots with a keep-in row
        b_in = ca.SX.sym("b_in", S_n, Pq)  # and its keep-in bound (parked slots: far, inactive)
        c = ca.SX.sym("c", 2, P)  # own tube at point p: c[0, p] + c[1, p] * (speed integral of the plan)
        delta = ca.SX.sym("delta")
        if obstacle_slots is None:  # every obstacle, its centre a constant
            obst_c = [cs.obstacle_centres[l_i] for l_i in range(L)]
        else:  # obstacle slots: centre (n) and bound per slot are parameters
            L = int(obstacle_slots)
            obst_cm = ca.SX.sym("obstacle_centres", n, L)
            obst_c = [obst_cm[:, l_i] for l_i in range(L)]
        obst_b = ca.SX.sym("b_obstacles", L)
        bnd_b = ca.SX.sym("b_boundary")
        ub = ca.SX.sym("u_bound")
        Q, R, Pm = ca.SX.sym("Q", nx, nx), ca.SX.sym("R", nu, nu), ca.SX.sym("P", nx, nx)
        u_prop = ca.SX.sym("u_prop", nu)
        u_tail = ca.SX.sym("u_tail", nu, K - 1)  # the filter's reference of u_1 .. u_{K-1}
        eps = self.scenario.margin

        x = x0
        J = 0
        pts = []
        nodes = [x0]
        for k in range(K):
            m = points_first if k == 0 else points_later
            if cost == "track":
                e = x - ref[:, k]
                J += (ca.bilin(Q, e, e) + ca.bilin(R, U[:, k], U[:, k])) * h
            for _ in range(m):
                x = dyn.rk4_casadi(x, U[:, k], h / m, 1)
                pts.append(x[:n])
            nodes.append(x)
        e_T = x - ref[:, K]
        V = ca.bilin(Pm, e_T, e_T)
        if cost == "track":
            J += V
        else:
            J = ca.sumsqr(U[:, 0] - u_prop) + filter_regularisation * ca.sumsqr(U[:, 1:] - u_tail)

        # The own tube (DynamicsTube: c = w s + w int g(u) tau dtau, the plan's gains as CasADi terms;
        # a fixed tube has c[1] = 0) and the inter-sample terms of each interval between points:
        # the nominal arc is within dt^2 / 8 max|p''| of its chord, and a chord of length l between two
        # points of squared distance >= rho^2 + l^2 / 4 from a centre stays rho away from it.
        times = self.point_times
        k_of = np.minimum((times - 1e-12) // h, K - 1).astype(int)  # control interval of each point
        lo = np.arange(K) * h
        hi = np.minimum(times[:, None], (np.arange(K) + 1) * h)
        Jt = np.where(hi > lo, 0.5 * (hi * hi - lo * lo), 0.0)  # (P, K): int over interval k up to t_p of tau
        smooth = SmoothCasadiOps
        gain = [dyn.tube_gain([U[j, k] for j in range(nu)], smooth) for k in range(K)]
        acc = [dyn.path_acceleration([U[j, k] for j in range(nu)], smooth) for k in range(K)]
        gain = [0 if g_ is None else g_ for g_ in gain]
        acc = [0 if a_ is None else a_ for a_ in acc]
        c_own = []
        for p_i in range(P):
            integral = sum(float(Jt[p_i, k]) * gain[k] for k in range(K) if Jt[p_i, k] > 0)
            c_own.append(c[0, p_i] + c[1, p_i] * integral)
        prev_t = np.concatenate([[0.0], times[:-1]])
        dts = times - prev_t
        dev = [float(dts[p_i]) ** 2 / 8.0 * acc[int(k_of[p_i])] for p_i in range(P)]  # interval ending at p
        chain = [x0[:n], *pts]
        step = [chain[p_i + 1] - chain[p_i] for p_i in range(P)]  # own chord of the interval ending at p

        def keep_in(rho, d):
            return rho * ca.fabs(rho) - ca.sumsqr(d)  # rho |rho| >= |d|^2: also refuses rho < 0

        g = []
        kinds = []
        point_data = []  # per point (now first): position, inter-sample term, own tube
        for p_i in range(-1, P):  # -1: now (the first interval's left end, untightened: the true specs)
            if p_i < 0:
                pt, dv, ln, c_p = x0[:n], dev[0], [step[0]], 0
            else:
                pt = pts[p_i]
                right = p_i + 1 < P
                dv = dev[p_i] + (dev[p_i + 1] if right else 0)
                ln = [step[p_i], step[p_i + 1]] if right else [step[p_i]]
                c_p = c_own[p_i]
            l2 = sum(ca.sumsqr(v) for v in ln) / 4.0
            point_data.append((pt, dv, c_p))
            for l_i in range(L):
                b = tighten(Spec.OBSTACLES, obst_b[l_i], -eps if p_i < 0 else c_p)
                g.append(ca.sumsqr(pt - obst_c[l_i]) - l2 - (b + dv) ** 2)
                kinds.append((Spec.OBSTACLES, p_i, l_i))
            b = tighten(Spec.BOUNDARY, bnd_b, -eps if p_i < 0 else c_p)
            g.append(keep_in(b - dv, pt - cs.workspace_centre))
            kinds.append((Spec.BOUNDARY, p_i, -1))
            for s in range(0 if mapped_slots else S):
                col = s * Pq + p_i + 1
                rel = pt - q[:, col]
                if p_i < 0:
                    lr = [step[0] - (q[:, col + 1] - q[:, col])]
                else:
                    lr = [step[p_i] - (q[:, col] - q[:, col - 1])]
                    if p_i + 1 < P:
                        lr.append(step[p_i + 1] - (q[:, col + 1] - q[:, col]))
                l2r = sum(ca.sumsqr(v) for v in lr) / 4.0
                g.append(ca.sumsqr(rel) - l2r - (tighten(Spec.AGENTS, b_out[s, p_i + 1], c_p) + dv) ** 2)
                kinds.append((Spec.AGENTS, p_i, s))
                if s < S_n:
                    g.append(keep_in(tighten(Spec.NEIGHBOURS, b_in[s, p_i + 1], c_p) - dv, rel))
                    kinds.append((Spec.NEIGHBOURS, p_i, s))
        slot_rows = None
        if mapped_slots and S > 0:  # every slot's rows at once, slot-major (put in order below)
            slot_rows = self._slot_rows(point_data, step, q, b_out, b_in, P, S, S_n, keep_in)
            for s_ in range(S):
                for p_i in range(-1, P):
                    kinds.append((Spec.AGENTS, p_i, s_))
                    if s_ < S_n:
                        kinds.append((Spec.NEIGHBOURS, p_i, s_))
        n_main = len(g)
        # Unseen agents (Assumption 2 gives no information about them): bound the
        # displacement over the applied interval, see DNMPC docs.
        for p_i in range(points_first):
            g.append(delta * delta - ca.sumsqr(pts[p_i] - x0[:n]))
            kinds.append(("unseen", p_i, -1))
        for k in range(K):
            g.append(ub * ub - ca.sumsqr(U[:, k]))
            kinds.append(("input", k, -1))
        w = [ca.vec(U)]
        n_slack = 0
        if terminal_set == "hard":
            g.append(eps_omega - V)
            kinds.append(("terminal", K, -1))
        elif terminal_set == "soft":
            sigma = ca.SX.sym("sigma")
            w.append(sigma)
            n_slack = 1
            g.append(eps_omega + sigma - V)
            kinds.append(("terminal", K, -1))
            g.append(sigma)
            kinds.append(("slack", K, -1))
            J += terminal_penalty * sigma
        wv = ca.vertcat(*w)
        obst_p = [obst_b] if obstacle_slots is None else [ca.vec(obst_cm), obst_b]
        pv = ca.vertcat(x0, ca.vec(ref), ca.vec(q), ca.vec(b_out), ca.vec(b_in), ca.vec(c), delta,
                        *obst_p, bnd_b, ub, ca.vec(Q), ca.vec(R), ca.vec(Pm), u_prop, ca.vec(u_tail))
        if slot_rows is None:
            gv = ca.vertcat(*g)
        else:
            # the unrolled rows' order: per point its obstacle and boundary rows, then per slot its
            # keep-out and keep-in rows; then the rest
            gv = ca.vertcat(*g[:n_main], slot_rows, *g[n_main:])
            at = {k: r for r, k in enumerate(kinds)}
            order = []
            for p_i in range(-1, P):
                order += [at[(Spec.OBSTACLES, p_i, l_i)] for l_i in range(L)] + [at[(Spec.BOUNDARY, p_i, -1)]]
                for s_ in range(S):
                    order.append(at[(Spec.AGENTS, p_i, s_)])
                    if s_ < S_n:
                        order.append(at[(Spec.NEIGHBOURS, p_i, s_)])
            order += list(range(n_main + slot_rows.numel(), len(kinds)))
            kinds = [kinds[r] for r in order]
            gv = gv[order]
        keep = np.array([k[0] not in ("terminal", "slack") for k in kinds])
        nlp = {"x": wv, "p": pv, "f": J, "g": gv}
        name = f"fhocp_{self.agent.name}"
        if solver == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.max_iter": int(max_iter),
                    "ipopt.tol": 1e-6, "ipopt.warm_start_init_point": "yes"}
            plugin, opts = "ipopt", {**opts, **(solver_options or {})}
            nlp_solver = ca.nlpsol(name, "ipopt", nlp, opts)
        elif solver == "sqp":
            opts = {
                "qpsol": "qpoases",
                "qpsol_options": {"printLevel": "none", "error_on_fail": False},
                "print_header": False,
                "print_iteration": False,
                "print_time": 0,
                "print_status": False,
                "error_on_fail": False,
                # the filter's cost has a tiny Hessian on u_1.. (reg I): reflected eigenvalues of
                # the Lagrangian's curvature made qpOASES fail on most of its QPs (measured on
                # the paper scenario behind a PPO policy: 165 of 300 agent-steps fell back to
                # the previous plan and the team stalled); "regularize" solved them
                "convexify_strategy": "regularize" if cost == "filter" else "eigen-reflect",
                "tol_du": 1e-3,
                "tol_pr": 1e-6,
                "max_iter": max_iter,
            }
            plugin, opts = "sqpmethod", {**opts, **(solver_options or {})}
            with quiet_stdout():  # qpOASES' licence banner
                nlp_solver = ca.nlpsol(name, "sqpmethod", nlp, opts)
        else:
            raise ValueError(f"solver must be 'sqp' or 'ipopt', got {solver!r}")
        g_fun = ca.Function("g", [wv, pv], [gv])
        traj_fun = ca.Function("traj", [x0, ca.vec(U)], [ca.horzcat(*pts), ca.horzcat(*nodes)])
        #: the agent's own tube at the constraint points (P,) for inputs and the c parameter
        self_tube = ca.Function("own_tube", [ca.vec(U), ca.vec(c)], [ca.vertcat(*c_own)])
        return FHOCPStructure(nlp_solver, plugin, opts, g_fun, traj_fun, kinds, keep, self.point_times,
                              int(gv.numel()), int(pv.numel()), n_slack, time.perf_counter() - t0, tube_fun=self_tube)

    @staticmethod
    def _slot_rows(point_data: list, step: list, q: Any, b_out: Any, b_in: Any, P: int, S: int, S_n: int,
                   keep_in: Any) -> Any:
        """Every slot's rows, slot-major (slot s: per point, now first, its keep-out row and, for
        ``s < S_n``, its keep-in row), as one SX column. The rows of one slot are written once, as an
        SX function of the own trajectory's terms (positions ``(n, P+1)`` now first, inter-sample
        terms ``(P+1,)``, own tube ``(P,)``, chords ``(n, P)``) and the slot's parameters (positions
        ``(n, P+1)``, keep-out and keep-in bounds ``(1, P+1)``), and called for all slots at once
        (``Function.map``, evaluated on SX: CasADi writes out the same expressions in C++), instead
        of once per slot and point in Python: the same rows, built in a time that hardly grows with
        ``S``."""
        n, Pq = point_data[0][0].numel(), P + 1
        pt = ca.SX.sym("pt", n, Pq)
        dv = ca.SX.sym("dv", Pq)
        cp = ca.SX.sym("cp", P)
        st = ca.SX.sym("st", n, P)
        qs = ca.SX.sym("q", n, Pq)
        bo = ca.SX.sym("b_out", 1, Pq)
        bi = ca.SX.sym("b_in", 1, Pq)
        out_rows, in_rows = [], []
        for p_i in range(-1, P):  # the expressions of the unrolled rows (see _build), one slot
            col = p_i + 1
            c_p = 0 if p_i < 0 else cp[p_i]
            rel = pt[:, col] - qs[:, col]
            if p_i < 0:
                lr = [st[:, 0] - (qs[:, col + 1] - qs[:, col])]
            else:
                lr = [st[:, p_i] - (qs[:, col] - qs[:, col - 1])]
                if p_i + 1 < P:
                    lr.append(st[:, p_i + 1] - (qs[:, col + 1] - qs[:, col]))
            l2r = sum(ca.sumsqr(v) for v in lr) / 4.0
            out_rows.append(ca.sumsqr(rel) - l2r - (tighten(Spec.AGENTS, bo[col], c_p) + dv[col]) ** 2)
            in_rows.append(keep_in(tighten(Spec.NEIGHBOURS, bi[col], c_p) - dv[col], rel))
        terms = [ca.horzcat(*[ca.SX(d[0]) for d in point_data]), ca.vertcat(*[ca.SX(d[1]) for d in point_data]),
                 ca.vertcat(*[ca.SX(d[2]) for d in point_data[1:]]), ca.horzcat(*[ca.SX(v) for v in step])]
        parts = []
        if S_n:
            both = [r for pair in zip(out_rows, in_rows, strict=True) for r in pair]
            f_in = ca.Function("slot_rows", [pt, dv, cp, st, qs, bo, bi], [ca.vertcat(*both)])
            parts.append(ca.vec(f_in.map(S_n)(*terms, q[:, : S_n * Pq], ca.reshape(b_out[:S_n, :].T, 1, S_n * Pq),
                                              ca.reshape(b_in.T, 1, S_n * Pq))))
        if S > S_n:
            f_out = ca.Function("slot_rows_out", [pt, dv, cp, st, qs, bo], [ca.vertcat(*out_rows)])
            parts.append(ca.vec(f_out.map(S - S_n)(*terms, q[:, S_n * Pq:],
                                                   ca.reshape(b_out[S_n:, :].T, 1, (S - S_n) * Pq))))
        return ca.vertcat(*parts)

    # -- parameters ------------------------------------------------------
    def params(
        self,
        x0: np.ndarray,
        ref: np.ndarray,
        slot_positions: np.ndarray,
        b_out: np.ndarray,
        b_in: np.ndarray,
        c: np.ndarray,
        delta: float,
        u_prop: np.ndarray | None = None,
    ) -> np.ndarray:
        """Pack the parameter vector. ``ref`` ``(K+1, n_x)``; ``slot_positions`` ``(S, P+1, n)``:
        each slot's position now (column 0, measured) and at the constraint points;
        ``b_out``/``b_in`` ``(S, P+1)``: its keep-out and keep-in bounds, column 0 untightened
        (the true spec over the first interval), the others tightened for the pair except for
        the agent's own tube (see ``_Coordinator._slot_data``); ``c`` ``(2, P)``: the agent's own
        tube, ``c[0] + c[1] * int_0^s g(u) tau dtau`` at each point (a ``(P,)`` fixed tube is
        ``c[1] = 0``), also for the obstacle and boundary rows; ``delta``: the unseen-agent
        displacement bound. With obstacle slots, the slots are filled with the obstacles within
        reach of ``x0`` (:meth:`obstacle_params`)."""
        shape = (self.slots, self.n_points + 1)
        for what, arr in (("b_out", b_out), ("b_in", b_in)):
            if np.shape(arr) != shape:
                raise ValueError(f"{self.agent.name}'s FHOCP: {what} must have shape {shape} "
                                 f"(slots x (now and the constraint points)), got {np.shape(arr)}")
        if np.shape(slot_positions) != (*shape, self.n):
            raise ValueError(f"{self.agent.name}'s FHOCP: slot_positions must have shape {(*shape, self.n)}, "
                             f"got {np.shape(slot_positions)}")
        c = np.asarray(c, dtype=float)
        if c.shape == (self.n_points,):
            c = np.vstack([c, np.zeros(self.n_points)])
        if c.shape != (2, self.n_points):
            raise ValueError(f"{self.agent.name}'s FHOCP: c must have shape (2, {self.n_points}) or "
                             f"({self.n_points},), got {c.shape}")
        q = np.transpose(slot_positions, (2, 0, 1)).reshape(self.n, -1)  # (n, S*(P+1))
        if self.neighbour_slots is not None:
            rest = np.asarray(b_in)[self.neighbour_slots:]
            if rest.size and not np.all(rest >= 10 * FAR - 1e-6):
                s = self.neighbour_slots + int(np.argmax(np.any(rest < 10 * FAR - 1e-6, axis=1)))
                raise ValueError(f"{self.agent.name}'s FHOCP: slot {s} has a keep-in bound "
                                 f"{float(np.min(np.asarray(b_in)[s])):.3f} m, but only slots 0 to "
                                 f"{self.neighbour_slots - 1} have keep-in rows (neighbours fill the first slots)")
            b_in = np.asarray(b_in)[: self.neighbour_slots]
        if self.obstacle_slots is None:
            obst = np.zeros(0)
        else:
            tube = own_tube_bound(c, self.point_times, self._gain_bound)
            if tube > self.obstacle_tube + 1e-9:
                raise ValueError(f"{self.agent.name}'s FHOCP: the own tube reaches {tube:.4f} m, more than the "
                                 f"{self.obstacle_tube:.4f} m its obstacle slots were chosen for")
            obst = self.obstacle_params(x0)
        return np.concatenate(
            [x0, ref.reshape(-1), q.reshape(-1, order="F"), np.ravel(b_out, order="F"), np.ravel(b_in, order="F"),
             np.ravel(c, order="F"), [delta], obst, self.constants,
             np.zeros(self.nu) if u_prop is None else u_prop, np.zeros(self.nu * (self.K - 1))]
        )

    def obstacle_params(self, x0: np.ndarray) -> np.ndarray:
        """The obstacle slots' part of ``p`` for the state ``x0``: the centres ``(n, S_o)`` column-major,
        then the bounds ``(S_o,)`` (m). The obstacles within reach of ``x0``'s position
        (:meth:`~dnmpc_gym.controllers.neighbourhood.ReachableObstacles.select`) keep the slots they
        held at the previous call (the solver's multipliers and active set stay with their rows),
        new ones take the free slots in order; free slots are parked ``FAR`` away (bound 0).

        Raises:
            RuntimeError: more obstacles within reach than slots (the slot count is below the
                bound of :meth:`~dnmpc_gym.controllers.neighbourhood.ReachableObstacles.bound`)."""
        n, S_o = self.n, self.obstacle_slots
        pos = np.asarray(x0, dtype=float)[:n]
        key = pos.tobytes()
        if self._obstacle_cache is not None and self._obstacle_cache[0] == key:
            return self._obstacle_cache[1]
        ids = self.reachable.select(pos)
        if len(ids) > S_o:
            d = np.linalg.norm(self.reachable.centres[ids] - pos, axis=1)
            raise RuntimeError(
                f"{self.agent.name} at {np.round(pos, 3).tolist()} has {len(ids)} obstacles within reach "
                f"({', '.join(f'obstacle_{k} at {dk:.2f} m' for k, dk in zip(ids, d, strict=True))}), "
                f"more than its FHOCP's {S_o} obstacle slots")
        slot_ids = self.obstacle_slot_ids
        slot_ids[~np.isin(slot_ids, ids)] = -1
        new = ids[~np.isin(ids, slot_ids)]
        slot_ids[np.flatnonzero(slot_ids < 0)[: len(new)]] = new
        centres = np.tile(pos + FAR, (S_o, 1))  # parked: far away, inactive
        bounds = np.zeros(S_o)
        used = slot_ids >= 0
        centres[used] = self.reachable.centres[slot_ids[used]]
        bounds[used] = self.obstacle_bounds[slot_ids[used]]
        out = np.concatenate([centres.T.reshape(-1, order="F"), bounds])
        self._obstacle_cache = (key, out)
        return out

    def reset_obstacle_slots(self) -> None:
        """Forget which obstacle held which slot (an episode does not depend on the ones before it)."""
        if self.obstacle_slots is not None:
            self.obstacle_slot_ids[:] = -1
            self._obstacle_cache = None

    def with_tail_reference(self, p: np.ndarray, tail: np.ndarray | None) -> np.ndarray:
        """``p`` with the filter cost's reference of the later inputs ``u_1 .. u_{K-1}`` set to
        ``tail`` ``(K-1, m)`` (``None``: zero, a stop). Only the ``"filter"`` cost reads it; no row
        depends on it."""
        k = self.nu * (self.K - 1)
        out = np.array(p, dtype=float)
        if tail is None:
            out[out.size - k:] = 0.0
            return out
        tail = np.asarray(tail, dtype=float)
        if tail.shape != (self.K - 1, self.nu) or not np.all(np.isfinite(tail)):
            raise ValueError(f"{self.agent.name}'s FHOCP: the tail reference must be a finite "
                             f"({self.K - 1}, {self.nu}) array, got shape {tail.shape}")
        out[out.size - k:] = tail.reshape(-1)  # row k-1 is u_k; the parameter is (m, K-1) column-major
        return out

    def own_tube(self, inputs: np.ndarray, c: np.ndarray) -> np.ndarray:
        """The agent's own tube (m) at the constraint points for ``inputs`` ``(K, m)`` and ``c`` ``(2, P)``."""
        c = np.asarray(c, dtype=float)
        if c.shape == (self.n_points,):
            return c.copy()
        return np.asarray(self.structure.tube_fun(np.asarray(inputs, float).reshape(-1), c.reshape(-1, order="F"))
                          ).reshape(-1)

    def constraint_values(self, inputs: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Every row's value ``(n_g,)`` for ``inputs`` ``(K, m)`` (slack at 1e9) and ``p``: CasADi's
        buffer interface on preallocated arrays (one evaluation, no DM conversion; 7x faster)."""
        if "_gev" not in self.__dict__:
            self._gin = (np.zeros(self.nu * self.K + self.n_slack), np.zeros(self.n_p))
            self._gin[0][self.nu * self.K:] = 1e9
            self._gout = np.zeros(self.n_g)
            self._gbuf, self._gev = self.g_fun.buffer()
            for k, a in enumerate(self._gin):
                self._gbuf.set_arg(k, memoryview(a))
            self._gbuf.set_res(0, memoryview(self._gout))
        self._gin[0][: self.nu * self.K] = np.asarray(inputs, dtype=float).reshape(-1)
        self._gin[1][:] = p
        self._gev()
        return self._gout.copy()

    def is_feasible(self, inputs: np.ndarray, p: np.ndarray, tol: float = 1e-7) -> bool:
        """Whether ``inputs`` ``(K, m)`` satisfy every row (terminal rows excepted) for ``p``."""
        return self._rows_hold(self.constraint_values(inputs, p), tol)

    def _rows_hold(self, g: np.ndarray, tol: float) -> bool:
        return bool(np.all(g[self._keep] >= -tol))

    def trajectory(self, x0: np.ndarray, inputs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nominal positions at the constraint points ``(P, n)`` and states at the nodes ``(K+1, n_x)``."""
        if "_tev" not in self.__dict__:
            self._bind()
        self._tin[0][:] = x0
        self._tin[1][:] = inputs.reshape(-1)
        self._tev()
        return self._tout[0].T.copy(), self._tout[1].T.copy()

    # -- CasADi's buffer interface: preallocated numpy arrays, no conversions -------------
    def _bind(self) -> None:
        nw = self.lbx.size
        self._in = {"x0": np.zeros(nw), "p": np.zeros(self.n_p), "lbx": self.lbx.copy(), "ubx": self.ubx.copy(),
                    "lbg": self.lbg.copy(), "ubg": self.ubg.copy(), "lam_x0": np.zeros(nw),
                    "lam_g0": np.zeros(self.n_g)}
        self._out = {"x": np.zeros(nw), "f": np.zeros(1), "g": np.zeros(self.n_g), "lam_x": np.zeros(nw),
                     "lam_g": np.zeros(self.n_g), "lam_p": np.zeros(self.n_p)}
        with _SHARED_LOCK, quiet_stdout():  # a new solver memory: qpOASES prints its banner again
            self._bound_solver = self.structure.solver
            self._buf, self._ev = self._bound_solver.buffer()
        for k, name in enumerate(self.solver.name_in()):
            self._buf.set_arg(k, memoryview(self._in[name]))
        for k, name in enumerate(self.solver.name_out()):
            self._buf.set_res(k, memoryview(self._out[name]))
        P, K = self.n_points, self.K
        self._tin = (np.zeros(self.nx), np.zeros(self.nu * K))
        self._tout = (np.zeros((self.n, P), order="F"), np.zeros((self.nx, K + 1), order="F"))
        self._tbuf, self._tev = self.traj_fun.buffer()
        for k, a in enumerate(self._tin):
            self._tbuf.set_arg(k, memoryview(a))
        for k, a in enumerate(self._tout):
            self._tbuf.set_res(k, memoryview(a.reshape(-1, order="F")))

    def __getstate__(self) -> dict:  # the buffers hold raw pointers
        state = self.__dict__.copy()
        for key in ("_in", "_out", "_buf", "_ev", "_tin", "_tout", "_tbuf", "_tev", "_retired", "_bound_solver",
                    "_gin", "_gout", "_gbuf", "_gev"):
            state.pop(key, None)
        return state

    @property
    def solver(self) -> Any:
        """The compiled solver (shared by the agents of this structure)."""
        return self.structure.solver

    #: retired solver memories of one agent kept before the solver is rebuilt (0.1 to 0.6 MB each,
    #: 4 to 51 slots).
    MAX_RETIRED = 32
    #: retired memories of all the agents of a structure kept before it is rebuilt: bounds the
    #: memory of a swarm (500 agents x 32 would be gigabytes).
    MAX_RETIRED_SHARED = 128

    def reset_memory(self) -> None:
        """Make the next solve start from a fresh solver memory.

        sqpmethod's qpOASES hot-starts every QP from the state the previous
        solve left in the same memory. After some failed solves that state is
        broken and every later solve fails too (measured: the safety filter
        on the paper scenario, one solver object reused for 22 episodes,
        fallbacks grew from ~10 to ~150 per episode; a fresh memory solved
        the same problems). :meth:`solve` calls this after every failure, the
        coordinators on ``reset()`` (so an episode does not depend on the
        ones before it). CasADi hands a released memory out again as it is,
        so retired memories are kept alive while their solver hands out new
        ones; once ``MAX_RETIRED`` of this agent's, or ``MAX_RETIRED_SHARED``
        of all the structure's agents, have piled up, the shared solver is
        rebuilt from its own NLP (``solver.oracle()``) for every agent of the
        structure, and memories of replaced solvers (which hand out no more) are
        let go, each agent's at its next reset.
        """
        retired = self.__dict__.setdefault("_retired", [])
        st = self.structure
        if "_buf" in self.__dict__:
            retired.append((self._buf, self._ev, self._bound_solver))
            if self._bound_solver is st.solver:
                st.n_retired += 1
        for key in ("_in", "_out", "_buf", "_ev", "_tin", "_tout", "_tbuf", "_tev", "_bound_solver"):
            self.__dict__.pop(key, None)
        self._lam = None
        mine = sum(r[2] is st.solver for r in retired)
        if mine >= self.MAX_RETIRED or st.n_retired >= self.MAX_RETIRED_SHARED:
            with _SHARED_LOCK, quiet_stdout():
                st.solver = ca.nlpsol(st.solver.name(), st.plugin, st.solver.oracle(), st.opts)
                st.n_retired = 0
        # a buffer keeps its solver alive; only memories of the current solver must stay checked out
        retired[:] = [r for r in retired if r[2] is st.solver]

    def solve(self, p: np.ndarray, warm: np.ndarray, first_input: np.ndarray | None = None) -> SolveResult:
        """Solve for parameters ``p`` from the warm start ``warm`` ``(K, m)``.

        ``first_input`` ``(m,)``: solve over the later inputs only, ``u_0`` held at it (its
        bounds set to it for this solve; the input-ball row still checks it)."""
        if "_ev" not in self.__dict__:
            self._bind()
        args, out = self._in, self._out
        args["x0"][: self.nu * self.K] = warm.reshape(-1)
        args["x0"][self.nu * self.K :] = 0.0
        args["p"][:] = p
        args["lam_g0"][:] = 0.0 if self._lam is None else self._lam
        if first_input is not None:
            args["x0"][: self.nu] = first_input
            args["lbx"][: self.nu] = first_input
            args["ubx"][: self.nu] = first_input
        t0 = time.perf_counter()
        try:
            if self.quiet:
                with quiet_stdout():
                    self._ev()
            else:
                self._ev()
        finally:
            if first_input is not None:
                args["lbx"][: self.nu] = self.lbx[: self.nu]
                args["ubx"][: self.nu] = self.ubx[: self.nu]
        ms = (time.perf_counter() - t0) * 1e3
        try:
            stats = self._buf.stats()  # the buffer evaluates in its own memory: its stats, not solver.stats()
        except RuntimeError:  # sqpmethod can leave return_status unset after a failed QP
            stats = {"success": False, "return_status": "QP_failed_no_status", "iter_count": -1}
        status = str(stats.get("return_status", "unknown"))
        # sqpmethod reports success=False when the warm start already meets the tolerances
        # (iteration 0), with return_status "Solve_Succeeded": accept that, then verify.
        ok = bool(stats.get("success", False)) or status == "Solve_Succeeded"
        inputs = out["x"][: self.nu * self.K].reshape(self.K, self.nu).copy()
        lam = out["lam_g"].copy()
        if not np.all(np.isfinite(inputs)):
            ok, status = False, f"non-finite iterate ({status})"
        elif ok and not self._rows_hold(out["g"], tol=1e-6):
            ok, status = False, f"infeasible iterate ({status})"  # never apply an unchecked iterate
        self._lam = lam if ok else None
        if not ok:
            self.reset_memory()  # a failed solve can leave qpOASES' hot-start state broken
        return SolveResult(inputs, ok, status, ms, int(stats.get("iter_count", -1)), lam)
