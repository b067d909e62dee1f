"""Env-steps per second of ``navigation_v0.vector_env`` next to VMAS's ``navigation``, in the same run.

Usage::

    python bench/vector_speed.py                          # num_envs = 1, 64, 1024
    python bench/vector_speed.py --sizes 1 64 1024 4096 --seconds 2
    python bench/vector_speed.py --accelerator numpy      # the numpy reference engine
    python bench/vector_speed.py --sizes 1024 --policy zero --continuous-share   # benign inputs; check's share
    python bench/vector_speed.py --sizes 1024 --no-vmas --breakdown   # the stages of one step, per copy

What is measured: env-steps per second = copies x ``step`` calls per second,
with random actions (a bank of 8 batches drawn beforehand, cycled; a third of
them outside the input ball, so projected), default settings: 10 RK4
sub-steps per period and all four specs checked at every sub-step,
``terminate_on="any"`` (random actions break a spec within a few steps, so
copies auto-reset often — with random(10, 2) nearly every copy at every step
— and the resets are timed) and ``terminate_on=None`` ("no-term": specs are
checked and reported, episodes run to ``max_steps``). Our scenarios: the paper's
(N = 3, L = 0) and ``scenarios.random(10, 2, seed=0)`` (N = 10, L = 2,
"ball" disturbances drawn per copy from its own RNG stream).

VMAS: ``vmas.make_env("navigation", num_envs=B, device="cpu",
continuous_actions=True, seed=0, n_agents=...)`` with its defaults otherwise
(LIDAR observations), at its default 4 agents and at our N, ``torch.set_num_threads(1)``, uniform random actions in
``[-1, 1]``, no resets (VMAS does not auto-reset; its episodes do not end
within the run). Our engine is single-threaded (no ``prange``), so the
comparison is one core against one core.

VMAS's step cost grows with ``N (N - 1)``: with its default collisions every
agent carries a 12-ray LIDAR cast against every other agent's sphere (``12 N
(N - 1)`` ray-sphere casts per copy and step: 72 at N = 3, 144 at its default
N = 4, 1,080 at N = 10) and its 2 physics sub-steps test ``N (N - 1) / 2``
collision pairs. So VMAS at 3 agents steps about 1.7-1.8x faster than at its
default 4 (measured here), and a ratio against VMAS at 3 agents is about half
the ratio against its default: both columns are printed, at the same agent
count as ours and at VMAS's default, with VMAS's own defaults otherwise.

The envs are timed in alternation, ``--repeats`` times each, for about
``--seconds`` each, and the best rate is reported; by default on this
process's CPU time (``--clock cpu``: both peers run single-threaded in this
process, so other load on a shared machine affects the figures less),
``--clock wall`` for wall time. Memory: the bytes held by
the engine's arrays (``Engine.memory_bytes()``: state, per-copy parameters,
buffers, outputs) and the peak ``tracemalloc`` growth of building, resetting
and stepping a vector env of ``--memory-envs`` copies of ``random(10, 2)``,
and the bytes of one step's returned arrays (the compiled step allocates
them itself, outside ``tracemalloc``'s view). Nothing passes or fails on time: it prints figures.
"""

from __future__ import annotations

import argparse
import platform
import time
import tracemalloc
from typing import Any

import numpy as np


def _ours(scenario: Any, num_envs: int, accelerator: str, policy: str = "random", continuous: bool = True,
          **kwargs: Any):
    from dnmpc_gym.envs import navigation_v0

    venv = navigation_v0.vector_env(num_envs=num_envs, scenario=scenario, accelerator=accelerator, **kwargs)
    if not continuous:  # this measurement only: the sub-step check alone (what the continuous check costs)
        venv.engine._continuous = None
    venv.reset(seed=0)
    rng = np.random.default_rng(0)
    hi = venv.single_action_space.high
    scale = 1.1 if policy == "random" else 0.0
    bank = [rng.uniform(-1, 1, (num_envs, venv.num_agents, hi.size)) * hi * scale for _ in range(8)]

    def step(k: int) -> None:
        venv.step(bank[k % 8])

    return step


def _vmas(num_envs: int, n_agents: int):
    import torch
    import vmas

    torch.set_num_threads(1)
    env = vmas.make_env("navigation", num_envs=num_envs, device="cpu", continuous_actions=True, seed=0,
                        n_agents=n_agents)
    env.reset()
    g = torch.Generator().manual_seed(0)
    bank = [[torch.rand((num_envs, 2), generator=g) * 2 - 1 for _ in env.agents] for _ in range(8)]

    def step(k: int) -> None:
        env.step(bank[k % 8])

    return step


def _rate(step, num_envs: int, seconds: float, clock) -> float:
    step(0)
    n = 0
    t0 = clock()
    while True:
        step(n)
        n += 1
        el = clock() - t0
        if el >= seconds and n >= 3:
            return n * num_envs / el


def _breakdown(scenario: Any, num_envs: int, seconds: float, clock, **kwargs: Any) -> dict[str, float]:
    """CPU microseconds per copy-step of each stage of ``vector_env.step`` (compiled engine), random actions:
    the action check and projection, the disturbance draws done outside the compiled advance (the "ball"
    of a team with more than 2 states per agent), the advance kernel (inputs, the other draws), the RK4,
    the geometry kernel (the sub-step check's last distances, observations, running cost, the continuous
    check, the finish) and the outputs (final rows, auto-reset, infos); then the geometry kernel again on
    a twin engine without the continuous check (its difference: what the continuous check costs)."""
    from dnmpc_gym.envs import _fused, navigation_v0

    out: dict[str, float] = {}
    for cont in (True, False):
        venv = navigation_v0.vector_env(num_envs=num_envs, scenario=scenario, **kwargs)
        if not cont:
            venv.engine._continuous = None
        venv.reset(seed=0)
        eng = venv.engine
        if venv._fast is None or not eng.compiled_step:
            raise SystemExit("--breakdown needs the compiled engine (numba)")
        rng = np.random.default_rng(0)
        hi = venv.single_action_space.high
        bank = [rng.uniform(-1, 1, (num_envs, venv.num_agents, hi.size)) * hi * 1.1 for _ in range(8)]
        names = ("actions", "draws outside the kernels", "advance kernel", "RK4", "geometry kernel", "outputs")
        tot = dict.fromkeys(names, 0.0)
        outputs, _ = venv._fast
        n, t_start = 0, clock()
        while clock() - t_start < seconds or n < 13:
            t = [clock()]
            U, projected = venv._actions.from_array(bank[n % 8], num_envs)
            t.append(clock())
            kind = eng._draw_kind
            if kind == _fused.DRAW_BALL and not (eng.streams.all_hot or eng.streams.heat()):
                kind = _fused.DRAW_GIVEN
            if kind == _fused.DRAW_GIVEN and not eng.state_dependent:
                eng._draw()
            t.append(clock())
            eng._k_adv(eng._state, np.ascontiguousarray(U, dtype=np.float64), kind)
            t.append(clock())
            if eng.state_dependent:
                eng._substeps()
            else:
                eng._k_rk4(eng._state, 0, eng.S)
            t.append(clock())
            eng._geometry()
            t.append(clock())
            count, done, f, q, o = outputs(eng._state, np.ascontiguousarray(projected, dtype=np.bool_), 2,
                                           *venv._sizes)
            venv._layout.views(f, q, o, count > 0)
            t.append(clock())
            n += 1
            if n > 3:  # (warm-up)
                for k, name in enumerate(names):
                    tot[name] += t[k + 1] - t[k]
        per = {k: v / (n - 3) / num_envs * 1e6 for k, v in tot.items()}
        if cont:
            out = per
        else:
            out["continuous check (geometry kernel with it - without it)"] = out["geometry kernel"] - per["geometry kernel"]
    return out


def _memory(num_envs: int, accelerator: str) -> tuple[float, float]:
    from dnmpc_gym import scenarios
    from dnmpc_gym.envs import navigation_v0

    sc = scenarios.random(10, 2, seed=0)
    navigation_v0.vector_env(num_envs=2, scenario=sc, accelerator=accelerator).reset(seed=0)  # compile first
    tracemalloc.start()
    venv = navigation_v0.vector_env(num_envs=num_envs, scenario=sc, accelerator=accelerator)
    venv.reset(seed=0)
    out = venv.step(np.zeros((num_envs, 10, 2)))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    blocks: dict[int, int] = {}  # the step's outputs: the compiled step allocates them outside tracemalloc's view
    todo = list(out)
    while todo:
        a = todo.pop()
        if isinstance(a, dict):
            todo += list(a.values())
        elif isinstance(a, np.ndarray):
            while a.base is not None and isinstance(a.base, np.ndarray):
                a = a.base
            blocks[id(a)] = a.nbytes
    return venv.engine.memory_bytes() / 1e6, peak / 1e6, sum(blocks.values()) / 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1, 64, 1024])
    ap.add_argument("--seconds", type=float, default=1.0)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--accelerator", default="numba")
    ap.add_argument("--memory-envs", type=int, default=4096)
    ap.add_argument("--no-vmas", action="store_true")
    ap.add_argument("--policy", choices=["random", "zero"], default="random",
                    help="random: uniform in 1.1x the input bound (projected); zero: zero inputs (benign: the "
                         "disturbance alone moves the agents, few violations and resets)")
    ap.add_argument("--continuous-share", action="store_true",
                    help="also time ours without the continuous-time check (sub-step check only) and print its share")
    ap.add_argument("--breakdown", action="store_true",
                    help="also print the CPU time per copy-step of each stage of the step at the largest size")
    ap.add_argument("--clock", choices=["cpu", "wall"], default="cpu",
                    help="cpu: this process's CPU time (time.process_time; steadier on a shared machine); wall")
    args = ap.parse_args()

    import numba

    from dnmpc_gym import scenarios

    print(f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}, "
          f"engine back-end {args.accelerator} (single thread)")
    if not args.no_vmas:
        import torch
        import vmas

        print(f"vmas {vmas.__version__}, torch {torch.__version__}, torch threads 1, device cpu")
    print(f"best of {args.repeats} alternating timings of ~{args.seconds:.1f} s each; env-steps/s = copies x steps/s\n")
    clock = time.process_time if args.clock == "cpu" else time.perf_counter
    print(f"clock: {args.clock}, policy: {args.policy}\n")
    paper, r10 = scenarios.paper(), scenarios.random(10, 2, seed=0)
    cases = [("paper", 3, paper, {}), ("paper, no-term", 3, paper, {"terminate_on": None}),
             ("random(10, 2)", 10, r10, {}), ("random(10, 2), no-term", 10, r10, {"terminate_on": None})]
    head = f"{'num_envs':>8}  {'N':>3}  {'ours':>12}  {'VMAS (4 ag.)':>12}  {'VMAS (N ag.)':>12}  "
    head += f"{'vs VMAS 4':>9}  {'vs VMAS N':>9}  scenario"
    print(head)
    for B in args.sizes:
        vm4 = None if args.no_vmas else _vmas(B, 4)
        for name, N, sc, kw in cases:
            steps = [_ours(sc, B, args.accelerator, args.policy, **kw)]
            if not args.no_vmas:
                steps += [vm4, _vmas(B, N)]
            if args.continuous_share:
                steps.append(_ours(sc, B, args.accelerator, args.policy, continuous=False, **kw))
            best = [0.0] * len(steps)
            for _ in range(args.repeats):
                for k, st in enumerate(steps):
                    best[k] = max(best[k], _rate(st, B, args.seconds, clock))
            row = f"{B:>8}  {N:>3}  {best[0]:>12,.0f}  "
            if not args.no_vmas:
                row += f"{best[1]:>12,.0f}  {best[2]:>12,.0f}  {best[0] / best[1]:>8.1f}x  {best[0] / best[2]:>8.1f}x  "
            if args.continuous_share:
                row += f"[w/o continuous check {best[-1]:,.0f}: the check is {1 - best[0] / best[-1]:.0%} of the step]  "
            print(row + name, flush=True)
    if args.breakdown:
        B = max(args.sizes)
        for name, _, sc, kw in cases[::2]:
            parts = _breakdown(sc, B, args.seconds, clock, accelerator=args.accelerator, **kw)
            total = sum(v for k, v in parts.items() if not k.startswith("continuous"))
            print(f"\nstages of one step, {name}, {B} copies (CPU us per copy-step; total {total:.2f}):")
            for k, v in parts.items():
                print(f"  {k:<58} {v:6.2f}  {v / total:4.0%}")
    held, peak, outs = _memory(args.memory_envs, args.accelerator)
    print(f"\nmemory, random(10, 2) x {args.memory_envs} copies: engine arrays {held:.1f} MB "
          f"(Engine.memory_bytes), tracemalloc peak of build + reset + step {peak:.1f} MB, "
          f"one step's returned arrays {outs:.1f} MB")


if __name__ == "__main__":
    main()
