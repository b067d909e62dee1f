"""The files of a training run directory: ``config.json`` and the checkpoints.

Layout (written by :func:`dnmpc_gym.training.train.train`)::

    DIR/model.zip            the final SB3 model
    DIR/vecnormalize.pkl     observation / reward normalisation statistics
    DIR/config.json          the full TrainConfig, versions, timing, final stats
    DIR/checkpoints/         model_<steps>_steps.zip + model_vecnormalize_<steps>_steps.pkl
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterable
from pathlib import Path
from typing import Any

__all__ = ["copy_finished_twin", "load_config", "latest_checkpoint", "vecnormalize_path"]

_CKPT = re.compile(r"model_(\d+)_steps\.zip$")


def load_config(run_dir: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a run directory (or of the directory holding a model file)."""
    p = Path(run_dir)
    if p.is_file():
        p = p.parent
    if not (p / "config.json").exists() and (p.parent / "config.json").exists():
        p = p.parent  # a checkpoint inside DIR/checkpoints/
    with open(p / "config.json") as f:
        return json.load(f)


def vecnormalize_path(model_path: str | Path) -> Path:
    """The VecNormalize statistics saved beside ``model_path`` (a final model or a checkpoint)."""
    model_path = Path(model_path)
    m = _CKPT.search(model_path.name)
    if m:
        return model_path.parent / f"model_vecnormalize_{m.group(1)}_steps.pkl"
    return model_path.parent / "vecnormalize.pkl"


def latest_checkpoint(out: str | Path) -> tuple[Path, Path | None, int] | None:
    """The newest ``(model.zip, vecnormalize.pkl or None, timesteps)`` in ``out/checkpoints``."""
    ckpt_dir = Path(out) / "checkpoints"
    found = []
    for p in ckpt_dir.glob("model_*_steps.zip"):
        m = _CKPT.search(p.name)
        if m:
            found.append((int(m.group(1)), p))
    if not found:
        return None
    steps, path = max(found)
    vn = vecnormalize_path(path)
    return path, (vn if vn.exists() else None), steps


def copy_finished_twin(config: dict[str, Any], twins: Iterable[str | Path]) -> Path | None:
    """Copy a finished run of the same training as ``config`` (a ``TrainConfig.to_dict()``) into its empty ``out``.

    A twin is a run directory whose ``config.json`` holds ``config`` but for ``out`` and a finished status: the
    same preset, seed and every setting, so the same training (SB3 with a fixed seed, one torch thread and a
    timestep budget; measured on the sweep: the ``random`` preset's runs and the ``random-filter`` preset's warm
    starts of seeds 0-4 have byte-identical ``policy.pth``, optimizer state and ``vecnormalize.npz``). A stopped
    run (``stopped at max_minutes``) is no twin: where it stopped depends on the machine's load. The first twin
    found is copied (model, statistics, checkpoints, logs), its ``config.json`` with ``out`` set to this run's
    and ``copied_from`` naming the twin. Returns the twin, or ``None`` (nothing copied) when none is finished
    or ``out`` already holds files (never overwritten)."""
    out = Path(config["out"])
    if out.exists() and any(out.iterdir()):
        return None
    want = json.loads(json.dumps({k: v for k, v in config.items() if k != "out"}, default=str))
    for twin in twins:
        twin = Path(twin)
        path = twin / "config.json"
        if twin.resolve() == out.resolve() or not path.exists() or not (twin / "model.zip").exists():
            continue
        rec = json.loads(path.read_text())
        got = {k: v for k, v in (rec.get("config") or {}).items() if k != "out"}
        if rec.get("status") != "done" or got != want:
            continue
        tmp = out.with_name(out.name + ".copying")
        if tmp.exists():
            shutil.rmtree(tmp)
        shutil.copytree(twin, tmp, ignore=shutil.ignore_patterns(  # the twin's own evaluation and warm start stay
            "warm_start", "episodes", "sweep_result*.json", "*.per_slot.csv", "*.tmp"))
        rec["config"]["out"] = config["out"]
        rec["copied_from"] = str(twin)
        (tmp / "config.json").write_text(json.dumps(rec, indent=2, default=str))
        if out.exists():
            out.rmdir()  # empty (checked above)
        tmp.rename(out)
        return twin
    return None
