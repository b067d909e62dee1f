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

import time
from typing import Any

import casadi as ca
import numpy as np

from dnmpc_gym.controllers.memo import BoundedMemo
from dnmpc_gym.controllers.neighbourhood import ReachableObstacles
from dnmpc_gym.controllers.ocp_build import FHOCPBuilder
from dnmpc_gym.controllers.ocp_parts import (
    _SHARED_LOCK,
    FAR,
    FHOCPStructure,
    SolveResult,
    constraint_point_times,
    quiet_stdout,
    structure_key,
)
from dnmpc_gym.controllers.row_selection import (
    obstacle_reach_margin,
    own_tube_bound,
    smooth_gain_bound,
)
from dnmpc_gym.scenario import Scenario

__all__ = ["AgentOCP", "FHOCPStructure", "SolveResult", "FAR", "quiet_stdout", "structure_key",
           "constraint_point_times", "obstacle_reach_margin", "own_tube_bound", "smooth_gain_bound"]


def rebuilt_solver(solver: Any, plugin: str, opts: dict[str, Any]) -> Any:
    """A new solver of ``solver``'s NLP (``solver.oracle()``) with the options ``opts``: new memories, the
    same iterates. sqpmethod is handed the derivative functions ``solver`` generated (its options
    ``hess_lag`` and ``jac_fg``: the same CasADi functions, evaluated alike) instead of generating them
    again from the NLP (11 ms instead of 53 ms for a 6-agent team's FHOCP)."""
    if plugin == "sqpmethod":
        made = {opt: solver.get_function(name) for opt, name in (("hess_lag", "nlp_hess_l"), ("jac_fg", "nlp_jac_fg"))
                if opt not in opts and solver.has_function(name)}
        opts = {**opts, **made}
    return ca.nlpsol(solver.name(), plugin, solver.oracle(), opts)


#: the solver bounds ``(lbx, ubx, lbg, ubg)`` per (input size, horizon, input bound, slack and row counts)
_BOUNDS = BoundedMemo(64)


class AgentOCP(FHOCPBuilder):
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
        # the solver's bounds: made once per input size, horizon, bound and row counts, each agent its own copies
        bkey = (nu, K, type(ub), ub, self.n_slack, self.n_g)
        made = _BOUNDS.get_or_make(bkey, lambda: (np.concatenate([np.full(nu * K, -ub), np.zeros(self.n_slack)]),
                                                  np.concatenate([np.full(nu * K, ub), np.full(self.n_slack, np.inf)]),
                                                  np.zeros(self.n_g), np.full(self.n_g, np.inf)))
        self.lbx, self.ubx, self.lbg, self.ubg = made[0].copy(), made[1].copy(), made[2].copy(), made[3].copy()
        self._lam = None
        self._retired: list[Any] = []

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
                st.solver = rebuilt_solver(st.solver, st.plugin, st.opts)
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
