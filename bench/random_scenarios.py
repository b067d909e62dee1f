"""DNMPC on the seeded random scenarios: success rate, violations, failures per seed.

Usage: python bench/random_scenarios.py [--seeds 50] [--out results/random]

Scenarios: ``dnmpc_gym.scenarios.random(N, L, seed)`` with N = 3 + seed % 4
(3..6 agents), L = 2 + seed % 3 (2..4 obstacles), the ball disturbance on.
An episode succeeds when every agent is within the goal tolerance (0.1 m)
with no violation of any spec at any sub-step before the scenario's duration.
Prints one line per seed and a summary; every deadlock or failure is listed
with its seed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.reproduce import _jsonable, run_closed_loop, summarise


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--solver", default="sqp")
    ap.add_argument("--out", default=None)
    args = ap.parse_args()
    rows = []
    for seed in range(args.first_seed, args.first_seed + args.seeds):
        n, L = 3 + seed % 4, 2 + seed % 3
        sc = scenarios.random(n, L, seed)
        t0 = time.perf_counter()
        ctrl = DNMPC(sc, solver=args.solver)
        run = run_closed_loop(sc, ctrl, seed=seed, full_duration=False)
        res = summarise(sc, run, ctrl)
        viol = sum(res["violations"].values())
        worst = max(res["final_position_error"].values())
        row = {"seed": seed, "n_agents": n, "n_obstacles": L, "success": res["success"], "violations": viol,
               "sim_time_s": res["sim_time_s"], "max_final_error_m": worst, "failures": res["solver"]["failures"],
               "fallbacks": res["solver"]["fallbacks"], "median_ms": res["solver"]["median_ms"],
               "wall_s": time.perf_counter() - t0}
        rows.append(row)
        print(json.dumps(_jsonable(row)), flush=True)
    ok = [r for r in rows if r["success"]]
    print(f"\nsuccess {len(ok)}/{len(rows)} = {len(ok) / len(rows):.0%}; "
          f"episodes with a violation: {sum(r['violations'] > 0 for r in rows)}; "
          f"solver failures: {sum(r['failures'] for r in rows)}; "
          f"median solve {np.median([r['median_ms'] for r in rows]):.3f} ms")
    for r in rows:
        if not r["success"]:
            kind = "violation" if r["violations"] else "deadlock/timeout"
            print(f"  seed {r['seed']} (N={r['n_agents']}, L={r['n_obstacles']}): {kind}, "
                  f"max final error {r['max_final_error_m']:.2f} m, failures {r['failures']}")
    if args.out:
        Path(args.out).mkdir(parents=True, exist_ok=True)
        (Path(args.out) / "random_scenarios.json").write_text(json.dumps(_jsonable(rows), indent=2))


if __name__ == "__main__":
    main()
