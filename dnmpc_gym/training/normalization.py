"""Observation-normalisation statistics as data (``.npz``), not as a pickle.

SB3's ``VecNormalize.save`` pickles the whole wrapper; loading a pickle runs
whatever code the file names, so a run directory from someone else would be
code. Training writes the statistics a second time as ``vecnormalize.npz``
(plain arrays, read with ``numpy.load(allow_pickle=False)``), and evaluation
reads only that file. :func:`convert_pickle` turns an old ``.pkl`` into the
``.npz``: it unpickles the file, so run it only on files you trust.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ObservationNormalizer", "save_normalization", "load_normalization", "convert_pickle", "npz_path"]


def npz_path(pkl_path: str | Path) -> Path:
    """The ``.npz`` beside a ``vecnormalize`` ``.pkl`` path."""
    return Path(pkl_path).with_suffix(".npz")


class ObservationNormalizer:
    """``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)``, as ``VecNormalize.normalize_obs``
    with ``training=False``."""

    def __init__(self, mean: np.ndarray, var: np.ndarray, clip_obs: float, epsilon: float, norm_obs: bool) -> None:
        self.mean = np.asarray(mean, dtype=np.float64)
        self.var = np.asarray(var, dtype=np.float64)
        if self.mean.shape != self.var.shape or not (np.all(np.isfinite(self.mean)) and np.all(self.var >= 0)):
            raise ValueError(f"normalisation statistics are malformed: mean {self.mean.shape}, var {self.var.shape}")
        self.clip_obs = float(clip_obs)
        self.epsilon = float(epsilon)
        self.norm_obs = bool(norm_obs)

    def normalize_obs(self, obs: np.ndarray) -> np.ndarray:
        if not self.norm_obs:
            return obs
        out = np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)
        return out.astype(np.float32)


def save_normalization(vecnorm: Any, path: str | Path) -> Path:
    """Write a ``VecNormalize``'s observation statistics to ``path`` (``.npz``)."""
    path = Path(path)
    rms = vecnorm.obs_rms
    np.savez(path, obs_mean=np.asarray(rms.mean), obs_var=np.asarray(rms.var), obs_count=np.asarray(rms.count),
             clip_obs=np.asarray(vecnorm.clip_obs), epsilon=np.asarray(vecnorm.epsilon),
             norm_obs=np.asarray(vecnorm.norm_obs))
    return path


def load_normalization(path: str | Path) -> ObservationNormalizer:
    """Read statistics written by :func:`save_normalization` (no pickle is loaded)."""
    with np.load(Path(path), allow_pickle=False) as d:
        return ObservationNormalizer(d["obs_mean"], d["obs_var"], float(d["clip_obs"]), float(d["epsilon"]),
                                     bool(d["norm_obs"]))


def convert_pickle(pkl_path: str | Path) -> Path:
    """Unpickle a ``VecNormalize`` file YOU TRUST and write its statistics beside it as ``.npz``."""
    import pickle

    with open(pkl_path, "rb") as f:
        vecnorm = pickle.load(f)  # noqa: S301 - explicit, documented trust decision of the caller
    return save_normalization(vecnorm, npz_path(pkl_path))


def checkpoint_callback(**kwargs: Any) -> Any:
    """SB3's ``CheckpointCallback`` that also writes each checkpoint's statistics as
    ``model_vecnormalize_<steps>_steps.npz`` (what evaluation reads)."""
    from stable_baselines3.common.callbacks import CheckpointCallback

    class _Checkpoint(CheckpointCallback):
        def _on_step(self) -> bool:
            ok = super()._on_step()
            vn = self.model.get_vec_normalize_env()
            if self.n_calls % self.save_freq == 0 and self.save_vecnormalize and vn is not None:
                save_normalization(vn, self._checkpoint_path("vecnormalize_", extension="npz"))
            return ok

    return _Checkpoint(**kwargs)
