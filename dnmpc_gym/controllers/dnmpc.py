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
   FHOCPs of slot classes 4, 8, 16, ... shared by all agents, see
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
   :meth:`_Coordinator._slot_data` for the derivation); inter-sample terms keep the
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
   published (``repass_on_stop``). No applied input is unchecked. ``last_info[agent]`` says
   which plan was applied (``applied_plan``), whether it met every tightened
   row (``checked``) and ``recovering``; every failure, level and source is
   counted in :meth:`stats`, and the applied plan is published.
"""

from __future__ import annotations

import logging
import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from dataclasses import replace as dc_replace
from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.backup import (
    Backup,
    away_directions,
    backup_candidates,
    constraint_normals,
)
from dnmpc_gym.controllers.colouring import colour_classes, constraint_edges, greedy_colouring
from dnmpc_gym.controllers.guidance import Guidance, GuidanceConfig, _TimedPath, shortest_path
from dnmpc_gym.controllers.neighbourhood import Neighbourhood, neighbour_lists, packing_bound
from dnmpc_gym.controllers.ocp import FAR, AgentOCP, SolveResult, quiet_stdout
from dnmpc_gym.controllers.recovery import RecoveryOCP, applied_violation, verify_round
from dnmpc_gym.controllers.tightening import (
    DynamicsTube,
    EmptyTightenedSetError,
    certificate,
    describe_empty,
    make_tightening,
    max_tube_gain,
    warn_invalid_tube,
)
from dnmpc_gym.disturbances import make_disturbance
from dnmpc_gym.dynamics import SmoothNumpyOps
from dnmpc_gym.scenario import Scenario, ScenarioError

_log = logging.getLogger(__name__)

#: seconds over which a follower's offset from its leader is drawn in (see ``DNMPC._follow_leaders``)
FOLLOW_BLEND_S = 2.0

__all__ = ["DNMPC", "DNMPCConfig", "Plan"]


@dataclass
class DNMPCConfig:
    """DNMPC settings (every field is recorded in results).

    Args:
        horizon: prediction horizon T_p, seconds (paper 0.6).
        tightening: ``"dynamics"`` (default: the tube of each agent's model, see
            :class:`~dnmpc_gym.controllers.tightening.DynamicsTube`), ``"lipschitz:L=1"``,
            ``"lipschitz:L=10.7354"`` (the paper's, refused: empty set), ``"constant:c=0.02"``,
            ``"none"``; a fixed tube smaller than the model's warns
            (:class:`~dnmpc_gym.controllers.tightening.TubeValidityWarning`).
        disturbance: model whose norm bound the tightening uses (default the
            scenario's; the paper's sinusoid has ``||w|| = sqrt(3) w~``).
        scheme: ``"round_robin"`` (paper: agents in the scenario's order, each
            against the plans just published), ``"colouring"`` (colours of the
            constraint graph in sequence, the agents of one colour solved in
            parallel: the round robin's result in a colour-sorted order, so the
            same guarantee; see :mod:`~dnmpc_gym.controllers.colouring`) or
            ``"concurrent"`` (every agent against the previous period's plans, in
            parallel: no recursive-feasibility guarantee, since two agents may
            plan into the same free space).
        solver: ``"sqp"`` (sqpmethod + qpOASES) or ``"ipopt"``.
        terminal_set: ``"off"`` (default, SPEC 4.4), ``"soft"`` or ``"hard"``.
        eps_omega: terminal level eps_Omega (paper 0.0035).
        points_first, points_later: constraint points per interval.
        slots: the most other agents an FHOCP holds. Default: the most that can
            be in an agent's sensing range at once given the radii
            (:func:`~dnmpc_gym.controllers.neighbourhood.packing_bound`), so no
            agent in range is ever left out. FHOCPs are built for slot classes
            4, 8, 16, ... up to it, shared by all agents of a structure, and each
            agent solves, every period, the smallest class that holds the agents
            it sees (classes are built when first needed).
        workers: threads for the parallel schemes (default: the CPU count).
        share_solvers: agents of one structure share one compiled FHOCP
            (default; ``False`` builds one per agent and slot class, as a reference).
        guidance: use reference paths and schedule (see guidance module).
        deadlock_window: seconds without progress after which an agent that
            has not arrived counts as stalled (a deadlock); ``None`` turns the
            detection off.
        deadlock_progress: metres the distance to the goal must shrink by
            within the window to count as progress.
        verify_round: after the round (round robin and colouring), check the applied
            interval of every agent that planned against a plan its owner then replaced
            (and whose pair the other agent's checked solve does not cover) against the
            plans finally published, and solve again the agents whose rows fail
            (:func:`~dnmpc_gym.controllers.recovery.verify_round`; the safety filter's
            check, here only where a plan went stale). Counted in :meth:`DNMPC.stats`
            (``verify_resolves``, ``unverified_rounds``).
        parking_radius: metres; a stalled agent with a heading (the unicycle) this
            close to its goal is *parked*: its reference heading points at the goal
            position until it is within ``0.3`` goal tolerances (then the goal's heading
            again). Without it a unicycle held a lateral offset of 0.10-0.12 m (the
            goal tolerance is 0.1 m) for 25 s, facing the goal's heading: the short
            horizon's quadratic cost does not pay for the turn-drive-turn manoeuvre
            that removes a small lateral offset (random seeds 20050, 20078).
        unseen_guard: bound the displacement when some agent is out of range.
        allow_empty_tightened_set: run even if the certificate finds an
            empty tightened set (every solve will then fail and fall back).
        repass_on_stop: when an agent falls back to a backup or recovery plan
            (level 2 or 3) after agents earlier in the round planned against
            its previous plan, solve the round again with that plan published
            (see ``_Coordinator._round``). Default on: without it, under the
            push toward the nearest agent at w = 0.17 an earlier agent kept a
            plan made against a neighbour that then followed a recovery plan,
            and the pair collided 67 mm deep.
    """

    horizon: float = 0.6
    tightening: Any = "dynamics"
    disturbance: Any = None
    scheme: str = "round_robin"
    solver: str = "sqp"
    terminal_set: str = "off"
    eps_omega: float = 0.0035
    points_first: int = 10
    points_later: int = 2
    slots: int | None = None
    guidance: bool = True
    guidance_config: GuidanceConfig = field(default_factory=GuidanceConfig)
    deadlock_window: float | None = 3.0
    deadlock_progress: float = 0.1
    parking_radius: float = 0.5
    verify_round: bool = True
    unseen_guard: bool = True
    allow_empty_tightened_set: bool = False
    max_iter: int = 30
    solver_options: dict[str, Any] = field(default_factory=dict)
    workers: int | None = None
    share_solvers: bool = True
    repass_on_stop: bool = True

    def to_dict(self) -> dict[str, Any]:
        return config_dict(self)


#: the coordinator's schemes (see :class:`DNMPCConfig`).
SCHEMES = ("round_robin", "colouring", "concurrent")


def slot_classes(slots: int) -> list[int]:
    """The slot counts FHOCPs are built for: 4, 8, 16, ... below ``slots``, then ``slots``."""
    out = []
    c = 4
    while c < slots:
        out.append(c)
        c *= 2
    return [*out, int(slots)]


def _check_config(cfg: Any, scenario: Scenario) -> None:
    """Refuse settings that cannot make an FHOCP (the message names the field and the value)."""
    for name in ("points_first", "points_later", "max_iter"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    if cfg.slots is not None:
        v = cfg.slots
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ValueError(f"slots must be a non-negative integer (other agents per FHOCP) or None, got {v!r}")
    h = cfg.horizon
    if not isinstance(h, (int, float, np.floating)) or not np.isfinite(h) or h <= 0:
        raise ValueError(f"horizon must be a positive number of seconds, got {h!r}")


def config_dict(cfg: Any) -> dict[str, Any]:
    """A coordinator config as a JSON-ready dict (the tightening and disturbance spelled out)."""
    d = asdict(cfg)
    d["tightening"] = make_tightening(cfg.tightening).to_dict()
    d["disturbance"] = None if cfg.disturbance is None else str(cfg.disturbance)
    return d


@dataclass
class Plan:
    """A published plan: absolute times ``(P+1,)`` from the solve time, positions ``(P+1, n)``,
    the inputs ``(K, m)`` and the states at the nodes ``(K+1, n_x)``."""

    times: np.ndarray
    positions: np.ndarray
    inputs: np.ndarray
    nodes: np.ndarray

    def positions_at(self, t: np.ndarray) -> np.ndarray:
        """Linear interpolation; held constant after the end (the stop)."""
        t = np.asarray(t, dtype=float)
        k = np.clip(np.searchsorted(self.times, t, side="right") - 1, 0, len(self.times) - 2)
        t0, t1 = self.times[k], self.times[k + 1]
        w = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)[..., None]
        return self.positions[k] * (1.0 - w) + self.positions[k + 1] * w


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


class _Coordinator:
    """The per-agent loop shared by :class:`DNMPC` and the safety filter
    (:class:`~dnmpc_gym.controllers.safety_filter.SafetyFilter`).

    Everything except the cost lives here, written once: the certificate
    check, the per-agent :class:`AgentOCP` built with ``cost=self.cost``, the
    tightening, the round-robin (or concurrent) exchange of published plans,
    the slots, the unseen-agent guard, the fallback chain and the statistics.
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
        self.certificate = certificate(sc, self.tightening, cfg.horizon, h, self.disturbance, scheme=cfg.scheme)
        if not self.certificate["feasible"] and not cfg.allow_empty_tightened_set:
            raise EmptyTightenedSetError(describe_empty(self.certificate))
        self.cs = sc.constraint_set()
        N = sc.n_agents
        self.n = sc.position_dim
        self._neighbour_lists = neighbour_lists(self.cs.neighbour_mask)
        self._names = sc.agent_names
        if cfg.slots is not None:
            self.slots = int(cfg.slots)
        else:
            self.slots = int(packing_bound(self.cs.radii, self.cs.sensing_ranges, self.n).max())
        self.slot_classes = slot_classes(self.slots)
        # Build once, solve many: one compiled FHOCP per structure (dynamics, slot class, options),
        # shared by every agent; per agent only a solver memory, bounds and warm starts.
        self._shared: dict = {}
        self._ocp_table: dict[tuple[int, int], AgentOCP] = {}
        t0 = time.perf_counter()
        start = Neighbourhood(sc.start_positions(), self.cs.sensing_ranges, self._neighbour_lists)
        self.ocps = [self._ocp_for(i, len(start.seen(i)[0])) for i in range(N)]
        self.build_s = time.perf_counter() - t0
        #: seconds spent building slot classes first needed after construction (see stats())
        self.lazy_build_s = 0.0
        self._pool: ThreadPoolExecutor | None = None
        self._workers = int(getattr(cfg, "workers", None) or os.cpu_count() or 1)
        self.w_norm = np.array(
            [self.disturbance.norm_bound(a.disturbance_bound, a.dynamics.state_dim) for a in sc.agents]
        )
        #: the agent's own tube at its constraint points as the FHOCP's ``c`` ``(2, P)``: a fixed tube
        #: ``c_i(s)`` in row 0; the dynamics tube ``w s`` in row 0 and ``w`` in row 1 (times the plan's
        #: speed integral, see :class:`~dnmpc_gym.controllers.tightening.DynamicsTube`)
        self.c = [self._own_tube_param(i, o.point_times) for i, o in enumerate(self.ocps)]
        self._other_tube: dict[tuple[int, float], np.ndarray] = {}
        self.tube_validity = self.certificate["tube_validity"]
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
        for i, a in enumerate(sc.agents):
            key = (repr(sorted(a.dynamics.to_dict().items())), float(a.input_bound), float(self.w_norm[i]))
            if key not in deviation_of:
                deviation_of[key] = self._period_deviation(i)
        self.period_deviation = np.array([
            deviation_of[(repr(sorted(a.dynamics.to_dict().items())), float(a.input_bound), float(self.w_norm[i]))]
            for i, a in enumerate(sc.agents)])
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
                           **self._ocp_options())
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
        self.warm = [np.tile(np.eye(a.dynamics.input_dim)[0] * 1e-2 * a.input_bound, (self.K, 1))
                     for a in self.scenario.agents]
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
        self.last_info: dict[str, dict[str, Any]] = {}
        for o in self._ocp_table.values():
            o.reset_memory()  # fresh solver state: an episode does not depend on the ones before it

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
            # the smooth |v| of the FHOCPs, so this covers the tube j's own problem used
            gains = np.zeros(self.K) if plan is None else np.array(
                [float(dyn.tube_gain(list(u), SmoothNumpyOps)) for u in plan.inputs])
            return self.tightening.other(self.ocps[j].point_times, gains, h, float(age), w=float(self.w_norm[j]))
        key = (j, round(float(age), 9))
        tube = self._other_tube.get(key)
        if tube is None:
            s = np.minimum(self.ocps[j].point_times, h)  # held after the applied interval
            tube = np.asarray(self.tightening(age + s, w=self.w_norm[j]), float)
            self._other_tube[key] = tube
        return tube

    def _arc_deviation(self, j: int, plan: Plan | None, times: np.ndarray) -> np.ndarray:
        """How far j's nominal motion can leave the linear interpolation of its published plan on
        each interval ``[times[m], times[m+1]]`` (m): ``dt^2 / 8`` times the path acceleration of
        the plan's input on the segment of the plan holding it (0 after the plan's end: the stop)."""
        if plan is None:
            return np.zeros(len(times) - 1)
        dyn = self.scenario.agents[j].dynamics
        acc = np.array([float(dyn.path_acceleration(list(u), SmoothNumpyOps) or 0.0) for u in plan.inputs])
        mid = 0.5 * (times[1:] + times[:-1])
        seg = np.searchsorted(plan.times, mid, side="right") - 1
        inside = (seg >= 0) & (seg < len(plan.times) - 1)
        seg = np.clip(seg, 0, len(plan.times) - 2)
        dt = plan.times[seg + 1] - plan.times[seg]
        k = np.clip(((mid - plan.times[0]) // self.scenario.sampling_time).astype(int), 0, len(acc) - 1)
        return np.where(inside, dt * dt / 8.0 * acc[k], 0.0)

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
        on = np.ones(P, dtype=bool) if tube_until is None else ocp.point_times <= tube_until + 1e-9
        if not tube:
            on[:] = False
        q = np.zeros((S, P + 1, n))
        q[:] = positions[i] + FAR  # parked far away: inactive
        b_out = np.zeros((S, P + 1))
        b_in = np.full((S, P + 1), 10 * FAR)
        times = np.concatenate([[t], t + ocp.point_times])  # now, then the constraint points
        eps = self.scenario.margin
        for s, j in enumerate(chosen):
            plan = published[j]
            if plan is None:
                q[s] = positions[j]  # no plan yet: standing where it is measured
                age = 0.0
            else:
                pred = plan.positions_at(times)
                q[s] = pred + (positions[j] - pred[0])  # shifted by the measured offset
                age = t - float(plan.times[0])
            arc = self._arc_deviation(j, plan, times)  # (P,): interval m ends at point m + 1
            arc_at = arc + np.concatenate([arc[1:], [0.0]])  # both intervals at each point
            margin = np.concatenate([[arc[0]], eps + arc_at + np.where(on, self.other_tube(j, age, plan), 0.0)])
            out, keep_in = self.cs.pair_bounds(i, j, margin)
            b_out[s] = out
            if neigh[s]:
                b_in[s] = keep_in
        return q, b_out, b_in, unseen, chosen

    def _groups(self, nb: Neighbourhood) -> list[np.ndarray]:
        """The round's solve order as groups solved together: one agent each (round robin),
        the colour classes (colouring), or everyone (concurrent)."""
        N = self.scenario.n_agents
        scheme = self.config.scheme
        if scheme == "round_robin":
            return [np.array([i]) for i in range(N)]
        if scheme == "concurrent":
            return [np.arange(N)]
        edges = constraint_edges([nb.seen(i)[0] for i in range(N)])
        self.last_colouring = greedy_colouring(N, edges)
        return colour_classes(self.last_colouring)

    def _presolve(self, group: np.ndarray, states, positions, t, source, proposed) -> None:
        """Solve the FHOCPs of one group in parallel threads (CasADi releases the GIL in a
        solve; each agent has its own solver memory). :meth:`solve_agent` then picks the
        result up if its parameters are the same (they are: the group's agents see none of
        each other's new plans)."""
        jobs = []
        overflows = self.slot_overflows  # counted when solve_agent builds the same slots
        for i in group.tolist():
            x = states[i]
            u_prop = None if proposed is None else proposed[self.scenario.agents[i].name]
            q, b_out, b_in, unseen, _ = self._slot_data(i, positions, t, source)
            delta = float(self.delta[i]) if (unseen and self.config.unseen_guard) else FAR
            p = self.ocps[i].params(x, self.reference(i, x, t), q, b_out, b_in, self.c[i], delta, u_prop)
            jobs.append((i, p, u_prop))
        self.slot_overflows = overflows
        if self._pool is None:
            self._pool = ThreadPoolExecutor(max_workers=self._workers or os.cpu_count() or 1)
        quiet = [self.ocps[i].quiet for i, _, _ in jobs]
        with quiet_stdout():  # once for the batch: redirecting fd 1 is not thread-safe
            for i, _, _ in jobs:
                self.ocps[i].quiet = False
            try:
                results = list(self._pool.map(lambda job: self._solve(*job), jobs))
            finally:
                for (i, _, _), qt in zip(jobs, quiet, strict=True):
                    self.ocps[i].quiet = qt
        self._presolved = {i: (p, res) for (i, p, _), res in zip(jobs, results, strict=True)}

    def _solve_presolved(self, i: int, p: np.ndarray, u_prop: np.ndarray | None) -> SolveResult:
        """The parallel pass's result for agent i if it solved these parameters, else a solve."""
        hit = self.__dict__.get("_presolved", {}).pop(i, None)
        if hit is not None and np.array_equal(hit[0], p, equal_nan=True):
            return hit[1]
        return self._solve(i, p, u_prop)

    # -- the per-agent loop --------------------------------------------------
    def _round(
        self, state: np.ndarray, t: float | None, proposed: dict[str, np.ndarray] | None = None
    ) -> dict[str, np.ndarray]:
        """One sampling time: every agent in the scenario order solves its FHOCP and
        publishes its plan; ``proposed`` gives the filter cost's ``u_prop`` per agent.

        With ``repass_on_stop`` (the default of both configs), an agent that falls
        back to the stop, another backup or a recovery plan (level 2 or 3) after another
        agent planned against its *previous* plan (one earlier in the round,
        or any with the concurrent scheme) makes the round start again: the
        stopped agents keep the stop, which is now published, and every other
        agent solves again from the same warm start against the plans
        published so far. Without it, the earlier agent would execute a plan
        made for a neighbour that is no longer following its plan (the
        collisions seen with random actions under the filter). At most N
        passes: each one adds a stopped agent. Fallbacks are counted for the
        applied results; solves, failures and solver statuses for every solve.
        """
        states = self.split_state(state)
        if t is None:
            t = float(np.asarray(state)[-1])
        positions = np.array([x[: self.n] for x in states])
        agents = self.scenario.agents
        names = self.scenario.agent_names
        published = list(self.plans)
        saved = ([w.copy() for w in self.warm], dict(self._prev_inputs)) if self.repass_on_stop else None
        #: per agent of this round, the plans it planned against ({j: plan}) and whether its rows hold
        self._seen: dict[int, dict[int, Plan | None]] = {}
        self._checked: dict[int, bool] = {}
        frozen: set[int] = set()
        results: dict[int, tuple[np.ndarray, dict[str, Any]]] = {}
        nb = self._neighbourhood(positions)
        for i in range(len(agents)):
            self._select_ocp(i, len(nb.seen(i)[0]))
        groups = self._groups(nb)
        rank = np.empty(len(agents), dtype=int)
        for g, group in enumerate(groups):
            rank[group] = g
        for n_pass in range(1, len(agents) + 1):
            stops = []
            for group in groups:
                todo = [i for i in group.tolist() if i not in frozen]
                if n_pass > 1 and saved is not None:  # the same starting point as the first pass
                    for i in todo:
                        self.warm[i] = saved[0][i].copy()
                        self._prev_inputs.pop(i, None)
                        if i in saved[1]:
                            self._prev_inputs[i] = saved[1][i]
                # a group's agents plan against the plans published before the group
                source = published if len(todo) == 1 else list(published)
                if len(todo) > 1 and self._workers > 1:
                    self._presolve(np.array(todo), states, positions, t, source, proposed)
                for i in todo:
                    u_prop = None if proposed is None else proposed[agents[i].name]
                    u, plan, info = self.solve_agent(i, states[i], positions, t, source, u_prop)
                    published[i] = plan
                    results[i] = (u, info)
                    if info["fallback_level"] >= 2:
                        stops.append(i)
                self._presolved = {}
            # agents that planned against the previous plan of an agent that now follows a backup
            # or recovery plan (a missing plan, or one that predicted this plan already, changes nothing),
            # before it in the round, or in its group (concurrent: everyone)
            changed = [j for j in stops if self.plans[j] is not None and not np.allclose(
                published[j].inputs, np.vstack([self.plans[j].inputs[1:], np.zeros_like(self.plans[j].inputs[:1])]))]
            affected = [
                i for i in results if i not in frozen and i not in stops
                and any(names[j] in results[i][1]["in_problem"] and rank[i] <= rank[j] for j in changed)
            ]
            if not (self.repass_on_stop and affected):
                break
            frozen.update(stops)
        actions: dict[str, np.ndarray] = {}
        for i, a in enumerate(agents):
            u, info = results[i]
            info["passes"] = n_pass
            if info["fallback_level"]:
                self.fallbacks[info["fallback_level"]] += 1
            actions[a.name] = u
            self.last_info[a.name] = info
        self.plans = published
        return actions

    def _solve(self, i: int, p: np.ndarray, u_prop: np.ndarray | None) -> SolveResult:
        """Solve agent i's FHOCP for the parameters ``p`` (warm start: the shifted plan)."""
        return self.ocps[i].solve(p, self.warm[i])

    def solve_agent(
        self,
        i: int,
        x: np.ndarray,
        positions: np.ndarray,
        t: float,
        published: list[Plan | None],
        u_prop: np.ndarray | None = None,
    ):
        """One agent's FHOCP with fallbacks: ``(u_0, published plan, info)``."""
        ocp = self.ocps[i]
        a = self.scenario.agents[i]
        q, b_out, b_in, unseen, chosen = self._slot_data(i, positions, t, published)
        delta = float(self.delta[i]) if (unseen and self.config.unseen_guard) else FAR
        ref = self.reference(i, x, t)
        p = ocp.params(x, ref, q, b_out, b_in, self.c[i], delta, u_prop)
        res = self._solve_presolved(i, p, u_prop)
        self.solve_ms.append(res.solve_ms)
        self.iterations.append(res.iterations)
        self.status_counts[res.status] = self.status_counts.get(res.status, 0) + 1
        level = 0
        inputs = res.inputs
        source = "solve" if res.status != "pass_through" else "pass_through"
        violation = 0.0
        if not res.success:
            self.failures += 1
            _log.debug("t=%.2f s %s: solve failed (%s, %d iterations)", t, a.name, res.status, res.iterations)
            prev = self._prev_inputs.get(i)
            if prev is not None and ocp.is_feasible(prev, p):
                inputs, level, source = prev, 1, "previous_plan"
            elif self.accept_failed_iterate and ocp.is_feasible(res.inputs, p):
                inputs, level, source = res.inputs, 1, "failed_iterate"
            else:
                backups = self._backups(i, x, q, b_out, b_in)
                passed = next((b for b in backups if ocp.is_feasible(b.inputs, p)), None)
                reseeded = None if passed is not None else self._reseed(i, p, backups)
                if passed is not None:
                    inputs, level, source = passed.inputs, 2, passed.name
                elif reseeded is not None:
                    inputs, level, source = reseeded, 1, "resolve_from_backup"  # a verified FHOCP solution
                else:
                    # the first tier of the recovery: the rows of the applied interval with the tube
                    # (the true specs until the next sampling time), the later rows at eps
                    h = self.scenario.sampling_time
                    q0, bo0, bi0 = self._slot_data(i, positions, t, published, tube_until=h)[:3]
                    c0 = np.where(ocp.point_times <= h + 1e-9, self.c[i], 0.0)
                    p_eps = ocp.params(x, ref, q0, bo0, bi0, c0, delta, u_prop)
                    inputs, violation, source = self._recover(i, p, p_eps, prev, res, backups)
                    level = 3
        recovering = level == 3
        if recovering:
            self.recoveries += 1
        self.__dict__.setdefault("_seen", {})[i] = {int(j): published[j] for j in chosen}
        self.__dict__.setdefault("_checked", {})[i] = level <= 2
        self.sources[source] = self.sources.get(source, 0) + 1
        pts, nodes = ocp.trajectory(x, inputs)
        plan = Plan(
            times=np.concatenate([[t], t + ocp.point_times]),
            positions=np.vstack([x[: self.n], pts]),
            inputs=inputs,
            nodes=nodes,
        )
        # warm start for the next period: shift by one interval, repeat the last input
        self.warm[i] = np.vstack([inputs[1:], inputs[-1:]])
        self._prev_inputs[i] = np.vstack([inputs[1:], np.zeros((1, ocp.nu))])
        info = {
            "solver_status": res.status,
            "success": res.success,
            "fallback_level": level,
            "solve_ms": res.solve_ms,
            "iterations": res.iterations,
            "in_problem": [self._names[j] for j in chosen],
            "unseen_guard": delta < FAR,
            "applied_plan": source,
            "checked": violation <= 0.0,
            "recovering": recovering,
            "row_violation": violation,
        }
        return inputs[0].copy(), plan, info

    def applied_violation_of(self, i: int, states: list[np.ndarray], positions: np.ndarray, t: float) -> float:
        """How far (m^2) agent i's published plan misses the rows of its applied interval against the
        plans the others published as they are now (:func:`~dnmpc_gym.controllers.recovery.applied_violation`)."""
        guard = bool(self.last_info[self._names[i]]["unseen_guard"])
        return applied_violation(self, i, states[i], positions, t, guard)

    def _backups(self, i: int, x: np.ndarray, q: np.ndarray, b_out: np.ndarray, b_in: np.ndarray) -> list[Backup]:
        """Agent i's candidate backup plans (:mod:`~dnmpc_gym.controllers.backup`), in the order tried."""
        a = self.scenario.agents[i]
        n = self.n
        b = self.cs.bounds(self.scenario.margin)
        normals, clear = constraint_normals(
            x[:n], self.cs.obstacle_centres, b[Spec.OBSTACLES][i], self.cs.workspace_centre,
            float(b[Spec.BOUNDARY][i]), q[:, 0, :], np.asarray(b_out).reshape(len(q), -1)[:, 0],
            np.asarray(b_in).reshape(len(q), -1)[:, 0],
        )
        dirs = away_directions(x[:n], normals, clear)
        return backup_candidates(a.dynamics, x, a.input_bound, self.K, self.scenario.sampling_time, dirs)

    def _reseed(self, i: int, p: np.ndarray, backups: list[Backup]) -> np.ndarray | None:
        """No backup passes as it is: solve the FHOCP once more from the move-away backup that
        violates the rows least (a start on the right side of the constraint often converges
        where the shifted plan did not). The result is applied only if the solve succeeds and
        its rows are verified (:meth:`AgentOCP.solve`)."""
        ocp = self.ocps[i]
        moving = [b for b in backups if b.name != "stop"]
        if not moving:
            return None
        g = [ocp.constraint_values(b.inputs, p)[ocp._keep] for b in moving]
        best = moving[int(np.argmin([float(np.sum(np.maximum(-v, 0.0))) for v in g]))]
        res = ocp.solve(p, best.inputs)
        self.solve_ms.append(res.solve_ms)
        self.iterations.append(res.iterations)
        self.status_counts[res.status] = self.status_counts.get(res.status, 0) + 1
        return res.inputs if res.success else None

    def _recover(self, i: int, p: np.ndarray, p_eps: np.ndarray, prev: np.ndarray | None, res: SolveResult,
                 backups: list[Backup]) -> tuple[np.ndarray, float, str]:
        """The recovery problem (level 3): among the recovery optimum, the backups, the previous
        plan and the failed iterate, the plan with the least violation of ``p_eps`` (the applied
        interval's rows with the tube, the later rows at margin eps: the true specs' side), then
        of all the tube-tightened rows (``p``); an optimum that meets every row is polished by
        one FHOCP solve from it (the recovery weighs the cost only as a tie-breaker).
        Returns ``(inputs, tube violation in m^2, source)``."""
        ocp = self.ocps[i]
        key = (i, ocp.slots)  # the FHOCP of this agent and slot class (see _ocp_for)
        rec = self._recovery.get(key)
        if rec is None or rec.ocp is not ocp:
            rec = self._recovery[key] = RecoveryOCP(ocp)
        cands: list[tuple[str, np.ndarray]] = [(bk.name, bk.inputs) for bk in backups]
        if prev is not None:
            cands.append(("previous_plan", prev))
        if self.accept_failed_iterate and np.all(np.isfinite(res.inputs)):
            cands.append(("failed_iterate", res.inputs))
        scored = [(rec.violations(u, p, p_eps), name, u) for name, u in cands if rec.hard_ok(u, p)]
        scored.sort(key=lambda c: c[0])
        best = scored[0]  # the stop always meets the hard rows (input ball, displacement bound)
        sol = rec.solve(p, p_eps, best[2])
        self.solve_ms.append(sol.solve_ms)
        self.status_counts[sol.status] = self.status_counts.get(sol.status, 0) + 1
        if np.all(np.isfinite(sol.inputs)) and rec.hard_ok(sol.inputs, p):
            v = rec.violations(sol.inputs, p, p_eps)
            if v <= best[0]:
                if v[3] + v[4] <= 0.0:  # the optimum meets every tightened row: polish its cost with the FHOCP
                    res2 = ocp.solve(p, sol.inputs)
                    self.solve_ms.append(res2.solve_ms)
                    self.status_counts[res2.status] = self.status_counts.get(res2.status, 0) + 1
                    if res2.success:
                        return res2.inputs, 0.0, "resolve_from_recovery"
                return sol.inputs, v[3] + v[4], "recovery"
        return best[2], best[0][3] + best[0][4], f"recovery:{best[1]}"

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
            "build_s": self.build_s,
            "lazy_build_s": self.lazy_build_s,
            "structures": self.n_structures,
            "slot_classes": list(self.slot_classes),
        }


class DNMPC(_Coordinator):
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

    # -- deadlocks ------------------------------------------------------------
    def _check_progress(self, states: list[np.ndarray], t: float) -> None:
        """Deadlock detection and the way out.

        An agent that is not at its goal and whose distance to the goal has
        not shrunk by ``deadlock_progress`` within ``deadlock_window`` seconds
        is stalled. Then the guidance is planned again (:class:`Guidance`)
        from the measured states of all agents, with another seed for its
        roadmap and priority orders at each replan, and its schedule starts
        now: the myopic FHOCP gets reference paths round the obstacle that
        holds it (or the formation that holds it) instead of the goal behind
        it, and round the agents that stand in its way
        (:meth:`_detour_standing`). A stalled agent with a heading within
        ``parking_radius`` of its goal is parked (:meth:`reference`). Safety is
        untouched (the guidance never enters the constraints).
        """
        cfg = self.config
        if cfg.deadlock_window is None:
            return
        sc = self.scenario
        dist = np.array([
            float(np.linalg.norm(a.dynamics.state_error(x, a.goal)[: a.dynamics.position_dim]))
            for a, x in zip(sc.agents, states, strict=True)
        ])
        self.parking &= dist > 0.3 * sc.goal_tolerance  # parked until well inside the tolerance
        self.parked_steps += int(self.parking.sum())
        better = dist < self._best - cfg.deadlock_progress
        self._best = np.where(better, dist, self._best)
        self._last_progress = np.where(better, t, self._last_progress)
        g = self.guidance
        if g is not None:  # waiting for its scheduled start (e.g. for another flow to pass) is no stall
            gt = t - self.guidance_t0
            waiting = np.array([gt < p.delay for p in g.paths])
            if g.turn != 0.0:  # a turning formation's rim first moves away from its goals: following is progress
                pos = np.array([x[: self.n] for x in states])
                ref = np.array([p.position(np.array(gt)) for p in g.paths])
                moving = np.array([gt < p.arrival for p in g.paths])
                waiting |= moving & (np.linalg.norm(pos - ref, axis=1) <= 5 * cfg.deadlock_progress)
            self._last_progress = np.where(waiting, t, self._last_progress)
        arrived = dist <= sc.goal_tolerance
        stalled = ~arrived & (t - self._last_progress >= cfg.deadlock_window)
        if not stalled.any():
            return
        self.deadlocks += 1
        stalled_names = [sc.agent_names[i] for i in np.flatnonzero(stalled)]
        headed = np.array([bool(a.dynamics.angle_indices) and a.dynamics.position_dim == 2 for a in sc.agents])
        park = stalled & headed & (dist <= cfg.parking_radius)
        self.parking |= park
        blocked = stalled & ~park  # the agents that need another way (the parked ones have theirs)
        _log.debug("t=%.2f s: deadlock, %s made no progress for %.1f s; replanning the guidance",
                   t, stalled_names, cfg.deadlock_window)
        replan = {"time_s": t, "stalled": stalled_names, "distances_m": dist[stalled].round(3).tolist(),
                  "parked": [sc.agent_names[i] for i in np.flatnonzero(park)]}
        if not blocked.any():  # only parking: the others keep their guidance and its clock
            self.replans.append(replan)
            self._last_progress[park] = t
            self._best[park] = dist[park]
            return
        if cfg.guidance:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    now = sc.replace(
                        agents=[dc_replace(a, start=x) for a, x in zip(sc.agents, states, strict=True)],
                        neighbours=sc.neighbours,
                    )
                    gcfg = dc_replace(cfg.guidance_config, seed=cfg.guidance_config.seed + len(self.replans) + 1)
                    self.guidance = Guidance(now, gcfg)
                    leaders = self._leaders(blocked, dist)
                    followers = {sc.agent_names[k]: sc.agent_names[lead] for k, lead in leaders.items()}
                    standing = stalled | (dist <= sc.goal_tolerance)  # held, parked or arrived
                    replan["detours"] = self._detour_standing(blocked, standing, states, followers)
                    replan["followers"] = self._follow_leaders(leaders, states)
                self.guidance_t0 = t
                replan["mode"] = self.guidance.mode
            except ScenarioError as exc:  # the measured states do not make a valid task: keep the old guidance
                replan["error"] = str(exc)
        self.replans.append(replan)
        self._last_progress[:] = t  # a fresh window for everyone
        self._best = dist.copy()

    def _leaders(self, stalled: np.ndarray, dist: np.ndarray) -> dict[int, int]:
        """Stalled neighbours hold each other (on two sides of an obstacle, too far apart to pass it
        on both sides and stay connected; or one ahead, held back by the link to one that is
        blocked): in each connected group of stalled agents (neighbour links) one leads, in turn
        over the replans, farthest from its goal first (the one held back by the others' world,
        not by a link). Returns ``{follower: leader}``."""
        mask = self.cs.neighbour_mask | self.cs.neighbour_mask.T
        todo = set(np.flatnonzero(stalled).tolist())
        out: dict[int, int] = {}
        while todo:
            group, stack = [], [todo.pop()]
            while stack:
                k = stack.pop()
                group.append(k)
                for j in np.flatnonzero(mask[k]):
                    if j in todo:
                        todo.discard(j)
                        stack.append(j)
            if len(group) < 2:
                continue
            group.sort(key=lambda k: (-dist[k], k))
            leader = group[len(self.replans) % len(group)]
            out.update({k: leader for k in group if k != leader})
        return out

    def _follow_leaders(self, leaders: dict[int, int], states: list[np.ndarray]) -> dict[str, str]:
        """Each follower's reference moves with its leader's (after :meth:`_detour_standing`): the
        leader's reference plus the follower's offset from it, drawn in over ``FOLLOW_BLEND_S``
        seconds to half their smaller sensing range (not nearer than their keep-out plus 0.3 m),
        so the link keeps slack while the leader finds its way; once the leader's reference has
        arrived the follower's goes on to its own goal (the shortest way round the obstacles);
        reference points inside an obstacle take the shortest way round it
        (:meth:`Guidance._detour`). Returns ``{follower: leader}``."""
        sc = self.scenario
        cs = self.cs
        g = self.guidance
        gc = self.config.guidance_config
        rng = np.random.default_rng(gc.seed + len(self.replans))
        b = cs.bounds(sc.margin)
        out: dict[str, str] = {}
        for k, leader in leaders.items():
            a = sc.agents[k]
            lead = g.paths[leader]
            x_k, x_l = states[k][: self.n], states[leader][: self.n]
            off = x_k - x_l
            norm = max(float(np.linalg.norm(off)), 1e-9)
            near = float(self.b_agents[k, leader]) + 0.3
            far = 0.5 * float(min(cs.sensing_ranges[k], cs.sensing_ranges[leader]))
            off_end = off * min(1.0, max(far, near) / norm)
            end = max(lead.arrival, FOLLOW_BLEND_S)
            times = np.linspace(0.0, end, max(2, int(np.ceil(end / 0.1)) + 1))
            lam = np.minimum(1.0, times / FOLLOW_BLEND_S)[:, None]
            pts = lead.position(times) + (1.0 - lam) * off + lam * off_end
            pts[0] = x_k
            tail = shortest_path(pts[-1], a.goal_position, cs.obstacle_centres, b[Spec.OBSTACLES][k],
                                 cs.workspace_centre, float(b[Spec.BOUNDARY][k]), gc.clearance,
                                 gc.samples_per_obstacle, rng)
            seg = np.linalg.norm(np.diff(tail, axis=0), axis=1)
            t_tail = end + np.cumsum(seg) / float(g.speeds[k])
            path = g._detour(k, np.concatenate([times, t_tail]), np.vstack([pts, tail[1:]]), rng)
            g.paths[k] = path
            out[a.name] = sc.agent_names[leader]
        return out

    def _standing_discs(self, k: int, x_k: np.ndarray, goal_k: np.ndarray, standing: np.ndarray,
                        states: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The discs (centres ``(J, n)``, radii ``(J,)``, already inflated by agent k's radius and
        eps) of the standing agents that k's replanned path goes round: their keep-out
        ``r_k + r_j + eps``, shrunk to leave k's own position ``clearance`` outside (an agent
        pressed against another starts outside the disc it goes round). Left out: k itself, a
        disc holding k's goal (that agent must make way: the schedule, not the path, decides),
        and one shrunk below half its keep-out."""
        gc = self.config.guidance_config
        b = self.b_agents[k]  # r_k + r_j + eps
        centres, radii = [], []
        for j in np.flatnonzero(standing):
            if j == k:
                continue
            c = states[j][: self.n]
            keep = float(b[j])
            r = min(keep, float(np.linalg.norm(x_k - c)) - gc.clearance)
            if r < 0.5 * keep or float(np.linalg.norm(goal_k - c)) <= keep + gc.clearance:
                continue
            centres.append(c)
            radii.append(r)
        return np.array(centres, float).reshape(-1, self.n), np.array(radii, float)

    def _detour_standing(self, stalled: np.ndarray, standing: np.ndarray, states: list[np.ndarray],
                         followers: dict[str, str]) -> list[str]:
        """Stalled agents whose way to the goal is barred by agents that stand (arrived, or stalled
        too): the replanned guidance avoids obstacles only, so its path (and the myopic FHOCP)
        pushes straight into an agent parked at its own goal (measured: random seeds 20050 and
        20078, an agent held 2.4-2.5 m short for 30 s). Each stalled agent's path is planned
        again round the standing agents' discs (:meth:`_standing_discs`) as well as the
        obstacles (each disc shrunk to leave the agent's position outside the roadmap's
        clearance), and starts now; kept where it is not the straight line. Returns the agents
        whose path changed. Safety is untouched: the guidance is a reference only."""
        sc = self.scenario
        cs = self.cs
        g = self.guidance
        gc = self.config.guidance_config
        rng = np.random.default_rng([gc.seed, len(self.replans), 104729])
        out = []
        b = cs.bounds(sc.margin)
        for k in np.flatnonzero(stalled).tolist():
            a = sc.agents[k]
            if a.name in followers:
                continue
            x_k = states[k][: self.n]
            centres, radii = self._standing_discs(k, x_k, a.goal_position, standing, states)
            obst_c = np.vstack([cs.obstacle_centres.reshape(-1, self.n), centres])
            # an agent held against an obstacle starts inside the roadmap's clearance band round
            # it, where every segment from the start is blocked (the search then gives the
            # straight line): the obstacle discs, too, leave the start ``clearance`` outside
            gap = np.linalg.norm(cs.obstacle_centres.reshape(-1, self.n) - x_k, axis=1) - gc.clearance
            obst_r = np.concatenate([np.minimum(b[Spec.OBSTACLES][k], gap), radii])
            path = shortest_path(x_k, a.goal_position, obst_c, obst_r, cs.workspace_centre,
                                 float(b[Spec.BOUNDARY][k]), gc.clearance, gc.samples_per_obstacle, rng)
            if len(path) <= 2:  # the straight way is clear (or no way round exists): keep the guidance's
                continue
            g.paths[k] = _TimedPath.at_speed(path, float(g.speeds[k]), 0.0)
            out.append(a.name)
        return out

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
        saved = ([w.copy() for w in self.warm], dict(self._prev_inputs)) if check else None
        actions = super()._round(state, t, proposed)
        if check:
            resolves, failing = verify_round(self, state, t, proposed, actions, saved)
            self.verify_resolves += resolves
            self.unverified_rounds += bool(failing)
            for i in failing:
                self.last_info[self._names[i]]["checked"] = False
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
