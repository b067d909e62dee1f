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
from pathlib import Path
from typing import Any

__all__ = ["load_config", "latest_checkpoint", "vecnormalize_path"]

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
