"""The RL results of RESULTS.md in one command: ``python -m dnmpc_gym.training.rl_results``.

Runs, in order, the ``dnmpc-gym`` commands listed in :data:`STEPS` (printing
each before it runs) and writes everything under ``runs/`` (models;
gitignored) and ``results/rl/`` (tables, JSON, learning curves). The steps are
the current recipes of RESULTS.md section 0: the ``paper``, ``random`` and
``random-filter`` presets x 5 training seeds (:mod:`dnmpc_gym.training.sweep`,
Ray tasks on both local cores; ``--address`` for a cluster, ``--backend
sequential`` without Ray), each evaluated on 100 held-out episodes per seed,
unfiltered and behind the filter given the policy (the random presets under the
ball, the worst case at the bound and the paper's sinusoid; the paper preset's
filtered rows on the first 20), the random preset's prior alone, and the DNMPC
rows on the same episodes; across-seed means with 95 % stratified bootstrap
intervals in ``results/rl/seeds_*/summary.md``. ``--legacy`` adds the earlier
single-seed steps of sections 1-3 (:data:`LEGACY_STEPS`, ~85 min).

Cost on the 2-core machine, not measured end to end: 5 paper trainings of ~10
minutes, 5 random trainings of a fixed 368,640 timesteps (1.5-2.5 min each at load
4-7, RESULTS.md 0.6.3), 5 random-filter trainings (timestep budget), plus about
1,500 filtered random-team episodes at 4-8 s each (a time-out 40-150 s) on the
loaded machine (RESULTS.md 0.6.2-0.6.3), so **more than the 2 hours the issue
asks for** unless the machine is quiet; every step resumes where it
stopped (finished runs and finished episodes are kept), so it can be run in pieces.

``--only NAME[,NAME]`` runs a subset of steps by name; ``--dry-run`` prints
the commands only. Every step is an ordinary CLI call, so any of them can be
rerun by hand; ``dnmpc-gym sweep ... --collect`` writes a step's tables from the
episodes finished so far without running anything.

**Resumable step by step.** A finished step leaves
``results/rl/steps/NAME.json`` (its command, exit code and wall time); a
rerun skips it, and refuses (naming the step) to run a finished step whose
command has changed unless ``--force NAME`` is given. Inside a sweep step
finished runs are skipped too (``runs/sweep/PRESET/seedS/sweep_result.json``), and
finished held-out episodes (``runs/sweep/PRESET/seedS/episodes/*.jsonl``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import time
from pathlib import Path

__all__ = ["STEPS", "LEGACY_STEPS", "main"]

_BALL = json.dumps({"disturbance": "ball"})
#: evaluation seeds start here: disjoint from the demo seeds (0-59, 1000-1059)
#: and from the training copies' first resets (0 .. n_envs - 1).
EVAL_SEED = "10000"

#: the held-out evaluation of the random presets: 100 episodes per seed for every setting (the filtered ones
#: included), under the ball, the worst case at the bound and the paper's sinusoid.
RANDOM_EVAL = ["--episodes", "100", "--filter-episodes", "100", "--disturbances", "ball,worst_case,paper"]

#: the current recipes (RESULTS.md, section 0): the three presets x 5 training seeds on Ray, their held-out
#: evaluations, and the reference rows. Every sweep step is resumable run by run and episode by episode.
STEPS: list[tuple[str, list[str]]] = [
    # the paper preset (sections 0.1-0.4.1): 100 held-out episodes per seed, the first 20 behind the filter
    ("seed_sweep_paper", ["sweep", "--presets", "paper", "--seeds", "0-4", "--episodes", "100",
                          "--filter-episodes", "20", "--root", "runs/sweep", "--results", "results/rl/seeds_paper"]),
    # the random preset (residual PPO over the potential-field prior, section 0.6.0) and its prior alone
    ("seed_sweep_random", ["sweep", "--presets", "random", "--seeds", "0-4", *RANDOM_EVAL, "--prior",
                           "--root", "runs/sweep", "--results", "results/rl/seeds_random"]),
    # the random-filter preset: the same residual recipe with the filter in the training loop
    ("seed_sweep_random_filter", ["sweep", "--presets", "random-filter", "--seeds", "0-4", *RANDOM_EVAL,
                                  "--root", "runs/sweep", "--results", "results/rl/seeds_random_filter"]),
    # the DNMPC and DNMPC + filter rows on the random presets' held-out episodes (once: the same for every seed)
    ("random_reference", ["sweep", "--presets", "random", "--seeds", "none", "--reference", *RANDOM_EVAL,
                          "--root", "runs/sweep", "--results", "results/rl/random_reference"]),
]

#: the earlier single-seed record (RESULTS.md, sections 1-3; ``--legacy`` runs them, after the current steps).
LEGACY_STEPS: list[tuple[str, list[str]]] = [
    # -- paper scenario: DNMPC demos -> BC -> PPO (the 30-minute run) -------------------------
    ("demos_paper", ["demos", "--scenario", "paper", "--episodes", "60", "--out", "runs/demos_paper.npz",
                     "--env-config", _BALL, "--action-noise", "0.1", "--only-success", "--seed", "0"]),
    ("train_paper", ["train", "--algo", "ppo", "--scenario", "paper", "--init", "bc:runs/demos_paper.npz",
                     "--bc-epochs", "50", "--bc-log-std", "-2.5", "--env-config", _BALL,
                     "--timesteps", "20000000", "--max-minutes", "29", "--seed", "0", "--out", "runs/ppo_paper"]),
    ("eval_paper_a", ["evaluate", "--policies", "ppo:runs/ppo_paper,dnmpc,random", "--scenarios", "paper",
                      "--episodes", "100", "--seed", EVAL_SEED, "--out", "results/rl/paper_a"]),
    ("eval_paper_b", ["evaluate", "--policies", "filter:ppo:runs/ppo_paper,filter:random", "--scenarios", "paper",
                      "--episodes", "100", "--seed", EVAL_SEED, "--out", "results/rl/paper_b"]),
    ("eval_paper_c", ["evaluate", "--policies", "filter:dnmpc", "--scenarios", "paper",
                      "--episodes", "100", "--seed", EVAL_SEED, "--out", "results/rl/paper_c"]),
    ("merge_paper", ["evaluate", "--merge", "results/rl/paper_a,results/rl/paper_b,results/rl/paper_c",
                     "--out", "results/rl/paper"]),
    ("eval_ball_a", ["evaluate", "--policies", "ppo:runs/ppo_paper,dnmpc,random", "--scenarios", "paper",
                     "--disturbance", "ball", "--episodes", "100", "--seed", EVAL_SEED,
                     "--out", "results/rl/paper_ball_a"]),
    ("eval_ball_b", ["evaluate", "--policies", "filter:ppo:runs/ppo_paper,filter:random", "--scenarios", "paper",
                     "--disturbance", "ball", "--episodes", "100", "--seed", EVAL_SEED,
                     "--out", "results/rl/paper_ball_b"]),
    ("merge_ball", ["evaluate", "--merge", "results/rl/paper_ball_a,results/rl/paper_ball_b",
                    "--out", "results/rl/paper_ball"]),
    # -- follow-up (8 min): the same BC + PPO trained under the paper's own sinusoidal disturbance
    ("train_paper_sin", ["train", "--algo", "ppo", "--scenario", "paper", "--init", "bc:runs/demos_paper.npz",
                         "--bc-epochs", "50", "--bc-log-std", "-2.5", "--timesteps", "20000000",
                         "--max-minutes", "8", "--seed", "0", "--out", "runs/ppo_paper_sin"]),
    ("eval_paper_sin", ["evaluate", "--policies", "ppo:runs/ppo_paper_sin", "--scenarios", "paper",
                        "--episodes", "100", "--seed", EVAL_SEED, "--out", "results/rl/paper_sin"]),
    ("eval_paper_sin_ball", ["evaluate", "--policies", "ppo:runs/ppo_paper_sin", "--scenarios", "paper",
                             "--disturbance", "ball", "--episodes", "100", "--seed", EVAL_SEED,
                             "--out", "results/rl/paper_sin_ball"]),
    ("curves_paper", ["curves", "--runs", "ball (29 min)=runs/ppo_paper,paper sinusoid (8 min)=runs/ppo_paper_sin",
                      "--window", "200", "--out", "results/rl/paper_curves.png"]),
    # -- random scenarios (N = 3): filter in the loop, BC vs from scratch ------------------------
    ("demos_random", ["demos", "--scenario", "random", "--episodes", "60", "--out", "runs/demos_random.npz",
                      "--action-noise", "0.1", "--only-success", "--seed", "1000"]),
    ("train_random_scratch", ["train", "--algo", "ppo", "--scenario", "random", "--safety-filter",
                              "--correction-penalty", "0.5", "--timesteps", "20000000", "--max-minutes", "8",
                              "--seed", "0", "--out", "runs/ppo_random_filter"]),
    ("train_random_bc", ["train", "--algo", "ppo", "--scenario", "random", "--safety-filter",
                         "--correction-penalty", "0.5", "--init", "bc:runs/demos_random.npz", "--bc-epochs", "50",
                         "--bc-log-std", "-2.5", "--timesteps", "20000000", "--max-minutes", "8", "--seed", "0",
                         "--out", "runs/ppo_random_filter_bc"]),
    ("curves_random", ["curves", "--runs", "scratch=runs/ppo_random_filter,BC=runs/ppo_random_filter_bc",
                       "--window", "50", "--out", "results/rl/random_bc_vs_scratch.png"]),
    ("eval_random_a", ["evaluate", "--policies", "ppo:runs/ppo_random_filter,ppo:runs/ppo_random_filter_bc,dnmpc,random",
                       "--scenarios", "random", "--episodes", "100", "--seed", EVAL_SEED,
                       "--out", "results/rl/random_a"]),
    ("eval_random_b", ["evaluate", "--policies", "filter:ppo:runs/ppo_random_filter",
                       "--scenarios", "random", "--episodes", "100", "--seed", EVAL_SEED,
                       "--out", "results/rl/random_b"]),
    ("eval_random_c", ["evaluate", "--policies", "filter:ppo:runs/ppo_random_filter_bc",
                       "--scenarios", "random", "--episodes", "100", "--seed", EVAL_SEED,
                       "--out", "results/rl/random_c"]),
    ("merge_random", ["evaluate", "--merge", "results/rl/random_a,results/rl/random_b,results/rl/random_c",
                      "--out", "results/rl/random"]),
]

#: where finished steps are recorded.
STEP_DIR = "results/rl/steps"


def main(argv: list[str] | None = None) -> int:
    from dnmpc_gym.cli import main as cli

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default=None, help="comma list of step names")
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--address", default=None, help="Ray cluster for the seed sweep (default: local, 2 CPUs)")
    p.add_argument("--backend", choices=["ray", "sequential"], default="ray", help="seed sweep backend")
    p.add_argument("--force", default="", help="comma list of finished steps to run again")
    p.add_argument("--legacy", action="store_true", help="also the earlier single-seed steps (sections 1-3)")
    args = p.parse_args(argv)
    steps = STEPS + (LEGACY_STEPS if args.legacy or args.only else [])
    force = {n for n in args.force.split(",") if n}
    names = set(args.only.split(",")) if args.only else None
    unknown = (names or set()) - {n for n, _ in steps}
    if unknown:
        raise SystemExit(f"unknown steps {sorted(unknown)}; steps: {[n for n, _ in steps]}")
    done_dir = Path(STEP_DIR)
    for name, step in steps:
        if names is not None and name not in names:
            continue
        step = list(step)
        if step[0] == "sweep":
            step += ["--backend", args.backend] + (["--address", args.address] if args.address else [])
        marker = done_dir / f"{name}.json"
        if marker.exists() and name not in force:
            old = json.loads(marker.read_text())
            if old.get("command") != step:
                raise SystemExit(f"step {name} finished with another command ({shlex.join(old.get('command', []))}); "
                                 f"its results are not overwritten: rerun with --force {name}")
            print(f"# {name}: finished before ({marker}), skipped", flush=True)
            continue
        print(f"# {name}\ndnmpc-gym {shlex.join(step)}", flush=True)
        if args.dry_run:
            continue
        t0 = time.time()
        rc = cli(step)
        print(f"# {name}: exit {rc}, {time.time() - t0:.0f} s", flush=True)
        if rc:
            return rc
        done_dir.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"command": step, "exit": rc, "wall_time_s": time.time() - t0}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
