"""Episode videos: :func:`save_video` writes GIF (Pillow, through imageio) or MP4
(needs ``imageio-ffmpeg`` or ``av``); :func:`record_episode` runs one episode
through :func:`dnmpc_gym.rollout.rollout` and records a frame per step."""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["save_video", "record_episode"]


def save_video(frames: Iterable[np.ndarray], path: str | Path, fps: float = 10) -> Path:
    """Write frames ``(H, W, 3)`` uint8 as a GIF or an MP4, chosen by ``path``'s extension.

    GIF needs imageio (``pip install dnmpc-gym[video]``); MP4 also needs
    ``imageio-ffmpeg`` (or PyAV). Returns the path written.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in (".gif", ".mp4"):
        raise ValueError(f"save_video writes .gif or .mp4, got {path.name!r}")
    frames = [np.asarray(f) for f in frames]
    if not frames:
        raise ValueError("save_video needs at least one frame")
    shape = frames[0].shape
    for k, f in enumerate(frames):
        if f.shape != shape or f.ndim != 3 or f.shape[2] != 3:
            raise ValueError(f"frame {k} has shape {f.shape}; every frame must be (H, W, 3) like frame 0 {shape}")
        if f.dtype != np.uint8:
            raise ValueError(f"frame {k} has dtype {f.dtype}, expected uint8")
    if fps <= 0:
        raise ValueError(f"fps must be positive, got {fps}")
    try:
        import imageio.v3 as iio
    except ImportError as exc:  # pragma: no cover - imageio is in the test and video extras
        raise ImportError("save_video needs imageio: pip install 'dnmpc-gym[video]'") from exc
    path.parent.mkdir(parents=True, exist_ok=True)
    stack = np.stack(frames)
    if ext == ".gif":
        iio.imwrite(path, stack, extension=".gif", duration=1000.0 / fps, loop=0)
        return path
    try:
        import imageio.v2 as iio2
        import imageio_ffmpeg  # noqa: F401

        iio2.mimwrite(path, stack, fps=fps, codec="libx264", macro_block_size=16)
        return path
    except ImportError:
        pass
    try:
        import av  # noqa: F401
    except ImportError as exc:
        raise RuntimeError(
            f"writing {path.name} needs an MP4 encoder: pip install imageio-ffmpeg (or av), "
            f"or save a .gif instead"
        ) from exc
    iio.imwrite(path, stack, plugin="pyav", codec="libx264", fps=fps)
    return path


def record_episode(
    env: Any,
    policy_fn: Callable[[dict[str, np.ndarray], Any], dict[str, Any]] | Any | None = None,
    path: str | Path | None = None,
    seed: int | None = None,
    fps: float | None = None,
    max_steps: int | None = None,
) -> dict[str, Any]:
    """Run one episode with ``render_mode="rgb_array"``, collect a frame per step, optionally save it.

    The episode is run by :func:`dnmpc_gym.rollout.rollout` (the project's one
    episode runner), which records the frames.

    Args:
        env: a parallel env (or a wrapper of one) created with
            ``render_mode="rgb_array"``.
        policy_fn: ``policy_fn(observations, env) -> {agent: action}``, or
            anything :func:`dnmpc_gym.policies.as_policy` accepts; ``None``
            samples random actions from the action spaces.
        path: where to save the video (``.gif`` or ``.mp4``); ``None`` keeps
            the frames in memory only.
        seed: passed to ``env.reset``.
        fps: video frame rate (default the env's ``render_fps``).
        max_steps: stop after this many steps even if the episode goes on.

    Returns:
        ``{"frames", "path", "steps", "returns" (per agent), "terminated",
        "truncated", "infos" (of the last step), "episode"}`` (the
        :class:`~dnmpc_gym.rollout.Episode`).
    """
    from dnmpc_gym.rollout import (
        rollout,  # the runner imports the env's wrappers: import it when used
    )

    if getattr(env, "render_mode", None) != "rgb_array":
        raise ValueError(
            f"record_episode needs an env made with render_mode='rgb_array', got {getattr(env, 'render_mode', None)!r}"
        )
    if policy_fn is None:
        def policy_fn(observations: dict[str, np.ndarray], env: Any) -> dict[str, Any]:
            return {a: env.action_space(a).sample() for a in env.agents}

    episode = rollout(env, policy_fn, seed=seed, max_steps=max_steps, render=True)
    if fps is None:
        fps = getattr(env, "metadata", {}).get("render_fps", 10)
    if path is not None:
        path = save_video(episode.frames, path, fps)
    rewards = np.asarray(episode.rewards, dtype=float).reshape(episode.length, -1)
    return {
        "frames": episode.frames,
        "path": path,
        "steps": episode.length,
        "returns": {a: float(rewards[:, k].sum()) for k, a in enumerate(episode.agents)},
        "terminated": episode.terminated,
        "truncated": episode.truncated,
        "infos": episode.final_infos,
        "episode": episode,
    }
