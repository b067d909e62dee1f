"""The DNMPC's settings (:class:`DNMPCConfig`), their checks and the slot classes, moved out of
:mod:`~dnmpc_gym.controllers.dnmpc` unchanged (which still exports every name).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from dnmpc_gym.controllers.guidance import GuidanceConfig
from dnmpc_gym.controllers.tightening import make_tightening
from dnmpc_gym.scenario import Scenario

__all__ = ["DNMPCConfig", "SCHEMES", "AUTO_OBSTACLE_ROWS", "OBSTACLE_ROWS", "AUTO_NEIGHBOUR_ROWS", "NEIGHBOUR_ROWS",
           "slot_classes", "config_dict"]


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
            4, 8, 12, 16, 24, 32, ... up to it (the smallest class holds every agent's start
            neighbourhood: one class at the start, e.g. 5, 8, 12, ... when some
            agent sees 5 others), shared by all agents of a structure, and each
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
        obstacle_rows: which obstacles each FHOCP holds rows for. ``"all"``: every obstacle of
            the scenario at every constraint point (the centres compiled in; the paper's problem).
            ``"reachable"``: obstacle slots filled every period with the obstacles that can bind
            over the horizon from the agent's position (the input bound, the horizon, the own tube
            and the inter-sample terms bound how far a row can reach:
            :func:`~dnmpc_gym.controllers.row_selection.obstacle_reach_margin`; every other obstacle's rows
            hold strictly for every plan in the input ball, so leaving them out changes no
            feasible set), as many slots as the most obstacles within reach of any one position
            (:meth:`~dnmpc_gym.controllers.neighbourhood.ReachableObstacles.bound`, from the
            obstacles' density). ``"auto"`` (default): ``"reachable"`` when the scenario has more than
            ``AUTO_OBSTACLE_ROWS`` (8) obstacles, the model a speed bound and the slot count is
            below the obstacle count; else ``"all"`` (so scenarios with few obstacles, the paper's
            and random teams, solve the same FHOCP as before). On
            ``swarms.obstacle_field(200)`` (50 obstacles) every obstacle's rows are 1,050 of the
            1,759 rows of a 16-slot FHOCP; 4 to 6 obstacles are ever within reach (BENCHMARKS.md).
        neighbour_rows: which slots of an FHOCP hold a keep-in (connectivity) row. ``"all"``:
            every slot (a slot without a neighbour has an inactive bound, ``10 FAR``). ``"neighbours"``:
            only the first ``max_i |N_i|`` slots (the slots are filled neighbours first, so every
            neighbour is in one of them; the rows left out are the inactive ones, the feasible set is
            the same). ``"auto"`` (default): ``"neighbours"`` when the scenario has more than
            ``AUTO_NEIGHBOUR_ROWS`` (8) agents, else ``"all"`` (the FHOCP of before for the paper's
            and the random teams). On the swarm generators most slots hold agents in range that are
            not neighbours (``obstacle_field``: one or two neighbours per agent, 8 to 16 slots).
        repass_on_stop: when an agent falls back to a backup or recovery plan
            (level 2 or 3) after agents earlier in the round planned against
            its previous plan, solve the round again with that plan published
            (see ``RoundSchedule._round`` in :mod:`~dnmpc_gym.controllers.schedule`). Default on: without it, under the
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
    obstacle_rows: str = "auto"
    neighbour_rows: str = "auto"
    repass_on_stop: bool = True

    def to_dict(self) -> dict[str, Any]:
        return config_dict(self)


#: the coordinator's schemes (see :class:`DNMPCConfig`).
SCHEMES = ("round_robin", "colouring", "concurrent")

#: ``obstacle_rows="auto"`` uses obstacle slots above this many obstacles (the paper scenario has 2,
#: the random teams of the safety benchmarks at most 4: they keep every obstacle's rows).
AUTO_OBSTACLE_ROWS = 8

#: the values of ``obstacle_rows`` (see :class:`DNMPCConfig`).
OBSTACLE_ROWS = ("auto", "all", "reachable")

#: ``neighbour_rows="auto"`` keeps keep-in rows for neighbour slots only above this many agents.
AUTO_NEIGHBOUR_ROWS = 8

#: the values of ``neighbour_rows`` (see :class:`DNMPCConfig`).
NEIGHBOUR_ROWS = ("auto", "all", "neighbours")


def slot_classes(slots: int, smallest: int = 4) -> list[int]:
    """The slot counts FHOCPs are built for: 4, 8, then 12, 16, 24, 32, 48, ... (powers of two
    and the midway 1.5 times) below ``slots``, then ``slots``.

    ``smallest`` (at least 4): the smallest class; the coordinator passes the most agents any
    agent sees at the start, so that every agent starts in one class (one compiled structure
    at construction, not one per class of the start neighbourhoods): classes below it are dropped
    (``slot_classes(51, 5)`` is ``[5, 8, 12, 16, 24, 32, 48, 51]``). The steps above 8 are half
    as wide as below it: in a swarm most agents see 8 to 24 others, and an FHOCP's solve
    time grows with its rows (about 21 per slot), so an agent seeing 10 solves 12 slots, not
    16 (``swarms.formation_swap(50)``: agents spend most periods seeing 9 to 16 others). Classes
    up to 8 are those of before (teams of up to 9 agents solve the same FHOCPs)."""
    slots = int(slots)
    first = min(max(int(smallest), 4), slots)
    out = [first]
    c = 4
    while c < slots:
        for k in ((c,) if c < 8 else (c, c + c // 2)):
            if first < k < slots:
                out.append(k)
        c *= 2
    return out if out[-1] == slots else [*out, slots]


def _check_config(cfg: Any, scenario: Scenario) -> None:
    """Refuse settings that cannot make an FHOCP (the message names the field and the value)."""
    for name in ("points_first", "points_later", "max_iter"):
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    rows = getattr(cfg, "obstacle_rows", "all")
    if rows not in OBSTACLE_ROWS:
        raise ValueError(f"obstacle_rows must be one of {OBSTACLE_ROWS}, got {rows!r}")
    rows = getattr(cfg, "neighbour_rows", "all")
    if rows not in NEIGHBOUR_ROWS:
        raise ValueError(f"neighbour_rows must be one of {NEIGHBOUR_ROWS}, got {rows!r}")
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
