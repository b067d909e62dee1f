"""The sweep's finished held-out episodes on disk, one JSON line each: resumable episode by episode.

:class:`EpisodeCache` (one run, setting and disturbance), its key, and :func:`collect` (a run's
result from what is finished, running nothing); see :mod:`dnmpc_gym.training.sweep`.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from dnmpc_gym.training.sweep_specs import episodes_of

__all__ = ["EpisodeCache", "collect"]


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
