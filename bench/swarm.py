"""Swarm scale: the DNMPC, the safety filter and the env at N = 10 to 500 (prints figures, never asserts).

    python bench/swarm.py                      # N = 10, 50, 100, 200; 60 periods per DNMPC episode
    python bench/swarm.py --quick              # N = 10, 50, 100; 15 periods
    python bench/swarm.py --periods 0 --sizes 10 50 100 --only dnmpc   # whole DNMPC episodes
    python bench/swarm.py --scenario crossing_flows --periods 0 --sizes 50 --only dnmpc
    python bench/swarm.py --scenario obstacle_field --periods 0 --sizes 50 100 200 --only dnmpc --peer-all-rows
    python bench/swarm.py --only build --scenario obstacle_field --seeds 0 1 2   # the build alone, several seeds

DNMPC on ``scenarios.random(N, 3, seed=5353)`` (the issue's case) or a swarm
generator (seed 0): build time (the constructor: certificate, guidance, the
FHOCPs needed at t = 0; slot classes first needed later are timed separately as
``lazy``), solver ms per agent per period (every solve of the period summed:
the FHOCP, re-solves and the recovery problem, over N agents; its recovery
share is timed by wrapping ``RecoveryOCP.solve``), the mean wall ms of
``act()`` per agent per period (solver plus the coordinator's Python),
violations counted by the env in continuous time, the final position errors
and how many agents arrived. A whole episode ends when every agent has
arrived (the env's success) or at the scenario's duration. The colouring
scheme is timed next to the round robin at N = 100. The safety filter runs on
random actions at N = 100 (N = 10 the peer): the median per agent and step of the
filter's own wall timer (``filter_ms``) and of the CPU time of the same calls. The env step (``parallel_env``, random actions) is
timed at N = 100 and 500 on ``swarms.formation_swap`` next to mpe2's
``simple_spread_v4`` at N = 100 in the same run, with the engine's broad phase (the default from N = 40)
and over all agent pairs (the same results); then the engine step alone by N, both ways (where the
broad phase starts paying); the generators at N = 500.
``--only build`` times the constructor alone (process CPU seconds, the guidance's share, its mode) at
every size for every seed of ``--seeds`` and prints the ratio to the first size of the same seed in the
same run (the issue's "within 2x of the build at N = 10"); on every family with ``--scenario all``.
``--peer-all-rows`` also runs every size with ``obstacle_rows="all", neighbour_rows="all"`` (every
obstacle's rows and a keep-in row in every slot: the FHOCP before the row selection) and prints the
ratio of the solve CPU time, row selection / all rows, in the same run.
Ratios against a peer in the same run are the figures to compare across machines.
Next to every wall time the process CPU time (``time.process_time``) is printed: on a
loaded machine the wall times are several times the CPU times and the CPU figures are
the ones to compare (``--progress K`` prints running figures every K periods, for
whole episodes that may not finish).
"""

from __future__ import annotations

import argparse
import gc
import os
import time

import numpy as np

from dnmpc_gym import scenarios, swarms
from dnmpc_gym.controllers import DNMPC, SafetyFilter
from dnmpc_gym.controllers.ocp import AgentOCP
from dnmpc_gym.controllers.recovery import RecoveryOCP
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.pair_check import all_pairs_agent_clearances, swept_agent_clearances


def _final_errors(sc, ctrl, state) -> np.ndarray:
    xs = ctrl.split_state(state)
    return np.array([np.linalg.norm(x[: sc.position_dim] - a.goal_position) for x, a in zip(xs, sc.agents, strict=True)])


class _RecoveryTimer:
    """Sums the recovery problem's solve time (wraps ``RecoveryOCP.solve`` while in use)."""

    def __enter__(self):
        self.ms = 0.0
        self._orig = RecoveryOCP.solve

        def timed(rec, *args, **kwargs):
            res = self._orig(rec, *args, **kwargs)
            self.ms += res.solve_ms
            return res

        RecoveryOCP.solve = timed
        return self

    def __exit__(self, *exc):
        RecoveryOCP.solve = self._orig


class _SolveCpuTimer:
    """Sums the CPU seconds (``time.process_time``: robust to a loaded machine, unlike the solvers'
    wall-clock ``solve_ms``) of every FHOCP and recovery solve while in use (round robin: one
    solve at a time, so the process's CPU time is the solve's)."""

    def __enter__(self):
        self.s = 0.0
        self._orig = {cls: cls.solve for cls in (AgentOCP, RecoveryOCP)}

        def wrap(orig):
            def timed(obj, *args, **kwargs):
                t0 = time.process_time()
                try:
                    return orig(obj, *args, **kwargs)
                finally:
                    self.s += time.process_time() - t0
            return timed

        for cls, orig in self._orig.items():
            cls.solve = wrap(orig)
        return self

    def __exit__(self, *exc):
        for cls, orig in self._orig.items():
            cls.solve = orig


def make(name: str, N: int, seed: int | None = None):
    """The DNMPC's scenario: ``scenarios.random(N, 3, seed)`` (default seed 5353, the issue's) or a
    swarm generator (default seed 0)."""
    if name == "random":
        return scenarios.random(N, 3, seed=5353 if seed is None else seed)
    return swarms.SWARMS[name](N, seed=0 if seed is None else seed)


def run_dnmpc(sc, periods: int, scheme: str = "round_robin", seed: int = 0, progress: int = 0, **options) -> dict:
    t0, c0 = time.perf_counter(), time.process_time()
    ctrl = DNMPC(sc, scheme=scheme, **options)
    build, build_cpu = time.perf_counter() - t0, time.process_time() - c0
    # the compile time of the structures built by the constructor (the rest is per agent)
    compile_s = sum({id(o.structure): o.structure.build_s for o in ctrl._ocp_table.values()}.values())
    structures0 = ctrl.n_structures
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=seed)
    ctrl.reset()
    steps, act_s, act_cpu = 0, 0.0, 0.0
    with _RecoveryTimer() as rec, _SolveCpuTimer() as cpu:
        while env.agents and (periods <= 0 or steps < periods):
            t0, c0 = time.perf_counter(), time.process_time()
            actions = ctrl.act(env.state(), env.t)
            act_s += time.perf_counter() - t0
            act_cpu += time.process_time() - c0
            env.step(actions)
            steps += 1
            if progress and steps % progress == 0:
                err = _final_errors(sc, ctrl, env.state())
                print(f"    [N={sc.n_agents} period {steps}, t = {env.t:.1f} s: solve "
                      f"{float(np.sum(ctrl.solve_ms)) / (steps * sc.n_agents):.3f} ms/agent/period (CPU "
                      f"{cpu.s * 1e3 / (steps * sc.n_agents):.3f}), act {act_s * 1e3 / (steps * sc.n_agents):.3f} (CPU "
                      f"{act_cpu * 1e3 / (steps * sc.n_agents):.3f}), violations {sum(env.episode_violations.values())}, "
                      f"arrived {int(np.sum(err <= sc.goal_tolerance))}, deadlocks {ctrl.deadlocks}, "
                      f"structures {ctrl.n_structures}, lazy {ctrl.lazy_build_s:.2f} s]", flush=True)
    err = _final_errors(sc, ctrl, env.state())
    st = ctrl.stats()
    N = sc.n_agents
    agent_periods = max(steps * N, 1)
    return {
        "N": N, "scheme": scheme, "build_s": build, "ocp_build_s": ctrl.build_s, "guidance_s": ctrl.guidance_s,
        "compile_s": compile_s, "build_cpu_s": build_cpu, "solve_cpu_ms_per_agent": cpu.s * 1e3 / max(steps * N, 1),
        "act_cpu_ms_per_agent": act_cpu * 1e3 / max(steps * N, 1), "structures0": structures0, "per_agent_build_ms": (build - compile_s) * 1e3 / N,
        "lazy_build_s": ctrl.lazy_build_s, "structures": ctrl.n_structures, "slots": ctrl.slots,
        "obstacle_slots": ctrl.obstacle_slots, "neighbour_slots": ctrl.neighbour_slots,
        "n_obstacles": len(sc.obstacles), "rows": max(o.n_g for o in ctrl._ocp_table.values()),
        "periods": steps, "t_end": float(env.t), "duration": sc.duration,
        "solve_ms_per_agent": float(np.sum(ctrl.solve_ms)) / agent_periods,
        "recovery_ms_per_agent": rec.ms / agent_periods,
        "median_solve_ms": st["median_ms"], "solves": st["solves"],
        "act_ms_per_agent": act_s * 1e3 / agent_periods, "violations": sum(env.episode_violations.values()),
        "failures": st["failures"], "fallbacks": st["fallbacks"], "recoveries": st["recoveries"],
        "deadlocks": st["deadlocks"], "slot_overflows": st["slot_overflows"], "mode": ctrl.guidance.mode if ctrl.guidance else "-",
        "arrived": int(np.sum(err <= sc.goal_tolerance)), "mean_final_error_m": float(err.mean()),
        "max_final_error_m": float(err.max()),
    }


class _AgentCpuTimer:
    """Per agent and step, the CPU seconds of ``SafetyFilter.solve_agent`` (summed over the round's passes
    and the round check's re-solves, the scope of the filter's own ``filter_ms``; wraps it while in use)."""

    def __enter__(self):
        self.step: dict[int, float] = {}
        self.all: list[float] = []
        self._orig = SafetyFilter.solve_agent
        timer = self

        def timed(sf, i, *args, **kwargs):
            c0 = time.process_time()
            try:
                return timer._orig(sf, i, *args, **kwargs)
            finally:
                timer.step[i] = timer.step.get(i, 0.0) + time.process_time() - c0

        SafetyFilter.solve_agent = timed
        return self

    def end_step(self, n_agents: int) -> None:
        self.all += [self.step.get(i, 0.0) for i in range(n_agents)]
        self.step = {}

    def __exit__(self, *exc):
        SafetyFilter.solve_agent = self._orig


def run_filter(sc, periods: int, seed: int = 0) -> dict:
    t0 = time.perf_counter()
    sf = SafetyFilter(sc)
    build = time.perf_counter() - t0
    env = navigation_v0.parallel_env(scenario=sc, terminate_on=None)
    env.reset(seed=seed)
    sf.reset()
    rng = np.random.default_rng(seed)
    steps, cpu = 0, 0.0
    with _AgentCpuTimer() as agent_cpu:
        while env.agents and steps < periods:
            proposed = {a: rng.uniform(-1, 1, 2) * sc.agent(a).input_bound for a in env.agents}
            c0 = time.process_time()
            filtered = sf.filter(env.state(), env.t, proposed)
            cpu += time.process_time() - c0
            agent_cpu.end_step(sc.n_agents)
            env.step(filtered)
            steps += 1
    st = sf.stats()
    return {"N": sc.n_agents, "build_s": build, "periods": steps, "violations": sum(env.episode_violations.values()),
            "cpu_ms_per_agent": cpu * 1e3 / max(steps * sc.n_agents, 1),
            "agent_cpu_median_ms": float(np.median(agent_cpu.all)) * 1e3 if agent_cpu.all else 0.0,
            "filter_median_ms": st["filter_median_ms"], "filter_p99_ms": st["filter_p99_ms"],
            "intervention_rate": st["intervention_rate"], "fallbacks": st["fallbacks"]}


def time_env(env, steps: int, seed: int = 0) -> float:
    env.reset(seed=seed)
    for a in env.agents:
        env.action_space(a).seed(seed)
    acts = [{a: env.action_space(a).sample() for a in env.agents} for _ in range(steps)]
    t0, c0 = time.perf_counter(), time.process_time()
    for k in range(steps):
        if not env.agents:
            env.reset(seed=seed + k)
        env.step({a: acts[k][a] for a in env.agents})
    return (time.perf_counter() - t0) * 1e3 / steps, (time.process_time() - c0) * 1e3 / steps


def dnmpc_section(name: str, sizes: list[int], periods: int, colouring: bool, progress: int = 0,
                  seed: int | None = None, peer_all_rows: bool = False) -> None:
    shown = (5353 if name == "random" else 0) if seed is None else seed
    print(f"DNMPC on {f'scenarios.random(N, 3, seed={shown})' if name == 'random' else f'swarms.{name}(N, seed={shown})'}, "
          f"round robin, {periods or 'whole episodes'}{' periods' if periods else ''}; load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    rows = []
    for N in sizes:
        t0 = time.perf_counter()
        sc = make(name, N, seed)
        gen = time.perf_counter() - t0
        r = run_dnmpc(sc, periods, progress=progress)
        rows.append(r)
        if peer_all_rows:
            r["peer"] = run_dnmpc(sc, periods, progress=progress, obstacle_rows="all", neighbour_rows="all")
        print(f"  N={N:4d} generate {gen:.2f} s, build {r['build_s']:.2f} s (CPU {r['build_cpu_s']:.2f}; compiling {r['structures0']} FHOCP "
              f"structure(s) {r['compile_s']:.2f}, the rest {r['per_agent_build_ms']:.2f} ms per agent; guidance "
              f"{r['guidance_s']:.2f} [{r['mode']}]), lazy {r['lazy_build_s']:.2f} s ({r['structures']} structures "
              f"in all, slots {r['slots']}) | {r['periods']} periods to t = {r['t_end']:.1f} of {r['duration']:.0f} s: solve "
              f"{r['solve_ms_per_agent']:.3f} ms/agent/period (recovery {r['recovery_ms_per_agent']:.3f}; median solve "
              f"{r['median_solve_ms']:.3f} ms; CPU {r['solve_cpu_ms_per_agent']:.3f}), act {r['act_ms_per_agent']:.3f} "
              f"ms/agent (CPU {r['act_cpu_ms_per_agent']:.3f}) | violations {r['violations']} "
              f"failures {r['failures']} fallbacks {r['fallbacks']} recoveries {r['recoveries']} deadlocks {r['deadlocks']} | arrived "
              f"{r['arrived']}/{N}, final error mean {r['mean_final_error_m']:.2f} m, max {r['max_final_error_m']:.2f} m | "
              f"rows: {r['n_obstacles']} obstacles in {r['obstacle_slots'] or 'all'} slots, keep-in rows in "
              f"{r['neighbour_slots'] if r['neighbour_slots'] is not None else 'all'} slots, largest FHOCP {r['rows']} rows",
              flush=True)
        if peer_all_rows:
            q = r["peer"]
            print(f"         peer with every row (obstacle_rows='all', neighbour_rows='all'): build {q['build_s']:.2f} s "
                  f"(CPU {q['build_cpu_s']:.2f}), lazy {q['lazy_build_s']:.2f} s, {q['periods']} periods: solve "
                  f"{q['solve_ms_per_agent']:.3f} ms/agent/period (CPU {q['solve_cpu_ms_per_agent']:.3f}), violations "
                  f"{q['violations']}, arrived {q['arrived']}/{N}, largest FHOCP {q['rows']} rows | solve CPU, row "
                  f"selection / every row: {r['solve_cpu_ms_per_agent'] / q['solve_cpu_ms_per_agent']:.2f}", flush=True)
    base = rows[0]
    print(f"\n  per-agent cost against N (ratios to N = {base['N']} in this run; CPU: process time, robust to load)")
    print(f"  | N | build s | / N={base['N']} | build CPU s | / N={base['N']} | structures at t=0 | compile s | "
          f"rest ms/agent | lazy s | solve ms/agent/period | solve CPU | / N={base['N']} | of which recovery | "
          f"act ms/agent | act CPU | / N={base['N']} | violations | arrived | final error mean / max m |")
    print("  |" + "---|" * 19)
    for r in rows:
        print(f"  | {r['N']} | {r['build_s']:.2f} | {r['build_s'] / base['build_s']:.2f} | {r['build_cpu_s']:.2f} | "
              f"{r['build_cpu_s'] / base['build_cpu_s']:.2f} | {r['structures0']} | "
              f"{r['compile_s']:.2f} | {r['per_agent_build_ms']:.2f} | {r['lazy_build_s']:.2f} | "
              f"{r['solve_ms_per_agent']:.3f} | {r['solve_cpu_ms_per_agent']:.3f} | "
              f"{r['solve_cpu_ms_per_agent'] / base['solve_cpu_ms_per_agent']:.2f} | "
              f"{r['recovery_ms_per_agent']:.3f} | {r['act_ms_per_agent']:.3f} | {r['act_cpu_ms_per_agent']:.3f} | "
              f"{r['act_cpu_ms_per_agent'] / base['act_cpu_ms_per_agent']:.2f} | {r['violations']} | "
              f"{r['arrived']}/{r['N']} | {r['mean_final_error_m']:.2f} / {r['max_final_error_m']:.2f} |")
    if colouring and any(r["N"] == 100 for r in rows):
        col = run_dnmpc(make(name, 100, seed), periods, scheme="colouring")
        rr = next(r for r in rows if r["N"] == 100)
        print(f"\n  N=100 colouring scheme: act {col['act_ms_per_agent']:.3f} ms/agent "
              f"({col['act_ms_per_agent'] / rr['act_ms_per_agent']:.2f} x round robin), violations {col['violations']}, "
              f"arrived {col['arrived']}/100", flush=True)


class FullCollections:
    """CPU seconds the interpreter spends in full (generation-2) garbage collections while active (``gc.callbacks``).

    A full collection traverses every live object of the process (numba's and CasADi's included), so it costs
    ~0.1 s here whichever build the allocation count happens to trigger it in (one build in ~3 at N = 200)."""

    def __init__(self) -> None:
        self.s, self.n, self._t0, self.active = 0.0, 0, 0.0, False
        gc.callbacks.append(self._callback)

    def _callback(self, phase: str, info: dict) -> None:
        if not self.active or info.get("generation") != 2:
            return
        if phase == "start":
            self._t0 = time.process_time()
        else:
            self.s += time.process_time() - self._t0
            self.n += 1


def build_section(names: list[str], sizes: list[int], seeds: list[int], repeats: int = 3) -> None:
    """The DNMPC constructor alone, per family, seed and size: CPU seconds (the median of ``repeats`` builds) and
    the ratio to the first size; the full collections that landed in the timed builds are reported apart.

    The builds of one family and seed run in rounds, one build of every size per round (N = 10, 50, 100, 200,
    N = 10, ...), so that a slow stretch of the machine (this VM's CPU time per build varies by up to ~1.8x over
    seconds) falls on every size of the ratio alike instead of on the consecutive builds of one size."""
    print(f"DNMPC build (the constructor: certificate, guidance, the FHOCPs of t = 0), process CPU s, median of "
          f"{repeats} builds per size, the sizes interleaved round by round; load average "
          f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}")
    print(f"  | scenario | seed | {' | '.join(f'N={N}' for N in sizes)} | largest / N={sizes[0]} | slowest build at "
          f"N={sizes[-1]} | full collections in the timed builds (CPU s) | guidance wall s at N={sizes[-1]} | mode |")
    print("  |---|---|" + "---|" * (len(sizes) + 5))
    for name in names:  # one-time costs (imports, plugin loading, compiled kernels' caches) out of the figures
        DNMPC(make(name, sizes[0], seeds[0]))
    full = FullCollections()
    for name in names:
        for seed in seeds:
            full.s, full.n = 0.0, 0
            scs = [make(name, N, seed) for N in sizes]
            runs: list[list[float]] = [[] for _ in sizes]
            last = None
            for _ in range(repeats):
                for k, sc in enumerate(scs):
                    last = None
                    gc.collect()  # the earlier builds' garbage collected before the timing, not inside a later build
                    full.active = True
                    c0 = time.process_time()
                    ctrl = DNMPC(sc)
                    runs[k].append(time.process_time() - c0)
                    full.active = False
                    last = ctrl
                    del ctrl
            cpu = [float(np.median(r)) for r in runs]
            slowest = max(runs[-1])
            ratios = [c / cpu[0] for c in cpu[1:]] or [1.0]
            print(f"  | {name} | {seed} | {' | '.join(f'{c:.2f}' for c in cpu)} | {max(ratios):.2f} | {slowest:.2f} | "
                  f"{full.n} ({full.s:.2f}) | {last.guidance_s:.2f} | {last.guidance.mode if last.guidance else '-'} |",
                  flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 10, 50, 100 and 15 periods")
    parser.add_argument("--periods", type=int, default=None, help="periods per DNMPC episode (0: whole episodes)")
    parser.add_argument("--sizes", type=int, nargs="+", default=None, help="agent counts of the DNMPC runs")
    parser.add_argument("--scenario", default="random", choices=["random", *sorted(swarms.SWARMS), "all"],
                        help="the DNMPC's and the filter's scenario family ('all': every family, --only build alone)")
    parser.add_argument("--only", choices=["dnmpc", "build", "filter", "env", "generators"], default=None)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="the seeds of --only build")
    parser.add_argument("--build-repeats", type=int, default=3,
                        help="builds per size of --only build (the median is reported)")
    parser.add_argument("--progress", type=int, default=0, help="print a DNMPC progress line every so many periods")
    parser.add_argument("--peer-all-rows", action="store_true",
                        help="also run every DNMPC size with every obstacle's rows and every slot's keep-in row")
    parser.add_argument("--seed", type=int, default=None,
                        help="the DNMPC scenario's seed (default 5353 for random, 0 for the swarm generators)")
    args = parser.parse_args()
    sizes = args.sizes or ([10, 50, 100] if args.quick else [10, 50, 100, 200])
    periods = args.periods if args.periods is not None else (15 if args.quick else 60)
    if args.scenario == "all" and args.only != "build":
        parser.error("--scenario all goes with --only build")
    if args.only == "build":
        names = ["random", *sorted(swarms.SWARMS)] if args.scenario == "all" else [args.scenario]
        if args.build_repeats < 1:
            parser.error(f"--build-repeats must be at least 1, got {args.build_repeats}")
        build_section(names, sizes, args.seeds, args.build_repeats)
        return
    if args.only in (None, "dnmpc"):
        dnmpc_section(args.scenario, sizes, periods, colouring=args.only is None, progress=args.progress, seed=args.seed,
                      peer_all_rows=args.peer_all_rows)
    if args.only in (None, "filter"):
        print(f"\nSafety filter, random actions (N = 10 as the peer in this run); load average "
              f"{' '.join(f'{v:.1f}' for v in os.getloadavg())}")
        peer = None
        for N in (10, 100):
            f = run_filter(make(args.scenario, N), 15 if args.quick else 40)
            peer = peer or f
            print(f"  N={N}, {f['periods']} steps: violations {f['violations']}, median {f['filter_median_ms']:.3f} "
                  f"ms/agent/step ({f['filter_median_ms'] / peer['filter_median_ms']:.2f} x N=10; p99 "
                  f"{f['filter_p99_ms']:.2f}; CPU median {f['agent_cpu_median_ms']:.3f}, "
                  f"{f['agent_cpu_median_ms'] / peer['agent_cpu_median_ms']:.2f} x N=10); filter() CPU {f['cpu_ms_per_agent']:.3f} ms/agent/step (mean, "
                  f"{f['cpu_ms_per_agent'] / peer['cpu_ms_per_agent']:.2f} x N=10), build {f['build_s']:.2f} s, "
                  f"interventions {f['intervention_rate']:.2f}, "
                  f"fallbacks {f['fallbacks']}", flush=True)
    if args.only in (None, "env"):
        env_section(20 if args.quick else 50)
    if args.only in (None, "generators"):
        print("\nGenerators at N = 500 (validation included):")
        for name, fn in [*sorted(swarms.SWARMS.items()), ("scenarios.random", lambda n, seed: scenarios.random(n, 3, seed=seed))]:
            t0 = time.perf_counter()
            fn(500, seed=1)
            print(f"  {name}: {time.perf_counter() - t0:.2f} s", flush=True)


def _engine_step_table(steps: int) -> None:
    """The engine's step (no PettingZoo dicts) with the broad phase and over all pairs, by N (process time)."""
    from dnmpc_gym.envs.engine import Engine

    print("\n  engine step, formation_swap, random inputs in the bounds, CPU ms/step (minimum of 3 runs):")
    print("  | N | broad phase | all pairs | all / broad |")
    print("  |---|---|---|---|")
    for N in (16, 32, 48, 64, 100, 200, 500):
        sc = swarms.formation_swap(N, seed=0)
        best = []
        for ctl in (2, 2**62):
            runs = []
            for _ in range(3):
                e = Engine(sc, terminate_on=None)
                e.pair_control[0] = ctl
                e.reset(seeds=[0])
                rng = np.random.default_rng(0)
                Us = [np.ascontiguousarray(rng.uniform(-1, 1, e.U.shape) * 5 / np.sqrt(2)) for _ in range(steps)]
                e.step(Us[0])
                c0 = time.process_time()
                for U in Us:
                    e.step(U)
                runs.append((time.process_time() - c0) * 1e3 / steps)
            best.append(min(runs))
        print(f"  | {N} | {best[0]:.3f} | {best[1]:.3f} | {best[1] / best[0]:.2f} |", flush=True)


def env_section(steps: int) -> None:
    from mpe2 import simple_spread_v4

    mpe, mpe_cpu = time_env(simple_spread_v4.parallel_env(N=100, max_cycles=10_000), steps)
    print(f"\nEnv step, random actions ({steps} steps; load average {' '.join(f'{v:.1f}' for v in os.getloadavg())}):")
    print(f"  mpe2 simple_spread_v4 N=100: {mpe:.2f} ms/step (CPU {mpe_cpu:.2f})")
    for N in (100, 500):
        env = navigation_v0.parallel_env(scenario=swarms.formation_swap(N, seed=0), terminate_on=None)
        ms, cpu = time_env(env, steps)
        full = navigation_v0.parallel_env(scenario=swarms.formation_swap(N, seed=0), terminate_on=None)
        full.reset(seed=0)
        full.unwrapped.engine.pair_control[0] = 2**62  # the same step over all agent pairs (same results)
        ms_all, cpu_all = time_env(full, steps)
        print(f"  navigation_v0 formation_swap N={N}: {ms:.2f} ms/step (CPU {cpu:.2f}; {ms / mpe:.2f} x mpe2 at N=100, "
              f"CPU {cpu / mpe_cpu:.2f} x); over all agent pairs {ms_all:.2f} ms/step (CPU {cpu_all:.2f}; the broad "
              f"phase {cpu_all / cpu:.2f} x faster in CPU)")
    _engine_step_table(steps)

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
