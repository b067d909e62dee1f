"""The decentralized robust NMPC (paper Sec. IV) as a policy.

Usage::

    from dnmpc_gym import scenarios
    from dnmpc_gym.controllers import DNMPC
    from dnmpc_gym.envs import navigation_v0

    sc = scenarios.paper()
    env = navigation_v0.parallel_env(scenario=sc)
    ctrl = DNMPC(sc)                      # tightening="dynamics" (the model's tube) by default
    env.reset(seed=0); ctrl.reset()
    while env.agents:
        actions = ctrl.act(env.state(), env.t)
        env.step(actions)
    print(ctrl.stats())

Per agent and sampling time, in the round-robin order of the scenario (paper
Fig. 3), in the order of a colouring of the constraint graph (one colour
solved in parallel threads; the same guarantee, see
:mod:`~dnmpc_gym.controllers.colouring`) or concurrently (no guarantee):

1. **Information** (Assumption 4): the agent sees the agents in its sensing
   range R_i(t_k) and its neighbours N_i (measured positions from the state
   vector), and their latest *published* plans: agents earlier in the round
   have published for t_k, later ones still hold the plan of t_{k-1}, shifted
   and corrected by the measured offset. The nearest ``slots`` of them enter
   the FHOCP, neighbours first (by default every agent that can be in range:
   FHOCPs of slot classes 4, 8, 12, 16, 24, ... shared by all agents, see
   :class:`DNMPCConfig`). Who sees whom comes from one k-d tree per period.
2. **FHOCP** (:class:`~dnmpc_gym.controllers.ocp.AgentOCP`): the paper's cost
   with the reference from :mod:`~dnmpc_gym.controllers.guidance` (the goal
   itself once the reference has arrived, or always with ``guidance=False``),
   the tightened constraint set at 10 points of the applied interval and 2 of
   each later one, the input ball, optional terminal set.
   Every row holds the agent's own tube ``c_i(s)`` (by default the model's,
   a term of the plan's inputs: :class:`~dnmpc_gym.controllers.tightening.DynamicsTube`),
   and every agent-agent row (collision and connectivity) also the other's,
   ``eps + c_i(s) + c_j(a_j, s)``, with ``a_j`` the age of j's plan (see
   :meth:`~dnmpc_gym.controllers.exchange.PlanExchange._slot_data` for the derivation); inter-sample terms keep the
   rows valid between the constraint points (:mod:`~dnmpc_gym.controllers.ocp`).
3. **Unseen agents.** An agent out of range at t_k is farther than d_i, and
   nothing is known of its plan. If some agent is unseen (or does not see
   agent i), the nominal displacement over the applied interval is bounded by
   ``delta_i = (d_min - max_j (r_i + r_j + eps)) / 2 - dev_i`` with ``dev_i``
   the agent's own deviation over one period whatever its plan (:meth:`_period_deviation`), so the pair
   closes in by at most ``delta_i + dev_i + delta_j + dev_j <= d_min - (r_i +
   r_j + eps)`` in one period even if both move: two unseen agents cannot meet
   (a gap in the paper's scheme at u~ = 15, where one period moves 1.5 m).
4. **Status and fallbacks.** The solver's status is checked on every solve.
   Level 0: converged (and the iterate verified). Level 1: the previous plan
   shifted by one period and completed with a stop (the paper's feasibility
   construction, with the stop in place of the terminal feedback kappa that
   the unicycle lacks, SPEC 4.4), used if it satisfies the current rows, or
   else the verified iterate of the failed solve, or else (when no backup
   passes as it is) a second solve started from the least violating
   move-away backup, if it converges and its rows are verified. Level 2: the first *checked
   backup* (:mod:`~dnmpc_gym.controllers.backup`: the stop, then plans that
   turn and move away from the nearest constraints) whose rows all hold with
   the tube over the whole horizon. Level 3: no plan meets the tightened rows
   (the true state has left the tightened set, or is about to): the
   *recovery problem* (:mod:`~dnmpc_gym.controllers.recovery`, soft rows with
   an exact L1 penalty, collision rows weighted above connectivity) drives the
   clearance back up; the applied plan is the one with the least weighted violation
   (the applied interval's rows with the tube and the later rows at eps weighted
   most, then all rows with the tube) among its
   optimum, the backups and the previous plan; an optimum that meets every row
   is polished by an FHOCP solve from it. An agent at level 2 or 3 whose plan
   others planned against makes the round start again with its plan
   published (``repass_on_stop``). ``last_info[agent]`` says
   which plan was applied (``applied_plan``), whether it met every tightened
   row (``checked``) and ``recovering``; every failure, level and source is
   counted in :meth:`stats`, and the applied plan is published.
5. **The round checked as a whole** (``verify_round``, round robin and
   colouring): an agent that planned against a plan its owner then replaced
   (a repass's frozen agents; an agent that saw a neighbour with no plan yet,
   or one that then followed a recovery plan), and whose pair no checked solve
   of the other agent covers, has its applied interval checked against the
   plans finally published, and is solved again if a row fails
   (:func:`~dnmpc_gym.controllers.recovery.verify_round`).
6. **The round's certificate** (:mod:`~dnmpc_gym.controllers.certify`): an agent whose
   applied interval the round did not check (a recovery plan; an interval that still fails
   after the re-solves; every agent in the concurrent scheme) is checked against the final
   plans, and if it fails, the first input applied is the candidate nearest the chain's that
   passes (the last certified plan shifted, the stop, the failed solvers' iterates, the
   maximal-escape backups), else the one with the best worst-case margin, reported as
   ``no_certified_input`` (``stats()["uncertified_inputs"]``). No input is applied that no
   check passed without saying so.
7. **Deadlocks** (:mod:`~dnmpc_gym.controllers.deadlock`): an agent without
   progress for ``deadlock_window`` seconds is stalled; near its goal a
   unicycle is parked, else the guidance is planned again, round the agents
   standing in the way, a stalled group following one leader. The reference
   changes, never the constraints.
"""

from __future__ import annotations

import itertools
import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.certify import certify_round
from dnmpc_gym.controllers.deadlock import DeadlockHandling
from dnmpc_gym.controllers.dnmpc_config import (  # noqa: F401 - the settings, moved there unchanged (names of this module)
    AUTO_NEIGHBOUR_ROWS,
    AUTO_OBSTACLE_ROWS,
    NEIGHBOUR_ROWS,
    OBSTACLE_ROWS,
    SCHEMES,
    DNMPCConfig,
    _check_config,
    config_dict,
    slot_classes,
)
from dnmpc_gym.controllers.exchange import Plan, PlanExchange
from dnmpc_gym.controllers.fallback import FallbackChain
from dnmpc_gym.controllers.guidance import Guidance, GuidanceConfig  # noqa: F401 - GuidanceConfig: a name of this module
from dnmpc_gym.controllers.neighbourhood import (
    ReachableObstacles,
    neighbour_lists,
    packing_bound,
)
from dnmpc_gym.controllers.ocp import (
    AgentOCP,
    constraint_point_times,
)
from dnmpc_gym.controllers.recovery import RecoveryOCP, verify_round
from dnmpc_gym.controllers.row_selection import (
    obstacle_reach_margin,
    own_tube_bound,
    smooth_gain_bound,
)
from dnmpc_gym.controllers.schedule import RoundSchedule
from dnmpc_gym.controllers.tightening import (
    CertificateReport,
    DynamicsTube,
    make_tightening,
    max_tube_gain,
    warn_invalid_tube,
)
from dnmpc_gym.disturbances import make_disturbance
from dnmpc_gym.scenario import Scenario

_log = logging.getLogger(__name__)

__all__ = ["DNMPC", "DNMPCConfig", "Plan"]


def _seen_counts(positions: np.ndarray, sensing_ranges: np.ndarray, neighbour_mask: np.ndarray) -> list[int]:
    """Per agent, ``len(Neighbourhood(positions, sensing_ranges, neighbour_lists(neighbour_mask)).seen(i)[0])``:
    the agents in its range (closer than d_i, the same distances) or among its neighbours, counted for
    every agent at once from one k-d tree."""
    p = np.asarray(positions, dtype=float)
    d = np.asarray(sensing_ranges, dtype=float)
    balls = cKDTree(p).query_ball_point(p, r=d, return_sorted=False)
    rows = np.repeat(np.arange(len(p)), [len(b) for b in balls])
    cols = np.fromiter(itertools.chain.from_iterable(balls), dtype=np.intp, count=len(rows))
    dist = np.sqrt(np.sum((p[cols] - p[rows]) ** 2, axis=1))  # Neighbourhood.seen's distances
    seen = (dist < d[rows]) & (cols != rows)
    mask = np.asarray(neighbour_mask, dtype=bool)
    # |R_i U N_i| = |R_i| + |N_i| - |R_i n N_i|
    both = np.bincount(rows[seen], weights=mask[rows[seen], cols[seen]], minlength=len(p))
    counts = np.bincount(rows[seen], minlength=len(p)) + mask.sum(axis=1) - both.astype(np.intp)
    return [int(c) for c in counts]


def _max_path_acceleration(dynamics: Any, input_bound: float, samples: int = 64) -> float:
    """The largest :meth:`~dnmpc_gym.dynamics.Dynamics.path_acceleration` over the input sphere
    of radius ``u~`` (m/s^2), from the axes, the diagonals and ``samples`` directions per pair
    of inputs (exact for the unicycle's ``|v| |omega|``: ``u~^2 / 2`` on a diagonal); 0 if none."""
    m = dynamics.input_dim
    dirs = [np.eye(m)[k] for k in range(m)]
    for a in range(m):
        for b in range(a + 1, m):
            for phi in np.linspace(0.0, 2 * np.pi, samples, endpoint=False):
                d = np.zeros(m)
                d[a], d[b] = np.cos(phi), np.sin(phi)
                dirs.append(d)
            for sa, sb in ((1, 1), (1, -1)):
                d = np.zeros(m)
                d[a], d[b] = sa / np.sqrt(2), sb / np.sqrt(2)
                dirs.append(d)
    vals = [dynamics.path_acceleration(list(input_bound * d)) for d in dirs]
    return float(max(float(v) for v in vals)) if all(v is not None for v in vals) else 0.0


class _Coordinator(RoundSchedule, FallbackChain, PlanExchange, CertificateReport):
    """The per-agent loop shared by :class:`DNMPC` and the safety filter
    (:class:`~dnmpc_gym.controllers.safety_filter.SafetyFilter`).

    Everything except the cost lives here, written once: the certificate
    check, the per-agent :class:`AgentOCP` built with ``cost=self.cost``, the
    tightening, the unseen-agent guard and the statistics; and, each in its
    own module, the round schedule (:class:`~dnmpc_gym.controllers.schedule.RoundSchedule`:
    round robin, colouring or concurrent, the repass), the exchange of published
    plans and the slots (:class:`~dnmpc_gym.controllers.exchange.PlanExchange`) and
    the fallback chain (:class:`~dnmpc_gym.controllers.fallback.FallbackChain`).
    Subclasses choose the cost and override the hooks :meth:`reference` (the
    tracking reference, unused by the filter cost), :meth:`_solve` (how the
    FHOCP is solved, e.g. the filter's pass-through check) and
    :meth:`_ocp_options` (cost-specific :class:`AgentOCP` arguments).
    """

    #: the :class:`AgentOCP` cost, ``"track"`` or ``"filter"``.
    cost: str = "track"
    #: the config dataclass; keyword arguments of ``__init__`` override its fields.
    config_class: type = DNMPCConfig
    #: whether a failed solve's iterate may be applied (fallback level 1) when it
    #: passes the feasibility check; the previous plan is tried first either way.
    accept_failed_iterate: bool = True
    #: start the round again when an agent falls back to the stop after others planned
    #: against its previous plan (see :meth:`_round`).
    repass_on_stop: bool = False

    def __init__(self, scenario: Scenario | str, config: Any = None, **overrides: Any) -> None:
        from dnmpc_gym.scenarios import make_scenario

        self.scenario = sc = make_scenario(scenario)
        cfg = config or self.config_class()
        for k, v in overrides.items():
            if not hasattr(cfg, k):
                raise TypeError(f"{type(self).__name__} got an unknown option {k!r}; options: {sorted(asdict(cfg))}")
            setattr(cfg, k, v)
        self.config = cfg
        _check_config(cfg, sc)
        if cfg.scheme not in SCHEMES:
            raise ValueError(f"scheme must be one of {SCHEMES}, got {cfg.scheme!r}")
        h = sc.sampling_time
        self.K = int(round(cfg.horizon / h))
        if self.K < 1 or abs(self.K * h - cfg.horizon) > 1e-9:
            raise ValueError(f"horizon {cfg.horizon} s must be a positive multiple of h = {h} s")
        self.tightening = make_tightening(cfg.tightening)
        self.disturbance = make_disturbance(cfg.disturbance if cfg.disturbance is not None else sc.disturbance)
        # the feasibility and the tube's validity now; ``self.certificate``'s report when first read
        self.tube_validity = self._check_certificate(sc, self.tightening, cfg.horizon, h, self.disturbance,
                                                     cfg.scheme, cfg.allow_empty_tightened_set)
        self.cs = sc.constraint_set()
        N = sc.n_agents
        self.n = sc.position_dim
        self._neighbour_lists = neighbour_lists(self.cs.neighbour_mask)
        self._names = sc.agent_names
        if cfg.slots is not None:
            self.slots = int(cfg.slots)
        else:
            self.slots = int(packing_bound(self.cs.radii, self.cs.sensing_ranges, self.n).max())
        # Build once, solve many: one compiled FHOCP per structure (dynamics, slot class, options),
        # shared by every agent; per agent only a solver memory, bounds and warm starts. The
        # smallest class holds every start neighbourhood, so all agents start in one class: at
        # N = 200 on random(N, 3) a few agents see 5 others at the start, and a second class (8
        # slots) compiled at construction cost more than the rest of the build (see BENCHMARKS.md).
        self._shared: dict = {}
        self._ocp_table: dict[tuple[int, int], AgentOCP] = {}
        self.w_norm = np.array(
            [self.disturbance.norm_bound(a.disturbance_bound, a.dynamics.state_dim) for a in sc.agents]
        )
        t0 = time.perf_counter()
        #: obstacle slots per FHOCP (None: every obstacle's rows) and per agent the own tube bound (m)
        #: their reach is computed with (see ``obstacle_rows`` in :class:`DNMPCConfig`)
        self.obstacle_slots, self._obstacle_tube = self._plan_obstacle_rows()
        rows = getattr(cfg, "neighbour_rows", "all")  # coordinators without the field: every slot's rows
        #: slots with a keep-in row (None: every slot; see ``neighbour_rows`` in :class:`DNMPCConfig`)
        self.neighbour_slots = (max((len(nb) for nb in self._neighbour_lists), default=0)
                                if rows == "neighbours" or (rows == "auto" and N > AUTO_NEIGHBOUR_ROWS) else None)
        n_start = _seen_counts(sc.start_positions(), self.cs.sensing_ranges, self.cs.neighbour_mask)
        self.slot_classes = slot_classes(self.slots, max(n_start, default=0))
        self.ocps = [self._ocp_for(i, n_start[i]) for i in range(N)]
        self.build_s = time.perf_counter() - t0
        #: seconds spent building slot classes first needed after construction (see stats())
        self.lazy_build_s = 0.0
        self._pool: ThreadPoolExecutor | None = None
        self._workers = int(getattr(cfg, "workers", None) or os.cpu_count() or 1)
        #: the agent's own tube at its constraint points as the FHOCP's ``c`` ``(2, P)``: a fixed tube
        #: ``c_i(s)`` in row 0; the dynamics tube ``w s`` in row 0 and ``w`` in row 1 (times the plan's
        #: speed integral, see :class:`~dnmpc_gym.controllers.tightening.DynamicsTube`)
        tube_of: dict[tuple, np.ndarray] = {}  # agents of one w and constraint points: one computation, own copies
        self.c = []
        for i, o in enumerate(self.ocps):
            key = (float(self.w_norm[i]), o.point_times.tobytes())
            if key not in tube_of:
                tube_of[key] = self._own_tube_param(i, o.point_times)
            self.c.append(tube_of[key].copy())
        self._other_tube: dict[tuple[int, float], np.ndarray] = {}
        warn_invalid_tube(self.tube_validity, self.tightening)
        b = self.cs.bounds(sc.margin)
        self.b_agents = b[Spec.AGENTS]
        self.b_neigh = b[Spec.NEIGHBOURS]
        # Unseen agents: the pair's keep-out bound with eps, worst over the others, against the
        # smallest sensing range; each agent keeps half the room less its own deviation in a period.
        worst_pair = np.where(np.eye(N, dtype=bool), -np.inf, self.b_agents).max(axis=1)
        d_min = float(self.cs.bounds(0.0)[Spec.NEIGHBOURS].min())
        #: deviation of each agent from its plan over one period: its tube c_i(h), at least w_i h
        #: (computed once per model, input bound and w: agents that share them share it)
        deviation_of: dict[tuple, float] = {}
        keys = [(repr(sorted(a.dynamics.to_dict().items())), float(a.input_bound), float(self.w_norm[i]))
                for i, a in enumerate(sc.agents)]
        for i, key in enumerate(keys):
            if key not in deviation_of:
                deviation_of[key] = self._period_deviation(i)
        self.period_deviation = np.array([deviation_of[key] for key in keys])
        delta = (d_min - worst_pair) / 2 - self.period_deviation
        for i in np.flatnonzero(delta < 1e-3):
            _log.warning("%s: the unseen-agent displacement bound (d_min - (r_i + r_j + eps)) / 2 - c_i(h) = "
                         "%.4f m is not positive; using 1e-3 m", sc.agent_names[i], delta[i])
        self.delta = np.maximum(delta, 1e-3)
        #: per FHOCP (agent and slot class: the rows differ between classes), the recovery
        #: problem, built at its first use.
        self._recovery: dict[tuple[int, int], RecoveryOCP] = {}
        self.offsets = np.concatenate([[0], np.cumsum([a.dynamics.state_dim for a in sc.agents])])
        self.reset()

    def _ocp_options(self) -> dict[str, Any]:
        """Cost-specific keyword arguments of :class:`AgentOCP`."""
        return {}

    def _row_options(self, i: int, slots: int) -> dict[str, Any]:
        """Agent i's :class:`AgentOCP` arguments for the obstacle slots and the keep-in rows of an FHOCP
        of ``slots`` slots (none with every row, see ``obstacle_rows`` and ``neighbour_rows``):
        FHOCPs made for the same rows and parameters (e.g. with other solver options) pass them too."""
        out: dict[str, Any] = {}
        if self.obstacle_slots is not None:
            out.update(obstacle_slots=self.obstacle_slots, obstacle_tube=float(self._obstacle_tube[i]))
        if self.neighbour_slots is not None:
            out["neighbour_slots"] = min(self.neighbour_slots, int(slots))
        return out

    def _plan_obstacle_rows(self) -> tuple[int | None, np.ndarray | None]:
        """The obstacle slot count and the per-agent own tube bounds (m) for ``obstacle_rows``, or
        ``(None, None)`` for every obstacle's rows. Coordinators whose config has no
        ``obstacle_rows`` keep every obstacle's rows."""
        sc, cfg = self.scenario, self.config
        mode = getattr(cfg, "obstacle_rows", "all")
        L = len(self.cs.obstacle_radii)
        if mode == "all" or L == 0 or (mode == "auto" and L <= AUTO_OBSTACLE_ROWS):
            return None, None
        h = sc.sampling_time
        times = constraint_point_times(h, self.K, cfg.points_first, cfg.points_later)
        centres = self.cs.obstacle_centres.reshape(L, self.n)
        tubes = np.zeros(sc.n_agents)
        bound_of: dict[tuple, int] = {}  # agents with the same bounds and reach share the count
        count = 0
        tube_of: dict[tuple, float] = {}  # the tube bound is a function of w_i and the gain bound: once per pair
        for i, a in enumerate(sc.agents):
            gain = smooth_gain_bound(a.dynamics, a.input_bound)
            tube_key = (float(self.w_norm[i]), gain)
            if tube_key not in tube_of:
                tube_of[tube_key] = own_tube_bound(self._own_tube_param(i, times), times, gain)
            tubes[i] = tube_of[tube_key]
            margin = obstacle_reach_margin(a.dynamics, a.input_bound, times, tubes[i])
            if margin is None:
                if mode == "reachable":
                    raise ValueError(f"obstacle_rows='reachable': {a.name}'s model {a.dynamics!r} has no speed "
                                     "bound (neighbourhood.position_speed_bound); use obstacle_rows='all'")
                return None, None
            b_obst, _ = self.cs.agent_bounds(i, sc.margin)
            key = (np.asarray(b_obst, float).tobytes(), margin)
            if key not in bound_of:
                bound_of[key] = ReachableObstacles(centres, b_obst, margin).bound()
            count = max(count, bound_of[key])
        if mode == "auto" and count >= L:
            return None, None
        return max(min(count, L), 1), tubes

    def _own_tube_param(self, i: int, times: np.ndarray) -> np.ndarray:
        """The FHOCP's ``c`` ``(2, P)`` of agent i at its constraint ``times`` (s)."""
        w = float(self.w_norm[i])
        if isinstance(self.tightening, DynamicsTube):
            w = self.tightening._w(w)
            return np.vstack([w * times, np.full(len(times), w)])
        return np.vstack([np.asarray(self.tightening(times, w=w), float), np.zeros(len(times))])

    def _period_deviation(self, i: int) -> float:
        """How far agent i's true position can get from its nominal one over one period, whatever
        its plan (the tube at the input bound's gain, at least ``w h``), plus its nominal arc's
        deviation from the chords between the guard's points (``(h / points_first)^2 / 8`` times
        the largest path acceleration over the input ball)."""
        a = self.scenario.agents[i]
        h = self.scenario.sampling_time
        w = float(self.w_norm[i])
        g = max_tube_gain(a.dynamics, a.input_bound)
        if isinstance(self.tightening, DynamicsTube):
            dev = float(self.tightening.own(np.array(h), np.array([g if np.isfinite(g) else 0.0]), h, w=w))
        else:
            dev = float(self.tightening(np.array(h), w=w))
        dev = max(dev, w * h)
        acc = _max_path_acceleration(a.dynamics, a.input_bound)
        return dev + (h / self.config.points_first) ** 2 / 8.0 * acc

    def _ocp_for(self, i: int, n_seen: int) -> AgentOCP:
        """Agent i's FHOCP of the smallest slot class holding ``n_seen`` agents (made on first use)."""
        S = next((c for c in self.slot_classes if c >= n_seen), self.slot_classes[-1])
        ocp = self._ocp_table.get((i, S))
        if ocp is None:
            cfg = self.config
            t0 = time.perf_counter()
            ocp = AgentOCP(self.scenario, i, self.K, cfg.points_first, cfg.points_later, S, self.cost,
                           solver=cfg.solver, solver_options=cfg.solver_options, max_iter=cfg.max_iter,
                           shared=self._shared if getattr(cfg, "share_solvers", True) else None,
                           **self._ocp_options(), **self._row_options(i, S))
            self._ocp_table[(i, S)] = ocp
            if "lazy_build_s" in self.__dict__:
                self.lazy_build_s += time.perf_counter() - t0
        return ocp

    def _select_ocp(self, i: int, n_seen: int) -> AgentOCP:
        """Make ``self.ocps[i]`` the class for ``n_seen`` seen agents; a changed class starts
        without multipliers (they belong to the other class's rows)."""
        ocp = self._ocp_for(i, n_seen)
        if ocp is not self.ocps[i]:
            ocp._lam = None
            self.ocps[i] = ocp
        return ocp

    def __getstate__(self) -> dict:  # a thread pool does not pickle; it is made again on use
        state = self.__dict__.copy()
        state["_pool"] = None
        state.pop("_nb", None)
        state.pop("_presolved", None)
        return state

    @property
    def n_structures(self) -> int:
        """Compiled FHOCPs (one per structure and slot class) built so far."""
        return len({id(o.structure) for o in self._ocp_table.values()})

    # -- lifecycle ---------------------------------------------------------
    def reset(self) -> None:
        """Forget plans, warm starts and statistics (call with ``env.reset``)."""
        N = self.scenario.n_agents
        self.plans: list[Plan | None] = [None] * N
        # A small first input component avoids the unicycle's rank-deficient linearisation at v = 0.
        warm_of: dict[tuple, np.ndarray] = {}  # one per input size and bound; each agent its own copy
        self.warm = []
        for a in self.scenario.agents:
            key = (a.dynamics.input_dim, float(a.input_bound))
            if key not in warm_of:
                warm_of[key] = np.tile(np.eye(a.dynamics.input_dim)[0] * 1e-2 * a.input_bound, (self.K, 1))
            self.warm.append(warm_of[key].copy())
        #: per agent, the inputs of its last applied plan shifted by one period and completed with a stop.
        self._prev_inputs: dict[int, np.ndarray] = {}
        self.solve_ms: list[float] = []
        self.iterations: list[int] = []
        self.failures = 0
        self.fallbacks = {1: 0, 2: 0, 3: 0}
        #: agent-steps solved by the recovery problem (level 3) since reset.
        self.recoveries = 0
        #: applied plans by where they came from (``"solve"``, ``"previous_plan"``, ``"stop"``, ...).
        self.sources: dict[str, int] = {}
        self.status_counts: dict[str, int] = {}
        self.slot_overflows = 0
        #: the round's certificate (:mod:`~dnmpc_gym.controllers.certify`): agent-steps applied with no
        #: input that passed the round's check (reported, never silent), plans replaced by a certified
        #: candidate, and candidate checks made
        self.uncertified_inputs = 0
        self.certify_replacements = 0
        self.certify_checks = 0
        self._certified_plans: dict[int, tuple[float, np.ndarray]] = {}
        self._round_iterates: dict[int, list] = {}
        self.last_info: dict[str, dict[str, Any]] = {}
        for o in self._ocp_table.values():
            o.reset_memory()  # fresh solver state: an episode does not depend on the ones before it
            o.reset_obstacle_slots()

    # -- helpers -----------------------------------------------------------
    def split_state(self, state: np.ndarray) -> list[np.ndarray]:
        """Per-agent states from ``env.state()``: the agents' states in the scenario's order,
        then the time (s).

        Raises:
            ValueError: the state is not a flat vector of that length (e.g. without the
                trailing time), or an agent's state is not finite (the message names it).
        """
        state = np.asarray(state, dtype=float)
        n = int(self.offsets[-1])
        if state.shape != (n + 1,):
            raise ValueError(
                f"state must be env.state(): the {self.scenario.n_agents} agents' states ({n} numbers) "
                f"then the time, shape ({n + 1},); got shape {state.shape}"
            )
        parts = [state[self.offsets[i] : self.offsets[i + 1]] for i in range(self.scenario.n_agents)]
        for a, x in zip(self.scenario.agents, parts, strict=True):
            if not np.all(np.isfinite(x)):
                raise ValueError(f"state of {a.name} is not finite: {x.tolist()}")
        if not np.isfinite(state[-1]):
            raise ValueError(f"the state's trailing time is not finite: {state[-1]!r}")
        return parts

    def reference(self, i: int, x: np.ndarray, t: float) -> np.ndarray:
        """Reference states at the K + 1 nodes ``(K+1, n_x)``; here the current state
        (costs without a reference ignore it)."""
        return np.tile(np.asarray(x, dtype=float), (self.K + 1, 1))

    # -- reporting -----------------------------------------------------------
    def predicted_positions(self) -> dict[str, np.ndarray]:
        """The latest published plans, ``{agent: (P+1, n)}``, for rendering."""
        return {a: p.positions.copy() for a, p in zip(self.scenario.agent_names, self.plans, strict=True) if p is not None}

    def stats(self) -> dict[str, Any]:
        """Solve-time and failure statistics since :meth:`reset`."""
        ms = np.array(self.solve_ms) if self.solve_ms else np.zeros(1)
        return {
            "solves": len(self.solve_ms),
            "median_ms": float(np.median(ms)),
            "p95_ms": float(np.percentile(ms, 95)),
            "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()),
            "mean_iterations": float(np.mean(self.iterations)) if self.iterations else 0.0,
            "failures": self.failures,
            "fallbacks": {f"level_{k}": v for k, v in self.fallbacks.items()},
            "recoveries": self.recoveries,
            "applied_plans": dict(self.sources),
            "status_counts": dict(self.status_counts),
            "slot_overflows": self.slot_overflows,
            "uncertified_inputs": self.uncertified_inputs,
            "certify_replacements": self.certify_replacements,
            "certify_checks": self.certify_checks,
            "build_s": self.build_s,
            "lazy_build_s": self.lazy_build_s,
            "structures": self.n_structures,
            "slot_classes": list(self.slot_classes),
            "obstacle_slots": self.obstacle_slots,
            "neighbour_slots": self.neighbour_slots,
        }


class DNMPC(DeadlockHandling, _Coordinator):
    """The decentralized NMPC policy: ``act(state, t) -> {agent: input}``.

    Args:
        scenario: the :class:`~dnmpc_gym.scenario.Scenario` (or ``"paper"``).
        config: a :class:`DNMPCConfig`; keyword arguments override its fields.

    Raises:
        EmptyTightenedSetError: the tightened set is empty at some horizon
            step (the message names agent, step and numbers), unless
            ``allow_empty_tightened_set=True``.
    """

    cost = "track"
    config_class = DNMPCConfig

    def __init__(self, scenario: Scenario | str, config: DNMPCConfig | None = None, **overrides: Any) -> None:
        super().__init__(scenario, config, **overrides)
        cfg = self.config
        self.repass_on_stop = bool(cfg.repass_on_stop)
        if cfg.deadlock_window is not None and not (np.isfinite(cfg.deadlock_window) and cfg.deadlock_window > 0):
            raise ValueError(f"deadlock_window must be a positive number of seconds or None, got {cfg.deadlock_window!r}")
        if not (np.isfinite(cfg.deadlock_progress) and cfg.deadlock_progress > 0):
            raise ValueError(f"deadlock_progress must be a positive distance in metres, got {cfg.deadlock_progress!r}")
        if not (np.isfinite(cfg.parking_radius) and cfg.parking_radius >= 0):
            raise ValueError(f"parking_radius must be a non-negative distance in metres, got {cfg.parking_radius!r}")
        t0 = time.perf_counter()
        self._initial_guidance = Guidance(self.scenario, cfg.guidance_config) if cfg.guidance else None
        self.guidance = self._initial_guidance
        self.guidance_s = time.perf_counter() - t0
        self._reset_progress()

    def reset(self) -> None:
        """Forget plans, warm starts, statistics and replanned guidance (call with ``env.reset``)."""
        super().reset()
        if "_initial_guidance" in self.__dict__:
            self.guidance = self._initial_guidance
            self._reset_progress()

    def _reset_progress(self) -> None:
        N = self.scenario.n_agents
        #: the time (s) the current guidance starts at (0, or the time of the last replan).
        self.guidance_t0 = 0.0
        self._best = np.full(N, np.inf)
        self._last_progress = np.zeros(N)
        self.deadlocks = 0
        self.replans: list[dict[str, Any]] = []
        #: agent-solves of the round's check, and rounds where some applied interval still misses a row
        self.verify_resolves = 0
        self.unverified_rounds = 0
        #: per agent, whether it is parked (see ``parking_radius``)
        self.parking = np.zeros(N, dtype=bool)
        #: agent-periods spent parked since reset
        self.parked_steps = 0

    def _ocp_options(self) -> dict[str, Any]:
        return {"terminal_set": self.config.terminal_set, "eps_omega": self.config.eps_omega}

    def reference(self, i: int, x: np.ndarray, t: float) -> np.ndarray:
        """Reference states at the K + 1 nodes ``(K+1, n_x)`` for agent i at time t."""
        a = self.scenario.agents[i]
        dyn = a.dynamics
        h = self.scenario.sampling_time
        times = t + h * np.arange(self.K + 1)
        goal = dyn.nearest_goal(x, a.goal)
        ref = np.tile(goal, (self.K + 1, 1))
        if self.guidance is not None:
            path = self.guidance.paths[i]
            gt = times - self.guidance_t0  # the guidance's own clock
            moving = gt < path.arrival
            if moving.any():
                pos, tangent = self.guidance.reference(i, gt)
                ref[:, : dyn.position_dim] = pos
                if dyn.angle_indices and dyn.position_dim == 2:
                    heading = np.arctan2(tangent[:, 1], tangent[:, 0])
                    k = dyn.angle_indices[0]
                    # nearest copy of the path heading to the current heading
                    heading = x[k] + (heading - x[k] + np.pi) % (2 * np.pi) - np.pi
                    ref[moving, k] = heading[moving]
        if self.parking[i]:
            # parked: face the goal position (or away from it, whichever turns less: the unicycle
            # drives both ways), so the lateral offset becomes one to drive off
            k = dyn.angle_indices[0]
            d = ref[:, : dyn.position_dim] - x[: dyn.position_dim]
            heading = np.arctan2(d[:, 1], d[:, 0])
            ref[:, k] = x[k] + (heading - x[k] + np.pi / 2) % np.pi - np.pi / 2
        return ref

    def _round(self, state: np.ndarray, t: float | None, proposed: dict[str, np.ndarray] | None = None
               ) -> dict[str, np.ndarray]:
        """The coordinator's round, then (``verify_round``, sequential schemes) the round's check
        (:func:`~dnmpc_gym.controllers.recovery.verify_round`): every agent whose applied interval
        is not known to hold against the plans the others finally published is checked against them,
        and solved again if a row fails."""
        if t is None:
            t = float(np.asarray(state)[-1])
        check = self.config.verify_round and self.config.scheme != "concurrent"
        saved = ([w.copy() for w in self.warm], dict(self._prev_inputs))
        actions = super()._round(state, t, proposed)
        failing: list[int] = []
        if check:
            resolves, failing = verify_round(self, state, t, proposed, actions, saved)
            self.verify_resolves += resolves
            self.unverified_rounds += bool(failing)
            for i in failing:
                self.last_info[self._names[i]]["checked"] = False
        # the round's certificate: the agents whose applied interval the round did not check (a
        # recovery plan, an interval that still fails; every agent without the round's check)
        N = self.scenario.n_agents
        if check:
            todo = sorted(set(failing) | {i for i in range(N) if not self._checked.get(i, False)})
        else:
            todo = list(range(N))
        certify_round(self, state, t, proposed, actions, saved, todo)
        return actions

    # -- the policy ----------------------------------------------------------
    def act(self, state: np.ndarray, t: float | None = None) -> dict[str, np.ndarray]:
        """Inputs for every agent from the global state ``env.state()`` at time ``t`` (s)."""
        if t is None:
            t = float(np.asarray(state)[-1])
        self._check_progress(self.split_state(state), float(t))
        return self._round(state, t)

    def stats(self) -> dict[str, Any]:
        """Solve-time and failure statistics since :meth:`reset`."""
        out = super().stats()
        out["guidance_s"] = self.guidance_s
        out["deadlocks"] = self.deadlocks
        out["verify_resolves"] = self.verify_resolves
        out["unverified_rounds"] = self.unverified_rounds
        out["parked_steps"] = self.parked_steps
        out["replans"] = list(self.replans)
        return out
