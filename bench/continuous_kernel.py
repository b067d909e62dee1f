"""The continuous-time check alone, per copy and period, on periods captured from vector_env runs.

Usage::

    python bench/continuous_kernel.py                 # paper (any / no-term), random(10, 2)
    python bench/continuous_kernel.py --repeats 30    # more repetitions on a loaded machine
    python bench/continuous_kernel.py --counts        # how each column and sub-step is decided, per period
    python bench/continuous_kernel.py --stages        # where the compiled check's time goes, stage by stage

Each case steps ``navigation_v0.vector_env`` (``--copies`` copies, ``--steps`` steps) with random actions
drawn as in ``bench/vector_speed.py`` (uniform in 1.1x the input bound, projected) and keeps every
period's sub-step states, inputs, disturbances, start times and geometry; then
``BatchChecker.check`` (the compiled path) decides all of them in one call, ``--repeats`` times, and
the best time per copy-period is printed with the number of violated (agent, spec) pairs per copy.
Process CPU time (``time.process_time``). To compare two versions of the check, run this script on
each checkout in turn on the same machine: the captured periods are the same (same seeds).

``--counts`` runs the reference path (the same functions as plain Python) on ``--count-periods``
periods of each case (spread over the captured steps) with a copy of the branch and bound that counts,
per copy-period, how the work is decided: active columns, columns decided for the whole period, and per
sub-step of the others the first test that decides it (the period's end-state screen, the sub-step's
own end-state test, the chord in squares, the two-end speed bound, the chord lower bound), the exact
motions (pair cache hits, starts certified as the minimum, refinements, and refinements that lowered
the reported minimum) and the first-violation searches (sub-steps searched). The counts are exact and
do not depend on the machine; the counting run's results are checked against the compiled check's, bit
for bit.

``--stages`` times the compiled check stopped after each stage of the branch and bound (each a build of
its own, compiled in a subprocess with a private numba cache: about half a minute each), so the
differences between successive rows are what each stage costs, cumulatively measured (a build stopped
early also skips what later stages would have done to the running minimum, so the rows are estimates).
"""

from __future__ import annotations

import argparse
import collections
import inspect
import os
import pickle
import subprocess
import sys
import tempfile
import time
from typing import Any

import numpy as np

from dnmpc_gym import scenarios
from dnmpc_gym.envs import _ct_core, _ct_loops, _ct_search, navigation_v0
from dnmpc_gym.envs.continuous import BatchChecker

#: the stages of ``_ct_core._batch_core``, each with the statement it ends before (found by text: a change to
#: the kernel that moves one makes ``--stages`` fail loudly instead of timing something else)
STAGES = (
    ("finite check", "        clear = clear_o[b]\n"),
    ("row views; speed, curvature and jump bounds", "        # 2. squared distances"),
    ("squared distances at the sub-step states", "        for q in range(4):\n            for i in range(N):\n"
                                                 "                clear[q, i] = math.inf"),
    ("outputs initialised", "        # 3. sampled extremes"),
    ("sampled extremes (one root per column)", "        for q in range(4):  # the time of each sampled minimum"),
    ("time of each sampled minimum", "        # 4. whole columns"),
    ("whole-period column tests", "                # the end-state test below with the period's bounds"),
    ("sub-step screen with the period's bounds", "                    lim = clear[q, i] - tol\n"),
    ("sub-step end-state tests", "                    # the chord between the RK4 states, minus the jump"),
    ("chord in squares", "                    lb = 0.5 * (sg * math.sqrt(da2)"),
    ("two-end speed bound, chord lower bounds", "                    if not _PRUNE or lb < lim:  # the exact motion"),
    ("exact motion: cache, start test, refinement", "        for q in range(2 if cand else 0):"),
    ("inactive candidate columns", "        hit = False"),
    ("first-violation search", "        for q in range(4):\n            for i in range(N):\n                tf = t_first"),
)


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


def _cases(args: argparse.Namespace) -> list:
    out = []
    for name, sc, term in (("paper", scenarios.paper(), "any"), ("paper, no-term", scenarios.paper(), None),
                           ("random(10, 2)", scenarios.random(10, 2, seed=0), "any")):
        e, data = capture(sc, args.copies, args.steps, term)
        c = e._continuous
        out.append(dict(name=name, dynamics=sc.dynamics, layout=c.layout, xo=c.xo, uo=c.uo, dt=e.dt, N=e.N,
                        data=data))
    return out


def _time(case: dict, repeats: int, backend: str = "numba") -> tuple[float, float]:
    """Best CPU seconds per copy-period of ``BatchChecker.check`` over the captured periods, and the violated
    (agent, spec) pairs per copy."""
    traj, U, W, t0, offset, targets = case["data"]
    chk = BatchChecker(case["dynamics"], case["layout"], case["xo"], case["uo"], backend=backend)
    J, N = traj.shape[0], case["N"]
    out = (np.empty((J, 4, N)), np.empty((J, 4, N), np.int64), np.empty((J, 4, N)), np.empty((J, 4, N), np.int64))
    run = (np.arange(J), traj, U, W, case["dt"], t0, offset, targets, *out)
    chk.check(*run)
    best = np.inf
    for _ in range(repeats):
        t = time.process_time()
        chk.check(*run)
        best = min(best, time.process_time() - t)
    return best / J, (out[0] <= 0).sum() / J


# -- --counts: the reference path with counters ---------------------------------------------------------
#: (statement text, its occurrences in the kernel, the counter name of each occurrence); a counter goes
#: before the statement at that statement's indentation
_COUNTED = (
    ("state[i, c] = 1", 1, ("active columns",)),
    ("state[i, c] = 2", 1, ("columns decided for the whole period",)),
    ("lbs[s, i, c] = math.nan", 5, ("sub-steps: period screen (keep-out)", "sub-steps: period screen (keep-in)",
                                    "sub-steps: end-state test (keep-out)", "sub-steps: end-state test (keep-in)",
                                    "sub-steps: chord in squares")),
    ("lbs[s, i, c] = lb\n                        continue", 1, ("sub-steps: two-end speed bound",)),
    ("cl, lam = _chord_lower(a0, a1, a2, b0, b1, b2, sg, off, dt * dt * 0.5 * A)\n                    if cl - e > lb:",
     1, ("sub-steps: chord lower bound",)),
    ("hit = -1\n                        if ag:", 1, ("sub-steps: exact motion",)),
    ("U2 = rvals[hit, 2]", 1, ("  pair cache hits",)),
    ("U2 = Uref\n", 1, ("  starts certified as the minimum",)),
    ("U2, tU, imp = _refine(", 1, ("  refinements",)),
    ("clear[q, i] = U2\n", 1, ("  reported minimum lowered",)),
)


def _counting_kernel(counter: collections.Counter) -> Any:
    """A copy of ``_batch_core`` with a counter before each statement of :data:`_COUNTED`."""
    src = inspect.getsource(_ct_core._batch_core)
    for text, times, names in _COUNTED:
        if src.count(text) != times:
            raise RuntimeError(f"the kernel changed: {text.splitlines()[0]!r} occurs {src.count(text)} times, "
                               f"not {times}; update bench/continuous_kernel.py's counters")
        parts = src.split(text)
        out = parts[0]
        for k, name in enumerate(names):
            line_start = out.rfind("\n") + 1
            indent = out[line_start:]
            out += f"_CNT[{name!r}] += 1\n" + indent + text + parts[k + 1]
        src = out
    ns = dict(vars(_ct_core))
    ns["_CNT"] = counter
    exec(compile(src, "<counting _batch_core>", "exec"), ns)
    return ns["_batch_core"]


def counts(cases: list, periods: int) -> None:
    counter: collections.Counter = collections.Counter()
    kernel = _counting_kernel(counter)
    orig_core, orig_first = _ct_loops._batch_core, _ct_search._first_time

    def first_time(*a: Any) -> float:
        counter["first-violation sub-steps searched"] += 1
        return orig_first(*a)

    _ct_loops._batch_core, _ct_search._first_time = kernel, first_time
    rows, results = [], []
    try:
        for case in cases:
            counter.clear()
            pick = np.unique(np.linspace(0, case["data"][0].shape[0] - 1, periods).astype(np.int64))  # every step's
            traj, U, W, t0, offset, targets = (np.ascontiguousarray(a[pick]) for a in case["data"])
            J, N = traj.shape[0], case["N"]
            chk = BatchChecker(case["dynamics"], case["layout"], case["xo"], case["uo"], backend="numpy")
            out = (np.empty((J, 4, N)), np.empty((J, 4, N), np.int64), np.empty((J, 4, N)),
                   np.empty((J, 4, N), np.int64))
            chk.check(np.arange(J), traj, U, W, case["dt"], t0, offset, targets, *out)
            rows.append((case["name"], J, {k: v / J for k, v in counter.items()}))
            results.append((case, (traj, U, W, t0, offset, targets), out))
    finally:
        _ct_loops._batch_core, _ct_search._first_time = orig_core, orig_first
    for case, (traj, U, W, t0, offset, targets), out in results:  # the counters changed nothing
        J, N = traj.shape[0], case["N"]
        ref = (np.empty((J, 4, N)), np.empty((J, 4, N), np.int64), np.empty((J, 4, N)), np.empty((J, 4, N), np.int64))
        chk = BatchChecker(case["dynamics"], case["layout"], case["xo"], case["uo"], backend="numba")
        chk.check(np.arange(J), traj, U, W, case["dt"], t0, offset, targets, *ref)
        if not all(np.array_equal(a, b) for a, b in zip(out, ref, strict=True)):
            raise RuntimeError(f"{case['name']}: the counting kernel's results differ from the compiled check's")
    names = [n for _, _, ns in _COUNTED for n in ns] + ["first-violation sub-steps searched"]
    print(f"{'per copy-period':42}" + "".join(f"{name:>18}" for name, _, _ in rows))
    for n in names:
        print(f"{n:42}" + "".join(f"{r.get(n, 0.0):18.2f}" for _, _, r in rows))
    print(f"({', '.join(f'{name}: {J} periods' for name, J, _ in rows)})")


# -- --stages: truncated compiled builds ----------------------------------------------------------------
def _stage_worker(path: str, stage: int, repeats: int) -> None:
    """In a subprocess with a private numba cache: compile the kernel stopped before stage ``stage``'s end
    statement (``len(STAGES)``: the whole kernel) and print its time per copy-period for every case."""
    src = inspect.getsource(_ct_core._batch_core)
    if stage < len(STAGES):
        text = STAGES[stage][1]
        if src.count(text) != 1:
            raise RuntimeError(f"the kernel changed: the end of stage {STAGES[stage][0]!r} is not found once; "
                               "update bench/continuous_kernel.py's STAGES")
        indent = text[: len(text) - len(text.lstrip())]
        src = src.replace(text, indent + "continue\n" + text)
    ns = dict(vars(_ct_core))
    exec(compile(src, os.path.join(os.environ["NUMBA_CACHE_DIR"], "stage.py"), "exec"), ns)
    _ct_loops._batch_core = ns["_batch_core"]
    _ct_loops._FAST = None  # (compiled at import by the engine: compile again with this kernel)
    _ct_loops._FAST_BATCH.clear()
    _ct_loops._fast()
    with open(path, "rb") as f:
        cases = pickle.load(f)
    print(" ".join(f"{_time(c, repeats)[0] * 1e6:.4f}" for c in cases), flush=True)


def stages(cases: list, repeats: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "cases.pkl")
        with open(path, "wb") as f:
            pickle.dump(cases, f)
        rows = []
        for k in range(len(STAGES) + 1):
            cache = os.path.join(tmp, f"numba{k}")
            os.mkdir(cache)
            env = dict(os.environ, NUMBA_CACHE_DIR=cache)
            res = subprocess.run([sys.executable, __file__, "--stage-worker", str(k), "--repeats", str(repeats),
                                  "--cases", path], env=env, capture_output=True, text=True, check=True)
            rows.append([float(x) for x in res.stdout.split()[-len(cases):]])
            name = STAGES[k][0] if k < len(STAGES) else "(the whole kernel)"
            print(f"  stopped after stage {k:2d} ({name}): " + ", ".join(f"{v:.3f}" for v in rows[-1]), flush=True)
    print(f"\n{'us per copy-period, cost of each stage':48}" + "".join(f"{c['name']:>16}" for c in cases))
    prev = [0.0] * len(cases)
    for k, row in enumerate(rows):
        name = STAGES[k][0] if k < len(STAGES) else "output times"
        print(f"{name:48}" + "".join(f"{v - p:16.3f}" for v, p in zip(row, prev, strict=True)))
        prev = row
    print(f"{'whole kernel':48}" + "".join(f"{v:16.3f}" for v in rows[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--copies", type=int, default=256)
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=10)
    ap.add_argument("--counts", action="store_true", help="count how the work is decided (reference path)")
    ap.add_argument("--count-periods", type=int, default=256)
    ap.add_argument("--stages", action="store_true", help="time the compiled kernel stage by stage")
    ap.add_argument("--stage-worker", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--cases", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.stage_worker is not None:
        _stage_worker(args.cases, args.stage_worker, args.repeats)
        return
    cases = _cases(args)
    if args.counts:
        counts(cases, args.count_periods)
        return
    if args.stages:
        stages(cases, args.repeats)
        return
    for case in cases:
        per, viol = _time(case, args.repeats)
        J = case["data"][0].shape[0]
        print(f"{case['name']:16} {per * 1e6:6.2f} us per copy-period ({J} periods, "
              f"{viol:.2f} violated (agent, spec) per copy)", flush=True)


if __name__ == "__main__":
    main()
