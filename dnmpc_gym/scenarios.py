"""Scenario presets: the paper's simulation (Sec. V) and a seeded random generator.

``paper()`` is SPEC section 3 exactly, plus the one thing the paper never
gives: the workspace.  We take the ball centred at (0, 3.5) with radius 10 m:
it contains every start and goal with 3.4 m to spare and never comes near the
action, so the boundary spec is active in the model but not in the run.

The paper's ``Q = 0.7 (I + 0.5 D)``, ``P = 0.5 (I + 0.5 D)`` use a uniformly
random matrix D in [0, 1]; we draw its upper triangle from
``numpy.random.default_rng(seed)`` (seed 0 by default) and mirror it, so the
matrices are symmetric, positive definite (eigenvalues of I + 0.5 D are at
least 0.5 for 3x3 D with entries in [0, 1]... checked anyway) and reproducible.
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym.scenario import AgentSpec, Obstacle, Scenario, ScenarioError, Workspace

__all__ = ["paper", "random", "PAPER_CONSTANTS", "make_scenario", "workspace_radius"]

#: The paper's constants (Sec. V) that are not part of the scenario itself.
PAPER_CONSTANTS = {
    "L_f": 10.7354,
    "L_V": 0.0471,
    "eps_Psi": 0.0654,
    "eps_Omega": 0.0035,
    "horizon": 0.6,
    "wall_time_s": 1340.0,
}


def _paper_weights(seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    upper = np.triu(rng.uniform(0.0, 1.0, size=(3, 3)))
    dagger = upper + np.triu(upper, 1).T
    base = np.eye(3) + 0.5 * dagger
    return 0.7 * base, 0.5 * base


def paper(seed: int = 0, disturbance: str = "paper") -> Scenario:
    """The paper's three-unicycle scenario (Sec. V), workspace B((0, 3.5), 10 m)."""
    Q, P = _paper_weights(seed)
    R = 0.005 * np.eye(2)
    starts = ([-6.0, 3.5, 0.0], [-6.0, 2.3, 0.0], [-6.0, 4.7, 0.0])
    goals = ([6.0, 3.5, 0.0], [6.0, 2.3, 0.0], [6.0, 4.7, 0.0])
    agents = [
        AgentSpec(
            name=f"agent_{i}",
            start=s,
            goal=g,
            radius=0.5,
            sensing_range=2.0,
            input_bound=15.0,
            disturbance_bound=0.1,
            dynamics="unicycle",
            Q=Q,
            R=R,
            P=P,
        )
        for i, (s, g) in enumerate(zip(starts, goals, strict=True))
    ]
    return Scenario(
        agents=agents,
        obstacles=[Obstacle([0.0, 2.0], 1.0), Obstacle([0.0, 5.5], 1.0)],
        workspace=Workspace([0.0, 3.5], 10.0),
        margin=0.01,
        # Paper: N_1 = {2, 3}, N_2 = N_3 = {1}; our agent_0 is the paper's agent 1.
        neighbours={"agent_0": ["agent_1", "agent_2"], "agent_1": ["agent_0"], "agent_2": ["agent_0"]},
        sampling_time=0.1,
        duration=10.0,
        goal_tolerance=0.1,
        disturbance=disturbance,
        name="paper",
        metadata={"source": "Filotheou, Nikou, Dimarogonas, Sec. V", "weights_seed": seed,
                  "agent_numbering": "agent_k is the paper's agent k+1"},
    )


def random(
    n_agents: int = 3,
    n_obstacles: int = 2,
    seed: int | None = None,
    *,
    dim: int = 2,
    dynamics: str | None = None,
    radius: float = 0.4,
    sensing_range: float = 2.5,
    input_bound: float = 5.0,
    disturbance_bound: float = 0.05,
    disturbance: str = "ball",
    obstacle_radius: tuple[float, float] = (0.5, 1.2),
    sampling_time: float = 0.1,
    duration: float | None = None,
    max_tries: int = 1000,
) -> Scenario:
    """A seeded random scenario that is feasible by construction and validated.

    The agents start in a connected cluster on one side of the workspace and
    must reach the same formation, rotated by up to 45 degrees, on the other
    side; obstacles stand in between.  Generation rules (so that every task is
    navigable with room, not just feasible at its two ends):

    * consecutive agents are placed ``[r_i + r_j + 0.3, 0.75 d]`` apart from an
      already placed agent, and at least ``r_i + r_j + 0.3`` from all others, so
      every agent has a neighbour and the neighbour graph is connected; no pair
      is between ``0.75 d`` and ``d + 0.3`` apart, so every neighbour starts
      with at least ``0.25 d`` of connectivity slack;
    * obstacles do not overlap each other, and any two obstacles leave a gap of
      at least ``2 (2 r + 0.3)`` metres (two agents side by side can pass);
    * every obstacle is at least ``r + 0.6`` m clear of every start and goal,
      and ``2 r + 0.6`` m inside the workspace.

    Args:
        n_agents, n_obstacles: N >= 2 and L >= 0.
        seed: seeds ``numpy.random.default_rng``; equal seeds give equal scenarios.
        dim: position dimension (2 or 3). ``dynamics`` defaults to the
            unicycle in 2-D and the single integrator in 3-D.
        duration: episode length (s); default one that fits the task:
            ``1.5 D / v + 2 N + 10`` with ``D`` the distance between the start and
            goal formations' centres and ``v = 0.175 u~`` the guidance's slowest
            (formation) speed, so a detour round the obstacles and waiting for
            the others still fit.
    """
    if n_agents < 2:
        raise ScenarioError(f"random scenarios need n_agents >= 2, got {n_agents}")
    if n_obstacles < 0:
        raise ScenarioError(f"n_obstacles must be >= 0, got {n_obstacles}")
    if dynamics is None:
        dynamics = "unicycle" if dim == 2 else "single_integrator"
    if dynamics == "unicycle" and dim != 2:
        raise ScenarioError(f"the unicycle moves in 2-D, got dim={dim}")
    dyn_spec: str | dict = dynamics if dynamics == "unicycle" else {"name": dynamics, "dim": dim}
    rng = np.random.default_rng(seed)
    r_ws = workspace_radius(n_agents, n_obstacles)
    centre = np.zeros(dim)
    min_gap = radius * 2 + 0.3
    for _ in range(max_tries):
        direction = rng.standard_normal(dim)
        direction /= np.linalg.norm(direction)
        formation = _formation(rng, n_agents, dim, radius, sensing_range, min_gap)
        if formation is None:
            continue
        rot = _rotation(rng, dim, max_angle=np.pi / 4)
        start_c = centre - 0.55 * r_ws * direction
        goal_c = centre + 0.55 * r_ws * direction
        starts = start_c + formation
        goals = goal_c + formation @ rot.T
        extent = max(np.linalg.norm(formation, axis=1).max(), 0.0) + radius
        if 0.55 * r_ws + extent >= r_ws - 0.5:
            continue
        obstacles = _obstacles(rng, n_obstacles, dim, r_ws, radius, obstacle_radius, starts, goals, min_gap)
        if obstacles is None:
            continue
        agents = []
        heading = float(np.arctan2(direction[1], direction[0])) if dim == 2 else 0.0
        for i in range(n_agents):
            if dynamics == "unicycle":
                s = [*starts[i], heading + rng.uniform(-0.5, 0.5)]
                g = [*goals[i], heading]
            else:
                s, g = starts[i], goals[i]
            agents.append(
                AgentSpec(
                    name=f"agent_{i}",
                    start=s,
                    goal=g,
                    radius=radius,
                    sensing_range=sensing_range,
                    input_bound=input_bound,
                    disturbance_bound=disturbance_bound,
                    dynamics=dyn_spec,
                    Q=np.diag([1.0] * dim + ([0.1] if dynamics == "unicycle" else [])),
                    R=0.05,
                    P=np.diag([2.0] * dim + ([0.2] if dynamics == "unicycle" else [])),
                )
            )
        try:
            return Scenario(
                agents=agents,
                obstacles=obstacles,
                workspace=Workspace(centre, r_ws),
                margin=0.01,
                sampling_time=sampling_time,
                duration=duration if duration is not None else fitting_duration(
                    starts, goals, input_bound, n_agents),
                goal_tolerance=0.1,
                disturbance=disturbance,
                name=f"random-n{n_agents}-l{n_obstacles}-d{dim}-s{seed}",
                metadata={"generator": "dnmpc_gym.scenarios.random", "seed": seed},
            )
        except ScenarioError:
            continue
    raise ScenarioError(
        f"could not generate a feasible random scenario with {n_agents} agents and "
        f"{n_obstacles} obstacles in {max_tries} tries (seed {seed})"
    )


def workspace_radius(n_agents: int, n_obstacles: int) -> float:
    """The random scenarios' workspace radius, metres: ``6 + 1.2 N + 0.8 L`` up to N = 10, then
    growing with ``sqrt(N)`` as the formation does (its extent is about ``1.9 sqrt(N)`` m):
    ``18 + 5 (sqrt(N) - sqrt(10)) + 0.8 L`` (continuous at N = 10; 54.6 m at N = 100 where the
    linear rule gave 128.4 m and paths, episodes and the guidance grew with N)."""
    if n_agents <= 10:
        return 6.0 + 1.2 * n_agents + 0.8 * n_obstacles
    return 18.0 + 5.0 * (np.sqrt(n_agents) - np.sqrt(10.0)) + 0.8 * n_obstacles


def fitting_duration(starts: np.ndarray, goals: np.ndarray, input_bound: float, n_agents: int) -> float:
    """Episode length (s, rounded up to whole seconds) that fits a formation task: 1.5 times the
    centres' distance at 0.175 u~ (the guidance's formation speed, 0.7 x 0.25 u~), plus 2 s per
    agent and 10 s."""
    dist = float(np.linalg.norm(np.mean(goals, axis=0) - np.mean(starts, axis=0)))
    return float(np.ceil(1.5 * dist / (0.175 * input_bound) + 2.0 * n_agents + 10.0))


def _formation(rng, n, dim, radius, sensing, min_gap):
    # Only points closer than d + 0.3 can break the rule below, so candidates are checked
    # against the points of the neighbouring cells of a grid with that cell size (O(1) each).
    pts = np.zeros((n, dim))
    cell = sensing + 0.3
    grid: dict[tuple[int, ...], list[int]] = {}
    offsets = [tuple(o) for o in np.stack(np.meshgrid(*[[-1, 0, 1]] * dim, indexing="ij"), -1).reshape(-1, dim).tolist()]

    def key(x):
        return tuple(int(v) for v in np.floor(x / cell).tolist())

    def near_of(x):
        k = key(x)
        return [j for off in offsets for j in grid.get(tuple(a + b for a, b in zip(k, off, strict=True)), ())]

    def fits(cand):
        dists = np.sqrt(np.sum((pts[near_of(cand)] - cand) ** 2, axis=1))
        # every pair is a clear neighbour (<= 0.75 d) or clearly out of range (>= d + 0.3):
        # N_i = R_i(0) then has room for the margin and the tightening
        return bool(np.all((dists >= min_gap) & ((dists <= 0.75 * sensing) | (dists >= sensing + 0.3))))

    def draw(anchor):
        d = rng.standard_normal(dim)
        d /= np.linalg.norm(d)
        return anchor + d * rng.uniform(min_gap, 0.75 * sensing)

    def rim_of(count):
        # the placed points with the fewest others in the neighbouring grid cells
        crowd = np.array([len(near_of(pts[j])) for j in range(count)])
        return np.flatnonzero(crowd <= np.quantile(crowd, 0.25))

    grid[key(pts[0])] = [0]
    count = 1
    rim = None
    for _ in range(n - 1):
        cand = None
        if rim is None:
            for _ in range(200):
                c = draw(pts[rng.integers(count)])
                if fits(c):
                    cand = c
                    break
        if cand is None:
            # A large cluster: random anchors are mostly inside it, where nothing fits. From
            # now on grow it from its rim (refreshed every 16 points and after a miss).
            for attempt in range(2):
                if rim is None or attempt or count % 16 == 0:
                    rim = rim_of(count)
                for _ in range(200):
                    c = draw(pts[rim[rng.integers(len(rim))]])
                    if fits(c):
                        cand = c
                        break
                if cand is not None:
                    break
            else:
                return None
        pts[count] = cand
        grid.setdefault(key(cand), []).append(count)
        count += 1
    return pts - pts.mean(axis=0)


def _rotation(rng, dim, max_angle):
    a = rng.uniform(-max_angle, max_angle)
    c, s = np.cos(a), np.sin(a)
    rot = np.eye(dim)
    rot[:2, :2] = [[c, -s], [s, c]]
    return rot


def _obstacles(rng, n_obs, dim, r_ws, radius, r_range, starts, goals, min_gap):
    obs: list[Obstacle] = []
    points = np.vstack([starts, goals])
    for _ in range(n_obs):
        for _ in range(500):
            c = rng.uniform(-0.45 * r_ws, 0.45 * r_ws, size=dim)
            r = rng.uniform(*r_range)
            if np.linalg.norm(c) + r > r_ws - 2 * radius - 0.6:
                continue
            if np.min(np.linalg.norm(points - c, axis=1)) < r + radius + 0.6:
                continue
            if any(np.linalg.norm(c - o.centre) < r + o.radius + 2 * min_gap for o in obs):
                continue
            obs.append(Obstacle(c, r))
            break
        else:
            return None
    return obs


def make_scenario(spec, seed: int | None = None) -> Scenario:
    """``"paper"``, ``"random"`` (with ``seed``), a JSON path, or a :class:`Scenario`."""
    if isinstance(spec, Scenario):
        return spec
    if spec == "paper":
        return paper()
    if spec == "random":
        return random(seed=seed)
    if isinstance(spec, str) and spec.endswith(".json"):
        return Scenario.load(spec)
    raise ValueError(f"unknown scenario {spec!r}: use 'paper', 'random', a .json path or a Scenario")
