"""Guidance: collision-free reference paths and a schedule, so the myopic FHOCP does not deadlock.

The paper's FHOCP tracks the goal with a 0.6 s horizon. In front of an
obstacle that is a local minimum: agents stall (SPEC 4.6, "deadlock in front
of the gap"). A guidance layer gives each agent a *moving reference* instead
of its far-away goal; once the reference has reached the goal the FHOCP is
exactly the paper's. The guidance never enters the constraints: safety is the
FHOCP's, liveness is the guidance's.

* **Paths.** A roadmap in R^n: the start, the goal, and points on spheres
  around every obstacle (radius ``r_i + r_O + clearance``), joined when the
  straight segment keeps ``r_i + r_O + clearance/2`` from every obstacle and
  stays inside the workspace; shortest path by Dijkstra.
* **Schedule.** Every agent travels its path at ``speed`` (m/s) after a start
  delay. Delays are chosen greedily, in a priority order, so that the timed
  paths keep every pair ``r_i + r_j + separation`` apart; several orders are
  tried (all permutations for N <= 4, else the given order and a few seeded random ones) and the one
  whose timed paths keep the most neighbours connected, then the shortest
  makespan, wins.
* **Group schedule.** With several groups in the neighbour graph (flows,
  pairs), each group may instead start with one delay (a flow waits for
  another to pass); taken when it stretches no neighbour link.
* **Formation mode.** If those timed paths would still break a neighbour link
  (two neighbours passing an obstacle on different sides), or no delay clears
  the paths of over three quarters of the agents, the agents move as
  one formation instead: the centroid follows a path that clears the obstacles
  by the formation's radius (or by part of it, if the whole does not fit), the
  offsets blend from the start formation to the goal formation and are
  compressed (as tight as the agents' radii allow, plus 0.1 m) between the
  first and last 20 % of the way; where some agent's reference would still
  cross an obstacle, the whole formation moves sideways round it (a translation
  per reference sample, :mod:`~dnmpc_gym.controllers.formation_shift`: every
  pair distance kept), and only where no shift clears it does each such
  reference take the shortest way round on its own, in the same time. If the
  straight blend brings two agents together (a formation that ends turned half
  a turn), the formation turns on the way instead (in the plane).

* **Large teams first as a formation.** Above ``formation_first_above`` agents (40), a team that
  is one group of the neighbour graph, or in which an obstacle blocks some agent's straight
  segment, tries the formation mode first and takes it when it fits, without the agents' own
  roadmap paths or the schedules (whose cost grows with N; on such teams they ended in formation
  mode anyway). Flows in the open (several groups, no obstacle in the way) keep the schedules.

Everything is computed once, from the scenario that every agent
knows (starts, goals, obstacles): it is a shared plan, like a traffic rule,
not run-time communication.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from dnmpc_gym.constraints import Spec, clearance_from_distance
from dnmpc_gym.controllers import formation_shift
from dnmpc_gym.controllers._shift_kernel import blend_points, largest_need_ratio
from dnmpc_gym.controllers.formation_first import formation_without_schedule, unavoidable_shortfall
from dnmpc_gym.controllers.formation_shift import inside_bands, shift_round_obstacles
from dnmpc_gym.controllers.group_schedule import (
    group_schedule,
    group_times,
    neighbour_shortfall,
)
from dnmpc_gym.controllers.path_checks import (  # noqa: F401 - names of this module before the move
    _BLOCK,
    _CLOSE_STRIDE,
    _NEAR_LAG,
    _PAIR_MATRIX,
    _STRIDE,
    _WINDOW,
    _clear,
    _close_pairs,
    _close_pairs_strided,
    _min_norm,
    _norm,
    _pair_norms,
    _paths_at_speed,
    _sample_untimed,
    _sq_norm,
    _strided_reach,
    _TimedPath,
    _window_boxes,
)
from dnmpc_gym.controllers.roadmap import (  # noqa: F401 - names of this module before the move
    _CHUNK,
    _points_clear,
    _roadmap_search,
    _segment_clear,
    _sphere_points,
    shortest_path,
)
from dnmpc_gym.scenario import Scenario

__all__ = ["Guidance", "GuidanceConfig", "shortest_path"]


@dataclass(frozen=True)
class GuidanceConfig:
    """Guidance settings.

    Args:
        speed: reference speed along the path, m/s (``None``: 0.25 u~).
        clearance: extra distance from obstacles for the path, metres.
        separation: extra pairwise distance the schedule keeps, metres.
        samples_per_obstacle: roadmap points around each obstacle.
        delay_step: granularity of start delays, seconds.
        max_orders: priority orders tried when N > 4.
        max_delay: longest start delay considered, seconds.
        seed: seeds the sampling (3-D sphere points, random orders).
        formation_first_above: teams of more than this many agents that are one group of the
            neighbour graph, or in which an obstacle blocks some agent's straight segment, try the
            formation mode first and take it when it fits (:meth:`Guidance._formation_paths`
            returns paths), without the agents' own roadmap paths, the unavoidable-shortfall bound
            or the schedules; ``None``: the schedules first at every size. Teams of several groups
            in the open (flows that can take turns) keep the schedules. Above the default (40)
            the schedules' cost grows with N (at N = 200: 0.7 to 14 s CPU, most of it the roadmap
            paths of agents that the formation mode never uses) and large teams ended in formation
            mode anyway (``scenarios.random(N, 3)``: N = 40, seeds 0-5, 6 of 6; N = 50 to 200,
            seeds 0-2, 8 of 9; ``swarms.formation_swap`` and ``swarms.obstacle_field`` at N = 50 to
            200, seeds 0-2, 18 of 18). Up to it teams keep the schedules: where they send a random
            team on individual paths, the formation arrives later and costs more per solve
            (random(10, 3, seed=0), (12, 3, 1), (16, 3, 2): 27-31 s against 20-22 s, 1.02-1.17
            against 0.64-0.76 ms CPU per agent and period; every agent home, 0 violations both ways).
    """

    speed: float | None = None
    clearance: float = 0.25
    separation: float = 0.35
    samples_per_obstacle: int = 24
    delay_step: float = 0.1
    max_orders: int = 4
    max_delay: float = 10.0
    seed: int = 0
    formation_first_above: int | None = 40


def _row_trees(offs: np.ndarray) -> list[cKDTree]:
    """A k-d tree of each row of ``offs`` ``(M, N, n)`` (shared by :func:`_offset_pairs` and
    :func:`_largest_need_ratio`: the same trees they made for themselves)."""
    return [cKDTree(row) for row in offs]


def _offset_pairs(offs: np.ndarray, need: np.ndarray, reach: float, test, trees: list | None = None) -> bool:
    """Whether ``test(dist, need)`` holds for the pairs ``i < j`` of some row of ``offs``
    ``(M, N, n)`` closer than ``reach`` metres (found with a k-d tree per row, ``trees`` if the
    caller has them (:func:`_row_trees`); ``dist`` computed as :func:`_norm` of the difference,
    ``need`` the pairs' entries of the ``(N, N)`` array)."""
    for m, row in enumerate(offs):
        tree = cKDTree(row) if trees is None else trees[m]
        ij = tree.query_pairs(reach * (1 + 1e-9) + 1e-12, output_type="ndarray")
        if len(ij) and test(_norm(row[ij[:, 0]] - row[ij[:, 1]]), need[ij[:, 0], ij[:, 1]]):
            return True
    return False


#: the most agents whose need ratio is taken over every pair (compiled; more: the k-d trees)
_BRUTE_RATIO_MAX = 400


def _largest_need_ratio(offs: np.ndarray, need: np.ndarray, trees: list | None = None) -> float:
    """``max (need[i, j] / ||offs[m, i] - offs[m, j]||)`` over rows m and pairs ``i != j``, the
    distances computed as :func:`_norm` does: first from each row's nearest pairs (a k-d tree per
    row, ``trees`` if the caller has them), which bounds the distance of every pair that can do
    better, then exactly over the pairs within it."""
    if offs.shape[1] < 2:
        return 0.0
    N = offs.shape[1]
    if (formation_shift.COMPILED and N <= _BRUTE_RATIO_MAX and offs.shape[2] < 8 and offs.dtype == need.dtype == np.float64
            and np.array_equal(need, need.T) and bool(np.all((need > 0) | np.eye(N, dtype=bool)))):
        # every pair, compiled: the same maximum (the pairs the trees leave out have smaller ratios;
        # a symmetric, positive need: the trees' nearest pairs in either order are pairs i < j)
        best = largest_need_ratio(np.ascontiguousarray(offs), np.ascontiguousarray(need))
        if not np.isnan(best):
            return max(0.0, float(best))
    trees = _row_trees(offs) if trees is None else trees
    best = 0.0
    for m, row in enumerate(offs):
        _, nn = trees[m].query(row, k=2)
        i, j = np.arange(len(row)), nn[:, 1]
        best = max(best, float(np.max(need[i, j] / _norm(row[i] - row[j]))))
    if best <= 0.0:
        return best
    reach = float(need.max()) / best  # a pair farther apart has a smaller ratio than best
    for m, row in enumerate(offs):
        ij = trees[m].query_pairs(reach * (1 + 1e-9) + 1e-12, output_type="ndarray")
        if len(ij):
            best = max(best, float(np.max(need[ij[:, 0], ij[:, 1]] / _norm(row[ij[:, 0]] - row[ij[:, 1]]))))
    return best


def _blend(o0: np.ndarray, o1: np.ndarray, lam: np.ndarray, turn: float) -> np.ndarray:
    """Formation offsets ``(len(lam), N, n)`` from ``o0`` (lam = 0) to ``o1`` (lam = 1): the
    straight blend ``(1 - lam) o0 + lam o1`` for ``turn = 0``, else (in the plane) ``o0``
    turned by ``lam turn`` radians plus ``lam`` times what that turn leaves of ``o1``."""
    lam = np.asarray(lam, float)
    if turn == 0.0:
        return (1 - lam)[:, None, None] * o0[None] + lam[:, None, None] * o1[None]
    c, s = np.cos(turn), np.sin(turn)
    rest = o1 - o0 @ np.array([[c, s], [-s, c]])  # o1 less o0 turned by `turn`
    a = lam * turn
    ca, sa = np.cos(a)[:, None], np.sin(a)[:, None]
    turned = np.stack([ca * o0[None, :, 0] - sa * o0[None, :, 1], sa * o0[None, :, 0] + ca * o0[None, :, 1]], axis=-1)
    return turned + lam[:, None, None] * rest[None]


class Guidance:
    """Reference paths and schedule for every agent of a scenario.

    ``reference(i, times)`` gives agent i's reference position ``(len(times), n)``
    and unit direction of travel at absolute times (seconds).
    """

    def __init__(self, scenario: Scenario, config: GuidanceConfig | None = None) -> None:
        self.scenario = scenario
        self.config = cfg = config or GuidanceConfig()
        rng = np.random.default_rng(cfg.seed)
        cs = scenario.constraint_set()
        self.speeds = np.array(
            [cfg.speed if cfg.speed is not None else 0.25 * a.input_bound for a in scenario.agents]
        )
        self._bounds = cs.bounds(scenario.margin)
        self._waypoints: dict[int, np.ndarray] = {}
        self._shortfall: np.ndarray | None = None  # see _neighbour_shortfall
        self._shortfall_written: tuple | None = None  # its written columns (see group_schedule.shortfall_written)
        self._sampled: np.ndarray | None = None  # (N, T, n), the paths it sampled
        self._untimed_paths: tuple | None = None  # see _untimed
        if scenario.position_dim > 3:  # the roadmap draws from rng: every path now, in order
            #: agents whose straight segment is blocked (their paths go round an obstacle)
            self._blocked = np.array([len(self._waypoints_of(i, rng)) > 2 for i in range(scenario.n_agents)])
        else:  # a pure function of the agent: made when needed (the straight ones at once)
            self._blocked = self._straight_waypoints()
        # several groups (flows, pairs): a group schedule that stretches no link is taken as it is
        self.mode = "individual"
        #: radians the formation turns on the way (formation mode with a turn, else 0)
        self.turn = 0.0
        #: whether the formation was moved sideways round an obstacle (:func:`~dnmpc_gym.controllers.formation_shift.shift_round_obstacles`)
        self.shifted = False
        # a large team: the formation mode first (see ``formation_first_above``)
        first = cfg.formation_first_above
        if (first is not None and scenario.n_agents > first and (self._blocked.any() or self._n_groups() < 2)
                and self._formation_without_schedule(rng, None)):
            return
        # No schedule keeps every link (a pair breaks for every delay difference, and for the
        # group schedule's shared delays too): the formation mode, without running the schedules.
        bound, groups_break = self._unavoidable_shortfall()
        tried = False
        if bound > 0 and (groups_break or self._n_groups() < 2):
            if self._formation_without_schedule(rng, bound):
                self._shortfall = self._sampled = self._shortfall_written = None  # (T, E) samples, no longer needed
                return
            tried = True
        grouped = self._group_schedule()
        self._shortfall = self._sampled = self._shortfall_written = None  # (T, E) samples, no longer needed
        if grouped is not None and grouped[2]["connectivity_shortfall_m_s"] == 0 and grouped[2]["unresolved"] == 0:
            self.order, delays, self.schedule_report = grouped
        elif (bound > 0 and not tried and grouped is not None and grouped[2]["connectivity_shortfall_m_s"] > 0
              and self._formation_without_schedule(rng, bound)):
            return
        else:
            self.order, delays, self.schedule_report = self._schedule(rng)
            if grouped is not None and (round(grouped[2]["connectivity_shortfall_m_s"], 3), grouped[2]["makespan_s"]) < (
                    round(self.schedule_report["connectivity_shortfall_m_s"], 3), self.schedule_report["makespan_s"]):
                self.order, delays, self.schedule_report = grouped
        self.paths = _paths_at_speed(self.waypoints, self.speeds, delays)  # = _TimedPath.at_speed each
        # formation mode when the timed paths break a neighbour link, or when no delay clears
        # the paths of most agents (over three quarters: e.g. a formation that swaps sides)
        hopeless = self.schedule_report.get("unresolved", 0) > 0.75 * scenario.n_agents
        if self.schedule_report["connectivity_shortfall_m_s"] > 0 or hopeless:
            formation = self._formation_paths(rng)
            if formation is not None:
                self.mode = "formation"
                self.paths = formation
        self.schedule_report["mode"] = self.mode

    @property
    def waypoints(self) -> list[np.ndarray]:
        """Every agent's shortest path ``(K, n)`` (:func:`shortest_path`), made on first use."""
        return [self._waypoints_of(i) for i in range(self.scenario.n_agents)]

    def _waypoints_of(self, i: int, rng: np.random.Generator | None = None) -> np.ndarray:
        w = self._waypoints.get(i)
        if w is None:
            sc, cs, cfg, b = self.scenario, self.scenario.constraint_set(), self.config, self._bounds
            a = sc.agents[i]
            w = self._waypoints[i] = shortest_path(
                a.position, a.goal_position, cs.obstacle_centres, b[Spec.OBSTACLES][i], cs.workspace_centre,
                float(b[Spec.BOUNDARY][i]), cfg.clearance, cfg.samples_per_obstacle, rng)
        return w

    def _straight_waypoints(self) -> np.ndarray:
        """Fill in the paths of the agents whose straight segment keeps clear (what
        :func:`shortest_path` returns for them, checked for all at once); returns which are blocked."""
        sc, cs = self.scenario, self.scenario.constraint_set()
        S, G = sc.start_positions(), sc.goal_positions()
        inflated = self._bounds[Spec.OBSTACLES] + self.config.clearance / 2  # (N, L)
        clear = np.ones(sc.n_agents, dtype=bool)
        todo = np.ones(sc.n_agents, dtype=bool)
        while todo.any():  # agents of one size at once
            k = np.flatnonzero(todo & np.all(inflated == inflated[np.argmax(todo)], axis=1))
            clear[k] = _segment_clear(S[k], G[k], cs.obstacle_centres, inflated[k[0]])
            todo[k] = False
        SG = np.stack([S, G], axis=1)  # (N, 2, n): np.stack([S[i], G[i]]) per agent (each gets its own copy)
        for i in np.flatnonzero(clear).tolist():
            if i not in self._waypoints:
                self._waypoints[i] = SG[i].copy()
        return ~clear

    @property
    def delays(self) -> np.ndarray:
        return np.array([p.delay for p in self.paths])

    def reference(self, i: int, times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        p = self.paths[i]
        return p.position(times), p.tangent(times)

    def _untimed(self) -> list[_TimedPath]:
        """Every agent's path at its speed without delay (made once per waypoints and speeds)."""
        waypoints = self.waypoints  # every agent's (made on first use)
        key = (id(self._waypoints), len(self._waypoints), self.speeds.tobytes())
        if self._untimed_paths is None or self._untimed_paths[0] != key:
            paths = _paths_at_speed(waypoints, self.speeds, 0.0)  # = _TimedPath.at_speed(w, s, 0.0) each
            self._untimed_paths = (key, paths)
        return self._untimed_paths[1]

    def _schedule_samples(self):
        """The schedule's sampling: the untimed paths, the sample time ``dt`` (s), the sampled
        paths without delay ``(T, n)`` each, the delays in samples ``(D,)`` and the sample
        indices of each delayed copy ``(D, T)``."""
        cfg = self.config
        untimed = self._untimed()
        dt = cfg.delay_step / 2
        max_delay = min(sum(p.arrival for p in untimed) + 2.0, cfg.max_delay)
        horizon = max(p.arrival for p in untimed) + max_delay + 1.0
        times = np.arange(0.0, horizon, dt)
        base = list(_sample_untimed(untimed, times))  # (T, n) each, no delay
        shifts = np.arange(0, int(max_delay / cfg.delay_step) + 1) * 2  # delay k*delay_step = 2k samples
        idx = np.clip(np.arange(len(times))[None, :] - shifts[:, None], 0, None)  # (D, T)
        return untimed, dt, base, shifts, idx

    def _n_groups(self) -> int:
        return self._components()[0]

    def _components(self) -> tuple[int, np.ndarray]:
        """The connected groups of the neighbour graph: their count and each agent's label (computed
        once per constraint set)."""
        cs = self.scenario.constraint_set()
        hit = self.__dict__.get("_components_of")
        if hit is None or hit[0] is not cs.neighbour_mask:
            n, label = connected_components(cs.neighbour_mask | cs.neighbour_mask.T, directed=False)
            hit = self._components_of = (cs.neighbour_mask, int(n), label)
        return hit[1], hit[2]

    # the formation-first shortcuts (:mod:`~dnmpc_gym.controllers.formation_first`)
    _unavoidable_shortfall = unavoidable_shortfall
    _formation_without_schedule = formation_without_schedule

    def _schedule(self, rng: np.random.Generator):
        sc = self.scenario
        cs = sc.constraint_set()
        N = sc.n_agents
        cfg = self.config
        untimed, dt, base, shifts, idx = self._schedule_samples()
        start_d = np.linalg.norm(sc.start_positions()[:, None] - sc.start_positions()[None], axis=-1)
        goal_d = np.linalg.norm(sc.goal_positions()[:, None] - sc.goal_positions()[None], axis=-1)
        need = cs.bounds(sc.margin + cfg.separation)[Spec.AGENTS]
        # The ends are given: never ask for more than they have (less a little, since paths
        # leaving side by side may close in briefly; the FHOCP holds the real limit).
        floor = cs.bounds(sc.margin + 0.05)[Spec.AGENTS]
        need = np.maximum(np.minimum(need, np.minimum(start_d, goal_d) - 0.1), floor)
        # agents whose paths come within need of each other for some delays (at most the
        # largest), and for delays that differ by at most _NEAR_LAG samples (the check without
        # a delay against agents that start within that lag)
        close = _close_pairs(base, float(need.max()), lag=int(shifts[-1]))
        close_now = [set(c) for c in _close_pairs(base, float(need.max()), lag=_NEAR_LAG)]
        ii, jj = np.nonzero(cs.neighbour_mask)
        # the neighbour pairs' distances without delays: the same in every order for the
        # pairs whose agents both start at once (recomputed below only for the others)
        stacked = np.stack(base, axis=1)  # (T, N, n)
        dist0 = _pair_norms(stacked, ii, jj)  # (T, E)
        del stacked
        if N <= 4:
            orders = list(itertools.permutations(range(N)))
        else:
            orders = [tuple(range(N))] + [tuple(rng.permutation(N)) for _ in range(cfg.max_orders - 1)]
            orders = list(dict.fromkeys(orders))  # a repeated order gives the same schedule (the first one wins ties)
        best = None
        chunks = [(0, 1)] + [(lo, hi) for lo, hi in ((1, 17), (17, len(shifts))) if lo < len(shifts)]
        for order in orders:
            delays = np.zeros(N)
            traj: dict[int, np.ndarray] = {}
            coarse_all = np.zeros((N, len(base[0][::_STRIDE]), base[0].shape[1]))  # rows of placed agents
            shift_of: dict[int, int] = {}
            stuck: set[int] = set()  # agents no delay keeps clear of the ones placed before
            for i in order:
                k = 0  # no delay if none is clear (the FHOCP's constraints still hold)
                placed = [j for j in close[i] if j in traj]
                # without a delay, i meets j's samples at most j's delay apart in time
                now = [j for j in placed if j in close_now[i] or shift_of[j] > _NEAR_LAG]
                # the shortest clear delay: no delay alone first (against ``now``: the others
                # stay farther than need), then the next 16, then all the rest at once (the
                # first clear one is the same whatever the chunks)
                for lo, hi in chunks:
                    js = now if lo == 0 else placed
                    if not js:
                        break  # nobody to meet: this chunk's first delay is clear
                    if lo > 0 and hi >= len(shifts):
                        stuck.add(i)  # the last chunk: if it is not clear either, i starts at once
                    if lo <= 1:  # the others of this chunk (the same for every chunk after the first)
                        others = [traj[j] for j in js]
                        coarse = coarse_all[js]  # (J, T / stride, n)
                        step = (self.speeds[i] + self.speeds[js]) * dt
                    if lo == 0:
                        ok = _clear(base[i][None], others, coarse, need[i, js], step)
                    else:  # only the coarse samples of the delayed copies, full rows when needed
                        ok = _clear(base[i][idx[lo:hi, ::_STRIDE]], others, coarse, need[i, js], step,
                                    rows_of=lambda d, i=i, lo=lo: base[i][idx[lo + d]])
                    if ok.any():
                        k = lo + int(np.argmax(ok))
                        stuck.discard(i)
                        break
                shift_of[i] = int(shifts[k])
                delays[i] = k * cfg.delay_step
                traj[i] = base[i][idx[k]]
                coarse_all[i] = traj[i][::_STRIDE]
            moved = (delays[ii] != 0) | (delays[jj] != 0)
            dist = dist0.copy()  # (T, E): the neighbour pairs only
            if moved.any():
                P = np.stack([traj[i] for i in range(N)], axis=1)  # (T, N, n)
                dist[:, moved] = _norm(P[:, ii[moved]] - P[:, jj[moved]])
            slack = clearance_from_distance(
                Spec.NEIGHBOURS, dist, cs.bounds(sc.margin + cfg.separation / 2)[Spec.NEIGHBOURS][ii]
            )
            broken = float(np.sum(np.maximum(-slack, 0.0)) * dt)
            makespan = max(delays[i] + untimed[i].arrival for i in range(N))
            key = (round(broken, 3), makespan)
            if best is None or key < best[0]:
                best = (key, order, delays.copy(), len(stuck))
        (broken, makespan), order, delays, n_stuck = best
        names = sc.agent_names  # a tuple made per call: once, not once per agent
        report = {"order": [names[i] for i in order], "delays_s": [float(d) for d in delays],
                  "makespan_s": float(makespan), "connectivity_shortfall_m_s": broken, "unresolved": n_stuck}
        return list(order), delays, report

    # the group schedule (:mod:`~dnmpc_gym.controllers.group_schedule`)
    _group_schedule = group_schedule
    _group_times = group_times
    _neighbour_shortfall = neighbour_shortfall

    def _need(self) -> np.ndarray:
        """The pair distances (m) the schedule keeps: ``r_i + r_j + eps + separation``, at most
        what the starts and goals have (less 0.1 m), at least ``r_i + r_j + eps + 0.05``."""
        sc = self.scenario
        cs = sc.constraint_set()
        S, G = sc.start_positions(), sc.goal_positions()
        start_d = _norm(S[:, None] - S[None])  # np.linalg.norm(., axis=-1): the same operations
        goal_d = _norm(G[:, None] - G[None])
        need = cs.bounds(sc.margin + self.config.separation)[Spec.AGENTS]
        floor = cs.bounds(sc.margin + 0.05)[Spec.AGENTS]
        return np.maximum(np.minimum(need, np.minimum(start_d, goal_d) - 0.1), floor)

    def _formation_paths(self, rng: np.random.Generator) -> list[_TimedPath] | None:
        """Move as one (morphing) formation: the centroid follows a path that clears the
        obstacles by the formation's radius; each agent keeps its offset, blended from
        the start formation to the goal formation. ``None`` if no such path exists or the
        blend brings two agents too close."""
        sc = self.scenario
        cs = sc.constraint_set()
        cfg = self.config
        S, G = sc.start_positions(), sc.goal_positions()
        c0, c1 = S.mean(axis=0), G.mean(axis=0)
        o0, o1 = S - c0, G - c1
        lam = np.linspace(0.0, 1.0, 41)
        need = cs.bounds(sc.margin + 0.05)[Spec.AGENTS]
        need_max = float(need.max())
        turn = 0.0  # the blend: offsets (1 - lam) o0 + lam o1, or turning with the formation
        offs = _blend(o0, o1, lam, turn)  # (41, N, n)
        trees = _row_trees(offs)  # (one k-d tree per row, for the pairs and the need ratio)
        # pairs closer than need (only pairs within need_max of each other can be: k-d trees)
        if _offset_pairs(offs, need, need_max, lambda dist, nd: bool(np.any(dist < nd)), trees):
            # The straight blend brings agents together (e.g. a formation that ends turned half
            # a turn): in the plane, turn the formation by the angle that best maps o0 onto o1
            # (least squares) and blend only what the turn leaves.
            if self.scenario.position_dim != 2:
                return None
            turn = float(np.arctan2(np.sum(o0[:, 0] * o1[:, 1] - o0[:, 1] * o1[:, 0]), np.sum(o0 * o1)))
            offs = _blend(o0, o1, lam, turn)
            trees = _row_trees(offs)
            if _offset_pairs(offs, need, need_max, lambda dist, nd: bool(np.any(dist < nd)), trees):
                return None
        # Travel compressed: scale the offsets by sigma (as tight as the agents' sizes allow,
        # plus 0.1 m) between the first and last 20 % of the way, so the formation fits
        # between obstacles instead of straddling them.
        sigma = min(1.0, _largest_need_ratio(offs, need + 0.1, trees))
        full = sigma * float(np.max(np.linalg.norm(offs, axis=-1))) + float(cs.radii.max()) + sc.margin
        # Clear the obstacles by the whole formation if possible, else by part of it (the
        # FHOCP's constraints then bend the formation round the obstacle, on one side).
        for factor in (1.0, 0.75, 0.5, 0.25):
            obstacle_b, boundary_b = cs.disc_bounds(factor * full)  # the formation's disc about its centroid
            path = shortest_path(c0, c1, cs.obstacle_centres, obstacle_b, cs.workspace_centre,
                                 float(boundary_b), cfg.clearance, cfg.samples_per_obstacle, rng)
            if _segment_clear(path[:-1], path[1:], cs.obstacle_centres, obstacle_b).all():
                break
        else:
            return None
        seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        length = float(cum[-1])
        s_k = np.linspace(0.0, length, max(2, int(length / 0.1) + 1))
        centre = np.stack([np.interp(s_k, cum, path[:, k]) for k in range(path.shape[1])], -1)
        lam_k = s_k / max(length, 1e-9)
        speed = 0.7 * float(self.speeds.min())
        times = s_k / speed
        scale = 1.0 - (1.0 - sigma) * np.minimum(1.0, np.minimum(lam_k, 1.0 - lam_k) / 0.2)
        if turn == 0.0 and formation_shift.COMPILED:  # (N, K, n), in one compiled pass: the same numbers
            pts_all = np.empty((sc.n_agents, len(s_k), sc.position_dim))
            blend_points(np.ascontiguousarray(centre, dtype=float), np.ascontiguousarray(scale, dtype=float),
                         1 - lam_k, lam_k, np.ascontiguousarray(o0, dtype=float), np.ascontiguousarray(o1, dtype=float),
                         pts_all)
        elif turn == 0.0:
            pts_all = centre[None] + scale[None, :, None] * (
                (1 - lam_k)[None, :, None] * o0[:, None] + lam_k[None, :, None] * o1[:, None])  # (N, K, n)
        else:
            self.turn = turn
            offs_k = _blend(o0, o1, lam_k, turn)  # (K, N, n)
            pts_all = centre[None] + scale[None, :, None] * offs_k.transpose(1, 0, 2)  # (N, K, n)
            # a turning formation's rim moves faster than its centre: no agent's reference
            # faster than the formation speed
            step = np.max(np.linalg.norm(np.diff(pts_all, axis=1), axis=2), axis=0)
            times = np.concatenate([[0.0], np.cumsum(np.maximum(step, np.diff(s_k)) / speed)])
        # reference points inside an obstacle (compiled below 8 dimensions, else a k-d tree of the N K
        # points: memory and time O(N K + pairs); inside_bands chooses)
        radii = self._bounds[Spec.OBSTACLES] + cfg.clearance / 2  # (N, L)
        inside = inside_bands(pts_all, cs.obstacle_centres.reshape(-1, sc.position_dim), radii)  # (N, K)
        if inside.any():
            # the whole formation moved sideways round the obstacle (every pair distance kept); each
            # agent round it on its own way only where no shift clears it
            shifted = shift_round_obstacles(times, pts_all, cs.obstacle_centres, radii, self._bounds[Spec.OBSTACLES],
                                            speed, inside=inside)
            if shifted is not None:
                self.shifted = True
                return [_TimedPath(shifted[0], shifted[1][i]) for i in range(sc.n_agents)]
        return [self._detour(i, times, pts_all[i], rng, inside[i]) for i in range(sc.n_agents)]

    def _detour(self, i: int, times: np.ndarray, pts: np.ndarray, rng: np.random.Generator,
                inside: np.ndarray | None = None) -> _TimedPath:
        """Replace every run of reference points inside an (inflated) obstacle by the shortest way
        round it between the points just before and after, in the same time. ``inside`` flags the
        points inside an obstacle when the caller has computed them (computed here otherwise)."""
        sc = self.scenario
        cs = sc.constraint_set()
        cfg = self.config
        b = self._bounds
        radii = b[Spec.OBSTACLES][i]
        if inside is None:
            if len(radii) == 0:
                return _TimedPath(times, pts)
            dist = np.linalg.norm(pts[:, None] - cs.obstacle_centres[None], axis=-1)
            inside = (dist < radii + cfg.clearance / 2).any(axis=1)
        if not inside.any():
            return _TimedPath(times, pts)
        out_t, out_p = [], []
        k, n = 0, len(pts)
        while k < n:
            if not inside[k]:
                out_t.append(times[k])
                out_p.append(pts[k])
                k += 1
                continue
            a = k
            while k < n and inside[k]:
                k += 1
            if a == 0 or k == n:  # starts or ends inside: keep as is (the FHOCP copes)
                out_t.extend(times[a:k])
                out_p.extend(pts[a:k])
                continue
            p0, p1, t0, t1 = pts[a - 1], pts[k], times[a - 1], times[k]
            way = shortest_path(p0, p1, cs.obstacle_centres, radii, cs.workspace_centre,
                                float(b[Spec.BOUNDARY][i]), cfg.clearance,
                                cfg.samples_per_obstacle, rng)
            seg = np.linalg.norm(np.diff(way, axis=0), axis=1)
            frac = np.cumsum(seg) / max(seg.sum(), 1e-12)
            for f, w in zip(frac[:-1], way[1:-1], strict=True):
                out_t.append(t0 + f * (t1 - t0))
                out_p.append(w)
        return _TimedPath(np.array(out_t), np.array(out_p))
