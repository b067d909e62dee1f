"""Safety under worst-case disturbances, checked in continuous time by an independent dense check.

Usage::

    python bench/safety_worst_case.py --quick                  # paper + 2 random scenarios, 40 steps
    python bench/safety_worst_case.py                          # paper + 50 random scenarios, full episodes
    python bench/safety_worst_case.py --no-paper --start 0 --scenarios 25 --workers 2   # a split
    python bench/safety_worst_case.py --summary-only           # the table of what the episodes file holds

Episodes run in a process pool (``--workers``, default 2) and every finished
episode is appended to ``--episodes-file`` (JSON lines, default ``--out`` with
``.episodes.jsonl``): a run that stops is resumed by the same command (the
episodes already there are skipped), and splits (``--start``/``--scenarios``,
``--no-paper``, ``--no-drift``) with the same settings add to the same file.
The file's first line holds the settings that change results (``--points``,
``--max-steps``, ``--proposer-steps``); a run with other settings is refused.
The table and ``--out`` summarise every episode in the file.

For every scenario, every policy and every worst-case disturbance model
(``dnmpc_gym.disturbances.ADVERSARIAL_MODES``: ``worst_case``,
``adversarial:toward_agents``, ``toward_obstacles``, ``toward_boundary``,
``away_from_neighbours``, and for the unicycle ``lateral`` and ``rotation``)
at the scenario's own bound ``w~_i``, one episode of ``navigation_v0`` with
``terminate_on=None`` (violations are counted, they do not end the episode):

* ``dnmpc``: ``DNMPC(scenario, disturbance=<model>)`` (tightened with the
  model's norm bound);
* ``dnmpc+filter``: the DNMPC's actions and plans through ``SafetyFilterWrapper``;
* ``random+filter``: ``env.action_space(agent).sample()`` through the filter;
* ``adversarial+filter``: each agent proposes the full-norm input that drives
  it into its nearest constraint (the ``worst_case`` direction of
  :class:`~dnmpc_gym.disturbances.Adversarial`; the unicycle turns toward it
  and drives forward or in reverse), through the filter;
* ``ppo+filter``: a trained SB3 run (``--ppo RUN_DIR``, e.g. a ``random`` preset's
  seed) through the filter given the policy (``SafetyFilterWrapper(env,
  policy=SB3Policy(RUN_DIR))``, as the RL pipeline's ``ppo+filter`` rows), on the
  held-out random teams of ``--teams`` only (the teams such a run is trained for).
  ``model.zip`` is unpickled by SB3: pass only a run directory you trust.

Scenarios: ``scenarios.paper()`` and ``scenarios.random(N, L, seed)`` for seeds
0 .. ``--random`` - 1 with ``N = 3 + seed % 6`` (3 to 8), ``L = 1 + seed % 4``,
the unicycle for even seeds and the 2-D single integrator for odd ones; and
``--teams K`` held-out random teams ``training.teams.random_team(seed)`` (the RL
presets' evaluation teams: N = 3 to 6, 1 to 4 obstacles, unicycles) for seeds
``--teams-start`` .. ``--teams-start + K - 1``.

**Violations are counted at continuous-time resolution by a check independent
of the env's own checker**: every control period is rebuilt from the
engine's sub-step states, input and disturbances (``engine.geo``), each sub-step sampled at ``--points`` (default 100) times
of the model's exact closed-form motion (``Dynamics.substep_position``: 1,000
points per period with 10 sub-steps) plus the RK4 states, and the clearances
evaluated with ``ConstraintSet.clearances``. A violation is one (agent, spec,
period) with a clearance ``<= 0``; the env's own count is reported beside it.

Also the drift case: an agent starts 1 m from an obstacle, ``adversarial:
toward_obstacles`` pushes it there at ``w~ = 0.1``, the default filter, with
standing (zero) proposals, random and adversarial proposals, 100 steps.

Reported per (scenario set, policy, model): episodes, successes (all agents
within the goal tolerance before the end), dense violations, env-reported
violations (``infos[agent]["violated"]``, the env's own continuous-time check), the smallest dense clearance, fallbacks (level 1 / level 2 of the
DNMPC or the filter) and recoveries (steps with ``recovering`` in the infos,
where the filter reports it; ``null`` where it does not exist), agent-steps without a certified input
(``no_certified_input``) and the round certificate's joint escapes (``certify:joint_escape`` plans:
a blocked agent and the agents in its problem given first inputs together). Prints a table,
saves JSON (an existing output is refused unless ``--overwrite``).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym import AgentSpec, Obstacle, Scenario, Workspace, scenarios
from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.disturbances import ADVERSARIAL_MODES, Adversarial
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
from dnmpc_gym.jsonutil import jsonable
from dnmpc_gym.training.teams import random_team

SPECS = [s.value for s in SAFETY_SPECS]
POLICIES = ("dnmpc", "dnmpc+filter", "random+filter", "adversarial+filter", "ppo+filter")
MODELS = tuple("worst_case" if m == "worst_case" else f"adversarial:{m}" for m in ADVERSARIAL_MODES)


# -- the independent dense check ----------------------------------------------------------
def last_period(env: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(start state, input, sub-step states, disturbances) of the period the env just stepped (its engine's
    record of copy 0: ``geo.trajectory``, ``geo.inputs``, ``geo.disturbances``)."""
    g = env.unwrapped.engine.geo
    traj = g.trajectory[0]
    return traj[0].copy(), g.inputs[0].copy(), traj[1:].copy(), g.disturbances[0].copy()


def dense_period_clearances(sim: Any, constraints: Any, period: tuple, points: int) -> np.ndarray:
    """``(4, N)`` smallest clearance per spec over one period, from ``points`` samples per sub-step
    of each agent's exact motion (``Dynamics.substep_position``) and the RK4 states."""
    x0, u, traj, ws = period
    S = traj.shape[0]
    starts = np.concatenate([x0[None], traj[:-1]])  # (S, sum n_x)
    taus = np.linspace(0.0, sim.dt, points + 1)
    N = sim.n_agents
    n = sim.pos_dim
    P = np.empty((S, points + 1, N, n))
    for i, dyn in enumerate(sim.dyn):
        xs = starts[:, sim.offsets[i] : sim.offsets[i + 1]]
        wi = ws[:, sim.offsets[i] : sim.offsets[i + 1]]
        ui = u[sim.uoffsets[i] : sim.uoffsets[i + 1]]
        P[:, :, i] = dyn.substep_position(xs[:, None, :], ui, wi[:, None, :], taus[None, :])
    pos = np.concatenate([P.reshape(-1, N, n), sim.positions_of(traj), sim.positions_of(x0[None])])
    cl = constraints.clearances(pos)
    return np.stack([cl[s][0].min(axis=0) for s in SAFETY_SPECS])


# -- policies --------------------------------------------------------------------------------
def adversarial_actions(env: Any, pusher: Adversarial) -> dict[str, np.ndarray]:
    """Full-norm inputs that drive each agent into its nearest constraint."""
    base = env.unwrapped
    sc = base.scenario
    x = np.stack(base.sim.split(base.x))
    _, direction = pusher.directions(x)
    out = {}
    for i, a in enumerate(sc.agents):
        ub = a.input_bound
        if a.dynamics.angle_indices:  # unicycle: turn toward the direction, drive forward or in reverse
            err = math.atan2(direction[i, 1], direction[i, 0]) - x[i, 2]
            err = (err + math.pi) % (2 * math.pi) - math.pi
            sign = 1.0
            if abs(err) > math.pi / 2:
                sign = -1.0
                err = (err + 2 * math.pi) % (2 * math.pi) - math.pi - math.copysign(math.pi, err)
            out[a.name] = ub * np.array([sign * math.cos(err), math.sin(err)]) * (1 - 1e-9)
        else:
            out[a.name] = ub * direction[i] * (1 - 1e-9)
    return {k: v for k, v in out.items() if k in env.agents}


def filter_overrides(convexify: str | None) -> dict[str, Any]:
    """The filter's options for ``--filter-convexify``: ``None`` the defaults; a strategy (e.g.
    ``"eigen-reflect"``, the filter's before the ``"regularize"`` change) for every filter FHOCP, without
    the second convexification."""
    if convexify is None:
        return {}
    return {"solver_options": {"convexify_strategy": convexify}, "second_convexification": None}


def run_episode(sc: Scenario, policy: str, model: str, seed: int, max_steps: int | None, points: int,
                filter_convexify: str | None = None, ppo: str | None = None) -> dict[str, Any]:
    base = navigation_v0.parallel_env(scenario=sc, disturbance=model, terminate_on=None, max_steps=max_steps)
    learned = None
    if policy == "ppo+filter":
        if ppo is None:
            raise ValueError("policy 'ppo+filter' needs a trained run directory (--ppo RUN_DIR)")
        from dnmpc_gym.training.policies import SB3Policy  # torch and SB3: the train extra

        learned = SB3Policy(ppo)
        env = SafetyFilterWrapper(base, policy=learned, **filter_overrides(filter_convexify))
    else:
        env = SafetyFilterWrapper(base, **filter_overrides(filter_convexify)) if policy.endswith("+filter") else base
    obs, _ = env.reset(seed=seed)
    ctrl = DNMPC(sc, disturbance=model) if policy.startswith("dnmpc") else None
    pusher = Adversarial("worst_case")
    pusher.bind(sc)
    names = list(base.possible_agents)
    dense_viol = dict.fromkeys(SPECS, 0)
    env_viol = dict.fromkeys(SPECS, 0)
    min_clear = dict.fromkeys(SPECS, math.inf)
    recovering = 0
    recovering_reported = False
    uncertified = 0  # agent-steps whose applied input passed no check against the round's final plans
    steps = 0
    success = False
    cs = base.constraints
    t0 = time.perf_counter()
    while env.agents:
        if ctrl is not None:
            actions = ctrl.act(base.state(), base.t)
            if policy == "dnmpc+filter":
                env.proposed_plans = {a: p.inputs for a, p in zip(names, ctrl.plans, strict=True) if p is not None}
        elif policy == "random+filter":
            actions = {a: env.action_space(a).sample() for a in env.agents}
        elif policy == "adversarial+filter":
            actions = adversarial_actions(env, pusher)
        elif policy == "ppo+filter":
            actions = learned(obs, env)
        elif policy == "standing+filter":
            actions = {a: np.zeros(env.action_space(a).shape) for a in env.agents}
        else:
            raise ValueError(f"unknown policy {policy!r}")
        obs, _, _, _, infos = env.step(actions)
        steps += 1
        dense = dense_period_clearances(base.sim, cs, last_period(base), points)
        for k, s in enumerate(SPECS):
            dense_viol[s] += int(np.sum(dense[k] <= 0.0))
            min_clear[s] = min(min_clear[s], float(dense[k].min()))
        for a in names:
            info = infos.get(a, {})
            for k, s in enumerate(SPECS):
                env_viol[s] += int(bool(info["violated"][k])) if "violated" in info else 0
            sf = info.get("safety_filter", {})
            uncertified += int(bool(sf.get("no_certified_input", False)))
            if "recovering" in sf or "recovering" in info:
                recovering_reported = True
                recovering += int(bool(sf.get("recovering", info.get("recovering", False))))
        success = all(infos[a]["success"] for a in infos) if infos else success
    wall = time.perf_counter() - t0
    st = env.episode_stats() if policy.endswith("+filter") else ctrl.stats()
    fallbacks = [st["fallbacks"]["level_1"], st["fallbacks"]["level_2"]]
    if ctrl is not None and policy == "dnmpc":
        uncertified = int(st.get("uncertified_inputs", 0))
    return {
        "scenario": sc.name, "n_agents": sc.n_agents, "dynamics": sc.agents[0].dynamics.name, "policy": policy,
        "disturbance": model, "seed": seed, "steps": steps, "success": bool(success),
        "dense_violations": dense_viol, "env_violations": env_viol, "min_clearance": min_clear,
        "fallbacks": fallbacks, "recovering": recovering if recovering_reported else int(st["recoveries"]),
        "no_certified_input": uncertified, "certify_replacements": int(st.get("certify_replacements", 0)),
        "joint_escapes": int(st.get("applied_plans", {}).get("certify:joint_escape", 0)),
        "wall_s": wall,
    }


def drift_scenario() -> Scenario:
    """agent_0 starts 1 m clear of an obstacle (centres 2.5 m apart), its goal behind it; its neighbour agent_1
    1.5 m behind it."""
    agents = [
        AgentSpec(name="agent_0", start=[-2.5, 0.0, 0.0], goal=[-6.0, 0.0, 0.0], radius=0.5, sensing_range=2.0,
                  input_bound=5.0, disturbance_bound=0.1, dynamics="unicycle", Q=1.0, R=0.01),
        AgentSpec(name="agent_1", start=[-4.0, 0.0, 0.0], goal=[-7.5, 0.0, 0.0], radius=0.5, sensing_range=2.0,
                  input_bound=5.0, disturbance_bound=0.1, dynamics="unicycle", Q=1.0, R=0.01),
    ]
    return Scenario(agents=agents, obstacles=[Obstacle([0.0, 0.0], 1.0)], workspace=Workspace([-3.0, 0.0], 10.0),
                    neighbours={"agent_0": ["agent_1"], "agent_1": ["agent_0"]}, duration=10.0, name="drift")


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in rows:
        kind = str(r.get("key", "")).split("|")[0]
        sset = "teams" if kind == "team" else ("paper" if r["scenario"] == "paper" else
                                               ("drift" if r["scenario"] == "drift" else "random"))
        key = (sset, r["policy"], r["disturbance"])
        groups.setdefault(key, []).append(r)
    out = []
    order = {"paper": 0, "random": 1, "teams": 2, "drift": 3}
    for (sset, pol, model), rs in sorted(groups.items(), key=lambda kv: (order[kv[0][0]], kv[0][1], kv[0][2])):
        rec = [r["recovering"] for r in rs if r["recovering"] is not None]
        out.append({
            "set": sset, "policy": pol, "disturbance": model, "episodes": len(rs),
            "successes": sum(r["success"] for r in rs),
            "dense_violations": sum(sum(r["dense_violations"].values()) for r in rs),
            "dense_violations_per_spec": {s: sum(r["dense_violations"][s] for r in rs) for s in SPECS},
            "episodes_with_violation": sum(sum(r["dense_violations"].values()) > 0 for r in rs),
            "env_violations": sum(sum(r["env_violations"].values()) for r in rs),
            "min_clearance_m": min(min(r["min_clearance"].values()) for r in rs),
            "fallback_level_1": sum(r["fallbacks"][0] for r in rs),
            "fallback_level_2": sum(r["fallbacks"][1] for r in rs),
            "recovering_steps": sum(rec) if rec else None,
            "no_certified_input": sum(int(r.get("no_certified_input", 0)) for r in rs),
            "certify_replacements": sum(int(r.get("certify_replacements", 0)) for r in rs),
            "joint_escapes": sum(int(r.get("joint_escapes", 0)) for r in rs),
        })
    return out


def print_table(summary: list[dict[str, Any]]) -> None:
    hdr = (f"{'set':7} {'policy':19} {'disturbance':34} {'ep':>3} {'succ':>4} {'viol':>5} {'ep_v':>4} "
           f"{'env_v':>5} {'min clear m':>11} {'fb1':>4} {'fb2':>4} {'recov':>5} {'uncert':>6} {'joint':>5}")
    print(hdr)
    print("-" * len(hdr))
    for s in summary:
        rec = "n/a" if s["recovering_steps"] is None else str(s["recovering_steps"])
        print(f"{s['set']:7} {s['policy']:19} {s['disturbance']:34} {s['episodes']:>3} {s['successes']:>4} "
              f"{s['dense_violations']:>5} {s['episodes_with_violation']:>4} {s['env_violations']:>5} "
              f"{s['min_clearance_m']:>11.4f} {s['fallback_level_1']:>4} {s['fallback_level_2']:>4} {rec:>5} "
              f"{s['no_certified_input']:>6} {s['joint_escapes']:>5}")


def random_case(seed: int) -> Scenario:
    """Random scenario ``seed`` of the benchmark: N = 3 + seed % 6, L = 1 + seed % 4, the unicycle for even
    seeds and the 2-D single integrator for odd ones."""
    dyn = "unicycle" if seed % 2 == 0 else "single_integrator"
    return scenarios.random(3 + seed % 6, 1 + seed % 4, seed, dynamics=dyn)


def make_case(kind: str, seed: int) -> Scenario:
    """``("paper", 0)``, ``("random", seed)``, ``("team", seed)`` (``random_team(seed)``) or ``("drift", 0)``."""
    if kind == "team":
        return random_team(seed)
    return {"paper": lambda: scenarios.paper(), "drift": drift_scenario}.get(kind, lambda: random_case(seed))()


def episode_key(kind: str, seed: int, policy: str, model: str) -> str:
    return f"{kind}|{seed}|{policy}|{model}"


def code_version() -> str:
    """The git commit of the code under test (``"unknown"`` outside a checkout), with ``+dirty`` for local edits."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("+dirty" if dirty else "")


def run_task(task: tuple) -> dict[str, Any]:
    """One episode in a worker process: ``(kind, seed, policy, model, max_steps, points, code, convexify, ppo)``."""
    kind, seed, policy, model, max_steps, points, code, convexify, ppo = task
    r = run_episode(make_case(kind, seed), policy, model, seed, max_steps, points, convexify, ppo)
    r["key"] = episode_key(kind, seed, policy, model)
    r["code"] = code
    return r


def tasks_for(args: argparse.Namespace, n_random: int, max_steps: int | None) -> list[tuple]:
    """Every episode of the run, scenario by scenario (a partial run covers whole scenarios)."""
    code = code_version()
    cases: list[tuple[str, int]] = [] if args.no_paper else [("paper", 0)]
    cases += [("random", seed) for seed in range(args.start, args.start + n_random)]
    cases += [("team", seed) for seed in range(args.teams_start, args.teams_start + args.teams)]
    out = []
    for kind, seed in cases:
        sc = make_case(kind, seed)
        for model in args.models:
            try:
                Adversarial(model.split(":")[-1]).bind(sc)
            except ValueError:  # the heading modes on the single integrator
                continue
            for pol in args.policies:
                if (pol == "ppo+filter") != (kind == "team"):  # a learned run on the teams it is trained for only
                    continue
                steps = max_steps
                if pol in ("random+filter", "adversarial+filter") and args.proposer_steps is not None:
                    steps = args.proposer_steps if steps is None else min(steps, args.proposer_steps)
                out.append((kind, seed, pol, model, steps, args.points, code, args.filter_convexify, args.ppo))
    if not args.no_drift:  # first: three short episodes
        drift = [("drift", 0, pol, "adversarial:toward_obstacles", 100, args.points, code,  # the 100 steps
                  args.filter_convexify, None)
                 for pol in ("standing+filter", "random+filter", "adversarial+filter")]
        out = drift + out
    return out


def read_episodes(path: Path, settings: dict[str, Any]) -> dict[str, dict[str, Any]]:
    """The episodes already in ``path`` (JSON lines after a settings line); refuses other settings."""
    if not path.exists():
        return {}
    lines = path.read_text().splitlines()
    head = json.loads(lines[0]) if lines else {}
    if head.get("settings") != settings:
        raise SystemExit(f"{path} holds episodes run with {head.get('settings')}, not {settings}: "
                         "choose another --episodes-file (nothing was changed)")
    rows = {}
    for line in lines[1:]:
        if line.strip():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:  # a line cut by a stopped run
                continue
            rows[r["key"]] = r
    return rows


def print_markdown(summary: list[dict[str, Any]]) -> None:
    """The table as Markdown (for BENCHMARKS.md)."""
    print("| set | policy | disturbance | episodes | successes | dense violations (episodes) | env violations "
          "| min clearance (m) | fallbacks level 1 / 2 | recovering steps | no certified input | joint escapes |")
    print("|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for s in summary:
        rec = "n/a" if s["recovering_steps"] is None else str(s["recovering_steps"])
        print(f"| {s['set']} | {s['policy']} | {s['disturbance']} | {s['episodes']} | {s['successes']} | "
              f"**{s['dense_violations']}** ({s['episodes_with_violation']}) | {s['env_violations']} | "
              f"{s['min_clearance_m']:+.4f} | {s['fallback_level_1']} / {s['fallback_level_2']} | {rec} | "
              f"{s['no_certified_input']} | {s['joint_escapes']} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="paper + 2 random scenarios, 40 steps per episode")
    ap.add_argument("--scenarios", "--random", dest="random", type=int, default=None,
                    help="number of random scenarios (default 50; quick 2)")
    ap.add_argument("--start", type=int, default=0, help="first random scenario seed (default 0)")
    ap.add_argument("--no-paper", action="store_true", help="skip the paper scenario")
    ap.add_argument("--max-steps", type=int, default=None, help="steps per episode (default: the scenario's)")
    ap.add_argument("--proposer-steps", type=int, default=None,
                    help="steps of the random+filter and adversarial+filter episodes (default: the scenario's)")
    ap.add_argument("--points", type=int, default=100, help="dense samples per sub-step (default 100)")
    ap.add_argument("--policies", nargs="*", default=list(POLICIES), choices=list(POLICIES))
    ap.add_argument("--models", nargs="*", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--no-drift", action="store_true", help="skip the drift case")
    ap.add_argument("--teams", type=int, default=0, help="number of held-out random teams (random_team(seed); "
                    "the episodes of ppo+filter; default 0)")
    ap.add_argument("--teams-start", type=int, default=556000, help="first held-out team seed (default 556000)")
    ap.add_argument("--ppo", default=None, help="a trained SB3 run directory for ppo+filter (model.zip is "
                    "unpickled by SB3: only a directory you trust)")
    ap.add_argument("--filter-convexify", default=None, help="sqpmethod's convexify_strategy for every filter "
                    "FHOCP, without the second convexification (e.g. eigen-reflect, the filter's before "
                    "'regularize'); default: the filter's own")
    ap.add_argument("--workers", type=int, default=2, help="worker processes (default 2; 1 runs in this process)")
    ap.add_argument("--out", default="results/safety_worst_case.json")
    ap.add_argument("--episodes-file", default=None, help="JSON lines of finished episodes (default: --out's "
                    "name with .episodes.jsonl); resumed and added to, never overwritten")
    ap.add_argument("--summary-only", action="store_true", help="only summarise the episodes file")
    ap.add_argument("--markdown", action="store_true", help="print the table as Markdown too")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing --out summary")
    args = ap.parse_args()
    n_random = args.random if args.random is not None else (2 if args.quick else 50)
    max_steps = args.max_steps if args.max_steps is not None else (40 if args.quick else None)
    if "ppo+filter" in args.policies and args.teams and args.ppo is None:
        ap.error("--policies ppo+filter on --teams needs --ppo RUN_DIR (a trained run)")
    if args.ppo is not None and not (Path(args.ppo) / "model.zip").exists():
        ap.error(f"--ppo {args.ppo}: no model.zip there")
    if (args.teams < 0 or args.teams_start < 0 or n_random < 0 or args.start < 0 or (max_steps is not None and max_steps < 1) or args.points < 1
            or args.workers < 1 or (args.proposer_steps is not None and args.proposer_steps < 1)):
        ap.error(f"--teams, --teams-start, --scenarios and --start must be >= 0, --max-steps, --proposer-steps, "
                 f"--points and --workers >= 1 (got {args.teams}, {args.teams_start}, {n_random}, {args.start}, "
                 f"{max_steps}, {args.proposer_steps}, {args.points}, {args.workers})")
    out = Path(args.out)
    if out.exists() and not args.overwrite:
        ap.error(f"{out} exists; pass --overwrite to replace it or choose another --out")
    ep_path = Path(args.episodes_file) if args.episodes_file else out.with_suffix(".episodes.jsonl")
    settings = {"points": args.points, "max_steps": max_steps, "proposer_steps": args.proposer_steps}
    if args.ppo is not None:  # only then: the episodes files of the runs without a learned policy stay valid
        settings["ppo"] = str(Path(args.ppo).resolve())
    if args.filter_convexify is not None:  # only then: the episodes files of the default settings stay valid
        settings["filter_convexify"] = args.filter_convexify
    done = read_episodes(ep_path, settings)
    t0 = time.perf_counter()
    if not args.summary_only:
        tasks = [tk for tk in tasks_for(args, n_random, max_steps) if episode_key(*tk[:4]) not in done]
        print(f"{len(tasks)} episodes to run ({len(done)} already in {ep_path}), {args.workers} workers", flush=True)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        if not ep_path.exists():
            ep_path.write_text(json.dumps({"settings": settings}) + "\n")
        with ep_path.open("a") as fh:
            def record(r: dict[str, Any]) -> None:
                done[r["key"]] = r
                fh.write(json.dumps(jsonable(r)) + "\n")
                fh.flush()
                print(f"{r['scenario']:24} {r['policy']:19} {r['disturbance']:34} steps {r['steps']:3d} success "
                      f"{r['success']!s:5} dense violations {sum(r['dense_violations'].values()):3d} (env "
                      f"{sum(r['env_violations'].values())}) min clearance {min(r['min_clearance'].values()):+.4f} m"
                      f" fallbacks {r['fallbacks']} recovering {r['recovering']} no certified input "
                      f"{r.get('no_certified_input', 0)} certified replacements {r.get('certify_replacements', 0)} "
                      f"joint escapes {r.get('joint_escapes', 0)} "
                      f"{r['wall_s']:.1f} s", flush=True)

            if args.workers == 1:
                for tk in tasks:
                    record(run_task(tk))
            else:
                with ProcessPoolExecutor(max_workers=args.workers) as pool:
                    futures = [pool.submit(run_task, tk) for tk in tasks]
                    for fut in as_completed(futures):
                        record(fut.result())
    rows = list(done.values())
    summary = summarise(rows)
    print()
    print_table(summary)
    if args.markdown:
        print()
        print_markdown(summary)
    total = sum(s["dense_violations"] for s in summary)
    n_sc = len({(r["scenario"]) for r in rows if r["scenario"] not in ("paper", "drift")})
    codes = sorted({r.get("code", "unknown") for r in rows})
    print(f"\n{len(rows)} episodes ({n_sc} random scenarios), {total} dense violations in total, "
          f"{time.perf_counter() - t0:.0f} s; code {', '.join(codes)}")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and not args.overwrite:  # appeared while running
        raise SystemExit(f"{out} appeared while running; not overwritten (pass --overwrite)")
    out.write_text(json.dumps(jsonable({"args": vars(args), "summary": summary, "episodes": rows}), indent=2))
    print(f"saved {out}")


if __name__ == "__main__":
    main()
