"""Safety filter on uniformly random actions: violations, interventions, fallbacks, filter time.

Usage::

    python bench/safety_filter.py                       # the full run (BENCHMARKS.md, "Safety filter")
    python bench/safety_filter.py --paper-episodes 5 --seeds 4    # a quick look
    python bench/safety_filter.py --out results/safety_filter.json

Two scenario sets, disturbances on (each scenario's own model: the paper's
sinusoid ``0.1 sin(2t) [1, 1, 1]``; the ``ball`` model, ``w~ = 0.05``, on the
random ones):

* ``paper``: ``scenarios.paper()``, ``--paper-episodes`` episodes (env seeds
  0, 1, ...);
* ``random``: ``scenarios.random(N, L, seed)`` for each N in ``--agents``
  (default 3 4 5 6) and seeds 0 .. ``--seeds`` - 1 (default 50: 200
  episodes), ``L = 2 + seed % 3`` obstacles, env seed = scenario seed; one
  row per N. (``--mixed`` instead takes the 50 scenarios of
  ``bench/random_scenarios.py``, ``N = 3 + seed % 4``.)

Every episode runs ``navigation_v0`` with ``terminate_on=None`` (violations
are reported, they do not end the episode) for the scenario's full duration
(``duration / h`` steps: 100 for the paper, 20 + 2N seconds for the random
ones) unless ``--max-steps`` is given. The actions are
``env.action_space(agent).sample()`` (uniform in the box ``[-u~, u~]^m``;
the env projects the corners radially onto the ball ``||u|| <= u~``), the
action spaces being seeded by ``env.reset(seed)``, so the filtered and the
unfiltered run of an episode draw the same action sequence.

(a) filtered (``SafetyFilterWrapper`` with its defaults): violations at the
env's sub-step resolution (every entry of ``infos[agent]["violations"]``),
intervention rate, fallbacks; (b) the same actions unfiltered: the fraction
of episodes with a violation; (c) the filter's time per agent per step
(``filter_ms``: slot assembly, pass-through checks, solves, fallbacks and the
published plan) and of the projection alone (``solve_ms``).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.constraints import SAFETY_SPECS
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.infos import violated_specs
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper

SPECS = [s.value for s in SAFETY_SPECS]


def run_episode(env: Any, seed: int, filtered: bool) -> dict[str, Any]:
    """One episode of sampled actions; violation counts per spec and, if filtered, the filter's stats."""
    env.reset(seed=seed)
    per_spec = dict.fromkeys(SPECS, 0)
    agent_steps_violating = 0
    steps = 0
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        _, _, _, _, infos = env.step(actions)
        steps += 1
        for info in infos.values():
            specs = violated_specs(info)
            if specs:
                agent_steps_violating += 1
            for s in specs:
                per_spec[s] += 1
    out: dict[str, Any] = {"seed": seed, "steps": steps, "violations": sum(per_spec.values()),
                           "violations_per_spec": per_spec, "agent_steps_violating": agent_steps_violating}
    if filtered:
        sf = env.filter
        st = env.episode_stats()
        out.update(
            agent_steps=st["agent_steps"], interventions=st["interventions"],
            interventions_beyond_input_ball=st["interventions_beyond_input_ball"],
            pass_throughs=st["pass_throughs"], failures=st["failures"],
            level_1=st["fallbacks"]["level_1"], level_2=st["fallbacks"]["level_2"],
            corrections=list(sf.corrections), filter_ms=list(sf.filter_ms), solve_ms=list(sf.solve_ms),
            status_counts=st["status_counts"],
        )
    return out


def run_set(name: str, cases: list[tuple[Any, int]], max_steps: int | None) -> dict[str, Any]:
    """Filtered and unfiltered episodes for ``cases`` = [(scenario, env seed)]."""
    filtered, unfiltered = [], []
    build_s = 0.0
    t0 = time.perf_counter()
    cache: dict[int, Any] = {}
    for sc, seed in cases:
        kw = {"scenario": sc, "terminate_on": None, "max_steps": max_steps}
        key = id(sc)
        if key not in cache:
            tb = time.perf_counter()
            cache = {key: SafetyFilterWrapper(navigation_v0.parallel_env(**kw))}
            build_s += time.perf_counter() - tb
        ep = run_episode(cache[key], seed, filtered=True)
        ep["n_agents"] = sc.n_agents
        filtered.append(ep)
        raw = run_episode(navigation_v0.parallel_env(**kw), seed, filtered=False)
        unfiltered.append(raw)
        print(f"{name} seed {seed} N={sc.n_agents}: filtered {ep['violations']} violations, "
              f"{ep['interventions']}/{ep['agent_steps']} interventions, fallbacks {ep['level_1']}/{ep['level_2']}; "
              f"unfiltered {raw['violations']} violations", flush=True)
    wall = time.perf_counter() - t0
    fms = np.concatenate([e["filter_ms"] for e in filtered])
    sms = np.concatenate([e["solve_ms"] for e in filtered])
    corr = np.concatenate([e["corrections"] for e in filtered])
    agent_steps = sum(e["agent_steps"] for e in filtered)
    status: dict[str, int] = {}
    for e in filtered:
        for k, v in e["status_counts"].items():
            status[k] = status.get(k, 0) + v

    def spec_sum(eps: list[dict[str, Any]]) -> dict[str, int]:
        return {s: sum(e["violations_per_spec"][s] for e in eps) for s in SPECS}

    def spec_episodes(eps: list[dict[str, Any]]) -> dict[str, float]:
        return {s: sum(e["violations_per_spec"][s] > 0 for e in eps) / len(eps) for s in SPECS}

    return {
        "set": name,
        "episodes": len(filtered),
        "n_agents": sorted({e["n_agents"] for e in filtered}),
        "steps": sum(e["steps"] for e in filtered),
        "agent_steps": agent_steps,
        "filtered": {
            "violations": sum(e["violations"] for e in filtered),
            "violations_per_spec": spec_sum(filtered),
            "episodes_with_violation": sum(e["violations"] > 0 for e in filtered),
            "intervention_rate": sum(e["interventions"] for e in filtered) / agent_steps,
            "intervention_rate_beyond_input_ball": sum(e["interventions_beyond_input_ball"] for e in filtered)
            / agent_steps,
            "pass_through_rate": sum(e["pass_throughs"] for e in filtered) / agent_steps,
            "mean_correction": float(corr.mean()),
            "failed_solves": sum(e["failures"] for e in filtered),
            "fallback_level_1": sum(e["level_1"] for e in filtered),
            "fallback_level_2": sum(e["level_2"] for e in filtered),
            "episodes_with_level_2": sum(e["level_2"] > 0 for e in filtered),
            "status_counts": dict(sorted(status.items(), key=lambda kv: -kv[1])),
        },
        "unfiltered": {
            "violations": sum(e["violations"] for e in unfiltered),
            "violations_per_spec": spec_sum(unfiltered),
            "episodes_with_violation": sum(e["violations"] > 0 for e in unfiltered),
            "fraction_episodes_with_violation": sum(e["violations"] > 0 for e in unfiltered) / len(unfiltered),
            "fraction_episodes_per_spec": spec_episodes(unfiltered),
        },
        "timing": {
            "filter_ms_median": float(np.median(fms)),
            "filter_ms_p99": float(np.percentile(fms, 99)),
            "filter_ms_max": float(fms.max()),
            "solve_ms_median": float(np.median(sms)),
            "solve_ms_p99": float(np.percentile(sms, 99)),
            "build_s_total": build_s,
            "wall_s": wall,
        },
        "per_episode": [
            {k: v for k, v in e.items() if k not in ("corrections", "filter_ms", "solve_ms", "status_counts")}
            for e in filtered
        ],
    }


def _git_commit() -> str:
    try:
        return subprocess.check_output(["git", "rev-parse", "--short", "HEAD"], text=True,
                                       cwd=Path(__file__).parent).strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paper-episodes", type=int, default=100)
    ap.add_argument("--first-seed", type=int, default=0, help="first env / scenario seed")
    ap.add_argument("--seeds", type=int, default=50, help="random scenarios per N")
    ap.add_argument("--agents", type=int, nargs="+", default=[3, 4, 5, 6])
    ap.add_argument("--mixed", action="store_true", help="N = 3 + seed %% 4 instead of every N per seed")
    ap.add_argument("--max-steps", type=int, default=None, help="steps per episode (default: full duration)")
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    args = ap.parse_args()

    t0 = time.perf_counter()
    results = {
        "command": "python bench/safety_filter.py "
        + f"--paper-episodes {args.paper_episodes} --seeds {args.seeds} --agents {' '.join(map(str, args.agents))}"
        + (f" --first-seed {args.first_seed}" if args.first_seed else "") + (" --mixed" if args.mixed else "") + (f" --max-steps {args.max_steps}" if args.max_steps else ""),
        "commit": _git_commit(),
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                    "load_average_start": os.getloadavg()},
        "sets": [],
    }
    paper = scenarios.paper()
    if args.paper_episodes:
        results["sets"].append(run_set("paper", [(paper, s) for s in range(args.first_seed, args.first_seed + args.paper_episodes)],
                                       args.max_steps))
    if args.seeds and args.mixed:
        cases = [(scenarios.random(3 + s % 4, 2 + s % 3, s), s) for s in range(args.first_seed, args.first_seed + args.seeds)]
        results["sets"].append(run_set("random", cases, args.max_steps))
    elif args.seeds:
        for n in args.agents:
            cases = [(scenarios.random(n, 2 + s % 3, s), s) for s in range(args.first_seed, args.first_seed + args.seeds)]
            results["sets"].append(run_set(f"random N={n}", cases, args.max_steps))
    results["machine"]["load_average_end"] = os.getloadavg()
    results["wall_s"] = time.perf_counter() - t0

    print()
    print("| set | episodes | agent-steps | filtered: violations (episodes) | intervention rate "
          "(beyond input ball) | fallbacks L1 / L2 | unfiltered: episodes with a violation | "
          "filter ms median / p99 |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in results["sets"]:
        f, u, tm = r["filtered"], r["unfiltered"], r["timing"]
        print(f"| {r['set']} | {r['episodes']} | {r['agent_steps']} | "
              f"{f['violations']} ({f['episodes_with_violation']}) | {f['intervention_rate']:.1%} "
              f"({f['intervention_rate_beyond_input_ball']:.1%}) | {f['fallback_level_1']} / "
              f"{f['fallback_level_2']} | {u['episodes_with_violation']}/{r['episodes']} = "
              f"{u['fraction_episodes_with_violation']:.0%} | {tm['filter_ms_median']:.2f} / "
              f"{tm['filter_ms_p99']:.2f} |")
    for r in results["sets"]:
        print(f"\n{r['set']}: {json.dumps({k: r[k] for k in ('filtered', 'unfiltered', 'timing')}, indent=1)}")
    print(f"\ntotal wall time {results['wall_s']:.0f} s; load average {results['machine']['load_average_start']} "
          f"-> {results['machine']['load_average_end']}; commit {results['commit']}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=1))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
