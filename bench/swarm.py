"""Swarm scale: the DNMPC, the safety filter and the env at N = 10 to 500 (prints figures, never asserts).

    python bench/swarm.py            # N = 10, 50, 100, 200; 60 periods per episode
    python bench/swarm.py --quick    # N = 10, 50, 100; 15 periods
    python bench/swarm.py --periods 0   # whole episodes (long: random(N) runs 20 + 2 N seconds)

DNMPC on ``scenarios.random(N, 3, seed=5353)`` (the issue's case): build time
(the constructor: certificate, guidance, the FHOCPs needed at t = 0; slot classes
first needed later are timed separately as ``lazy``), mean solver ms per agent
per period, mean wall ms of ``act()`` per agent per period (solver plus the
coordinator's Python), violations counted by the env at every sub-step, the
final position errors and whether every agent arrived. The colouring scheme is
timed next to the round robin at N = 100. The safety filter runs on random
actions at N = 100. The env step (``parallel_env``, random actions) is timed
at N = 100 and 500 on ``swarms.formation_swap`` next to mpe2's
``simple_spread_v4`` at N = 100 in the same run. Ratios against a peer in the
same run are the figures to compare across machines.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.pair_check import all_pairs_agent_clearances, swept_agent_clearances


def _final_errors(sc, ctrl, state) -> np.ndarray:
    xs = ctrl.split_state(state)
    return np.array([np.linalg.norm(x[: sc.position_dim] - a.goal_position) for x, a in zip(xs, sc.agents, strict=True)])


def run_dnmpc(sc, periods: int, scheme: str = "round_robin", seed: int = 0) -> dict:
    t0 = time.perf_counter()
    ctrl = DNMPC(sc, scheme=scheme)
    build = time.perf_counter() - t0
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=seed)
    ctrl.reset()
    steps, act_s = 0, 0.0
    while env.agents and (periods <= 0 or steps < periods):
        t0 = time.perf_counter()
        actions = ctrl.act(env.state(), env.t)
        act_s += time.perf_counter() - t0
        env.step(actions)
        steps += 1
    err = _final_errors(sc, ctrl, env.state())
    st = ctrl.stats()
    N = sc.n_agents
    return {
        "N": N, "scheme": scheme, "build_s": build, "ocp_build_s": ctrl.build_s, "guidance_s": ctrl.guidance_s,
        "lazy_build_s": ctrl.lazy_build_s, "structures": ctrl.n_structures, "slots": ctrl.slots,
        "periods": steps, "solve_ms_per_agent": float(np.mean(ctrl.solve_ms)),
        "act_ms_per_agent": act_s * 1e3 / max(steps * N, 1), "violations": sum(env.episode_violations.values()),
        "failures": st["failures"], "fallbacks": st["fallbacks"], "slot_overflows": st["slot_overflows"],
        "arrived": int(np.sum(err <= sc.goal_tolerance)), "mean_final_error_m": float(err.mean()),
        "max_final_error_m": float(err.max()),
    }


def run_filter(sc, periods: int, seed: int = 0) -> dict:
    t0 = time.perf_counter()
    sf = SafetyFilter(sc)
    build = time.perf_counter() - t0
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=seed)
    sf.reset()
    rng = np.random.default_rng(seed)
    steps = 0
    while env.agents and steps < periods:
        proposed = {a: rng.uniform(-1, 1, 2) * sc.agent(a).input_bound for a in env.agents}
        env.step(sf.filter(env.state(), env.t, proposed))
        steps += 1
    st = sf.stats()
    return {"N": sc.n_agents, "build_s": build, "periods": steps, "violations": sum(env.episode_violations.values()),
            "filter_median_ms": st["filter_median_ms"], "filter_p99_ms": st["filter_p99_ms"],
            "intervention_rate": st["intervention_rate"], "fallbacks": st["fallbacks"]}


def time_env(env, steps: int, seed: int = 0) -> float:
    env.reset(seed=seed)
    for a in env.agents:
        env.action_space(a).seed(seed)
    acts = [{a: env.action_space(a).sample() for a in env.agents} for _ in range(steps)]
    t0 = time.perf_counter()
    for k in range(steps):
        if not env.agents:
            env.reset(seed=seed + k)
        env.step({a: acts[k][a] for a in env.agents})
    return (time.perf_counter() - t0) * 1e3 / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 10, 50, 100 and 15 periods")
    parser.add_argument("--periods", type=int, default=None, help="periods per DNMPC episode (0: whole episodes)")
    args = parser.parse_args()
    sizes = [10, 50, 100] if args.quick else [10, 50, 100, 200]
    periods = args.periods if args.periods is not None else (15 if args.quick else 60)

    print(f"DNMPC on scenarios.random(N, 3, seed=5353), round robin, {periods or 'all'} periods")
    rows = []
    for N in sizes:
        sc = scenarios.random(N, 3, seed=5353)
        r = run_dnmpc(sc, periods)
        rows.append(r)
        print(f"  N={N:4d} build {r['build_s']:.2f} s (FHOCPs {r['ocp_build_s']:.2f}, guidance {r['guidance_s']:.2f}, "
              f"lazy {r['lazy_build_s']:.2f}; {r['structures']} structures, slots {r['slots']}) | "
              f"{r['periods']} periods: solve {r['solve_ms_per_agent']:.3f} ms/agent, act {r['act_ms_per_agent']:.3f} "
              f"ms/agent | violations {r['violations']} failures {r['failures']} fallbacks {r['fallbacks']} | "
              f"arrived {r['arrived']}/{N}, final error mean {r['mean_final_error_m']:.2f} m, "
              f"max {r['max_final_error_m']:.2f} m", flush=True)
    base = rows[0]
    print("\n  per-agent cost against N (ratios to N = 10 in this run)")
    print("  | N | build s | build / N=10 | solve ms/agent | / N=10 | act ms/agent | / N=10 |")
    print("  |---|---|---|---|---|---|---|")
    for r in rows:
        print(f"  | {r['N']} | {r['build_s']:.2f} | {r['build_s'] / base['build_s']:.2f} | "
              f"{r['solve_ms_per_agent']:.3f} | {r['solve_ms_per_agent'] / base['solve_ms_per_agent']:.2f} | "
              f"{r['act_ms_per_agent']:.3f} | {r['act_ms_per_agent'] / base['act_ms_per_agent']:.2f} |")

    sc = scenarios.random(100, 3, seed=5353)
    col = run_dnmpc(sc, periods, scheme="colouring")
    rr = next(r for r in rows if r["N"] == 100)
    print(f"\n  N=100 colouring scheme: act {col['act_ms_per_agent']:.3f} ms/agent "
          f"({col['act_ms_per_agent'] / rr['act_ms_per_agent']:.2f} x round robin), violations {col['violations']}, "
          f"arrived {col['arrived']}/100", flush=True)

    f = run_filter(sc, 15 if args.quick else 40)
    print(f"\nSafety filter, random actions, N=100, {f['periods']} steps: violations {f['violations']}, "
          f"median {f['filter_median_ms']:.3f} ms/agent/step (p99 {f['filter_p99_ms']:.2f}), build {f['build_s']:.2f} s, "
          f"interventions {f['intervention_rate']:.2f}, fallbacks {f['fallbacks']}", flush=True)

    from mpe2 import simple_spread_v4

    steps = 20 if args.quick else 50
    mpe = time_env(simple_spread_v4.parallel_env(N=100, max_cycles=10_000), steps)
    print(f"\nEnv step, random actions ({steps} steps):")
    print(f"  mpe2 simple_spread_v4 N=100: {mpe:.2f} ms/step")
    for N in (100, 500):
        ms = time_env(navigation_v0.parallel_env(scenario=swarms.formation_swap(N, seed=0), terminate_on=None), steps)
        print(f"  navigation_v0 formation_swap N={N}: {ms:.2f} ms/step ({ms / mpe:.2f} x mpe2 at N=100)")

    print("\nAgent-pair check of one period (10 sub-steps), k-d tree vs all pairs (same result):")
    rng = np.random.default_rng(0)
    for N in (100, 500):
        sc = swarms.formation_swap(N, seed=0)
        cs = sc.constraint_set()
        P = sc.start_positions()[None] + rng.normal(scale=0.05, size=(10, N, 2)).cumsum(axis=0)
        reps = 20
        t0 = time.perf_counter()
        for _ in range(reps):
            fast = swept_agent_clearances(P, cs.radii)
        t_fast = (time.perf_counter() - t0) * 1e3 / reps
        t0 = time.perf_counter()
        for _ in range(reps):
            ref = all_pairs_agent_clearances(cs, P)
        t_ref = (time.perf_counter() - t0) * 1e3 / reps
        same = all(np.array_equal(a, b) for a, b in zip(fast, ref, strict=True))
        print(f"  N={N}: k-d tree {t_fast:.2f} ms, all pairs {t_ref:.2f} ms ({t_ref / t_fast:.1f} x), equal: {same}")


if __name__ == "__main__":
    main()
