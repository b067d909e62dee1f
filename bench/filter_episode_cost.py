"""Per-episode cost of PPO + the safety filter on random teams: an old checkout against this one.

The episodes of the RL pipeline's ``ppo+filter`` rows
(:func:`dnmpc_gym.training.sweep_runs.evaluate_run`): ``SafetyFilterWrapper(env,
policy=SB3Policy(run_dir))`` on ``random_team(seed)`` for the held-out seeds ``start + i``, one
disturbance model at a time. Two worker processes per disturbance, one importing the old checkout
(``--old``), one this checkout, each warmed up by one episode (compilation, model load), run the
same seeds in alternation (old first on even seeds, new first on odd ones), so that a loaded
machine slows both alike. Printed per disturbance: the mean wall and CPU seconds per episode of
each, their ratios (old / new), and whether both took the same decisions (a digest of every
step's proposed and applied actions, the filter's infos without wall times, and the episode's
metrics without wall times). Never asserts.

Usage::

    git worktree add /tmp/old main            # the code to compare against
    PYTHONPATH=. python bench/filter_episode_cost.py --old /tmp/old --model RUN_DIR --episodes 10
    PYTHONPATH=. python bench/filter_episode_cost.py --old /tmp/old --model RUN_DIR --disturbances worst_case \
        --seeds 555049,555042            # chosen episodes (e.g. the longest of a run's episodes cache)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

HERE = Path(__file__).resolve().parents[1]
#: wall-clock entries: left out of the digest
TIMING = {"compute_ms", "policy_ms", "filter_ms", "solve_ms", "wall_s"}


def _feed(h: Any, value: Any) -> None:
    if isinstance(value, dict):
        for k in sorted(value):
            if k not in TIMING:
                h.update(str(k).encode())
                _feed(h, value[k])
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _feed(h, v)
        h.update(b"]")
    elif isinstance(value, (np.ndarray, np.generic, float, int, bool)):
        a = np.asarray(value)
        h.update(str(a.dtype.kind).encode() + str(a.shape).encode())
        h.update(np.ascontiguousarray(a, dtype=float if a.dtype.kind in "fiub" else a.dtype).tobytes())
    else:
        h.update(repr(value).encode())


def worker(model: str, disturbance: str) -> None:
    """Run the episodes asked for on stdin (one seed per line); one JSON line per episode on stdout."""
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
    from dnmpc_gym.training.evaluate import run_episode
    from dnmpc_gym.training.policies import SB3Policy
    from dnmpc_gym.training.presets import random_team

    policy = SB3Policy(model)
    env = None
    digest = None

    def record(step):
        def wrapped(actions):
            out = step(actions)
            _feed(digest, {k: np.asarray(v, float) for k, v in actions.items()})
            _feed(digest, {a: out[4][a].get("safety_filter") for a in sorted(out[4])})
            _feed(digest, {a: out[4][a].get("applied_action") for a in sorted(out[4])})
            return out
        return wrapped

    for line in sys.stdin:
        seed = int(line)
        if env is None:
            env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=random_team(seed), disturbance=disturbance),
                                      policy=policy)
            env.step = record(env.step)
        digest = hashlib.sha256()
        w0, c0 = time.perf_counter(), time.process_time()
        ep = run_episode(env, policy, seed, options={"scenario": random_team(seed)})
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        _feed(digest, ep)
        print(json.dumps({"seed": seed, "wall_s": wall, "cpu_s": cpu, "length": ep["length"],
                          "n_agents": env.unwrapped.scenario.n_agents, "digest": digest.hexdigest()}), flush=True)


class Worker:
    def __init__(self, checkout: Path, model: str, disturbance: str) -> None:
        env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--worker", "--model", model,
                                      "--disturbance", disturbance], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     text=True, env=env, cwd=str(checkout))

    def run(self, seed: int) -> dict:
        self.proc.stdin.write(f"{seed}\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"worker stopped (exit code {self.proc.poll()})")
        return json.loads(line)

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--old", help="the checkout to compare against (its root directory)")
    ap.add_argument("--model", required=True, help="a trained run directory (model.zip, vecnormalize.npz, "
                    "config.json)")
    ap.add_argument("--disturbances", default="ball,worst_case,paper")
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--start", type=int, default=555000, help="first held-out seed")
    ap.add_argument("--seeds", help="comma-separated held-out seeds to run instead of --start/--episodes "
                    "(e.g. the long episodes of a run's episode cache)")
    ap.add_argument("--verbose", action="store_true", help="one line per episode pair")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--disturbance", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args.model, args.disturbance)
        return
    if not args.old:
        ap.error("--old is required (a checkout of the code to compare against)")
    old_root = Path(args.old).resolve()
    seeds = ([int(s) for s in args.seeds.split(",")] if args.seeds
             else list(range(args.start, args.start + args.episodes)))
    print(f"old: {old_root}\nnew: {HERE}\nmodel: {args.model}; seeds {seeds[0]}..{seeds[-1]}; "
          "s per episode (mean), ratio old / new")
    rows = []
    for dist in args.disturbances.split(","):
        old, new = Worker(old_root, args.model, dist), Worker(HERE, args.model, dist)
        try:
            for w in (old, new):
                w.run(args.start)  # warm up: compilation, model load, the first filter build
            res: dict[str, list[dict]] = {"old": [], "new": []}
            for k, s in enumerate(seeds):
                order = (("old", old), ("new", new)) if k % 2 == 0 else (("new", new), ("old", old))
                for name, w in order:
                    res[name].append(w.run(s))
                if args.verbose:
                    a, b = res["old"][-1], res["new"][-1]
                    print(f"  {dist} seed {s} N={b['n_agents']} {b['length']} steps: wall {a['wall_s']:.2f} -> "
                          f"{b['wall_s']:.2f} s, cpu {a['cpu_s']:.2f} -> {b['cpu_s']:.2f} s, "
                          f"same {a['digest'] == b['digest']}", flush=True)
        finally:
            old.close()
            new.close()
        same = sum(a["digest"] == b["digest"] for a, b in zip(res["old"], res["new"], strict=True))
        wo, wn = (np.mean([e["wall_s"] for e in res[k]]) for k in ("old", "new"))
        co, cn = (np.mean([e["cpu_s"] for e in res[k]]) for k in ("old", "new"))
        steps = np.mean([e["length"] for e in res["new"]])
        rows.append((dist, wo, wn, co, cn, same))
        print(f"{dist:12s} wall {wo:6.2f} -> {wn:6.2f} s (x{wo / wn:.2f})   cpu {co:6.2f} -> {cn:6.2f} s "
              f"(x{co / cn:.2f})   {steps:.0f} steps/episode   same decisions {same}/{len(seeds)}", flush=True)
    if rows:
        wo, wn, co, cn = (np.mean([r[k] for r in rows]) for k in (1, 2, 3, 4))
        print(f"{'mean':12s} wall {wo:6.2f} -> {wn:6.2f} s (x{wo / wn:.2f})   cpu {co:6.2f} -> {cn:6.2f} s "
              f"(x{co / cn:.2f})")


if __name__ == "__main__":
    main()
