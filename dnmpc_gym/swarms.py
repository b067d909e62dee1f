"""Swarm scenarios (N = 50 to 500 and beyond): seeded, fast, feasible by construction.

Three generators, all built on a hexagonal lattice block of ``spacing`` metres
(default 1.5 m for radius 0.4 m and sensing range 2.5 m), each agent jittered
by at most ``jitter`` metres per coordinate:

* :func:`formation_swap` - one block crosses the workspace and turns half a
  turn on the way: every agent ends on the other side of the formation. The
  motion is rigid, so every neighbour pair (lattice-adjacent agents) is as far
  apart at the goals as at the starts.
* :func:`crossing_flows` - ``n_flows`` blocks cross the workspace centre on
  lines ``180 / n_flows`` degrees apart (two flows: at right angles), starting
  (and ending) out of each other's way: a block at its start or goal keeps 2 r +
  0.3 m from every other flow's corridor, so flows can take turns.
* :func:`obstacle_field` - a block crosses a crowded field of ball obstacles;
  neighbours are pairs of adjacent agents (a matching of the lattice), so the
  block may split round the obstacles, each pair keeping together.

Construction rules (so that :class:`~dnmpc_gym.scenario.Scenario` validation
passes and every task starts with room):

* neighbours are lattice-adjacent agents, at most ``spacing + 2 sqrt(2)
  jitter`` apart, which must be at most ``0.75 d`` (a quarter of the sensing
  range is connectivity slack); every other pair is at least ``spacing - 2
  sqrt(2) jitter`` apart, which must exceed ``2 r + 0.3`` (0.3 m between any
  two agents); goals are the starts moved rigidly, so the same holds there;
* blocks of different flows are at least ``d + 0.3`` apart at the starts and
  at the goals (no agent sees another flow's agents at t = 0);
* obstacles do not overlap, leave gaps of at least ``2 r + spacing + 0.3`` (a
  neighbour pair passes side by side), and are ``r + 0.6`` m clear of every
  start and goal and ``2 r + 0.6`` m inside the workspace.

A rule that the arguments cannot meet raises :class:`ScenarioError` naming it.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from dnmpc_gym.scenario import AgentSpec, Obstacle, Scenario, ScenarioError, Workspace

__all__ = ["formation_swap", "crossing_flows", "obstacle_field", "hex_block", "SWARMS"]


def hex_block(n: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """The ``n`` points of a hexagonal lattice of ``spacing`` metres nearest its centre,
    centred on their mean, and the ``(E, 2)`` lattice-adjacent pairs ``i < j``."""
    if n < 2:
        raise ScenarioError(f"a swarm block needs n >= 2 agents, got {n}")
    m = int(np.ceil(np.sqrt(n))) + 2
    a, b = np.meshgrid(np.arange(-m, m + 1), np.arange(-m, m + 1), indexing="ij")
    a, b = a.ravel(), b.ravel()
    pts = spacing * np.column_stack([a + 0.5 * b, (np.sqrt(3) / 2) * b])
    r = np.linalg.norm(pts, axis=1)
    order = np.lexsort((a, b, np.round(r / spacing, 9)))  # nearest first, ties in lattice order
    pts = pts[order[:n]]
    pts = pts - pts.mean(axis=0)
    pairs = cKDTree(pts).query_pairs(1.01 * spacing, output_type="ndarray")
    return pts, np.sort(pairs, axis=1) if len(pairs) else np.zeros((0, 2), dtype=np.intp)


def _check_spacing(spacing: float, jitter: float, radius: float, sensing_range: float) -> None:
    far = spacing + 2 * np.sqrt(2) * jitter
    near = spacing - 2 * np.sqrt(2) * jitter
    if far > 0.75 * sensing_range:
        raise ScenarioError(
            f"lattice neighbours may be {far:.2f} m apart (spacing {spacing} m + jitter), more than "
            f"0.75 d = {0.75 * sensing_range:.2f} m: no connectivity slack"
        )
    if near <= 2 * radius + 0.3:
        raise ScenarioError(
            f"agents may be {near:.2f} m apart (spacing {spacing} m - jitter), not more than "
            f"2 r + 0.3 = {2 * radius + 0.3:.2f} m"
        )


def _rot(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s], [s, c]])


def _agents(starts, goals, headings, goal_headings, radius, sensing_range, input_bound, disturbance_bound):
    Q, R, P = np.diag([1.0, 1.0, 0.1]), 0.05, np.diag([2.0, 2.0, 0.2])
    return [
        AgentSpec(name=f"agent_{i}", start=[*starts[i], headings[i]], goal=[*goals[i], goal_headings[i]],
                  radius=radius, sensing_range=sensing_range, input_bound=input_bound,
                  disturbance_bound=disturbance_bound, dynamics="unicycle", Q=Q, R=R, P=P)
        for i in range(len(starts))
    ]


def _neighbours(pairs: np.ndarray, n: int) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {f"agent_{i}": [] for i in range(n)}
    for i, j in pairs.tolist():
        out[f"agent_{i}"].append(f"agent_{j}")
        out[f"agent_{j}"].append(f"agent_{i}")
    return out


def _scenario(name, agents, obstacles, neighbours, duration, disturbance, seed, extra=None) -> Scenario:
    pts = np.array([a.position for a in agents] + [a.goal_position for a in agents])
    r_ws = float(np.max(np.linalg.norm(pts, axis=1))) + 2 * agents[0].radius + 3.0
    return Scenario(
        agents=agents, obstacles=obstacles, workspace=Workspace([0.0, 0.0], r_ws), margin=0.01,
        neighbours=neighbours, sampling_time=0.1, duration=duration, goal_tolerance=0.1,
        disturbance=disturbance, name=name,
        metadata={"generator": f"dnmpc_gym.swarms.{name.split('-')[0]}", "seed": seed, **(extra or {})},
    )


def _duration(distance: float, input_bound: float) -> float:
    # the guidance's formation speed is 0.7 * 0.25 u~; twice that time, plus 20 s
    return float(np.ceil(20.0 + 2.0 * distance / (0.175 * input_bound)))


def formation_swap(
    n_agents: int = 100,
    seed: int | None = None,
    *,
    spacing: float = 1.5,
    jitter: float = 0.1,
    radius: float = 0.4,
    sensing_range: float = 2.5,
    input_bound: float = 5.0,
    disturbance_bound: float = 0.05,
    disturbance: str = "ball",
    travel: float | None = None,
    duration: float | None = None,
) -> Scenario:
    """A hexagonal block crosses ``travel`` metres (default: its diameter + 4 m) along a seeded
    direction and turns half a turn: each agent's goal is the start of its mirror image."""
    _check_spacing(spacing, jitter, radius, sensing_range)
    rng = np.random.default_rng(seed)
    block, pairs = hex_block(n_agents, spacing)
    block = block + rng.uniform(-jitter, jitter, size=block.shape)
    extent = float(np.max(np.linalg.norm(block, axis=1)))
    travel = 2 * extent + 4.0 if travel is None else float(travel)
    direction = rng.uniform(-np.pi, np.pi)
    u = np.array([np.cos(direction), np.sin(direction)])
    starts = block - 0.5 * travel * u
    goals = block @ _rot(np.pi).T + 0.5 * travel * u
    heading = np.full(n_agents, direction)
    agents = _agents(starts, goals, heading + rng.uniform(-0.5, 0.5, n_agents), heading, radius, sensing_range,
                     input_bound, disturbance_bound)
    return _scenario(f"formation_swap-n{n_agents}-s{seed}", agents, [], _neighbours(pairs, n_agents),
                     duration or _duration(travel + np.pi * extent, input_bound), disturbance, seed)


def crossing_flows(
    n_agents: int = 100,
    seed: int | None = None,
    *,
    n_flows: int = 2,
    spacing: float = 1.5,
    jitter: float = 0.1,
    radius: float = 0.4,
    sensing_range: float = 2.5,
    input_bound: float = 5.0,
    disturbance_bound: float = 0.05,
    disturbance: str = "ball",
    duration: float | None = None,
) -> Scenario:
    """``n_flows`` blocks (agents split as evenly as possible) cross the centre on lines
    ``180 / n_flows`` degrees apart, each to the mirror of its start."""
    _check_spacing(spacing, jitter, radius, sensing_range)
    if n_flows < 1 or n_agents < 2 * n_flows:
        raise ScenarioError(f"crossing_flows needs n_flows >= 1 and n_agents >= 2 n_flows, got {n_flows}, {n_agents}")
    rng = np.random.default_rng(seed)
    sizes = [n_agents // n_flows + (k < n_agents % n_flows) for k in range(n_flows)]
    blocks = [hex_block(s, spacing) for s in sizes]
    extent = max(float(np.max(np.linalg.norm(b, axis=1))) for b, _ in blocks) + 2 * jitter
    gap = 2 * extent + sensing_range + 0.3  # block centres this far apart: no flow sees another at t = 0
    theta0 = rng.uniform(0.0, np.pi)
    angles = theta0 + np.pi * np.arange(n_flows) / n_flows
    # start centres at distance D on directions pi / n_flows apart, and their mirrors (the goals)
    # are at least 2 D sin(pi / (2 n_flows)) apart from each other; a block waiting at its start
    # (or standing at its goal) is D sin(pi / n_flows) from another flow's line, which must clear
    # both half-widths and 2 r + 0.3: one flow can pass while another waits
    D = gap / (2 * np.sin(np.pi / (2 * n_flows))) if n_flows > 1 else extent + 2.0
    if n_flows > 1:
        D = max(D, (2 * extent + 2 * radius + 0.3) / np.sin(np.pi / n_flows))
    D = max(D, extent + 2.0)
    starts, goals, head, pairs, offset = [], [], [], [], 0
    for (block, bp), ang in zip(blocks, angles, strict=True):
        u = np.array([np.cos(ang), np.sin(ang)])
        b = block + rng.uniform(-jitter, jitter, size=block.shape)
        starts.append(b - D * u)
        goals.append(b + D * u)
        head.append(np.full(len(b), ang))
        pairs.append(bp + offset)
        offset += len(b)
    starts, goals, head = np.vstack(starts), np.vstack(goals), np.concatenate(head)
    agents = _agents(starts, goals, head + rng.uniform(-0.5, 0.5, n_agents), head, radius, sensing_range,
                     input_bound, disturbance_bound)
    return _scenario(f"crossing_flows-n{n_agents}-f{n_flows}-s{seed}", agents, [],
                     _neighbours(np.vstack(pairs), n_agents), duration or _duration(2 * D, input_bound),
                     disturbance, seed, {"n_flows": n_flows})


def _pairs_matching(pairs: np.ndarray, n: int) -> np.ndarray:
    """A greedy matching of the lattice (each agent with one adjacent agent); agents left over
    join an adjacent matched agent, so every agent has a neighbour."""
    mate = np.full(n, -1)
    adj: list[list[int]] = [[] for _ in range(n)]
    for i, j in pairs.tolist():
        adj[i].append(j)
        adj[j].append(i)
    out = []
    for i in range(n):
        if mate[i] >= 0:
            continue
        free = [j for j in adj[i] if mate[j] < 0 and j != i]
        if free:
            j = min(free)
            mate[i], mate[j] = j, i
            out.append((i, j))
    for i in range(n):
        if mate[i] < 0:
            j = min(adj[i])  # the lattice block is connected: someone is adjacent
            out.append((min(i, j), max(i, j)))
            mate[i] = j
    return np.array(out, dtype=np.intp)


def obstacle_field(
    n_agents: int = 100,
    n_obstacles: int | None = None,
    seed: int | None = None,
    *,
    obstacle_radius: tuple[float, float] = (0.3, 0.6),
    spacing: float = 1.5,
    jitter: float = 0.1,
    radius: float = 0.4,
    sensing_range: float = 2.5,
    input_bound: float = 5.0,
    disturbance_bound: float = 0.05,
    disturbance: str = "ball",
    max_tries: int = 200,
    duration: float | None = None,
) -> Scenario:
    """A block of neighbour pairs crosses a field of ``n_obstacles`` ball obstacles (default
    ``n_agents // 4``) placed between its start and its goal."""
    _check_spacing(spacing, jitter, radius, sensing_range)
    rng = np.random.default_rng(seed)
    block, lattice_pairs = hex_block(n_agents, spacing)
    block = block + rng.uniform(-jitter, jitter, size=block.shape)
    extent = float(np.max(np.linalg.norm(block, axis=1)))
    n_obstacles = n_agents // 4 if n_obstacles is None else int(n_obstacles)
    r_lo, r_hi = obstacle_radius
    gap = 2 * radius + spacing + 0.3  # obstacle-to-obstacle surface gap: a pair passes side by side
    # the field: a square of side 2 * extent + 4 between the blocks, sized so the obstacles fit
    cell = 2 * r_hi + gap
    width = max(2 * extent + 4.0, cell * np.sqrt(2.5 * n_obstacles))
    travel = width + 2 * extent + 2 * (r_hi + radius + 0.6) + 1.0
    direction = rng.uniform(-np.pi, np.pi)
    u = np.array([np.cos(direction), np.sin(direction)])
    R = _rot(direction)
    starts = block - 0.5 * travel * u
    goals = block + 0.5 * travel * u
    ends = np.vstack([starts, goals])
    ends_tree = cKDTree(ends)
    centres: list[np.ndarray] = []
    radii: list[float] = []
    tree_pts = np.zeros((0, 2))
    for k in range(n_obstacles):
        for _ in range(max_tries):
            c = R @ rng.uniform(-0.5 * width, 0.5 * width, size=2)
            r = rng.uniform(r_lo, r_hi)
            if ends_tree.query(c)[0] < r + radius + 0.6:
                continue
            if len(tree_pts) and np.min(np.linalg.norm(tree_pts - c, axis=1) - np.array(radii)) < r + gap:
                continue
            centres.append(c)
            radii.append(r)
            tree_pts = np.array(centres)
            break
        else:
            raise ScenarioError(
                f"obstacle_field: could not place obstacle_{k} of {n_obstacles} in {max_tries} tries "
                f"(field {width:.1f} m wide, gaps {gap:.1f} m); use fewer obstacles"
            )
    heading = np.full(n_agents, direction)
    agents = _agents(starts, goals, heading + rng.uniform(-0.5, 0.5, n_agents), heading, radius, sensing_range,
                     input_bound, disturbance_bound)
    obstacles = [Obstacle(c, r) for c, r in zip(centres, radii, strict=True)]
    return _scenario(f"obstacle_field-n{n_agents}-l{n_obstacles}-s{seed}", agents, obstacles,
                     _neighbours(_pairs_matching(lattice_pairs, n_agents), n_agents),
                     duration or _duration(travel + width, input_bound), disturbance, seed)


#: the generators by name (for benchmarks and the CLI).
SWARMS = {"formation_swap": formation_swap, "crossing_flows": crossing_flows, "obstacle_field": obstacle_field}
