"""The sweep's runs: one task trains (unless finished) and evaluates one spec; the tasks run one after the other or on Ray.

:func:`run_one` (one task, its result in ``sweep_result.json``), :func:`evaluate_run` (its
held-out episodes) and :func:`run_sweep` (the backend); see :mod:`dnmpc_gym.training.sweep`.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any

from dnmpc_gym.training.episode_cache import EpisodeCache, _cache_key
from dnmpc_gym.training.sweep_specs import PRIOR_SETTINGS, episodes_of

__all__ = ["evaluate_run", "run_one", "run_sweep"]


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


def _twins(spec: dict[str, Any], cfg: Any) -> tuple[list[Path], list[Path]]:
    """The sweep's runs that may hold this spec's training finished elsewhere, and those that may hold its warm
    start's (the sweep's layout ``ROOT/PRESET/seedS``): the warm starts (``ROOT/P/seedS/warm_start``) of the
    presets ``P`` that warm-start from this spec's preset, and the run of the preset this one warm-starts from
    (``ROOT/NAME/seedS``). Copied only when finished with the same config but ``out``
    (:func:`~dnmpc_gym.training.run_files.copy_finished_twin`)."""
    from dnmpc_gym.training.presets import PRESETS

    root, seed = Path(spec["out"]).parent.parent, f"seed{int(spec['seed'])}"
    twins = [root / name / seed / "warm_start" for name, p in sorted(PRESETS.items())
             if p.get("warm_start") == f"preset:{spec['preset']}"]
    warm = str(getattr(cfg, "warm_start", None) or "")
    warm_twins = [root / warm.split(":", 1)[1] / seed] if warm.startswith("preset:") else []
    return twins, warm_twins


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


def _more_episodes_of_the_same_run(old: dict[str, Any] | None, new: dict[str, Any]) -> bool:
    """Whether ``new`` is ``old`` with other held-out episode counts only (``episodes``, ``filter_episodes``):
    the same training and the same episodes from the same seeds, so the cached episodes carry over."""
    if not old or "eval" not in old or "eval" not in new:
        return False
    counts = ("episodes", "filter_episodes")
    rest_old = {**old, "eval": {k: v for k, v in old["eval"].items() if k not in counts}}
    rest_new = {**new, "eval": {k: v for k, v in new["eval"].items() if k not in counts}}
    return rest_old == rest_new


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Train (unless finished) and evaluate (unless finished) one run; returns its result (see :mod:`dnmpc_gym.training.sweep`)."""
    import torch

    torch.set_num_threads(1)
    out = Path(spec["out"])
    result_path = out / "sweep_result.json"
    if result_path.exists():
        old = json.loads(result_path.read_text())
        if old.get("spec") == spec:
            return {**old, "skipped": True}
        if not _more_episodes_of_the_same_run(old.get("spec"), spec):
            raise FileExistsError(
                f"{result_path} holds a finished result for a different spec ({old.get('spec')}), not {spec}: "
                "delete it or choose another --root; it is not overwritten")
        # the same run asked for more (or fewer) held-out episodes: the finished ones come from the episode
        # cache, the previous result is kept beside the new one
        kept = out / "sweep_result.previous.json"
        if kept.exists():
            raise FileExistsError(f"{kept} exists: the evaluation of {out} was already extended once; move it away "
                                  "to extend it again (it is not overwritten)")
        result_path.rename(kept)
        print(f"{out}: the evaluation counts changed ({old['spec']['eval']} -> {spec['eval']}); the finished "
              f"episodes are reused from the cache, the previous result kept in {kept}", flush=True)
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
    copied_from = None
    twins, warm_twins = _twins(spec, cfg)
    if not _trained(cfg) and twins:
        from dnmpc_gym.training.run_files import copy_finished_twin

        copied_from = copy_finished_twin(cfg.to_dict(), twins)
    if not _trained(cfg):
        from dnmpc_gym.training.presets import prepare_demos
        from dnmpc_gym.training.train import train

        prepare_demos(cfg)
        train(cfg, warm_start_twins=warm_twins)
        trained_now = True
    train_s = time.time() - t0
    record = json.loads((out / "config.json").read_text())
    t1 = time.time()
    episodes = evaluate_run(spec)
    result = {"spec": spec, "num_timesteps": record.get("num_timesteps"),
              "train_wall_time_s": record.get("wall_time_s"), "trained_now": trained_now,
              "train_task_s": train_s, "eval_s": time.time() - t1, "episodes": episodes,
              "pid": os.getpid(), **({"copied_from": str(copied_from)} if copied_from is not None else {})}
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
