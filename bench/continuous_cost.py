"""Cost of the continuous-time spec check against the env step, measured in the same run.

Usage::

    python bench/continuous_cost.py            # paper, random(10, 2), vector env of the paper (B = 64)

For each case, two envs with the same scenario and actions: one as shipped
(specs decided over the continuous period), one with the continuous check
switched off (sub-step check only; ``engine._continuous = None``, for this
measurement only). Two action streams: ``goal`` (a proportional go-to-goal
input, about 1 m/s, no violation) and ``random`` (``action_space.sample() *
0.2``, with contacts, which adds the first-violation search). Reports the
best of 7 repetitions of: the env step with and without the continuous
check, and the continuous check call alone (``BatchChecker.check`` on the
last period), as a share of the step. Times are process CPU time
(``time.process_time``), steadier than wall time on a shared machine; the
ratios are what to compare.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.envs import navigation_v0


def goal_actions(env: Any) -> dict[str, np.ndarray]:
    """A smooth input toward each agent's goal (unicycle: heading error -> omega), about 1 m/s."""
    sc = env.unwrapped.scenario
    out = {}
    x = np.asarray(env.state()[:-1])
    off = 0
    for a in sc.agents:
        nx = a.dynamics.state_dim
        xi = x[off : off + nx]
        off += nx
        d = a.goal[: sc.position_dim] - xi[: sc.position_dim]
        if a.dynamics.angle_indices:
            err = (np.arctan2(d[1], d[0]) - xi[2] + np.pi) % (2 * np.pi) - np.pi
            out[a.name] = np.array([min(1.0, float(np.linalg.norm(d))) * np.cos(err), 2.0 * err])
        else:
            out[a.name] = d / max(1.0, float(np.linalg.norm(d)))
    return {k: v for k, v in out.items() if k in env.agents}


def measure(label: str, make: Any, policy: str, steps: int = 300, reps: int = 7) -> None:
    envs = {}
    for mode in ("continuous", "sub-step"):
        env = make()
        env.reset(seed=0)
        if mode == "sub-step":
            env.engine._continuous = None
        envs[mode] = env
    ref = envs["continuous"]
    vector = hasattr(ref, "num_envs")
    best = {"continuous": np.inf, "sub-step": np.inf, "check": np.inf}
    for _ in range(reps):
        for mode, env in envs.items():
            env.reset(seed=0)
            if vector:
                acts = [env.action_space.sample() * 0.2 for _ in range(steps)]
            t0 = time.process_time()
            for k in range(steps):
                if vector:
                    env.step(acts[k])
                elif policy == "goal":
                    env.step(goal_actions(env))
                else:
                    env.step({a: env.action_space(a).sample() * 0.2 for a in env.agents})
                if not vector and not env.agents:
                    env.reset(seed=0)
            best[mode] = min(best[mode], (time.process_time() - t0) / steps * 1e6)
        eng = ref.engine
        c, pt, g = eng._continuous, eng.params, eng.geo
        idx = np.arange(eng.B)
        t0s = eng.t.copy()
        t0 = time.process_time()
        for _ in range(steps):
            c.check(idx, eng.traj, eng.U, eng.W, eng.dt, t0s, pt.offset, pt.targets, g.clearance, g.other,
                    g.violation_time, g.first_substep)
        best["check"] = min(best["check"], (time.process_time() - t0) / steps * 1e6)
    print(f"{label:28} {policy:7} step {best['continuous']:8.1f} us (sub-step check only {best['sub-step']:8.1f} us, "
          f"{best['continuous'] / best['sub-step'] - 1:+6.1%}); continuous check {best['check']:7.1f} us "
          f"= {best['check'] / best['continuous']:5.1%} of the step")


def main() -> None:
    paper = scenarios.paper()
    rnd = scenarios.random(10, 2, seed=0)
    for policy in ("goal", "random"):
        measure("paper (3 unicycles)", lambda: navigation_v0.parallel_env(scenario=paper, terminate_on=None), policy)
        measure("random(10, 2)", lambda: navigation_v0.parallel_env(scenario=rnd, terminate_on=None), policy)
    if hasattr(navigation_v0, "vector_env"):
        measure("vector_env paper B=64", lambda: navigation_v0.vector_env(num_envs=64, scenario=paper,
                                                                           terminate_on=None), "random", steps=60)


if __name__ == "__main__":
    main()
