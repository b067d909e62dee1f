"""The RL results of RESULTS.md in one command: ``python -m dnmpc_gym.training.rl_results``.

Runs, in order, the ``dnmpc-gym`` commands listed in :data:`STEPS` (printing
each before it runs) and writes everything under ``runs/`` (models;
gitignored) and ``results/rl/`` (tables, JSON, learning curves). The current
recipes of RESULTS.md section 0 are **one** seed sweep (:mod:`dnmpc_gym.training.sweep`,
Ray tasks on both local cores; ``--address`` for a cluster, ``--backend
sequential`` without Ray): the ``random-filter``, ``paper`` and ``random`` presets x
5 training seeds, each on a **timestep budget** (the same models on any machine and
backend), evaluated on 100 held-out episodes per seed unfiltered under the ball,
the worst case at the bound and the paper's sinusoid, and behind the filter given
the policy on each preset's :data:`~dnmpc_gym.training.sweep.PRESET_FILTER_EPISODES`
(100 on every row of every preset); the random presets' prior alone and the DNMPC rows on the same 100 episodes;
across-seed means with 95 % stratified bootstrap intervals in
``results/rl/seeds/summary.md``. ``--legacy`` adds the earlier single-seed steps of
sections 1-3 (:data:`LEGACY_STEPS`, ~85 min).

**The 2-hour budget.** ``--dry-run`` prints the commands and an
estimate (:func:`estimate`) from the measured costs per training and per held-out
episode (:data:`TRAIN_COST_S`, :data:`EPISODE_COST_S`, measured on one core of the
2-core machine in the end-to-end runs, with the other core loaded): the sweep's tasks
scheduled in submission order on 2 cores (the long untrained rows first), and what
is still to run given the finished trainings and episodes; a test checks the
estimate against :data:`BUDGET_S` (2 hours): with 100 held-out episodes per seed on every row it is
126 minutes (143 before the ninth session's filter speed-ups, the copied warm starts and the re-measured
filtered training), over the budget, and that test is a strict ``xfail`` saying so. The episode costs are
those of the seventh and eighth sessions' end-to-end runs (per preset: ``random-filter``'s filtered episodes
cost more than ``random``'s), the filtered ones scaled by the measured speed-ups of the ninth (the same
decisions; see the comments); ``random-filter``'s training was re-measured in the ninth.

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
import hashlib
import json
import shlex
import time
from pathlib import Path

__all__ = ["STEPS", "LEGACY_STEPS", "REPORT_STEPS", "main"]

_BALL = json.dumps({"disturbance": "ball"})
#: evaluation seeds start here: disjoint from the demo seeds (0-59, 1000-1059)
#: and from the training copies' first resets (0 .. n_envs - 1).
EVAL_SEED = "10000"

#: the held-out evaluation of every trained run: 100 episodes per seed unfiltered under the ball, the worst case
#: at the bound and the paper's sinusoid; behind the filter given the policy the preset's
#: :data:`~dnmpc_gym.training.sweep.PRESET_FILTER_EPISODES` (100 on every row of every preset).
SWEEP_EVAL = ["--episodes", "100", "--filter-episodes", "preset", "--disturbances", "ball,worst_case,paper"]
#: the rows without training on the random presets' 100 held-out episodes, under the ball: the DNMPC and the
#: DNMPC + filter, the prior alone and behind the filter (the same episodes as the PPO rows).
REFERENCE_EVAL = ["--reference", "--reference-disturbances", "ball", "--reference-episodes", "100",
                  "--reference-filter-episodes", "100"]

#: the current recipes (RESULTS.md, section 0) in **one** Ray sweep, so that the 17 tasks (the three presets x 5
#: training seeds, the prior's rows, the DNMPC rows) keep both cores busy; the rows without training, then the
#: longest tasks (random-filter: the random preset's training, then the filter in the loop) are submitted first.
#: Every preset trains on a timestep budget (the same models on any machine); resumable run by run and episode
#: by episode.
STEPS: list[tuple[str, list[str]]] = [
    ("seed_sweep", ["sweep", "--presets", "random-filter,paper,random", "--seeds", "0-4", *SWEEP_EVAL, "--prior",
                    *REFERENCE_EVAL, "--root", "runs/sweep", "--results", "results/rl/seeds"]),
    ("results_md", ["results-md", "--results", "results/rl/seeds", "--steps", "results/rl/steps", "--out",
                    "RESULTS.md", "--docs", "docs/rl"]),
]
#: steps that only read finished results and write a report: run every time (no marker, nothing to resume).
REPORT_STEPS = frozenset({"results_md"})

#: measured costs on one core of the reference 2-core machine (torch 1 thread, the sweep's Ray workers on both
#: cores beside other jobs: load average 4-9), what ``--dry-run`` estimates from. Training: wall seconds per seed
#: of the sweep task (``train_task_s`` of ``sweep_result.json``: env builds, demos and the warm start included).
#: Evaluation: mean wall seconds per held-out episode (``wall_s`` of the sweep's episode files), by (preset,
#: setting, disturbance), else by (scenario kind, setting, disturbance). Every figure is from the end-to-end runs
#: of the seventh and eighth sessions (RESULTS.md, "Current results"), rounded up.
TRAIN_COST_S: dict[str, float] = {
    "paper": 70.0,  # demos + BC + 983,040 timesteps: 54-64 s per seed (learn 30-33 s)
    "random": 70.0,  # 368,640 timesteps: 52-59 s per seed
    # the warm start + 36,864 timesteps behind the filter. The seventh session's pipeline run (load 5-9: other
    # jobs on the 2 cores) took 292 / 446 / 376 / 600 / 601 s for seeds 0-4, seeds 3 and 4 stopped by the
    # 10-minute guard at 31,104 and 35,784 timesteps. Re-measured in the ninth session on the code with its filter
    # speed-ups, `dnmpc-gym train --preset random-filter --seed S` as its own process with the other core busy
    # (a second training or a bench: the pipeline's two workers): 148 / 202 / 175 / 385 / 297 s wall, every seed
    # the full 36,864 timesteps (seeds 0-2 give the pipeline's models byte for byte; 3 and 4 train further than
    # the guard let them): mean 241 s, rounded up
    "random-filter": 250.0,
}
EPISODE_COST_S: dict[tuple[str, str, str], float] = {
    # 5 x 100 episodes each unless noted (mean; median in the comment where the time-outs make the mean)
    ("random", "ppo", "ball"): 0.1, ("random", "ppo", "worst_case"): 0.25, ("random", "ppo", "paper"): 0.1,
    # the ppo+filter rows: the end-to-end runs' means (2.4 / 3.9 / 2.3 s; medians and maxima in the comments)
    # scaled by the ninth session's filter speed-ups, which take the same decisions: new = old / (old / new CPU s
    # per episode of bench/filter_episode_cost.py, seed 0's model, held-out seeds 555000-555019, in alternation)
    ("random", "ppo+filter", "ball"): 2.2,  # 2.4 / 1.08; median 1.33, max 23
    ("random", "ppo+filter", "worst_case"): 3.8,  # 3.9 / 1.03; median 1.38, max 102
    ("random", "ppo+filter", "paper"): 2.1,  # 2.3 / 1.07; median 1.20, max 34
    ("random-filter", "ppo", "ball"): 0.25, ("random-filter", "ppo", "worst_case"): 0.55,
    ("random-filter", "ppo", "paper"): 0.15,
    ("random-filter", "ppo+filter", "ball"): 3.6,  # 4.0 / 1.12 (as the random rows); median 2.11, max 66
    ("random-filter", "ppo+filter", "worst_case"): 5.6,  # 6.0 / 1.08; median 2.11, max 160
    ("random-filter", "ppo+filter", "paper"): 3.2,  # 3.4 / 1.06; median 1.64, max 64
    # the rows without training (1 x 100, under the ball): the prior alone and behind the filter, the DNMPC
    # alone and behind the filter with its plans
    ("random", "prior", "ball"): 0.1, ("random", "prior+filter", "ball"): 1.8,
    ("random", "dnmpc", "ball"): 1.2, ("random", "dnmpc+filter", "ball"): 2.4,
    # not in the pipeline's rows (other disturbances of the rows without training): the seventh session's
    # figures of the same kind
    ("random", "prior", "worst_case"): 0.4, ("random", "prior", "paper"): 0.2,
    ("random", "prior+filter", "worst_case"): 4.2, ("random", "prior+filter", "paper"): 2.5,
    ("random", "dnmpc", "worst_case"): 1.0, ("random", "dnmpc", "paper"): 1.0,
    ("random", "dnmpc+filter", "worst_case"): 1.7, ("random", "dnmpc+filter", "paper"): 1.7,
    # the paper scenario (100 steps): PPO alone 0.01-0.04 s; behind the filter ball 0.20 s, worst case 1.58 s,
    # sinusoid 0.21 s
    ("paper", "ppo", "ball"): 0.05, ("paper", "ppo", "worst_case"): 0.05, ("paper", "ppo", "paper"): 0.05,
    ("paper", "ppo+filter", "ball"): 0.2, ("paper", "ppo+filter", "worst_case"): 1.6,
    ("paper", "ppo+filter", "paper"): 0.25,
}
#: the 2-hour budget of issue 10 (seconds, both cores).
BUDGET_S = 7200.0
#: cores of the reference machine (the local Ray cluster's ``--num-cpus``).
CORES = 2
#: seconds to start and stop a local Ray cluster, per sweep step.
RAY_OVERHEAD_S = 30.0


def _task_cost(spec: dict, finished_only: bool = False, copied: bool = False) -> float:
    """Seconds of one sweep task on one core: training (unless finished, or ``copied``: a warm start of the same
    training made by a task submitted before it, see :func:`warm_started_before`) plus every held-out episode not
    yet in its episode files. A (kind, setting, disturbance) without a measured cost raises ``KeyError`` naming it."""
    from dnmpc_gym.training import sweep

    ev, kind = spec["eval"], "paper" if spec["preset"] == "paper" else "random"
    total = 0.0
    if not (spec.get("reference") or spec.get("prior") or copied):
        done = finished_only and sweep._trained(sweep._train_config(spec))
        total += 0.0 if done else TRAIN_COST_S[spec["preset"]]
    for dist in ev["disturbances"]:
        for setting in ev["settings"]:
            n = sweep.episodes_of(ev, setting, dist)
            if finished_only:
                path = Path(spec["out"]) / "episodes" / f"{setting}|{dist}.jsonl"
                n -= max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0
            key = (spec["preset"], setting, dist)
            key = key if key in EPISODE_COST_S else (kind, setting, dist)
            if key not in EPISODE_COST_S:
                raise KeyError(f"no measured cost per episode for {key} (spec {spec['out']}); add it to "
                               "EPISODE_COST_S with its source")
            total += max(n, 0) * EPISODE_COST_S[key]
    return total


def warm_started_before(specs: list[dict]) -> list[bool]:
    """Per spec, whether its training is the warm start of a task submitted before it: a task of a preset with
    ``warm_start="preset:NAME"`` and the same seed trains ``NAME`` first (its first minute), and the ``NAME``
    task copies that run instead of training again (:func:`~dnmpc_gym.training.run_files.copy_finished_twin`;
    submitted later, it starts after that minute on the reference machine's FIFO schedule)."""
    from dnmpc_gym.training.presets import PRESETS

    warmed: set[tuple[str, int]] = set()
    out = []
    for sp in specs:
        trained = not (sp.get("reference") or sp.get("prior")) and not sp.get("train")
        out.append(trained and (sp["preset"], int(sp["seed"])) in warmed)
        warm = str(PRESETS.get(sp["preset"], {}).get("warm_start") or "")
        if trained and warm.startswith("preset:"):
            warmed.add((warm.split(":", 1)[1], int(sp["seed"])))
    return out


def _makespan(costs: list[float], cores: int) -> float:
    """Wall time of tasks started in order on ``cores`` workers, each task on the first free one (Ray's FIFO)."""
    free = [0.0] * cores
    for c in costs:
        k = min(range(cores), key=free.__getitem__)
        free[k] += c
    return max(free) if costs else 0.0


def estimate(steps: list[tuple[str, list[str]]] | None = None, cores: int = CORES,
             remaining: bool = False) -> dict:
    """The estimated wall time of ``steps`` (default :data:`STEPS`) on ``cores`` from the measured costs.

    Per sweep step: its tasks' costs (:func:`_task_cost`) scheduled in submission order on ``cores`` workers,
    plus :data:`RAY_OVERHEAD_S`; ``remaining=True`` leaves out finished trainings and episodes. Returns
    ``{"steps": {name: {"tasks", "core_s", "wall_s"}}, "wall_s": total}``.
    """
    out: dict = {"steps": {}, "wall_s": 0.0, "cores": cores}
    for name, step in steps if steps is not None else STEPS:
        if name in REPORT_STEPS:  # reads finished files only: seconds
            continue
        if step[0] != "sweep":
            raise ValueError(f"step {name}: no measured costs for `{step[0]}` steps (only sweep steps)")
        specs = _sweep_specs(step)
        costs = [_task_cost(sp, finished_only=remaining, copied=c) for sp, c in zip(specs, warm_started_before(specs),
                                                                                   strict=True)]
        wall = _makespan(costs, cores) + (RAY_OVERHEAD_S if any(costs) else 0.0)
        out["steps"][name] = {"tasks": len(specs), "core_s": sum(costs), "wall_s": wall,
                              "longest_task_s": max(costs, default=0.0)}
        out["wall_s"] += wall
    return out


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


def _specs_digest(step: list[str]) -> str | None:
    """A digest of the runs a sweep step stands for (its specs: recipes, seeds, evaluation counts), so that a
    finished step whose presets changed in the code is not taken as finished; ``None`` for other steps."""
    if step[0] != "sweep":
        return None
    return hashlib.sha256(json.dumps(_sweep_specs(step), sort_keys=True, default=str).encode()).hexdigest()


def _sweep_specs(step: list[str]) -> list[dict]:
    """The runs (specs) a ``sweep`` step's command line stands for, as ``dnmpc-gym sweep`` builds them."""
    from dnmpc_gym.training import sweep

    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    return sweep.specs_from_args(p.parse_args(step[1:]))


def main(argv: list[str] | None = None) -> int:
    from dnmpc_gym.cli import main as cli

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--only", default=None, help="comma list of step names")
    p.add_argument("--dry-run", action="store_true")
    p.add_argument("--address", default=None, help="Ray cluster for the seed sweep (default: local, 2 CPUs)")
    p.add_argument("--backend", choices=["ray", "sequential"], default="ray", help="seed sweep backend")
    p.add_argument("--force", default="", help="comma list of finished steps to run again")
    p.add_argument("--legacy", action="store_true", help="also the earlier single-seed steps (sections 1-3)")
    p.add_argument("--cores", type=int, default=CORES, help="cores the --dry-run estimate schedules on")
    args = p.parse_args(argv)
    steps = STEPS + (LEGACY_STEPS if args.legacy or args.only else [])
    force = {n for n in args.force.split(",") if n}
    names = set(args.only.split(",")) if args.only else None
    unknown = (names or set()) - {n for n, _ in steps}
    if unknown:
        raise SystemExit(f"unknown steps {sorted(unknown)}; steps: {[n for n, _ in steps]}")
    done_dir = Path(STEP_DIR)
    if args.dry_run:
        sweeps = [(n, st) for n, st in steps if st[0] == "sweep" and (names is None or n in names)]
        total = estimate(sweeps, cores=args.cores)["wall_s"] if sweeps else 0.0
        print(f"# estimated from the measured costs (TRAIN_COST_S, EPISODE_COST_S): {total / 60:.0f} min on {args.cores} cores "
              f"for the sweep steps (budget {BUDGET_S / 60:.0f} min); legacy steps not estimated", flush=True)
    for name, step in steps:
        if names is not None and name not in names:
            continue
        step = list(step)
        if step[0] == "sweep":
            step += ["--backend", args.backend] + (["--address", args.address] if args.address else [])
        marker = done_dir / f"{name}.json"
        if name in REPORT_STEPS:
            print(f"# {name}\ndnmpc-gym {shlex.join(step)}", flush=True)
            if not args.dry_run:
                rc = cli(step)
                if rc:
                    return rc
            continue
        digest = _specs_digest(step)
        if marker.exists() and name not in force:
            old = json.loads(marker.read_text())
            if old.get("command") != step:
                raise SystemExit(f"step {name} finished with another command ({shlex.join(old.get('command', []))}); "
                                 f"its results are not overwritten: rerun with --force {name}")
            if old.get("specs_digest", digest) == digest:
                print(f"# {name}: finished before ({marker}), skipped", flush=True)
                continue
            # the same command now means other runs (a preset's recipe or evaluation counts changed in the code):
            # rerun it; the sweep reuses what still applies and refuses to overwrite what does not
            print(f"# {name}: finished before with other specs (the presets changed since); running it again",
                  flush=True)
        print(f"# {name}\ndnmpc-gym {shlex.join(step)}", flush=True)
        if args.dry_run:
            if step[0] == "sweep":
                full = estimate([(name, step)], cores=args.cores)["steps"][name]
                left = estimate([(name, step)], cores=args.cores, remaining=True)["steps"][name]
                print(f"#   estimate: {full['tasks']} tasks, {full['core_s'] / 60:.0f} core-minutes, "
                      f"{full['wall_s'] / 60:.0f} min on {args.cores} cores (longest task "
                      f"{full['longest_task_s'] / 60:.0f} min); still to run: {left['wall_s'] / 60:.0f} min", flush=True)
            continue
        t0 = time.time()
        rc = cli(step)
        print(f"# {name}: exit {rc}, {time.time() - t0:.0f} s", flush=True)
        if rc:
            return rc
        done_dir.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps({"command": step, "exit": rc, "wall_time_s": time.time() - t0,
                                      "specs_digest": digest}, indent=1))
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
