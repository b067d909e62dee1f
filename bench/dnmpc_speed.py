"""DNMPC speed: the paper's 10 s closed loop, per-solve times, build time, and scaling in N.

Usage: python bench/dnmpc_speed.py [--repeats 5] [--scaling-steps 40]

Prints, for each solver option (sqp = CasADi sqpmethod + qpOASES, ipopt):
the wall time of the whole 10 s closed loop of the paper scenario in
navigation_v0 (env stepping included; median over repeats), the speed-up
against the paper's 1340 s, the per-agent solve median / p99 / max, solver
failures and fallbacks, and the build time of all agents' solvers.

Then scaling: random scenarios with N = 3, 10, 20 agents (the same generator
as the tests), the per-agent solve time and the agents held in each FHOCP,
showing that an agent's cost depends on the agents in its range, not on N.
Never asserts on time: figures only (recorded in BENCHMARKS.md).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.reproduce import run_closed_loop, summarise
from dnmpc_gym.scenarios import PAPER_CONSTANTS


def paper_loop(solver: str, repeats: int) -> None:
    sc = scenarios.paper()
    walls, builds, res = [], [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        ctrl = DNMPC(sc, solver=solver)
        builds.append(time.perf_counter() - t0)
        run = run_closed_loop(sc, ctrl, seed=0)
        walls.append(run["wall_time_s"])
        res = summarise(sc, run, ctrl)
        st = ctrl.stats()
    wall = float(np.median(walls))
    print(f"{solver:6s} closed loop 10 s: median {wall:.3f} s (min {min(walls):.3f}, max {max(walls):.3f}) over {repeats}; "
          f"{PAPER_CONSTANTS['wall_time_s'] / wall:,.0f}x faster than the paper's 1340 s")
    print(f"       per-agent solve: median {st['median_ms']:.3f} ms, p99 {st['p99_ms']:.3f} ms, max {st['max_ms']:.2f} ms, "
          f"{st['solves']} solves, failures {st['failures']}, fallbacks {st['fallbacks']}")
    print(f"       build (3 solvers, incl. certificate and guidance): median {np.median(builds):.3f} s; "
          f"solver build alone {st['build_s']:.3f} s; violations {sum(res['violations'].values())}, "
          f"max final error {max(res['final_position_error'].values()):.3f} m")


def scaling(steps: int) -> None:
    print(f"\nscaling (random scenarios, {steps} control periods, sqp):")
    print(f"{'N':>4} {'agents in FHOCP (mean)':>24} {'solve median ms':>16} {'solve p99 ms':>13} {'ms per period':>14}")
    for n in (3, 10, 20):
        sc = scenarios.random(n, 3, seed=1)
        ctrl = DNMPC(sc)
        from dnmpc_gym.envs import navigation_v0

        env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
        env.reset(seed=1)
        held, per_step = [], []
        for _ in range(steps):
            t0 = time.perf_counter()
            actions = ctrl.act(env.state(), env.t)
            per_step.append(time.perf_counter() - t0)
            held.extend(len(i["in_problem"]) for i in ctrl.last_info.values())
            env.step(actions)
            if not env.agents:
                break
        st = ctrl.stats()
        print(f"{n:>4} {np.mean(held):>24.2f} {st['median_ms']:>16.3f} {st['p99_ms']:>13.3f} {1e3 * np.median(per_step):>14.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scaling-steps", type=int, default=40)
    ap.add_argument("--solvers", default="sqp,ipopt")
    args = ap.parse_args()
    for solver in args.solvers.split(","):
        paper_loop(solver, args.repeats)
    scaling(args.scaling_steps)


if __name__ == "__main__":
    main()
