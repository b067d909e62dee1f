"""Evaluate policies on the same seeded episodes and tabulate them with 95 % CIs.

``dnmpc-gym evaluate --policies dnmpc,ppo:runs/ppo_paper,filter:ppo:runs/ppo_paper,random
--scenarios paper,random --episodes 100 --seed 0 --out results/eval`` runs every
policy on episodes ``env.reset(seed=seed + i)``, ``i < episodes``, of every
scenario (for the random scenario the seed also draws the scenario, so every
policy meets the same tasks), with the env's own reward (never the training
shaping). ``filter:NAME`` runs ``NAME`` inside ``SafetyFilterWrapper``; an SB3 policy
(``ppo:``/``sac:``/``sb3:``, deterministic) or ``greedy`` is given to the filter
(``SafetyFilterWrapper(env, policy=...)``: the filter forecasts its plan over the
horizon, :mod:`dnmpc_gym.controllers.policy_forecast`), as the seed sweep does;
``filter_forecast=False`` evaluates the filter without it (the tail reference is then
a stop). ``random`` is not forecast (its forecast would be a draw of its own), the
DNMPC hands over its own plans.

Per-episode metrics (``episodes`` in ``results.json``):

======================  =========================================================
success                 every agent within ``goal_tolerance`` of its goal (0/1)
violated                any spec violated by any agent during the episode (0/1)
violated_<spec>         the same per spec: agents, neighbours, obstacles, boundary
return                  sum over agents and steps of the env reward (m^2 s units
                        of F h, minus ``violation_penalty`` per violating agent-step)
mpc_cost                sum over agents and steps of ``infos[agent]["mpc_cost"]``,
                        ``F_i(e_i, u_i) h``, the DNMPC's closed-loop cost. A policy
                        that crashes early stops paying, so compare costs only
                        between policies with equal violation rates
time_to_goal            seconds until success (successful episodes only)
interventions           fraction of agent-steps the filter changed the action
correction              mean ``||u_applied - u_proposed||`` per agent-step (env units)
compute_ms              policy wall time + filter solve time per env step (ms);
                        the filter's time is the sum over agents of
                        ``safety_filter["solve_ms"]`` (or the wrapped step's wall
                        time if the filter does not report it)
final_position_error    mean over agents of the distance to the goal at the end (m)
length                  env steps
min_clearance           smallest signed clearance over the episode, any spec (m)
======================  =========================================================

Summary (``summary.md`` / ``summary.csv`` / ``results.json``): rates with
Wilson 95 % intervals, means with BCa bootstrap 95 % intervals (see
:mod:`dnmpc_gym.training.stats`). Plots: ``rates.png`` (success and
violations per policy with CIs), ``trajectories_<scenario>.png`` (episode 0
per policy), ``learning_curves.png`` (from the ``episodes.csv`` of every
evaluated SB3 run).

Note: with the paper scenario's deterministic disturbance
(``w = w~ sin(2t)``) a deterministic policy repeats the same episode; use
``--disturbance ball`` for a random bounded disturbance per episode.
"""

from __future__ import annotations

import csv
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym.jsonutil import jsonable as _jsonable
from dnmpc_gym.rollout import SPECS, rollout
from dnmpc_gym.training.policies import make_policy
from dnmpc_gym.training.stats import mean_summary, rate_summary

__all__ = ["evaluate", "merge_results", "run_episode", "summarise", "RATE_METRICS", "MEAN_METRICS", "write_tables",
           "parse_policies"]

RATE_METRICS = ("success", "violated", *(f"violated_{s}" for s in SPECS))
MEAN_METRICS = ("return", "mpc_cost", "time_to_goal", "final_position_error", "interventions", "correction",
                "compute_ms", "length", "min_clearance")
_LABELS = {
    "success": "success", "violated": "violation (any)", "violated_agents": "viol. agents",
    "violated_neighbours": "viol. connectivity", "violated_obstacles": "viol. obstacles",
    "violated_boundary": "viol. boundary", "return": "return", "mpc_cost": "MPC cost",
    "time_to_goal": "time to goal (s)", "final_position_error": "final dist. (m)", "interventions": "filter interventions",
    "correction": "mean correction", "compute_ms": "compute / step (ms)", "length": "steps",
    "min_clearance": "min clearance (m)",
}


def parse_policies(text: str) -> list[str]:
    """Split ``"dnmpc,filter:ppo:PATH,..."``; paths may not contain commas."""
    out = [p.strip() for p in text.split(",") if p.strip()]
    if not out:
        raise ValueError("no policies given")
    return out


def forecastable(policy: Any) -> bool:
    """Whether the filter is given ``policy`` to forecast: a deterministic SB3 policy or the greedy one."""
    from dnmpc_gym.policies import GreedyPolicy
    from dnmpc_gym.training.policies import SB3Policy

    return isinstance(policy, GreedyPolicy) or (isinstance(policy, SB3Policy) and bool(policy.deterministic))


def _make_env(scenario: str, filtered: bool, env_kwargs: dict[str, Any], random_kwargs: dict[str, Any],
              filter_config: dict[str, Any], forecast: Any = None) -> Any:
    from dnmpc_gym.envs import navigation_v0

    kw = dict(env_kwargs)
    if scenario == "random":
        kw.setdefault("random_kwargs", dict(random_kwargs))
    env = navigation_v0.parallel_env(scenario=scenario, **kw)
    if filtered:
        try:
            from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
        except ImportError as exc:
            raise RuntimeError("filter:* policies need dnmpc_gym.envs.wrappers.SafetyFilterWrapper, "
                               "which is not available in this checkout") from exc
        env = SafetyFilterWrapper(env, policy=forecast, **filter_config)
    return env


def run_episode(env: Any, policy: Any, seed: int, keep_trajectory: bool = False,
                options: dict[str, Any] | None = None) -> dict[str, Any]:
    """One episode ``env.reset(seed=seed)`` of ``policy`` (:func:`~dnmpc_gym.rollout.rollout`); its metrics.

    See the module docstring for the metrics; ``mpc_cost`` is the sum of the
    env's ``infos[agent]["mpc_cost"]``.
    """
    ep = rollout(env, policy, seed=seed, options=options)
    filtered = ep.interventions is not None
    out: dict[str, Any] = {
        "seed": seed,
        "success": float(ep.success),
        "violated": float(any(ep.violated.values())),
        **{f"violated_{s}": float(ep.violated[s]) for s in SPECS},
        "return": ep.total_return,
        "mpc_cost": ep.total_mpc_cost,
        "time_to_goal": ep.success_time if ep.success_time is not None else math.nan,
        "interventions": float(np.mean(ep.interventions)) if filtered and ep.length else math.nan,
        "correction": float(np.mean(ep.corrections)) if filtered and ep.length else math.nan,
        "compute_ms": float(np.mean(ep.policy_ms) + (np.mean(ep.filter_ms) if filtered else 0.0)),
        "policy_ms": float(np.mean(ep.policy_ms)),
        "filter_ms": float(np.mean(ep.filter_ms)) if filtered else math.nan,
        "length": ep.length,
        "min_clearance": ep.min_clearance,
        "final_position_error": float(np.mean(ep.position_error[-1])),
    }
    if keep_trajectory:
        out["trajectory"] = ep.positions.tolist()
    return out


def summarise(episodes: list[dict[str, Any]], seed: int = 0) -> dict[str, dict[str, float]]:
    """Per-metric ``{"value", "low", "high", "n"}`` over a list of episode dicts."""
    summary = {}
    for key in RATE_METRICS:
        summary[key] = rate_summary([e[key] for e in episodes])
    for key in MEAN_METRICS:
        summary[key] = mean_summary([e[key] for e in episodes], seed=seed)
    return summary


def _fmt(metric: str, s: dict[str, float]) -> str:
    v, lo, hi = s["value"], s["low"], s["high"]
    if not np.isfinite(v):
        return "–"
    if metric in RATE_METRICS:
        return f"{100 * v:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}]"
    if metric == "interventions":
        return f"{100 * v:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]" if np.isfinite(lo) else f"{100 * v:.1f} %"

    def g(x: float) -> str:
        return f"{x:.3g}" if np.isfinite(x) else "?"

    return f"{g(v)} [{g(lo)}, {g(hi)}]" if np.isfinite(lo) else g(v)


def write_tables(rows: list[dict[str, Any]], out: Path, header_note: str = "") -> None:
    """``summary.md`` and ``summary.csv`` from summary rows ``{"scenario", "policy", "episodes", "summary"}``."""
    metrics = [*RATE_METRICS, *MEAN_METRICS]
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scenario", "policy", "episodes", *[f"{m}{suf}" for m in metrics for suf in ("", "_low", "_high")]])
        for r in rows:
            vals = []
            for m in metrics:
                s = r["summary"][m]
                vals += [s["value"], s["low"], s["high"]]
            w.writerow([r["scenario"], r["policy"], r["episodes"], *vals])
    shown = ["success", "violated", "violated_agents", "violated_neighbours", "violated_obstacles",
             "violated_boundary", "return", "mpc_cost", "time_to_goal", "final_position_error", "interventions",
             "correction", "compute_ms"]
    lines = []
    if header_note:
        lines += [header_note, ""]
    lines.append("| scenario | policy | n | " + " | ".join(_LABELS[m] for m in shown) + " |")
    lines.append("|" + "---|" * (3 + len(shown)))
    for r in rows:
        lines.append(f"| {r['scenario']} | `{r['policy']}` | {r['episodes']} | "
                     + " | ".join(_fmt(m, r["summary"][m]) for m in shown) + " |")
    lines += ["", "Rates: Wilson score 95 % CI; means: BCa bootstrap 95 % CI (scipy.stats.bootstrap, "
              "9999 resamples). Return and MPC cost are team sums over agents and steps; time to goal "
              "over successful episodes only; '–' = not applicable."]
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def evaluate(
    policies: list[str],
    scenarios: list[str],
    episodes: int = 100,
    seed: int = 0,
    out: str | Path = "results/eval",
    env_kwargs: dict[str, Any] | None = None,
    random_kwargs: dict[str, Any] | None = None,
    filter_config: dict[str, Any] | None = None,
    dnmpc_config: dict[str, Any] | None = None,
    action_limit: float | None = 4.0,
    plots: bool = True,
    verbose: bool = True,
    filter_forecast: bool = True,
) -> dict[str, Any]:
    """Run every policy on every scenario; write tables, ``results.json`` and plots to ``out``.

    ``filter_forecast``: give ``filter:`` runs of forecastable policies (:func:`forecastable`) to
    the filter (see the module docstring). Returns the content of ``results.json``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = dict(env_kwargs or {})
    random_kwargs = dict(random_kwargs or {"n_agents": 3, "n_obstacles": 2})
    filter_config = dict(filter_config or {})
    rows: list[dict[str, Any]] = []
    all_episodes: list[dict[str, Any]] = []
    trajectories: dict[str, dict[str, Any]] = {}
    for scenario in scenarios:
        trajectories[scenario] = {}
        for spec in policies:
            filtered = spec.startswith("filter:")
            inner = spec[len("filter:"):] if filtered else spec
            policy = make_policy(inner, action_limit=action_limit, dnmpc_config=dnmpc_config)
            forecast = policy if filtered and filter_forecast and forecastable(policy) else None
            env = _make_env(scenario, filtered, env_kwargs, random_kwargs, filter_config, forecast)
            t0 = time.time()
            eps = []
            for i in range(episodes):
                ep = run_episode(env, policy, seed + i, keep_trajectory=(i == 0))
                if i == 0:
                    trajectories[scenario][spec] = {"trajectory": ep.pop("trajectory"),
                                                    "scenario": env.unwrapped.scenario.to_dict()}
                eps.append(ep)
                all_episodes.append({"scenario": scenario, "policy": spec, "episode": i, **ep})
            env.close()
            summ = summarise(eps, seed=seed)
            rows.append({"scenario": scenario, "policy": spec, "episodes": episodes, "summary": summ,
                         "wall_time_s": time.time() - t0, "policy_stats": _jsonable(policy.stats())})
            if verbose:
                print(f"[{scenario}] {spec}: success {_fmt('success', summ['success'])}, "
                      f"violations {_fmt('violated', summ['violated'])}, "
                      f"MPC cost {_fmt('mpc_cost', summ['mpc_cost'])} ({time.time() - t0:.1f} s)")
    note = (f"Episodes: `env.reset(seed={seed} + i)`, i < {episodes}, identical for every policy. "
            f"env_kwargs={json.dumps(env_kwargs)}; RL/random action box capped at {action_limit}.")
    write_tables(rows, out, header_note=note)
    result = {
        "config": {"policies": policies, "scenarios": scenarios, "episodes": episodes, "seed": seed,
                   "env_kwargs": env_kwargs, "random_kwargs": random_kwargs, "filter_config": filter_config,
                   "dnmpc_config": dnmpc_config or {}, "action_limit": action_limit,
                   "filter_forecast": filter_forecast},
        "ci_method": {"rates": "Wilson score interval, 95 %",
                      "means": "BCa bootstrap (scipy.stats.bootstrap, 9999 resamples, seeded), 95 %"},
        "summary": rows,
        "episodes": all_episodes,
    }
    (out / "results.json").write_text(json.dumps(_jsonable(result), indent=1))
    (out / "trajectories.json").write_text(json.dumps(_jsonable(trajectories)))
    if plots:
        _plots(rows, trajectories, policies, out)
    return result


def _plots(rows: list[dict[str, Any]], trajectories: dict[str, dict[str, Any]], policies: list[str],
           out: Path) -> None:
    from dnmpc_gym.training import plots as P

    P.plot_rates(rows, out / "rates.png")
    for scenario, trajs in trajectories.items():
        if trajs:
            P.plot_trajectories(trajs, out / f"trajectories_{scenario}.png", title=scenario)
    runs = {}
    for spec in policies:
        inner = spec.split("filter:", 1)[-1]
        kind, _, path = inner.partition(":")
        if kind in ("ppo", "sac") and path:
            p = Path(path)
            run_dir = p if p.is_dir() else p.parent
            if run_dir.name == "checkpoints":
                run_dir = run_dir.parent
            if (run_dir / "episodes.csv").exists():
                runs[inner] = run_dir
    if runs:
        P.plot_learning_curves(runs, out / "learning_curves.png")


def merge_results(dirs: list[str | Path], out: str | Path, plots: bool = True) -> dict[str, Any]:
    """Re-tabulate several ``evaluate`` output directories as one (no episode is re-run).

    Episodes are grouped by (scenario, policy) in the order first seen; a
    (scenario, policy) pair present in two directories is an error (the
    episodes would not be the same seeded set).
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    results = [json.loads((Path(d) / "results.json").read_text()) for d in dirs]
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    origin: dict[tuple[str, str], str] = {}
    rows_by_key: dict[tuple[str, str], dict[str, Any]] = {}
    trajectories: dict[str, dict[str, Any]] = {}
    for d, res in zip(dirs, results, strict=True):
        for row in res["summary"]:
            key = (row["scenario"], row["policy"])
            if key in origin:
                raise ValueError(f"{key} is in both {origin[key]} and {d}")
            origin[key] = str(d)
            rows_by_key[key] = row
            groups[key] = []
        for ep in res["episodes"]:
            groups[(ep["scenario"], ep["policy"])].append(
                {k: (math.nan if v is None else v) for k, v in ep.items()})
        tpath = Path(d) / "trajectories.json"
        if tpath.exists():
            for scenario, trajs in json.loads(tpath.read_text()).items():
                trajectories.setdefault(scenario, {}).update(trajs)
    seed = int(results[0]["config"]["seed"])
    rows = []
    for key, eps in groups.items():
        row = dict(rows_by_key[key])
        row["summary"] = summarise(eps, seed=seed)
        row["source"] = origin[key]
        rows.append(row)
    configs = [r["config"] for r in results]
    note = (f"Merged from {', '.join(str(d) for d in dirs)}; episodes `env.reset(seed={seed} + i)`, "
            f"i < {max(r['episodes'] for r in rows)}, identical for every policy of a scenario.")
    write_tables(rows, out, header_note=note)
    merged = {"config": {"merged_from": [str(d) for d in dirs], "configs": configs},
              "ci_method": results[0]["ci_method"], "summary": rows,
              "episodes": [e for res in results for e in res["episodes"]]}
    (out / "results.json").write_text(json.dumps(_jsonable(merged), indent=1))
    (out / "trajectories.json").write_text(json.dumps(_jsonable(trajectories)))
    if plots:
        _plots(rows, trajectories, [r["policy"] for r in rows], out)
    return merged


