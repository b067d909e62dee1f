"""DNMPC on seeded random scenarios, N = 2 to 10: success rate, violations, deadlocks per seed.

Usage::

    python bench/random_scenarios.py                 # 100 scenarios, seeds 20000..20099
    python bench/random_scenarios.py --quick         # 12 scenarios, for development
    python bench/random_scenarios.py --out results/random [--overwrite]
    python bench/random_scenarios.py --start 50 --scenarios 50    # the second half only
    python bench/random_scenarios.py --first-seed 40000 --workers 2   # fresh seeds, two processes

Scenario k (k = 0, 1, ...) is ``dnmpc_gym.scenarios.random(N, L, seed)`` with
``N = 2 + k % 9`` (2..10 agents), ``L = 1 + (k // 9) % 5`` (1..5 obstacles) and
``seed = first_seed + k``; the generator's ball disturbance is on and its
episode length fits the task: ``scenarios.random`` sets it to
``1.5 D / (0.175 u~) + 2 N + 10`` seconds (``D`` the distance between the start
and goal formations' centres, 0.175 u~ the guidance's formation speed), and
this bench does not change it. The seeds from 20000 were looked at while
fixing the deadlocks (20044, 20050, 20078, 20087); report a fresh range too
(``--first-seed 40000``). An episode succeeds
when every agent is within the goal tolerance (0.1 m) with no violation of any
spec at any sub-step before the scenario's duration. Prints one JSON line per
scenario and a summary; every failure is listed with its seed, and the
deadlock detections and guidance replans are counted.
"""

from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.jsonutil import jsonable
from dnmpc_gym.reproduce import run_closed_loop, summarise


def scenario_spec(k: int, first_seed: int) -> tuple[int, int, int]:
    """``(N, L, seed)`` of the k-th scenario."""
    return 2 + k % 9, 1 + (k // 9) % 5, first_seed + k


def run_one(k: int, first_seed: int, solver: str) -> dict:
    """One scenario's row (see the module docstring)."""
    n, L, seed = scenario_spec(k, first_seed)
    sc = scenarios.random(n, n_obstacles=L, seed=seed)
    t0 = time.perf_counter()
    ctrl = DNMPC(sc, solver=solver)
    run = run_closed_loop(sc, ctrl, seed=seed, full_duration=False)
    res = summarise(sc, run, ctrl)
    st = ctrl.stats()
    viol = sum(res["violations"].values())
    worst = max(res["final_position_error"].values())
    return {"k": k, "seed": seed, "n_agents": n, "n_obstacles": L, "success": res["success"], "violations": viol,
            "sim_time_s": res["sim_time_s"], "duration_s": sc.duration, "max_final_error_m": worst,
            "failures": st["failures"], "fallbacks": st["fallbacks"], "recoveries": st["recoveries"],
            "deadlocks": st["deadlocks"], "replans": len(st["replans"]), "parked_steps": st["parked_steps"],
            "verify_resolves": st["verify_resolves"], "unverified_rounds": st["unverified_rounds"],
            "median_ms": st["median_ms"], "wall_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenarios", type=int, default=100, help="how many scenarios (default 100)")
    ap.add_argument("--first-seed", type=int, default=20000)
    ap.add_argument("--start", type=int, default=0,
                    help="index k of the first scenario (to split a run over processes)")
    ap.add_argument("--quick", action="store_true", help="12 scenarios (N = 2..10 and three more)")
    ap.add_argument("--solver", default="sqp")
    ap.add_argument("--workers", type=int, default=1, help="processes (default 1)")
    ap.add_argument("--out", default=None, help="directory for random_scenarios.json")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing random_scenarios.json")
    args = ap.parse_args()
    if args.scenarios < 1:
        ap.error(f"--scenarios must be at least 1, got {args.scenarios}")
    out_file = Path(args.out) / "random_scenarios.json" if args.out else None
    if out_file is not None and out_file.exists() and not args.overwrite:
        ap.error(f"{out_file} exists; pass --overwrite to replace it")
    if args.workers < 1:
        ap.error(f"--workers must be at least 1, got {args.workers}")
    count = 12 if args.quick else args.scenarios
    ks = list(range(args.start, args.start + count))
    rows = []
    if args.workers == 1:
        for k in ks:
            rows.append(run_one(k, args.first_seed, args.solver))
            print(json.dumps(jsonable(rows[-1])), flush=True)
    else:
        with ProcessPoolExecutor(max_workers=args.workers) as pool:
            futures = [pool.submit(run_one, k, args.first_seed, args.solver) for k in ks]
            for fut in futures:  # printed in scenario order as they complete
                rows.append(fut.result())
                print(json.dumps(jsonable(rows[-1])), flush=True)
    ok = [r for r in rows if r["success"]]
    print(f"\nsuccess {len(ok)}/{len(rows)} = {len(ok) / len(rows):.1%}; "
          f"episodes with a violation: {sum(r['violations'] > 0 for r in rows)}; "
          f"solver failures: {sum(r['failures'] for r in rows)}; "
          f"recoveries: {sum(r['recoveries'] for r in rows)}; "
          f"episodes with a deadlock detected: {sum(r['deadlocks'] > 0 for r in rows)}; "
          f"median solve {np.median([r['median_ms'] for r in rows]):.3f} ms")
    for r in rows:
        if not r["success"]:
            kind = "violation" if r["violations"] else "deadlock/timeout"
            print(f"  seed {r['seed']} (N={r['n_agents']}, L={r['n_obstacles']}): {kind}, "
                  f"max final error {r['max_final_error_m']:.2f} m after {r['sim_time_s']:.1f} s, "
                  f"failures {r['failures']}, replans {r['replans']}")
    if out_file is not None:
        out_file.parent.mkdir(parents=True, exist_ok=True)
        out_file.write_text(json.dumps(jsonable(rows), indent=2))


if __name__ == "__main__":
    main()
