"""Seed sweeps: train every (preset, seed), evaluate it on held-out episodes, aggregate across seeds; on Ray.

Usage::

    python -m dnmpc_gym.training.sweep --presets paper,random,random-filter --seeds 0-4 \\
        --episodes 100 --root runs/sweep --results results/rl/seeds            # Ray, both local cores
    python -m dnmpc_gym.training.sweep ... --address ray://head:10001         # the same on a cluster
    python -m dnmpc_gym.training.sweep ... --backend sequential               # no Ray

One run = one task (:func:`run_one`): train the preset with that seed into
``ROOT/PRESET/seedS`` (one core, ``torch.set_num_threads(1)``), then evaluate
the final model on ``episodes`` held-out episodes (reset seeds ``eval_seed +
i``; for the random presets also a held-out team
:func:`~dnmpc_gym.training.presets.random_team` of that seed, N = 3..6,
L = 1..4) under each evaluation disturbance, unfiltered (``ppo``) and behind
the safety filter given the policy (``ppo+filter``: ``SafetyFilterWrapper(env,
policy=...)``), and write ``ROOT/PRESET/seedS/sweep_result.json``.

**Resumable, never silent.** A run whose ``sweep_result.json`` exists with
the same spec is skipped (its result is read back); one whose result exists
with a *different* spec raises ``FileExistsError`` naming both (delete it or
choose another ``--root``); a trained model with a finished ``config.json`` of
the same training config is evaluated without retraining.

**Same results on Ray and sequentially.** A run depends only on its spec: the
seeds fix torch, numpy, the env copies and the evaluation episodes, and each
task runs in its own process with one thread. A *timestep* budget
(``--timesteps``) therefore gives identical models and results whichever
backend or machine runs it (tested); a *wall-time* budget (``--max-minutes``,
the presets' default of 10 minutes) stops training at a machine-dependent
timestep, so such runs are comparable, not bit-identical.

**Resumable episode by episode.** Every finished held-out episode is appended to
``ROOT/PRESET/seedS/episodes/SETTING|DISTURBANCE.jsonl`` (:class:`EpisodeCache`, keyed by the
recipe, the trained model's record and the evaluation seeds): an interrupted evaluation
resumes at the next episode, and a spec with more episodes (or other settings) reuses the
episodes already run; a file of another model or setting raises ``FileExistsError``.

Aggregation (:func:`aggregate`): per (preset, setting, evaluation disturbance),
the across-seed mean of the per-seed means with a 95 % stratified bootstrap
interval (:func:`~dnmpc_gym.training.stats.across_seeds`) for success,
violations, interventions, MPC cost and compute per step; ``summary.md`` and
``summary.json`` in ``--results``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from dnmpc_gym.training.episode_cache import EpisodeCache, collect
from dnmpc_gym.training.episode_cache import _cache_key as _cache_key  # re-exported
from dnmpc_gym.training.sweep_runs import _prior_policy as _prior_policy  # re-exported
from dnmpc_gym.training.sweep_runs import _train_config as _train_config  # re-exported
from dnmpc_gym.training.sweep_runs import _trained as _trained  # re-exported
from dnmpc_gym.training.sweep_runs import _write_json as _write_json  # re-exported
from dnmpc_gym.training.sweep_runs import evaluate_run as evaluate_run  # re-exported
from dnmpc_gym.training.sweep_runs import run_one, run_sweep
from dnmpc_gym.training.sweep_specs import EVAL_DISTURBANCES as EVAL_DISTURBANCES  # re-exported
from dnmpc_gym.training.sweep_specs import (
    EVAL_SEED,
    episodes_of,
    parse_filter_episodes,
    prior_rows_spec,
    reference_spec,
    run_spec,
)
from dnmpc_gym.training.sweep_specs import (
    PRESET_FILTER_EPISODES as PRESET_FILTER_EPISODES,  # re-exported
)
from dnmpc_gym.training.sweep_specs import PRIOR_SETTINGS as PRIOR_SETTINGS  # re-exported
from dnmpc_gym.training.sweep_specs import REFERENCE_SETTINGS as REFERENCE_SETTINGS  # re-exported
from dnmpc_gym.training.sweep_tables import METRICS, aggregate, plot_seed_curves

__all__ = ["EpisodeCache", "collect", "run_spec", "reference_spec", "prior_rows_spec", "run_one", "run_sweep", "aggregate", "plot_seed_curves", "main", "EVAL_SEED", "METRICS",
           "episodes_of", "parse_filter_episodes", "specs_from_args"]


def _seeds(text: str) -> list[int]:
    if text.strip().lower() in ("", "none"):  # e.g. only the --reference rows
        return []
    out: list[int] = []
    for part in text.split(","):
        a, sep, b = part.partition("-")
        out.extend(range(int(a), int(b) + 1) if sep else [int(a)])
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The sweep's options (``python -m dnmpc_gym.training.sweep`` and ``dnmpc-gym sweep``)."""
    p.add_argument("--presets", default="paper,random,random-filter")
    p.add_argument("--seeds", default="0-4", help="e.g. 0-4 or 0,2,7 ('none': only the --reference rows)")
    p.add_argument("--episodes", type=int, default=100, help="held-out evaluation episodes per seed")
    p.add_argument("--filter-episodes", type=parse_filter_episodes, default=None,
                   help="held-out episodes of the filtered settings per seed: N, per disturbance "
                        "(ball=100,worst_case=20; a disturbance not named: --episodes), or 'preset' (each preset's "
                        "PRESET_FILTER_EPISODES; default: --episodes)")
    p.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    p.add_argument("--root", default="runs/sweep")
    p.add_argument("--results", default="results/rl/seeds")
    p.add_argument("--backend", choices=["ray", "sequential"], default="ray")
    p.add_argument("--address", default=None, help="a running Ray cluster (default: a local one)")
    p.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray cluster")
    p.add_argument("--timesteps", type=int, default=None, help="timestep budget (bit-identical across backends)")
    p.add_argument("--max-minutes", type=float, default=None, help="wall-time budget (default: the presets' 10)")
    p.add_argument("--disturbances", default=None,
                   help="comma list of evaluation disturbances (default: the preset's, sinusoid, ball, worst case)")
    p.add_argument("--reference", action="store_true",
                   help="also evaluate the DNMPC and the DNMPC behind the filter on the random presets' held-out "
                        "episodes (once per preset: the episodes do not depend on the training seed)")
    p.add_argument("--reference-episodes", type=int, default=None,
                   help="held-out episodes of the rows without training (--reference, --prior; default: "
                        "--episodes; the DNMPC costs ~50 ms per step on random teams)")
    p.add_argument("--reference-filter-episodes", type=parse_filter_episodes, default=None,
                   help="held-out episodes of their filtered rows (N or per disturbance; default: "
                        "--filter-episodes)")
    p.add_argument("--reference-disturbances", default=None,
                   help="their evaluation disturbances (comma list; default: --disturbances)")
    p.add_argument("--settings", default="ppo,ppo+filter",
                   help="evaluation settings of the trained runs (comma list of ppo, ppo+filter)")
    p.add_argument("--prior", action="store_true",
                   help="also evaluate the scripted prior of the residual presets alone (unfiltered and behind the "
                        "filter given it) on their held-out episodes (once per preset)")
    p.add_argument("--collect", action="store_true",
                   help="write the tables from the finished episodes only (no training, no new episodes; "
                        "settings with fewer episodes than asked are listed)")
    p.add_argument("--dry-run", action="store_true")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(p)
    return run_from_args(p.parse_args(argv))


def specs_from_args(args: argparse.Namespace) -> list[dict[str, Any]]:
    """The run specs the parsed sweep options describe: the rows without training first (the DNMPC's, the
    prior's: one task each, started first so that a long one does not end the sweep alone), then the trained runs."""
    dists = args.disturbances.split(",") if getattr(args, "disturbances", None) else None
    settings = tuple(x for x in str(getattr(args, "settings", "ppo,ppo+filter")).split(",") if x)
    bad = sorted(set(settings) - {"ppo", "ppo+filter"})
    if bad:
        raise ValueError(f"--settings {bad} are not settings of a trained run; use ppo and/or ppo+filter")
    untrained: list[dict[str, Any]] = []
    # the rows without training (the DNMPC's, the prior's): their own episode counts if given
    ref_eps = getattr(args, "reference_episodes", None) or args.episodes
    ref_filter = getattr(args, "reference_filter_episodes", None)
    ref_filter = ref_filter if ref_filter is not None else args.filter_episodes
    ref_dists = getattr(args, "reference_disturbances", None)
    ref_dists = ref_dists.split(",") if ref_dists else dists
    if getattr(args, "reference", False):
        untrained += [reference_spec(pr, args.root, episodes=ref_eps, eval_seed=args.eval_seed,
                                     disturbances=ref_dists, filter_episodes=ref_filter)
                      for pr in [p for p in args.presets.split(",") if p != "paper"][:1]]  # the random presets share
    if getattr(args, "prior", False):
        from dnmpc_gym.training.presets import PRESETS

        seen: list[Any] = []  # presets with the same prior share its rows (the same held-out episodes)
        for pr in args.presets.split(","):
            prior = PRESETS.get(pr, {}).get("prior")
            if prior and prior not in seen:
                seen.append(prior)
                untrained.append(prior_rows_spec(pr, args.root, episodes=ref_eps, eval_seed=args.eval_seed,
                                                 disturbances=ref_dists, filter_episodes=ref_filter))
    trained = [run_spec(pr, s, args.root, episodes=args.episodes, eval_seed=args.eval_seed, disturbances=dists,
                        settings=settings, filter_episodes=args.filter_episodes, timesteps=args.timesteps,
                        max_minutes=args.max_minutes)
               for pr in args.presets.split(",") for s in _seeds(args.seeds)]
    return untrained + trained


def run_from_args(args: argparse.Namespace) -> int:
    """Run the sweep the parsed options describe."""
    specs = specs_from_args(args)
    for s in specs:
        print(json.dumps(s))
    if args.dry_run:
        return 0
    t0 = time.time()
    if getattr(args, "collect", False):
        results = [collect(s) for s in specs]
        for r in results:
            for line in r["partial"]:
                print(f"partial: {r['spec']['out']} {line}")
    else:
        results = run_sweep(specs, backend=args.backend, address=args.address, num_cpus=args.num_cpus)
    aggregate(results, args.results)
    by_preset: dict[str, list[str]] = {}
    for r in results:
        if r["spec"].get("reference"):
            continue
        by_preset.setdefault(r["spec"]["preset"], []).append(r["spec"]["out"])
    plot_seed_curves(by_preset, Path(args.results) / "learning_curves.png")
    print(Path(args.results, "summary.md").read_text())
    print(f"{len(specs)} runs ({sum(bool(r.get('skipped')) for r in results)} skipped) in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
