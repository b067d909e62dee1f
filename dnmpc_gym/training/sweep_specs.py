"""The seed sweep's task specs: what one run trains and evaluates, as JSON (its result is keyed by it).

:func:`run_spec` (a preset and a seed), :func:`reference_spec` (the DNMPC rows) and
:func:`prior_rows_spec` (a preset's scripted prior), with the held-out evaluation's seeds,
disturbances and episode counts; see :mod:`dnmpc_gym.training.sweep`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

__all__ = ["EVAL_DISTURBANCES", "EVAL_SEED", "PRESET_FILTER_EPISODES", "PRIOR_SETTINGS", "REFERENCE_SETTINGS",
           "episodes_of", "parse_filter_episodes", "prior_rows_spec", "reference_spec", "run_spec"]

#: held-out evaluation seeds start here (training copies reset with seed + c, c < n_envs; demos use 0..59).
EVAL_SEED = 555_000
#: evaluation disturbances per preset (the issue's rows: sinusoid, ball, the worst case at the bound).
EVAL_DISTURBANCES = {p: ["paper", "ball", "worst_case"] for p in ("paper", "random", "random-filter")}
#: filtered held-out episodes per seed and disturbance with ``--filter-episodes preset``: the issue's >= 100
#: episodes per seed on every row of every preset (the paper scenario's filtered episodes cost 0.2-1.5 s, a random
#: team's 2.4-4.1 s on average). ``random-filter``'s filtered rows under the worst case and the sinusoid were 20
#: and 10 until the eighth session; at 100 the ``--dry-run`` estimate of a run from scratch is past the 2 hours
#: (RESULTS.md says by how much).
PRESET_FILTER_EPISODES: dict[str, dict[str, int]] = {
    "paper": {"ball": 100, "worst_case": 100, "paper": 100},
    "random": {"ball": 100, "worst_case": 100, "paper": 100},
    "random-filter": {"ball": 100, "worst_case": 100, "paper": 100},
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
