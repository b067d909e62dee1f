"""Deadlocks as a handled case: detection and the ways out (a part of :class:`~dnmpc_gym.controllers.DNMPC`).

An agent that is not at its goal and makes no progress for ``deadlock_window`` seconds is
stalled. The ways out change the *reference* only (the guidance never enters the
constraints, so safety is the FHOCP's as ever):

* a stalled unicycle near its goal is parked (its reference heading along the line to the goal);
* otherwise the guidance is planned again from the measured states; agents at their goals keep
  them; a stalled agent's path goes round the agents standing in its way
  (:meth:`DeadlockHandling._detour_standing`); in a stalled connected group the followers
  meet their leader first, the leader waiting (:meth:`DeadlockHandling._follow_leaders`).
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import replace as dc_replace

import numpy as np

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.guidance import Guidance, _TimedPath, shortest_path
from dnmpc_gym.scenario import ScenarioError

__all__ = ["DeadlockHandling", "TIGHT_LINK"]

_log = logging.getLogger("dnmpc_gym.controllers.dnmpc")

#: a neighbour link stretched to this fraction of its bound d holds an agent back (see ``DeadlockHandling._leaders``)
TIGHT_LINK = 0.85



class DeadlockHandling:
    """Stall detection and the ways out (a part of :class:`~dnmpc_gym.controllers.DNMPC`: it uses
    its ``scenario``, ``config``, ``cs``, ``guidance``, ``b_agents`` and the progress state of
    ``DNMPC._reset_progress``)."""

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
            # keeping up with a moving reference is progress, also where the reference first leads
            # away from the goal (a turning formation's rim, a detour, a follower drawn to its leader)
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
                    # from the measured states the schedules first, as before (formation first is
                    # the initial guidance's build-time shortcut: ``GuidanceConfig.formation_first_above``)
                    gcfg = dc_replace(cfg.guidance_config, seed=cfg.guidance_config.seed + len(self.replans) + 1,
                                      formation_first_above=None)
                    self.guidance = Guidance(now, gcfg)
                    # agents at (or parked near) their goals keep them: a replanned formation would
                    # draw them in toward its centroid (measured: arrived agents pulled 0.15 m off)
                    settled = ~blocked & (dist <= max(cfg.parking_radius, sc.goal_tolerance))
                    leaders = self._leaders(blocked, dist, self._tight_links(states) & ~settled[None, :])
                    followers = {sc.agent_names[k]: sc.agent_names[lead] for k, lead in leaders.items()}
                    for k in np.flatnonzero(settled):
                        self.guidance.paths[k] = _TimedPath(np.zeros(1), sc.agents[k].goal_position[None])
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

    def _tight_links(self, states: list[np.ndarray]) -> np.ndarray:
        """``(N, N)`` bool: neighbour links (either way) stretched to ``TIGHT_LINK`` of their
        bound ``d``, the ones that hold an agent back."""
        cs = self.cs
        pos = np.array([x[: self.n] for x in states])
        gap = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
        d = np.minimum(cs.sensing_ranges[:, None], cs.sensing_ranges[None, :])
        return (cs.neighbour_mask | cs.neighbour_mask.T) & (gap >= TIGHT_LINK * d)

    def _leaders(self, stalled: np.ndarray, dist: np.ndarray, tight: np.ndarray | None = None) -> dict[int, int]:
        """Stalled neighbours hold each other (on two sides of an obstacle, too far apart to pass it
        on both sides and stay connected; or one ahead, held back by the link to one that is
        blocked): in each connected group of stalled agents (neighbour links), with the agents
        whose link to one of them is stretched (``tight[k, j]``: j holds k back though j itself
        still moves; measured on random seed 20050: two neighbours on two sides of an obstacle,
        stalled in turn, never together), one leads, in turn over the replans, farthest from
        its goal first (the one held back by the others' world, not by a link). Returns
        ``{follower: leader}``."""
        mask = self.cs.neighbour_mask | self.cs.neighbour_mask.T
        tight = np.zeros_like(mask) if tight is None else tight
        todo = set(np.flatnonzero(stalled).tolist())
        joined = set(todo)
        out: dict[int, int] = {}
        while todo:
            group, stack = [], [todo.pop()]
            while stack:
                k = stack.pop()
                group.append(k)
                for j in np.flatnonzero(mask[k]).tolist():
                    if j in todo:
                        todo.discard(j)
                        stack.append(j)
                    elif j not in joined and stalled[k] and tight[k, j]:
                        joined.add(j)
                        stack.append(j)
            if len(group) < 2:
                continue
            group.sort(key=lambda k: (-dist[k], k))
            leader = group[len(self.replans) % len(group)]
            out.update({k: leader for k in group if k != leader})
        return out

    def _follow_leaders(self, leaders: dict[int, int], states: list[np.ndarray]) -> dict[str, str]:
        """Meet first, then go: each follower's path goes to its leader's position first (the
        shortest way round the obstacles), then on to its own goal; the leader waits where it
        is until its last follower can have arrived (path length over the guidance speed), then
        follows its own path (after :meth:`_detour_standing`). A leader that went on at once
        dragged the link along and the follower never caught up (measured on random seed 20050:
        two neighbours on two sides of an obstacle, 2.45 m apart for 30 s). Returns
        ``{follower: leader}``."""
        sc = self.scenario
        cs = self.cs
        g = self.guidance
        gc = self.config.guidance_config
        rng = np.random.default_rng(gc.seed + len(self.replans))
        b = cs.bounds(sc.margin)
        out: dict[str, str] = {}
        wait: dict[int, float] = {}
        for k, leader in leaders.items():
            a = sc.agents[k]
            p_lead = states[leader][: self.n]
            radii, ws_r = b[Spec.OBSTACLES][k], float(b[Spec.BOUNDARY][k])
            to_leader = shortest_path(states[k][: self.n], p_lead, cs.obstacle_centres, radii,
                                      cs.workspace_centre, ws_r, gc.clearance, gc.samples_per_obstacle, rng)
            to_goal = shortest_path(p_lead, a.goal_position, cs.obstacle_centres, radii,
                                    cs.workspace_centre, ws_r, gc.clearance, gc.samples_per_obstacle, rng)
            g.paths[k] = _TimedPath.at_speed(np.vstack([to_leader, to_goal[1:]]), float(g.speeds[k]), 0.0)
            length = float(np.sum(np.linalg.norm(np.diff(to_leader, axis=0), axis=1)))
            wait[leader] = max(wait.get(leader, 0.0), length / float(g.speeds[k]))
            out[a.name] = sc.agent_names[leader]
        for leader, w in wait.items():
            lead = g.paths[leader]
            g.paths[leader] = _TimedPath(lead.times + w, lead.points)  # a start delay: waiting is no stall
        return out

    def _standing_discs(self, k: int, goal_k: np.ndarray, standing: np.ndarray,
                        states: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """The discs (centres ``(J, n)``, radii ``(J,)``, already inflated by agent k's radius and
        eps: ``r_k + r_j + eps``) of the standing agents that k's replanned path goes round.
        Left out: k itself and a disc that holds k's goal with the roadmap's clearance (that
        agent must make way: the schedule, not the path, decides)."""
        gc = self.config.guidance_config
        b = self.b_agents[k]  # r_k + r_j + eps
        keep = [j for j in np.flatnonzero(standing) if j != k
                and float(np.linalg.norm(goal_k - states[j][: self.n])) > float(b[j]) + gc.clearance]
        centres = np.array([states[j][: self.n] for j in keep], float).reshape(-1, self.n)
        return centres, np.array([float(b[j]) for j in keep], float)

    def _way_out(self, x: np.ndarray, goal: np.ndarray, centres: np.ndarray, radii: np.ndarray,
                 ws_radius: float) -> np.ndarray | None:
        """A point near ``x`` outside every disc's band ``radius + clearance`` (an agent held
        against an obstacle or another agent starts inside the roadmap's band, where every
        segment from the start is blocked and the search gives the straight line): ``x`` itself
        if it is outside, else the first point along the sum of the outward normals of the discs
        it is in (or, squeezed between two, along the perpendicular toward the goal), within 2 m
        and inside the workspace; ``None`` if there is none."""
        cs = self.cs
        gc = self.config.guidance_config
        band = radii + gc.clearance
        rel = x - centres
        dist = np.linalg.norm(rel, axis=1)
        inside = dist < band
        if not inside.any():
            return x
        normals = rel[inside] / np.maximum(dist[inside], 1e-9)[:, None]
        d = normals.sum(axis=0)
        if np.linalg.norm(d) < 0.2 and self.n == 2:  # held on opposite sides: go round them
            d = np.array([-normals[0, 1], normals[0, 0]])
            if d @ (goal - x) < 0:
                d = -d
        if np.linalg.norm(d) < 1e-9:
            return None
        d = d / np.linalg.norm(d)
        for step in np.linspace(0.05, 2.0, 40):
            p = x + step * d
            if (np.all(np.linalg.norm(p - centres, axis=1) >= band)
                    and np.linalg.norm(p - cs.workspace_centre) <= ws_radius - gc.clearance):
                return p
        return None

    def _detour_standing(self, stalled: np.ndarray, standing: np.ndarray, states: list[np.ndarray],
                         followers: dict[str, str]) -> list[str]:
        """Stalled agents whose way to the goal is barred by agents that stand (arrived, or stalled
        too): the replanned guidance avoids obstacles only, so its path (and the myopic FHOCP)
        pushes straight into an agent parked at its own goal (measured: random seeds 20050 and
        20078, an agent held 2.4-2.5 m short for 30 s). Each stalled agent's path is planned
        again round the standing agents' discs (:meth:`_standing_discs`) as well as the
        obstacles, from a way out of the discs' clearance band (:meth:`_way_out`), and starts
        now; kept where it is not the straight line. Returns the agents whose path changed.
        Safety is untouched: the guidance is a reference only."""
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
            centres, radii = self._standing_discs(k, a.goal_position, standing, states)
            obst_c = np.vstack([cs.obstacle_centres.reshape(-1, self.n), centres])
            obst_r = np.concatenate([b[Spec.OBSTACLES][k], radii])
            ws_r = float(b[Spec.BOUNDARY][k])
            start = self._way_out(x_k, a.goal_position, obst_c, obst_r, ws_r)
            if start is None:
                continue
            path = shortest_path(start, a.goal_position, obst_c, obst_r, cs.workspace_centre, ws_r,
                                 gc.clearance, gc.samples_per_obstacle, rng)
            if start is not x_k:
                path = np.vstack([x_k, path])
            if len(path) <= 2:  # the straight way is clear (or no way round exists): keep the guidance's
                continue
            g.paths[k] = _TimedPath.at_speed(path, float(g.speeds[k]), 0.0)
            out.append(a.name)
        return out
