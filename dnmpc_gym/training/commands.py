"""``dnmpc-gym train | demos | evaluate | curves``: argument parsing only.

Examples::

    dnmpc-gym demos --episodes 20 --out runs/demos_paper.npz
    dnmpc-gym train --algo ppo --scenario paper --timesteps 3000000 --out runs/ppo_paper
    dnmpc-gym train --scenario random --safety-filter --correction-penalty 0.5 \\
        --init bc:runs/demos_random.npz --out runs/ppo_random_filter_bc
    dnmpc-gym train --out runs/ppo_paper --resume            # continue from the last checkpoint
    dnmpc-gym evaluate --policies dnmpc,ppo:runs/ppo_paper,filter:ppo:runs/ppo_paper,random \\
        --scenarios paper --episodes 100 --seed 0 --out results/eval_paper
    dnmpc-gym curves --runs bc=runs/a,scratch=runs/b --out results/curves.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from dnmpc_gym.outputs import positive_int, refuse_existing
from dnmpc_gym.training.results_md import add_arguments as results_md_arguments
from dnmpc_gym.training.sweep import add_arguments as sweep_arguments

__all__ = ["add_subcommands"]


def _json(text: str) -> dict[str, Any]:
    """A JSON object, or ``@file.json``."""
    if text.startswith("@"):
        text = Path(text[1:]).read_text()
    value = json.loads(text)
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value


def _limit(text: str) -> float | None:
    return None if text.lower() in ("none", "inf", "") else float(text)


def _hp(items: list[str]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise argparse.ArgumentTypeError(f"--hp expects key=value, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    """Register ``train``, ``demos``, ``evaluate`` and ``curves`` on the CLI."""
    t = sub.add_parser("train", help="train an SB3 policy with parameter sharing",
                       description="Train PPO/SAC on navigation_v0 (see dnmpc_gym.training.train).")
    t.add_argument("--algo", choices=["ppo", "sac"], default="ppo")
    t.add_argument("--scenario", default="paper", help="paper, random or a scenario .json")
    t.add_argument("--timesteps", type=int, default=None,
                   help="total SB3 timesteps = agent-steps (default 300000)")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--n-envs", type=int, default=None,
                   help="env copies (slots = copies x agents; default 4, or the preset's)")
    t.add_argument("--engine", action=argparse.BooleanOptionalAction, default=None,
                   help="step the copies in one batched engine call (default: yes, unless --safety-filter)")
    t.add_argument("--subprocess", action=argparse.BooleanOptionalAction, default=None,
                   help="env copies in worker processes (default: only with --safety-filter)")
    t.add_argument("--safety-filter", action="store_true", help="train with SafetyFilterWrapper in the loop")
    t.add_argument("--filter-config", type=_json, default={}, help="JSON kwargs for SafetyFilterWrapper")
    t.add_argument("--correction-penalty", type=float, default=None,
                   help="reward penalty per unit of ||u_applied - u_proposed|| / u~")
    t.add_argument("--reward", choices=["shaped", "mpc"], default="shaped")
    t.add_argument("--reward-config", type=_json, default={},
                   help="JSON TrainingReward coefficients (progress, mpc_coef, success_bonus, violation_penalty)")
    t.add_argument("--env-config", type=_json, default={}, help="JSON kwargs for navigation_v0.parallel_env")
    t.add_argument("--random-config", type=_json, default=None,
                   help='JSON kwargs for the random scenario generator (default {"n_agents": 3, "n_obstacles": 2})')
    t.add_argument("--init", default=None, help="bc:DEMOS.npz to pre-train the actor by behaviour cloning")
    t.add_argument("--bc-epochs", type=int, default=30)
    t.add_argument("--critic-warmup", type=int, default=None,
                   help="timesteps of RL with the actor frozen after BC (default 30000)")
    t.add_argument("--bc-log-std", type=float, default=None, help="reset PPO's action log-std after BC")
    t.add_argument("--hp", action="append", default=[], metavar="KEY=VALUE",
                   help="override an algorithm hyperparameter (JSON value), repeatable")
    t.add_argument("--action-limit", type=_limit, default=4.0,
                   help="cap on the policy's action box in env units ('none' for u~)")
    t.add_argument("--no-normalize", action="store_true", help="no VecNormalize")
    t.add_argument("--checkpoint-freq", type=int, default=50_000, help="timesteps between checkpoints")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--max-minutes", type=float, default=None,
                   help="wall-time budget (BC included); stop early and save when used up")
    t.add_argument("--out", default=None, help="output directory (default runs/ppo_paper, or "
                   "runs/PRESET_seedS with --preset)")
    t.add_argument("--preset", default=None, choices=["paper", "random", "random-filter"],
                   help="a training recipe (dnmpc_gym.training.presets); --seed, --out, --timesteps, "
                        "--max-minutes, --n-envs, --hp (merged into the preset's) and --no-progress still apply")
    t.add_argument("--resume", action="store_true",
                   help="continue OUT from its last checkpoint with its saved config (--timesteps may raise the total)")
    t.add_argument("--overwrite", action="store_true",
                   help="without --resume: replace an earlier run in OUT (refused otherwise)")
    t.set_defaults(func=_train)

    d = sub.add_parser("demos", help="record DNMPC demonstrations for behaviour cloning")
    d.add_argument("--episodes", type=positive_int, default=10)
    d.add_argument("--out", required=True, help="output .npz")
    d.add_argument("--overwrite", action="store_true", help="replace an existing OUT")
    d.add_argument("--scenario", default="paper")
    d.add_argument("--seed", type=int, default=0)
    d.add_argument("--policy", default="dnmpc", help="dnmpc (default) or greedy")
    d.add_argument("--action-limit", type=_limit, default=4.0)
    d.add_argument("--dnmpc-config", type=_json, default={})
    d.add_argument("--env-config", type=_json, default={})
    d.add_argument("--random-config", type=_json, default=None)
    d.add_argument("--only-success", action="store_true", help="keep successful episodes only")
    d.add_argument("--action-noise", type=float, default=0.0,
                   help="std of Gaussian noise on the executed (not recorded) scaled action (DART)")
    d.add_argument("--dagger", default=None, metavar="RUN",
                   help="DAgger: a trained SB3 run drives with probability --student-prob, the reference labels")
    d.add_argument("--student-prob", type=float, default=0.5)
    d.add_argument("--merge", default=None, help="comma list of demo files to merge with the new one into --out")
    d.set_defaults(func=_demos)

    e = sub.add_parser(
        "evaluate", help="compare policies on the same seeded episodes",
        description="Compare policies on the same seeded episodes. Trusted files: ppo:PATH / sac:PATH load "
                    "PATH/model.zip with SB3, whose weights are read with torch.load(weights_only=True) but whose "
                    "'data' entry holds cloudpickled Python objects (spaces, schedules, the policy class) that SB3 "
                    "unpickles: a model.zip can run code, so evaluate only run directories you trust. The "
                    "observation statistics are read from PATH/vecnormalize.npz (plain arrays, no pickle); "
                    "vecnormalize.pkl is never loaded.")
    e.add_argument("--policies", default=None,
                   help="comma list: dnmpc, random, greedy, ppo:PATH, sac:PATH, each optionally filter:... "
                        "(PATH/model.zip must be trusted: see above)")
    e.add_argument("--merge", default=None, metavar="DIRS",
                   help="instead of running: re-tabulate these comma-separated evaluate outputs into --out")
    e.add_argument("--scenarios", default="paper", help="comma list: paper, random, X.json")
    e.add_argument("--episodes", type=positive_int, default=100)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--out", default="results/eval")
    e.add_argument("--overwrite", action="store_true", help="replace the results of an earlier evaluation in OUT")
    e.add_argument("--disturbance", default=None, help="override the scenario's disturbance (paper, ball, zero)")
    e.add_argument("--env-config", type=_json, default={})
    e.add_argument("--random-config", type=_json, default=None)
    e.add_argument("--filter-config", type=_json, default={})
    e.add_argument("--dnmpc-config", type=_json, default={})
    e.add_argument("--action-limit", type=_limit, default=4.0, help="action box of random/greedy")
    e.add_argument("--no-plots", action="store_true")
    e.set_defaults(func=_evaluate)

    c = sub.add_parser("curves", help="plot learning curves of training runs")
    c.add_argument("--runs", required=True, help="comma list of DIR or LABEL=DIR")
    c.add_argument("--out", required=True, help="output .png")
    c.add_argument("--window", type=int, default=200, help="rolling window in episodes")
    c.set_defaults(func=_curves)

    w = sub.add_parser("sweep", help="seed sweep of the presets on Ray (dnmpc_gym.training.sweep)")
    sweep_arguments(w)
    w.set_defaults(func=_sweep)

    r = sub.add_parser("results-md", help="write RESULTS.md's generated section from the seed sweep's tables "
                       "(dnmpc_gym.training.results_md)")
    results_md_arguments(r)
    r.set_defaults(func=_results_md)


def _train(args: argparse.Namespace) -> int:
    from dnmpc_gym.training.train import TrainConfig, load_config, train

    if args.preset is not None and not args.resume:
        from dnmpc_gym.training.presets import prepare_demos, preset_config

        cfg = TrainConfig(**preset_config(
            args.preset, seed=args.seed, out=args.out, timesteps=args.timesteps, max_minutes=args.max_minutes,
            n_envs=args.n_envs, progress_bar=not args.no_progress,
            hyperparams=_hp(args.hp) or None))
        out = Path(cfg.out)
        refuse_existing([out / "model.zip", out / "config.json", out / "checkpoints"], args.overwrite, "train")
        prepare_demos(cfg)
        record = train(cfg)
        seg = record["segments"][-1]
        warm = (f" after the warm start ({record['warm_start']['preset']}, {record['warm_start']['num_timesteps']} "
                f"timesteps; {record['wall_time_s_with_warm_start']:.0f} s with it)") if record.get("warm_start") else ""
        print(f"saved {Path(cfg.out) / 'model.zip'} (preset {args.preset}): {record['num_timesteps']} timesteps "
              f"in {record['wall_time_s']:.0f} s of training{warm}; {record['final_stats']}")
        return 0
    args.out = args.out or "runs/ppo_paper"
    if not args.resume:
        out = Path(args.out)
        refuse_existing([out / "model.zip", out / "config.json", out / "checkpoints"], args.overwrite, "train")
    if args.resume:
        saved = load_config(args.out)["config"]
        if args.timesteps is not None:
            saved["timesteps"] = args.timesteps
        saved["progress_bar"] = not args.no_progress
        if args.max_minutes is not None:
            saved["max_minutes"] = args.max_minutes
        cfg = TrainConfig(**saved)
    else:
        reward_kwargs = dict(args.reward_config)
        if args.correction_penalty is not None:
            reward_kwargs["correction_penalty"] = args.correction_penalty
        kwargs: dict[str, Any] = {}
        if args.random_config is not None:
            kwargs["random_kwargs"] = args.random_config
        cfg = TrainConfig(
            algo=args.algo, scenario=args.scenario,
            timesteps=args.timesteps if args.timesteps is not None else 300_000,
            seed=args.seed, n_envs=args.n_envs if args.n_envs is not None else 4, subprocess=args.subprocess, engine=args.engine, out=args.out,
            safety_filter=args.safety_filter, filter_config=args.filter_config, reward=args.reward,
            reward_kwargs=reward_kwargs, env_kwargs=args.env_config, init=args.init,
            bc_kwargs={"epochs": args.bc_epochs,
                       **({"critic_warmup": args.critic_warmup} if args.critic_warmup is not None else {}),
                       **({"log_std": args.bc_log_std} if args.bc_log_std is not None else {})}, hyperparams=_hp(args.hp), action_limit=args.action_limit,
            normalize=not args.no_normalize, checkpoint_freq=args.checkpoint_freq,
            progress_bar=not args.no_progress, max_minutes=args.max_minutes, **kwargs,
        )
    record = train(cfg, resume=args.resume)
    seg = record["segments"][-1]
    print(f"saved {Path(cfg.out) / 'model.zip'}: {record['num_timesteps']} timesteps, "
          f"{seg['timesteps_per_s']:.0f} timesteps/s this segment; {record['final_stats']}")
    return 0


def _demos(args: argparse.Namespace) -> int:
    from dnmpc_gym.training.bc import record_demos
    from dnmpc_gym.training.policies import make_policy

    refuse_existing([args.out], args.overwrite, "demos")
    policy = make_policy(args.policy, action_limit=args.action_limit, dnmpc_config=args.dnmpc_config)
    student = make_policy(f"sb3:{args.dagger}") if args.dagger else None
    new_path = args.out if not args.merge else str(Path(args.out).with_suffix("")) + ".new.npz"
    meta = record_demos(new_path, episodes=args.episodes, scenario=args.scenario, seed=args.seed,
                        policy=policy, action_limit=args.action_limit, env_kwargs=args.env_config,
                        random_kwargs=args.random_config, only_success=args.only_success,
                        action_noise=args.action_noise, student=student, student_prob=args.student_prob)
    if args.merge:
        from dnmpc_gym.training.bc import merge_demos

        merged = merge_demos([*args.merge.split(","), new_path], args.out)
        Path(new_path).unlink()
        print(f"merged into {args.out}: {merged['samples']} samples")
    print(f"wrote {args.out}: {meta['samples']} samples from {meta['kept_episodes']} episodes, "
          f"success rate {meta['success_rate']:.2f}, clipped {100 * meta['clip_fraction']:.1f} % of actions")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from dnmpc_gym.training.evaluate import evaluate, merge_results, parse_policies

    refuse_existing([Path(args.out) / "summary.md", Path(args.out) / "results.json"], args.overwrite, "evaluate")
    if args.merge:
        merge_results([d for d in args.merge.split(",") if d], args.out, plots=not args.no_plots)
        print(Path(args.out, "summary.md").read_text())
        return 0
    if not args.policies:
        raise SystemExit("evaluate: --policies (or --merge) is required")
    env_kwargs = dict(args.env_config)
    if args.disturbance:
        env_kwargs["disturbance"] = args.disturbance
    evaluate(parse_policies(args.policies), [s.strip() for s in args.scenarios.split(",") if s.strip()],
             episodes=args.episodes, seed=args.seed, out=args.out, env_kwargs=env_kwargs,
             random_kwargs=args.random_config, filter_config=args.filter_config,
             dnmpc_config=args.dnmpc_config, action_limit=args.action_limit, plots=not args.no_plots)
    print(Path(args.out, "summary.md").read_text())
    return 0


def _results_md(args: argparse.Namespace) -> int:
    from dnmpc_gym.training.results_md import main as results_md

    return results_md(args)


def _sweep(args: argparse.Namespace) -> int:
    from dnmpc_gym.training.sweep import run_from_args

    return run_from_args(args)


def _curves(args: argparse.Namespace) -> int:
    from dnmpc_gym.training.plots import plot_learning_curves

    runs = {}
    for item in args.runs.split(","):
        label, sep, path = item.partition("=")
        runs[label if sep else item] = path if sep else item
    plot_learning_curves(runs, args.out, window=args.window)
    print(f"wrote {args.out}")
    return 0
