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

__all__ = ["ObservationNormalizer", "save_normalization", "load_normalization", "restore_normalization",
           "convert_pickle", "npz_path", "freeze_observation_statistics"]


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


def restore_normalization(vecnorm: Any, path: str | Path) -> None:
    """Set a ``VecNormalize``'s observation statistics (mean, var, count) from a file written by
    :func:`save_normalization` (no pickle is loaded); ``ValueError`` if its observation width differs."""
    with np.load(Path(path), allow_pickle=False) as d:
        if d["obs_mean"].shape != vecnorm.obs_rms.mean.shape:
            raise ValueError(f"{path}: observation width {d['obs_mean'].shape} != the env's "
                             f"{vecnorm.obs_rms.mean.shape}")
        vecnorm.obs_rms.mean = np.array(d["obs_mean"], dtype=np.float64)
        vecnorm.obs_rms.var = np.array(d["obs_var"], dtype=np.float64)
        vecnorm.obs_rms.count = float(d["obs_count"])


def convert_pickle(pkl_path: str | Path) -> Path:
    """Unpickle a ``VecNormalize`` file YOU TRUST and write its statistics beside it as ``.npz``."""
    import pickle

    with open(pkl_path, "rb") as f:
        vecnorm = pickle.load(f)  # noqa: S301 - explicit, documented trust decision of the caller
    return save_normalization(vecnorm, npz_path(pkl_path))


def freeze_observation_statistics(vecnorm: Any) -> None:
    """Stop ``vecnorm`` (a ``VecNormalize``) from updating its observation statistics; rewards still are.

    Behaviour cloning fits the actor on observations normalised with the
    demonstrations' statistics. If PPO's rollouts keep updating them, the
    actor's inputs drift under it: on the paper scenario some components have
    a tiny spread in the demos (``cos`` of the heading: std 0.01), so a few
    thousand exploratory steps move their normalised values by several units.
    Measured (frozen clone, action std ``exp(-2.5)``, 32 copies, the ``paper``
    preset's mixture): 93 % team success and 0 % violations with the statistics
    frozen, 19 % success and 61 % violations with them updating, before any
    gradient step. The frozen statistics are saved and reloaded as usual.
    """
    rms = vecnorm.obs_rms
    frozen = __getattr__("FrozenRunningMeanStd")(shape=rms.mean.shape)
    frozen.mean, frozen.var, frozen.count = rms.mean.copy(), rms.var.copy(), rms.count
    vecnorm.obs_rms = frozen


def _frozen_class():
    from stable_baselines3.common.running_mean_std import RunningMeanStd

    class FrozenRunningMeanStd(RunningMeanStd):
        """A ``RunningMeanStd`` whose ``update`` does nothing (see :func:`freeze_observation_statistics`)."""

        def update(self, arr: np.ndarray) -> None:
            return None

    FrozenRunningMeanStd.__module__ = __name__
    FrozenRunningMeanStd.__qualname__ = "FrozenRunningMeanStd"
    return FrozenRunningMeanStd


def __getattr__(name: str) -> Any:  # SB3 is imported lazily; the class is built on first use (and by unpickling)
    if name == "FrozenRunningMeanStd":
        if name not in globals():
            globals()[name] = _frozen_class()
        return globals()[name]
    raise AttributeError(name)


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
