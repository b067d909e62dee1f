"""The continuous-time check alone, per copy and period, on periods captured from vector_env runs.

Usage::

    python bench/continuous_kernel.py                 # paper (any / no-term), random(10, 2)
    python bench/continuous_kernel.py --repeats 30    # more repetitions on a loaded machine

Each case steps ``navigation_v0.vector_env`` (``--copies`` copies, ``--steps`` steps) with random actions
drawn as in ``bench/vector_speed.py`` (uniform in 1.1x the input bound, projected) and keeps every
period's sub-step states, inputs, disturbances, start times and geometry; then
``BatchChecker.check`` (the compiled path) decides all of them in one call, ``--repeats`` times, and
the best time per copy-period is printed with the number of violated (agent, spec) pairs per copy.
Process CPU time (``time.process_time``). To compare two versions of the check, run this script on
each checkout in turn on the same machine: the captured periods are the same (same seeds).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.continuous import BatchChecker


def capture(sc, copies: int, steps: int, terminate_on) -> tuple:
    venv = navigation_v0.vector_env(num_envs=copies, scenario=sc, terminate_on=terminate_on)
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    hi = venv.single_action_space.high
    e = venv.engine
    parts = []
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (copies, venv.num_agents, hi.size)) * hi * 1.1)
        parts.append((e.traj.copy(), e.U.copy(), e.W.copy(), e._t0.copy(), e.params.offset.copy(),
                      e.params.targets.copy()))
    cat = [np.ascontiguousarray(np.concatenate([p[k] for p in parts])) for k in range(6)]
    return e, cat


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--copies", type=int, default=256)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=10)
    args = ap.parse_args()
    cases = [("paper", scenarios.paper(), "any"), ("paper, no-term", scenarios.paper(), None),
             ("random(10, 2)", scenarios.random(10, 2, seed=0), "any")]
    for name, sc, term in cases:
        e, (traj, U, W, t0, offset, targets) = capture(sc, args.copies, args.steps, term)
        c = e._continuous
        chk = BatchChecker(sc.dynamics, c.layout, c.xo, c.uo, backend="numba")
        J, N = traj.shape[0], e.N
        out = (np.empty((J, 4, N)), np.empty((J, 4, N), np.int64), np.empty((J, 4, N)),
               np.empty((J, 4, N), np.int64))
        run = (np.arange(J), traj, U, W, e.dt, t0, offset, targets, *out)
        chk.check(*run)
        best = np.inf
        for _ in range(args.repeats):
            t = time.process_time()
            chk.check(*run)
            best = min(best, time.process_time() - t)
        print(f"{name:16} {best / J * 1e6:6.2f} us per copy-period ({J} periods, "
              f"{(out[0] <= 0).sum() / J:.2f} violated (agent, spec) per copy)", flush=True)


if __name__ == "__main__":
    main()
