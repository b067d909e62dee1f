"""``dnmpc-gym reproduce paper``: the paper's simulation (Sec. V) with the DNMPC, figures and results.

Runs the paper scenario for its full 10 s in ``navigation_v0`` (the true
system, specs checked at every sub-step) under :class:`~dnmpc_gym.controllers.DNMPC`
and writes to ``--out``:

* ``results.json``: wall time, final errors, clearances over all sub-steps,
  violations per spec, solver statistics, the certificate of the paper-exact
  tightening and of ours, and the full configuration with every deviation
  from the paper;
* the paper's figures: ``trajectories.png``, ``errors.png``,
  ``neighbour_distances.png``, ``obstacle_distances.png``, ``inputs.png``;
* ``animation.gif`` with the predicted trajectories drawn (``--no-video`` skips it).

``dnmpc-gym simulate`` runs the DNMPC on any scenario (``paper``, ``random``
with ``--seed``/``--n-agents``/``--n-obstacles``, or a JSON file) and prints the
same summary.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.constraints import Spec, distance_from_clearance
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.jsonutil import jsonable as _jsonable
from dnmpc_gym.outputs import refuse_existing
from dnmpc_gym.policies import as_policy
from dnmpc_gym.rollout import arrival_times, rollout
from dnmpc_gym.scenario import Scenario

__all__ = ["run_closed_loop", "reproduce_paper", "add_subcommands", "PAPER_DEVIATIONS"]

#: Where our reproduction differs from the paper, and why (also in REPRODUCTION.md).
PAPER_DEVIATIONS = {
    "workspace": "not given by the paper; B((0, 3.5), 10 m), never active (SPEC 4.1)",
    "tightening": "the unicycle's own tube c(s) = w s + w int_0^s |v| tau dtau (the heading error grows as "
    "w t; the plan's speed is a term of every row) instead of the Lipschitz tube with L_f = 10.7354: the "
    "paper's value empties the neighbour band from horizon step 4 on, so every FHOCP is infeasible "
    "(SPEC 4.2; see certificate_paper_exact)",
    "disturbance_bound": "tightening uses ||w|| <= sqrt(3) * 0.1 = 0.173, the real bound of the "
    "paper's w = 0.1 sin(2t) [1,1,1] (the paper assumes ||w|| <= 0.1)",
    "terminal_set": "off: the unicycle has no linear terminal feedback (Brockett) and "
    "V(e) <= 0.0035 is unreachable in 0.6 s from 12 m (SPEC 4.3-4.4); convergence is measured",
    "guidance": "the FHOCP tracks a moving reference on a collision-free path (scheduled start "
    "delays) until it reaches the goal, then the goal itself; the paper's myopic goal cost "
    "deadlocks in front of the 0.48 m gap (SPEC 4.6)",
    "inter_sample_safety": "constraints held at 10 points of the applied interval (the env's "
    "sub-steps) and 2 of each later one; the paper holds them at the samples only (SPEC 4.5)",
    "unseen_agents": "displacement over one period bounded by 0.48 m while some agent is out "
    "of range (one period at u~ = 15 moves 1.5 m, more than d - r_i - r_j = 1 m)",
    "weights": "D_3 drawn from numpy default_rng(seed) and symmetrised",
}


def run_closed_loop(
    scenario: Scenario,
    controller: Any,
    seed: int = 0,
    full_duration: bool = True,
    record_frames: bool = False,
    substeps: int = 10,
    disturbance: Any = None,
) -> dict[str, Any]:
    """Run ``controller`` (a :class:`~dnmpc_gym.policies.Policy` or a controller with
    ``act(state, t)``) on ``scenario`` in navigation_v0, through :func:`~dnmpc_gym.rollout.rollout`.

    With ``full_duration`` the episode runs to ``scenario.duration`` even after
    every agent has arrived (the paper's fixed 10 s run).

    Returns a dict of time series (``times``, ``positions`` ``(T+1, N, n)``,
    ``states``, ``inputs`` ``(T, N, m)``, per-step minimum clearances per spec
    over the sub-steps ``(T, N)``, violation counts), the wall time and the
    :class:`~dnmpc_gym.rollout.Episode` itself (``"episode"``).
    """
    run_scenario = scenario.replace(goal_tolerance=1e-9) if full_duration else scenario
    env = navigation_v0.parallel_env(
        scenario=run_scenario, terminate_on=None, substeps=substeps, disturbance=disturbance,
        render_mode="rgb_array" if record_frames else None,
    )
    policy = as_policy(controller)
    on_step = None
    if record_frames and hasattr(policy, "predicted_positions"):
        def on_step(env: Any, record: dict[str, Any], infos: dict[str, Any]) -> None:
            env.unwrapped.render_overlays = {"plans": policy.predicted_positions()}

    ep = rollout(env, policy, on_step=on_step, seed=seed)
    # The paper's tolerance decides the arrival times (the env ran with a tolerance of 1e-9).
    arrival = arrival_times(ep.times, ep.position_error, ep.agents, scenario.goal_tolerance)
    out = {
        "times": ep.times,
        "positions": ep.positions,
        "states": ep.states,
        "inputs": ep.applied,
        "clearance": ep.clearance,
        "violations": ep.violations,
        "violation_log": ep.violation_log,
        "wall_time_s": ep.wall_time_s,
        "control_time_s": float(np.sum(ep.policy_ms)) / 1e3,
        "arrival_time": arrival,
        "frames": ep.frames[1:],  # the frames after each step, as the animation always had
        "episode": ep,
        "env": env,
    }
    env.close()
    return out


def summarise(scenario: Scenario, run: dict[str, Any], controller: Any) -> dict[str, Any]:
    """The results.json content for a run."""
    final = run["states"][-1]
    env = run["env"]
    per_agent = env.sim.split(final) if hasattr(env.sim, "split") else None
    pos_err, head_err = {}, {}
    for i, a in enumerate(scenario.agents):
        x = per_agent[i] if per_agent is not None else final
        e = a.dynamics.state_error(x, a.goal)
        pos_err[a.name] = float(np.linalg.norm(e[: a.dynamics.position_dim]))
        if a.dynamics.angle_indices:
            head_err[a.name] = float(np.abs(e[list(a.dynamics.angle_indices)]).max())
    cl = run["clearance"]
    cs = scenario.constraint_set()
    neigh_clear = cl["neighbours"]
    max_neigh = (
        float(np.max(distance_from_clearance(Spec.NEIGHBOURS, neigh_clear, cs.bounds(0.0)[Spec.NEIGHBOURS])))
        if neigh_clear.size else None
    )
    stats = controller.stats() if hasattr(controller, "stats") else {}
    horizon_steps = len(run["inputs"])
    arrived_all = all(v is not None for v in run["arrival_time"].values())
    return {
        "scenario": scenario.name,
        "wall_time_s": run["wall_time_s"],
        "control_time_s": run["control_time_s"],
        "sim_time_s": horizon_steps * scenario.sampling_time,
        "final_position_error": pos_err,
        "final_heading_error": head_err,
        "within_0.1m": {a: v <= 0.1 for a, v in pos_err.items()},
        "arrival_time_s": run["arrival_time"],
        "success": arrived_all and sum(run["violations"].values()) == 0,
        "min_clearance": {k: float(np.min(v)) for k, v in cl.items() if k != "neighbours"},
        "min_connectivity_slack": float(np.min(neigh_clear)) if neigh_clear.size else None,
        "max_neighbour_distance": max_neigh,
        "violations": run["violations"],
        "violation_log": run["violation_log"][:50],
        "solver": {
            "median_ms": stats.get("median_ms"),
            "p95_ms": stats.get("p95_ms"),
            "p99_ms": stats.get("p99_ms"),
            "max_ms": stats.get("max_ms"),
            "failures": stats.get("failures"),
            "fallbacks": stats.get("fallbacks"),
            "status_counts": stats.get("status_counts"),
            "build_s": stats.get("build_s"),
            "mean_iterations": stats.get("mean_iterations"),
        },
    }


def _plots(scenario: Scenario, run: dict[str, Any], out: Path) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = scenario.agent_names
    t = run["times"]
    P = run["positions"]  # (T+1, N, n)
    cs = scenario.constraint_set()
    files = []
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    label = {a: f"agent {k + 1} ({a})" for k, a in enumerate(names)}

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for c, r in zip(cs.obstacle_centres, cs.obstacle_radii, strict=True):
        ax.add_patch(plt.Circle(c[:2], r, color="0.6"))
        ax.add_patch(plt.Circle(c[:2], r + cs.radii.max(), color="0.6", fill=False, ls=":"))
    for k, a in enumerate(names):
        ax.plot(P[:, k, 0], P[:, k, 1], color=colors[k % 10], label=label[a])
        ax.plot(*scenario.agents[k].goal_position[:2], "x", color=colors[k % 10], ms=9)
    for step in range(0, len(t), max(1, len(t) // 10)):
        for i, j in zip(*np.nonzero(np.triu(cs.neighbour_mask | cs.neighbour_mask.T)), strict=True):
            ax.plot(P[step, [i, j], 0], P[step, [i, j], 1], color="0.3", lw=0.6, alpha=0.6)
        for k in range(len(names)):
            ax.add_patch(plt.Circle(P[step, k, :2], cs.radii[k], color=colors[k % 10], alpha=0.15))
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectories, agent bodies and neighbour links every 1 s")
    ax.legend(loc="upper left", fontsize=8)
    files.append(_save(fig, out / "trajectories.png"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for k, a in enumerate(scenario.agents):
        e = np.array([a.dynamics.state_error(x, a.goal) for x in _agent_states(run, k)])
        ax.plot(t, np.linalg.norm(e, axis=1), label=label[a.name], color=colors[k % 10])
    ax.set_yscale("log")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("||e_i|| (state error)")
    ax.axhline(0.1, color="k", ls=":", lw=0.8, label="0.1")
    ax.legend(fontsize=8)
    ax.set_title("Error norms")
    files.append(_save(fig, out / "errors.png"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    eps = scenario.margin
    for i, j in zip(*np.nonzero(np.triu(cs.neighbour_mask | cs.neighbour_mask.T)), strict=True):
        d = np.linalg.norm(P[:, i] - P[:, j], axis=1)
        ax.plot(t, d, label=f"{i + 1}-{j + 1}")
    upper = float(cs.sensing_ranges.min() - eps)
    lower = float(2 * cs.radii.max() + eps)
    ax.axhline(upper, color="r", ls="--", label=f"d - eps = {upper:.2f}")
    ax.axhline(lower, color="r", ls=":", label=f"r_i + r_j + eps = {lower:.2f}")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("distance (m)")
    ax.legend(fontsize=8)
    ax.set_title("Distances between neighbours")
    files.append(_save(fig, out / "neighbour_distances.png"))

    fig, axes = plt.subplots(1, max(1, len(cs.obstacle_radii)), figsize=(10, 3.5), squeeze=False)
    for l_i, ax in enumerate(axes[0]):
        if l_i >= len(cs.obstacle_radii):
            break
        for k in range(len(names)):
            ax.plot(t, np.linalg.norm(P[:, k] - cs.obstacle_centres[l_i], axis=1), label=str(k + 1), color=colors[k % 10])
        lim = float(cs.radii.max() + cs.obstacle_radii[l_i] + eps)
        ax.axhline(lim, color="r", ls="--", label=f"r_i + r_O + eps = {lim:.2f}")
        ax.set_title(f"Distance to obstacle {l_i + 1}")
        ax.set_xlabel("t (s)")
        ax.set_ylabel("m")
        ax.legend(fontsize=8)
    files.append(_save(fig, out / "obstacle_distances.png"))

    fig, ax = plt.subplots(figsize=(7, 3.5))
    U = run["inputs"]
    for k, a in enumerate(scenario.agents):
        ax.step(t[:-1], np.linalg.norm(U[:, k], axis=1), where="post", label=label[a.name], color=colors[k % 10])
    ax.axhline(float(scenario.agents[0].input_bound), color="r", ls="--", label="u~")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("||u_i||")
    ax.legend(fontsize=8)
    ax.set_title("Input norms")
    files.append(_save(fig, out / "inputs.png"))
    return files


def _agent_states(run: dict[str, Any], k: int) -> np.ndarray:
    env = run["env"]
    return np.array([env.sim.split(s)[k] for s in run["states"]])


def _save(fig, path: Path) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path.name


def reproduce_paper(out: Path, seed: int = 0, video: bool = True, **dnmpc_options: Any) -> dict[str, Any]:
    """Run the paper reproduction and write everything to ``out``; returns results."""
    from dnmpc_gym import scenarios
    from dnmpc_gym.controllers import DNMPC, EmptyTightenedSetError, certificate
    from dnmpc_gym.scenarios import PAPER_CONSTANTS

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    sc = scenarios.paper(seed=seed)
    pc = PAPER_CONSTANTS
    exact = certificate(sc, f"lipschitz:L={pc['L_f']},w=0.1", pc["horizon"], L_V=pc["L_V"],
                        eps_Psi=pc["eps_Psi"], eps_Omega=pc["eps_Omega"])
    try:
        DNMPC(sc, tightening=f"lipschitz:L={pc['L_f']},w=0.1")
        refusal = None
    except EmptyTightenedSetError as exc:
        refusal = str(exc)
    ctrl = DNMPC(sc, **dnmpc_options)
    run = run_closed_loop(sc, ctrl, seed=seed)
    results = summarise(sc, run, ctrl)
    results["paper"] = {"wall_time_s": pc["wall_time_s"], "speed_up": pc["wall_time_s"] / results["wall_time_s"]}
    results["config"] = {"scenario": sc.to_dict(), "dnmpc": ctrl.config.to_dict(), "env": {"substeps": 10, "seed": seed}}
    results["deviations_from_paper"] = PAPER_DEVIATIONS
    results["certificate_paper_exact"] = {
        "feasible": exact["feasible"],
        "c_per_step": [s["c"] for s in exact["agents"][0]["steps"]],
        "first_empty": exact["empty_steps"][0] if exact["empty_steps"] else None,
        "theorem2_w_max": exact["theorem2_condition3"]["w_max"],
        "refusal_message": refusal,
    }
    ours = ctrl.certificate
    results["certificate_ours"] = {"feasible": ours["feasible"], "c_per_step": [s["c"] for s in ours["agents"][0]["steps"]]}
    results["guidance"] = ctrl.guidance.schedule_report if ctrl.guidance is not None else None
    results["ultimate_bound"] = {
        "observed_final_position_error_max": max(results["final_position_error"].values()),
        "paper_remark_sqrt_epsOmega_over_lmaxP": float(np.sqrt(pc["eps_Omega"] / np.linalg.eigvalsh(sc.agents[0].P).max())),
    }
    results["figures"] = _plots(sc, run, out)
    if video:
        vid = run_closed_loop(sc, DNMPC(sc, **dnmpc_options), seed=seed, record_frames=True)
        try:
            from dnmpc_gym.envs.rendering import save_video

            save_video(vid["frames"], out / "animation.gif", fps=10)
            results["figures"].append("animation.gif")
        except ImportError as exc:  # imageio missing
            results["animation_error"] = str(exc)
    (out / "results.json").write_text(json.dumps(_jsonable(results), indent=2))
    return results


def _print_summary(res: dict[str, Any]) -> None:
    s = res["solver"]
    print(f"wall time {res['wall_time_s']:.3f} s for {res['sim_time_s']:.1f} s simulated")
    print("final position error (m): " + ", ".join(f"{a} {v:.4f}" for a, v in res["final_position_error"].items()))
    print(f"min clearance (m): {res['min_clearance']}, max neighbour distance {res['max_neighbour_distance']}")
    print(f"violations: {res['violations']}")
    print(f"solver: median {s['median_ms']:.3f} ms, p95 {s['p95_ms']:.3f} ms, max {s['max_ms']:.2f} ms, "
          f"failures {s['failures']}, fallbacks {s['fallbacks']}")


def _cmd_reproduce(args: argparse.Namespace) -> int:
    refuse_existing([Path(args.out) / "results.json"], args.overwrite, "reproduce")
    opts: dict[str, Any] = {"solver": args.solver}
    if args.tightening:
        opts["tightening"] = args.tightening
    res = reproduce_paper(Path(args.out), seed=args.seed, video=not args.no_video, **opts)
    _print_summary(res)
    print(f"wrote {args.out}/results.json and {', '.join(res['figures'])}")
    return 0 if res["success"] else 1


def _cmd_simulate(args: argparse.Namespace) -> int:
    from dnmpc_gym import scenarios
    from dnmpc_gym.controllers import DNMPC

    if args.out:
        refuse_existing([Path(args.out) / "results.json"], args.overwrite, "simulate")
    if args.scenario == "random":
        sc = scenarios.random(args.n_agents, args.n_obstacles, args.seed)
    else:
        sc = scenarios.make_scenario(args.scenario)
    opts: dict[str, Any] = {"solver": args.solver}
    if args.tightening:
        opts["tightening"] = args.tightening
    ctrl = DNMPC(sc, **opts)
    run = run_closed_loop(sc, ctrl, seed=args.seed, full_duration=False)
    res = summarise(sc, run, ctrl)
    _print_summary(res)
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "results.json").write_text(json.dumps(_jsonable(res), indent=2))
    return 0 if res["success"] else 1


def add_subcommands(sub: Any) -> None:
    p = sub.add_parser("reproduce", help="reproduce the paper's simulation with the DNMPC")
    p.add_argument("which", choices=["paper"], help="what to reproduce")
    p.add_argument("--out", default="results/paper", help="output directory")
    p.add_argument("--seed", type=int, default=0, help="seed of the weights D_3 and of the env")
    p.add_argument("--solver", choices=["sqp", "ipopt"], default="sqp")
    p.add_argument("--tightening", default=None, help="e.g. dynamics (default), lipschitz:L=1, constant:c=0.02, none")
    p.add_argument("--no-video", action="store_true", help="skip the animation")
    p.add_argument("--overwrite", action="store_true", help="replace the results of an earlier run in --out")
    p.set_defaults(func=_cmd_reproduce)

    s = sub.add_parser("simulate", help="run the DNMPC on a scenario and print a summary")
    s.add_argument("--scenario", default="paper", help="paper, random or a scenario .json")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--n-agents", type=int, default=3)
    s.add_argument("--n-obstacles", type=int, default=2)
    s.add_argument("--solver", choices=["sqp", "ipopt"], default="sqp")
    s.add_argument("--tightening", default=None)
    s.add_argument("--out", default=None)
    s.add_argument("--overwrite", action="store_true", help="replace an existing OUT/results.json")
    s.set_defaults(func=_cmd_simulate)
