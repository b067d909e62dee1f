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
import os
import time
from pathlib import Path
from typing import Any

__all__ = ["EpisodeCache", "collect", "run_spec", "reference_spec", "prior_rows_spec", "run_one", "run_sweep", "aggregate", "plot_seed_curves", "main", "EVAL_SEED", "METRICS",
           "episodes_of", "parse_filter_episodes", "specs_from_args"]

#: held-out evaluation seeds start here (training copies reset with seed + c, c < n_envs; demos use 0..59).
EVAL_SEED = 555_000
#: metrics aggregated across seeds (per-episode values from dnmpc_gym.training.evaluate.run_episode).
METRICS = ("success", "violated", "interventions", "mpc_cost", "compute_ms", "final_position_error")
#: evaluation disturbances per preset (the issue's rows: sinusoid, ball, the worst case at the bound).
EVAL_DISTURBANCES = {p: ["paper", "ball", "worst_case"] for p in ("paper", "random", "random-filter")}
#: filtered held-out episodes per seed and disturbance with ``--filter-episodes preset`` (RESULTS.md 0.6.5): on
#: the paper scenario the sinusoid and the worst case are deterministic (one episode repeated) and PPO passes
#: behind the filter uncorrected under the ball (0.4.1); on random teams the ball row carries the issue's
#: >= 100 episodes per seed.
PRESET_FILTER_EPISODES: dict[str, dict[str, int]] = {
    "paper": {"ball": 20, "worst_case": 5, "paper": 5},
    "random": {"ball": 100, "worst_case": 20, "paper": 10},
    "random-filter": {"ball": 100, "worst_case": 20, "paper": 10},
}


def run_spec(preset: str, seed: int, root: str | Path, episodes: int = 100, eval_seed: int = EVAL_SEED,
             disturbances: list[str] | None = None, settings: tuple[str, ...] = ("ppo", "ppo+filter"),
             filter_episodes: int | dict[str, int] | str | None = None, **train_overrides: Any) -> dict[str, Any]:
    """The JSON spec of one run (what :func:`run_one` takes; its result is keyed by it).

    ``filter_episodes``: held-out episodes of the filtered settings (the first ones of the
    ``episodes``; default all of them), one number or one per disturbance (``{"ball": 100,
    "worst_case": 20}``; a disturbance not named gets ``episodes``), or ``"preset"`` for the preset's
    :data:`PRESET_FILTER_EPISODES`: the filter costs 2-5 s per episode
    on the paper scenario, a median 3 s and up to 2 minutes (a time-out) on random teams.
    """
    ev = {"episodes": int(episodes), "eval_seed": int(eval_seed),
          "disturbances": list(disturbances or EVAL_DISTURBANCES.get(preset, ["ball"])), "settings": list(settings)}
    if filter_episodes == "preset":  # the preset's table, capped at the episodes
        filter_episodes = {d: min(int(n), int(episodes)) for d, n in PRESET_FILTER_EPISODES.get(preset, {}).items()
                           if d in ev["disturbances"]}
    if isinstance(filter_episodes, dict):
        bad = {d: n for d, n in filter_episodes.items() if int(n) < 0 or int(n) > int(episodes)}
        if bad:
            raise ValueError(f"filter_episodes {bad}: each must be 0..episodes = {episodes}")
        per = {d: int(n) for d, n in filter_episodes.items() if int(n) != int(episodes)}
        if per:
            ev["filter_episodes"] = per
    elif filter_episodes is not None and int(filter_episodes) != int(episodes):
        ev["filter_episodes"] = int(filter_episodes)
    from dnmpc_gym.training.presets import PRESETS

    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; presets: {sorted(PRESETS)}")
    # the recipe itself is part of the spec: a result of an earlier version of the preset is never reused
    return {"preset": preset, "seed": int(seed), "out": str(Path(root) / preset / f"seed{int(seed)}"),
            "recipe": json.loads(json.dumps(PRESETS[preset])),
            "train": {k: v for k, v in train_overrides.items() if v is not None}, "eval": ev}


#: the reference rows (the DNMPC, unfiltered and behind the filter with its plans) of a random preset.
REFERENCE_SETTINGS = ("dnmpc", "dnmpc+filter")


def reference_spec(preset: str, root: str | Path, episodes: int = 100, eval_seed: int = EVAL_SEED,
                   disturbances: list[str] | None = None, filter_episodes: int | dict[str, int] | None = None,
                   settings: tuple[str, ...] = REFERENCE_SETTINGS) -> dict[str, Any]:
    """The spec of the DNMPC rows on the held-out episodes of ``preset``'s runs (no training; ``seed`` -1).

    The held-out episodes (reset seeds ``eval_seed + i``, teams ``random_team(eval_seed + i)``) are the
    same for every training seed, so the reference is evaluated once per preset, not once per seed.
    """
    spec = run_spec(preset, -1, root, episodes=episodes, eval_seed=eval_seed, disturbances=disturbances,
                    settings=settings, filter_episodes=filter_episodes)
    spec.pop("recipe")
    spec.pop("train")
    spec["out"] = str(Path(root) / preset / "reference")
    spec["reference"] = True
    return spec


#: the rows of a preset's scripted prior alone (residual presets): unfiltered and behind the filter given it.
PRIOR_SETTINGS = ("prior", "prior+filter")


def prior_rows_spec(preset: str, root: str | Path, episodes: int = 100, eval_seed: int = EVAL_SEED,
                    disturbances: list[str] | None = None,
                    filter_episodes: int | dict[str, int] | None = None) -> dict[str, Any]:
    """The spec of the rows of ``preset``'s scripted prior alone (no learning) on its held-out episodes."""
    from dnmpc_gym.training.presets import PRESETS

    if not PRESETS.get(preset, {}).get("prior"):
        raise ValueError(f"preset {preset!r} has no scripted prior (presets with one: "
                         f"{sorted(k for k, v in PRESETS.items() if v.get('prior'))})")
    spec = reference_spec(preset, root, episodes=episodes, eval_seed=eval_seed, disturbances=disturbances,
                          filter_episodes=filter_episodes, settings=PRIOR_SETTINGS)
    spec["out"] = str(Path(root) / preset / "prior")
    spec["prior"] = json.loads(json.dumps(PRESETS[preset]["prior"]))
    return spec


def episodes_of(ev: dict[str, Any], setting: str, dist: str) -> int:
    """Held-out episodes of ``setting`` under ``dist`` in a spec's ``eval`` (see :func:`run_spec`)."""
    if not setting.endswith("+filter") or "filter_episodes" not in ev:
        return int(ev["episodes"])
    fe = ev["filter_episodes"]
    return int(fe.get(dist, ev["episodes"])) if isinstance(fe, dict) else int(fe)


def parse_filter_episodes(text: str | None) -> int | dict[str, int] | str | None:
    """``--filter-episodes``: ``"20"`` (every disturbance), ``"ball=100,worst_case=20"`` (per disturbance) or
    ``"preset"`` (:data:`PRESET_FILTER_EPISODES`)."""
    if text is None or str(text).strip() == "":
        return None
    if str(text).strip() == "preset":
        return "preset"
    if "=" not in str(text):
        return int(text)
    out: dict[str, int] = {}
    for part in str(text).split(","):
        name, _, n = part.partition("=")
        if not name or not n.strip().isdigit():
            raise ValueError(f"--filter-episodes {text!r}: expected N or DISTURBANCE=N,..., got the part {part!r}")
        out[name.strip()] = int(n)
    return out


def _prior_policy(spec: dict[str, Any]) -> Any:
    """The scripted prior of a preset as a policy (the padding and action cap of the preset's runs)."""
    from dnmpc_gym.training.presets import observation_padding, preset_config
    from dnmpc_gym.training.residual import PriorPolicy, make_prior
    from dnmpc_gym.training.train import prior_spec

    cfg = preset_config(spec["preset"])
    if spec.get("prior") is not None:
        cfg["prior"] = spec["prior"]
    return PriorPolicy(make_prior(observation_padding(cfg), prior_spec(cfg)))


def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, default=float))
    tmp.replace(path)


def _train_config(spec: dict[str, Any]) -> Any:
    from dnmpc_gym.training.presets import preset_config
    from dnmpc_gym.training.train import TrainConfig

    return TrainConfig(**preset_config(spec["preset"], seed=spec["seed"], out=spec["out"],
                                       progress_bar=False, **spec["train"]))


def _trained(cfg: Any) -> bool:
    path = Path(cfg.out) / "config.json"
    if not (Path(cfg.out) / "model.zip").exists() or not path.exists():
        return False
    rec = json.loads(path.read_text())
    return rec.get("status") in ("done", "stopped at max_minutes") and rec.get("config") == json.loads(
        json.dumps(cfg.to_dict()))


def evaluate_run(spec: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    """Per-episode metrics of the run's model, ``{"SETTING|DISTURBANCE": [episode, ...]}``."""
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
    from dnmpc_gym.policies import DNMPCPolicy
    from dnmpc_gym.training.evaluate import run_episode
    from dnmpc_gym.training.policies import SB3Policy
    from dnmpc_gym.training.presets import random_team

    ev = spec["eval"]
    random_teams = spec["preset"] != "paper"
    out: dict[str, list[dict[str, Any]]] = {}
    learned = None if spec.get("reference") else SB3Policy(spec["out"])
    for dist in ev["disturbances"]:
        for setting in ev["settings"]:
            scen = "paper" if not random_teams else random_team(ev["eval_seed"])
            env = navigation_v0.parallel_env(scenario=scen, disturbance=dist)
            if setting in ("dnmpc", "dnmpc+filter"):
                policy = DNMPCPolicy()
            elif setting in PRIOR_SETTINGS:
                policy = _prior_policy(spec)
            elif setting in ("ppo", "ppo+filter") and learned is not None:
                policy = learned
            else:
                raise ValueError(f"unknown evaluation setting {setting!r} for {spec['out']}; use 'ppo' or "
                                 "'ppo+filter' (a trained run), 'dnmpc' or 'dnmpc+filter' (a reference spec), "
                                 "'prior' or 'prior+filter' (a preset's scripted prior)")
            if setting in ("ppo+filter", "prior+filter"):
                env = SafetyFilterWrapper(env, policy=policy)
            elif setting == "dnmpc+filter":  # the DNMPC hands the filter its plans (proposed_plans)
                env = SafetyFilterWrapper(env)
            n_episodes = episodes_of(ev, setting, dist)
            cache = EpisodeCache(Path(spec["out"]) / "episodes" / f"{setting}|{dist}.jsonl",
                                 _cache_key(spec, setting, dist))
            eps = []
            for i in range(int(n_episodes)):
                s = ev["eval_seed"] + i
                ep = cache.get(s)
                if ep is None:
                    opts = {"scenario": random_team(s)} if random_teams else None
                    t0 = time.time()
                    ep = run_episode(env, policy, s, options=opts)
                    ep["n_agents"] = env.unwrapped.scenario.n_agents
                    ep["wall_s"] = time.time() - t0
                    cache.put(ep)
                eps.append(ep)
            env.close()
            out[f"{setting}|{dist}"] = eps
    return out


def _cache_key(spec: dict[str, Any], setting: str, dist: str) -> dict[str, Any]:
    """What one held-out episode of ``setting`` under ``dist`` depends on (besides its reset seed): the
    preset's recipe, the trained model (its ``config.json`` record, which a retraining rewrites) or the
    reference / prior spec, and the evaluation's reset-seed origin."""
    key: dict[str, Any] = {"preset": spec["preset"], "setting": setting, "disturbance": dist,
                           "eval_seed": spec["eval"]["eval_seed"], "recipe": spec.get("recipe"),
                           "train": spec.get("train"), "prior": spec.get("prior"),
                           "reference": bool(spec.get("reference"))}
    record = Path(spec["out"]) / "config.json"
    if not spec.get("reference") and record.exists():
        rec = json.loads(record.read_text())
        key["model"] = {k: rec.get(k) for k in ("config", "num_timesteps", "wall_time_s", "status")}
    return json.loads(json.dumps(key, default=float))


class EpisodeCache:
    """Finished held-out episodes of one (run, setting, disturbance), one JSON line each, so that an
    interrupted evaluation resumes at the next episode (and a longer one reuses the shorter's).

    The first line is the key (:func:`_cache_key`); a file with another key raises ``FileExistsError``
    naming both (it is never overwritten or mixed). Episodes are looked up by their reset seed.
    """

    def __init__(self, path: Path, key: dict[str, Any]) -> None:
        self.path, self.key = Path(path), key
        self.episodes: dict[int, dict[str, Any]] = {}
        if self.path.exists():
            text = self.path.read_text()
            if text and not text.endswith("\n"):  # an interrupted write: the next episode starts a new line
                with open(self.path, "a") as f:
                    f.write("\n")
            lines = [ln for ln in text.splitlines() if ln.strip()]
            old = json.loads(lines[0]) if lines else None
            if old != {"key": key}:
                raise FileExistsError(f"{self.path} holds episodes of another run or setting ({old}), not of "
                                      f"{key}: delete it or choose another --root; it is not overwritten")
            for ln in lines[1:]:
                try:
                    ep = json.loads(ln)
                except json.JSONDecodeError:  # a line cut by an interruption: that episode is run again
                    continue
                self.episodes[int(ep["seed"])] = ep
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.path.write_text(json.dumps({"key": key}) + "\n")

    def get(self, seed: int) -> dict[str, Any] | None:
        return self.episodes.get(int(seed))

    def put(self, ep: dict[str, Any]) -> None:
        self.episodes[int(ep["seed"])] = ep
        with open(self.path, "a") as f:
            f.write(json.dumps(ep, default=float) + "\n")


def collect(spec: dict[str, Any]) -> dict[str, Any]:
    """The result of ``spec`` from what is finished, running nothing: per (setting, disturbance) the cached
    episodes (:class:`EpisodeCache`) from the first held-out seed up to the first missing one, so a table
    can be written while (or after) an evaluation is cut short; ``"partial"`` lists the settings with fewer
    episodes than the spec asks for."""
    ev = spec["eval"]
    episodes: dict[str, list[dict[str, Any]]] = {}
    partial = []
    for dist in ev["disturbances"]:
        for setting in ev["settings"]:
            path = Path(spec["out"]) / "episodes" / f"{setting}|{dist}.jsonl"
            want = episodes_of(ev, setting, dist)
            if not path.exists():
                partial.append(f"{setting}|{dist}: 0 of {want}")
                continue
            cache = EpisodeCache(path, _cache_key(spec, setting, dist))
            eps = []
            for i in range(int(want)):
                ep = cache.get(ev["eval_seed"] + i)
                if ep is None:
                    break
                eps.append(ep)
            if len(eps) < int(want):
                partial.append(f"{setting}|{dist}: {len(eps)} of {want}")
            if eps:
                episodes[f"{setting}|{dist}"] = eps
    record = Path(spec["out"]) / "config.json"
    rec = json.loads(record.read_text()) if record.exists() and not spec.get("reference") else {}
    return {"spec": spec, "num_timesteps": rec.get("num_timesteps"), "train_wall_time_s": rec.get("wall_time_s"),
            "episodes": episodes, "partial": partial}


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Train (unless finished) and evaluate (unless finished) one run; returns its result (see module docstring)."""
    import torch

    torch.set_num_threads(1)
    out = Path(spec["out"])
    result_path = out / "sweep_result.json"
    if result_path.exists():
        old = json.loads(result_path.read_text())
        if old.get("spec") != spec:
            raise FileExistsError(
                f"{result_path} holds a finished result for a different spec ({old.get('spec')}), not {spec}: "
                "delete it or choose another --root; it is not overwritten")
        return {**old, "skipped": True}
    if spec.get("reference"):
        out.mkdir(parents=True, exist_ok=True)
        t1 = time.time()
        result = {"spec": spec, "num_timesteps": None, "train_wall_time_s": None, "trained_now": False,
                  "eval_s": None, "episodes": evaluate_run(spec), "pid": os.getpid()}
        result["eval_s"] = time.time() - t1
        _write_json(result_path, result)
        return result
    cfg = _train_config(spec)
    t0 = time.time()
    trained_now = False
    if not _trained(cfg):
        from dnmpc_gym.training.presets import prepare_demos
        from dnmpc_gym.training.train import train

        prepare_demos(cfg)
        train(cfg)
        trained_now = True
    train_s = time.time() - t0
    record = json.loads((out / "config.json").read_text())
    t1 = time.time()
    episodes = evaluate_run(spec)
    result = {"spec": spec, "num_timesteps": record.get("num_timesteps"),
              "train_wall_time_s": record.get("wall_time_s"), "trained_now": trained_now,
              "train_task_s": train_s, "eval_s": time.time() - t1, "episodes": episodes,
              "pid": os.getpid()}
    _write_json(result_path, result)
    return result


def run_sweep(specs: list[dict[str, Any]], backend: str = "ray", address: str | None = None,
              num_cpus: int | None = 2) -> list[dict[str, Any]]:
    """Run every spec (one task each) sequentially or as Ray tasks; results in the order of ``specs``.

    ``backend="ray"``: ``ray.init(address=address)`` for a running cluster,
    else a local one with ``num_cpus`` (2: both cores of the reference machine);
    each task asks for one CPU. Workers import this checkout (its parent
    directory goes on their ``PYTHONPATH``); on a cluster, install the package
    on every node (see README).
    """
    if backend == "sequential":
        return [run_one(s) for s in specs]
    if backend != "ray":
        raise ValueError(f"backend must be 'ray' or 'sequential', got {backend!r}")
    import ray

    root = str(Path(__file__).resolve().parents[2])
    env = {"env_vars": {"PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep),
                        "OMP_NUM_THREADS": "1"}}
    started = False
    if not ray.is_initialized():
        if address:
            ray.init(address=address, runtime_env=env)
        else:
            ray.init(num_cpus=num_cpus, include_dashboard=False, runtime_env=env, log_to_driver=False)
        started = True
    try:
        task = ray.remote(num_cpus=1, max_retries=0)(run_one)
        return ray.get([task.remote(s) for s in specs])
    finally:
        if started:
            ray.shutdown()


def aggregate(results: list[dict[str, Any]], out: str | Path | None = None) -> dict[str, Any]:
    """Across-seed summaries per (preset, setting|disturbance, metric); writes summary.json/.md to ``out``."""
    from dnmpc_gym.training.stats import across_seeds

    table: dict[str, dict[str, Any]] = {}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        for key, eps in r["episodes"].items():
            groups.setdefault((r["spec"]["preset"], key), []).append({"seed": r["spec"]["seed"], "episodes": eps,
                                                                      "timesteps": r.get("num_timesteps"),
                                                                      "train_s": r.get("train_wall_time_s")})
    for (preset, key), runs in sorted(groups.items()):
        row: dict[str, Any] = {"seeds": [g["seed"] for g in runs], "timesteps": [g["timesteps"] for g in runs],
                               "train_wall_time_s": [g["train_s"] for g in runs]}
        for m in METRICS:
            row[m] = across_seeds([[e.get(m, float("nan")) for e in g["episodes"]] for g in runs])
        table[f"{preset}|{key}"] = row
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "summary.json", table)
        lines = ["| preset | setting | eval disturbance | seeds x episodes | success | violations | "
                 "interventions | MPC cost | compute (ms/step) |", "|" + "---|" * 9]

        def f(s: dict[str, Any], pct: bool = False) -> str:
            if s["n_seeds"] == 0 or s["value"] != s["value"]:
                return "–"
            k = 100.0 if pct else 1.0
            fmt = "{:.0f}" if pct else "{:.3g}"
            return f"{fmt.format(k * s['value'])} [{fmt.format(k * s['low'])}, {fmt.format(k * s['high'])}]" + (
                " %" if pct else "")

        for name, row in table.items():
            preset, setting, dist = name.split("|")
            s = row["success"]
            lines.append(f"| {preset} | {setting} | {dist} | {s['n_seeds']} x {s['n_episodes'] // max(s['n_seeds'], 1)} "
                         f"| {f(s, True)} | {f(row['violated'], True)} | {f(row['interventions'], True)} "
                         f"| {f(row['mpc_cost'])} | {f(row['compute_ms'])} |")
        lines.append("")
        lines.append("Across-seed mean of per-seed means, 95 % stratified bootstrap interval (seeds, then "
                     "episodes within seeds; dnmpc_gym.training.stats.across_seeds).")
        (out / "summary.md").write_text("\n".join(lines) + "\n")
    return table


def plot_seed_curves(runs: dict[str, list[str | Path]], path: str | Path, window: int = 200,
                     grid: int = 100) -> Path | None:
    """Learning curves across seeds: per label, the mean over seeds of each run's rolling mean (window in
    episodes of ``episodes.csv``) on a common timestep grid, with the band from the lowest to the highest
    seed; panels success, violations, filter interventions, MPC cost. ``None`` if no run has episodes."""
    import numpy as np

    from dnmpc_gym.training.plots import plt, read_episodes, rolling

    panels = [("success", "success rate"), ("violated", "violation rate"),
              ("interventions", "filter intervention rate"), ("mpc_cost", "MPC cost (team sum F h)")]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2))
    drawn = False
    for label, dirs in runs.items():
        datas = [d for d in (read_episodes(r) for r in dirs if (Path(r) / "episodes.csv").exists()) if d]
        if not datas:
            continue
        top = min(float(d["timesteps"][-1]) for d in datas)
        xs = np.linspace(0.0, top, grid)
        for ax, (key, _) in zip(axes, panels, strict=True):
            curves = np.array([np.interp(xs, d["timesteps"], rolling(d.get(key, np.zeros(len(d["timesteps"]))),
                                                                     window)) for d in datas])
            line, = ax.plot(xs, curves.mean(axis=0), lw=1.2, label=f"{label} ({len(datas)} seeds)")
            ax.fill_between(xs, curves.min(axis=0), curves.max(axis=0), color=line.get_color(), alpha=0.2)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    for ax, (key, name) in zip(axes, panels, strict=True):
        if key != "mpc_cost":
            ax.set_ylim(-0.03, 1.03)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("SB3 timesteps (agent-steps)")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(f"training curves across seeds (rolling mean over {window} episodes; band: min-max over seeds)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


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
