"""Steps per second of ``navigation_v0`` next to mpe2's ``simple_spread_v4``, in the same run.

Usage::

    python bench/env_speed.py                    # N = 3 and 10, default settings
    python bench/env_speed.py --accelerator numpy   # the pure numpy/CasADi path
    python bench/env_speed.py --render           # also ms per rgb_array frame
    python bench/env_speed.py --continuous-share # also the default env without the continuous-time check
    python bench/env_speed.py --n 3 --breakdown  # where the default step's time goes (microseconds per step)

What is measured: ``env.step(actions)`` of the parallel API with random
actions (a bank of 256 joint actions sampled beforehand from each env's
action spaces, cycled, so the action sampling is not timed), no rendering,
default sub-steps (10 RK4 sub-steps per 0.1 s period, specs checked at each).
Episodes run with each env's defaults and are reset when they end; the time
of ``reset`` is included. Two settings of ours:

* ``default``: ``terminate_on="any"`` (an episode ends at the first violated
  spec, which random actions cause within a few steps, so resets are
  frequent);
* ``no-term``: ``terminate_on=None`` (specs are checked and reported but do not
  end the episode: the agents drift apart and nearly every step reports
  violations, the slowest path of ``step``).

mpe2 is ``simple_spread_v4.parallel_env(N=N, continuous_actions=True)`` with
its default ``max_cycles=25``. Our scenarios: the paper's (N = 3) and
``scenarios.random(N, n_obstacles=2, seed=0)``.

The two envs are timed in alternation, ``--repeats`` times each, on this
process's CPU time by default (``--clock cpu``; ``--clock wall`` for wall
time), and the best rate of each is reported (``--stat median`` for the median), so load from
other processes affects both alike and as little as possible. Nothing here
passes or fails on time: it prints figures.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# the package of this checkout: ``python bench/env_speed.py`` puts bench/ first on sys.path, so an
# installed copy of dnmpc_gym elsewhere (another checkout) would be measured instead
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _action_bank(env: Any, size: int, seed: int) -> list[dict[str, np.ndarray]]:
    for k, a in enumerate(env.possible_agents):
        env.action_space(a).seed(seed + k)
    return [{a: env.action_space(a).sample() for a in env.possible_agents} for _ in range(size)]


_CLOCK = {"cpu": time.process_time, "wall": time.perf_counter}
clock = time.process_time


def _rate(env: Any, bank: list[dict[str, np.ndarray]], steps: int, seed: int) -> float:
    """Steps per second over ``steps`` steps, resets included."""
    env.reset(seed=seed)
    nb = len(bank)
    t0 = clock()
    for k in range(steps):
        if not env.agents:
            env.reset()
        env.step(bank[k % nb])
    return steps / (clock() - t0)


def _ours(scenario: Any, accelerator: str, **kwargs: Any):
    from dnmpc_gym.envs import navigation_v0

    return navigation_v0.parallel_env(scenario=scenario, accelerator=accelerator, **kwargs)


def _mpe(n: int):
    from mpe2 import simple_spread_v4

    return simple_spread_v4.parallel_env(N=n, continuous_actions=True)


def _render_ms(scenario: Any, frames: int = 100) -> tuple[float, tuple[int, int]]:
    from dnmpc_gym.envs import navigation_v0

    env = navigation_v0.parallel_env(scenario=scenario, render_mode="rgb_array", terminate_on=None)
    env.reset(seed=0)
    bank = _action_bank(env, 64, 0)
    env.render()
    total = 0.0
    shape = (0, 0)
    for k in range(frames):
        env.step({a: 0.2 * u for a, u in bank[k % 64].items()})
        t0 = time.perf_counter()
        frame = env.render()
        total += time.perf_counter() - t0
        shape = frame.shape[:2]
    env.close()
    return 1e3 * total / frames, shape


def _engine_rate(env: Any, inputs: list[np.ndarray], steps: int, seed: int) -> tuple[float, int]:
    """Steps per second of the env's engine alone (the same validated inputs, resets included) and resets."""
    eng = env.engine
    eng.reset(seeds=[seed])
    nb = len(inputs)
    resets = 0
    t0 = clock()
    for k in range(steps):
        out = eng.step(inputs[k % nb])
        if out["flags"][1, 0] or out["flags"][2, 0]:
            eng.reset()
            resets += 1
    return steps / (clock() - t0), resets


def _breakdown(sc: Any, path: str, steps: int, repeats: int) -> None:
    """Microseconds per default step (resets included), split by layer, best of ``repeats`` alternating runs."""
    env = _ours(sc, path)
    bank = _action_bank(env, 256, 0)
    nocont = _ours(sc, path)
    nocont.engine._continuous = None
    inputs = [env._actions.rows_from_dict(a, env.possible_agents)[0].reshape(1, -1) for a in bank]
    for e in (env, nocont):
        _rate(e, bank, 200, 0)
        _engine_rate(e, inputs, 200, 0)
    best = dict.fromkeys(("env", "env_nocont", "eng", "eng_nocont", "act"), 0.0)
    resets = 0
    for r in range(repeats):
        best["env"] = max(best["env"], _rate(env, bank, steps, r))
        best["env_nocont"] = max(best["env_nocont"], _rate(nocont, bank, steps, r))
        rate, resets = _engine_rate(env, inputs, steps, r)
        best["eng"] = max(best["eng"], rate)
        best["eng_nocont"] = max(best["eng_nocont"], _engine_rate(nocont, inputs, steps, r)[0])
        t0 = clock()
        for k in range(steps):
            env._actions.rows_from_dict(bank[k % 256], env.possible_agents)
        best["act"] = max(best["act"], steps / (clock() - t0))
    us = {k: 1e6 / v for k, v in best.items()}
    print(f"\nwhere a default step goes ({resets / steps:.2f} resets per step, microseconds per step):")
    print(f"  whole step (env.step, resets included)        {us['env']:7.1f}")
    print(f"  continuous-time check                          {us['env'] - us['env_nocont']:7.1f}")
    print(f"  engine without it (draws, RK4, sub-step check, observations, finish; engine resets) "
          f"{us['eng_nocont']:7.1f}")
    print(f"  action validation and projection               {us['act']:7.1f}")
    print(f"  the PettingZoo view (infos, observations, dicts; env reset glue) "
          f"{us['env_nocont'] - us['eng_nocont'] - us['act']:7.1f}")
    if path == "numba":
        eng = env.engine
        st, U = eng._state, inputs[0]
        for label, fn in (("advance + RK4 kernels", lambda: (eng._k_adv(st, U, eng._draw_kind), eng._k_rk4(st, 0, eng.S))),
                          ("geometry kernel without the check", lambda: eng._k_geo(st, False))):
            fn()
            t0 = clock()
            for _ in range(steps):
                fn()
            print(f"    of which {label} (one call, a fixed state) {1e6 * (clock() - t0) / steps:7.2f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, nargs="+", default=[3, 10], help="team sizes (default 3 10)")
    parser.add_argument("--steps", type=int, default=2000, help="steps per timing (default 2000)")
    parser.add_argument("--repeats", type=int, default=5, help="alternating timings per env (default 5)")
    parser.add_argument(
        "--accelerator", default="auto", choices=["auto", "numba", "numpy"], help="navigation_v0 geometry path"
    )
    parser.add_argument("--render", action="store_true", help="also time rgb_array frames")
    parser.add_argument("--continuous-share", action="store_true",
                        help="also time the default env without the continuous-time check (sub-step check only)")
    parser.add_argument("--breakdown", action="store_true",
                        help="also split the default step's time by layer (the first scenario of each N)")
    parser.add_argument("--stat", default="best", choices=["best", "median"], help="statistic over the repeats")
    parser.add_argument("--clock", default="cpu", choices=["cpu", "wall"],
                        help="cpu: this process's CPU time (steadier on a shared machine; default); wall")
    args = parser.parse_args(argv)
    global clock
    clock = _CLOCK[args.clock]

    import dnmpc_gym
    from dnmpc_gym import scenarios
    from dnmpc_gym.envs import _accel

    path = _accel.resolve_accelerator(args.accelerator)
    import casadi
    import mpe2  # noqa: F401
    import pettingzoo

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, casadi {casadi.__version__}, "
        f"pettingzoo {pettingzoo.__version__}; navigation_v0 geometry path: {path}\n"
        f"dnmpc_gym measured: {Path(dnmpc_gym.__file__).parent}"
    )
    print(f"{args.repeats} alternating timings of {args.steps} steps each, {args.stat} steps/s, "
          f"{args.clock} clock\n")
    stat = max if args.stat == "best" else statistics.median
    rows = []
    for n in args.n:
        cases = [("paper", scenarios.paper())] if n == 3 else []
        cases.append((f"random(N={n}, L=2, seed=0)", scenarios.random(n, 2, seed=0)))
        mpe = _mpe(n)
        mpe_bank = _action_bank(mpe, 256, 0)
        for label, sc in cases:
            envs = {
                "default": _ours(sc, path),
                "no-term": _ours(sc, path, terminate_on=None),
            }
            if args.continuous_share:  # this measurement only: the sub-step check alone
                envs["no-cont"] = _ours(sc, path)
                envs["no-cont"].engine._continuous = None
            banks = {k: _action_bank(e, 256, 0) for k, e in envs.items()}
            for k, e in envs.items():  # warm-up (numba compile, caches)
                _rate(e, banks[k], 200, 0)
            _rate(mpe, mpe_bank, 200, 0)
            rates: dict[str, list[float]] = {k: [] for k in envs}
            rates["mpe2"] = []
            for r in range(args.repeats):
                for k, e in envs.items():
                    rates[k].append(_rate(e, banks[k], args.steps, r))
                rates["mpe2"].append(_rate(mpe, mpe_bank, args.steps, r))
            med = {k: stat(v) for k, v in rates.items()}
            rows.append((n, label, med))
    print(f"{'N':>3}  {'navigation_v0 scenario':<26} {'ours default':>13} {'ours no-term':>13} "
          f"{'mpe2 spread':>12} {'ratio default':>14} {'ratio no-term':>14}")
    for n, label, med in rows:
        print(
            f"{n:>3}  {label:<26} {med['default']:>13,.0f} {med['no-term']:>13,.0f} {med['mpe2']:>12,.0f} "
            f"{med['default'] / med['mpe2']:>13.1f}x {med['no-term'] / med['mpe2']:>13.1f}x"
        )
    if args.continuous_share:
        print("\ncontinuous-time check, share of the default step (same run):")
        for n, label, med in rows:
            print(f"{n:>3}  {label:<26} with {med['default']:>9,.0f}/s, without {med['no-cont']:>9,.0f}/s: "
                  f"{1 - med['default'] / med['no-cont']:.0%}")
    if args.breakdown:
        for n in args.n:
            sc = scenarios.paper() if n == 3 else scenarios.random(n, 2, seed=0)
            print(f"\nN = {n}, {'paper' if n == 3 else f'random(N={n}, L=2, seed=0)'}:", end="")
            _breakdown(sc, path, args.steps, args.repeats)
    if args.render:
        print()
        for label, sc in [("paper", scenarios.paper()), ("random(N=10, L=2, seed=0)", scenarios.random(10, 2, seed=0))]:
            ms, shape = _render_ms(sc)
            print(f"rgb_array frame, {label}: {ms:.1f} ms per frame ({shape[1]}x{shape[0]} px)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
