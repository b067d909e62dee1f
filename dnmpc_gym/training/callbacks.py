"""SB3 callbacks: per-episode training statistics to TensorBoard and ``episodes.csv``."""

from __future__ import annotations

import csv
import time
from collections import deque
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

__all__ = ["InfoStatsCallback", "StopOnWallTime", "EPISODE_COLUMNS"]

#: columns of ``episodes.csv`` (one row per finished episode of an env copy).
EPISODE_COLUMNS = (
    "timesteps", "copy", "return", "mpc_cost", "success", "violated",
    "violated_agents", "violated_neighbours", "violated_obstacles", "violated_boundary",
    "interventions", "length",
)


class InfoStatsCallback(BaseCallback):
    """Logs success / violation / intervention rates of finished training episodes.

    Reads ``infos[slot]["episode_summary"]`` written by
    :class:`dnmpc_gym.envs.wrappers.EpisodeSummary` (or
    :class:`~dnmpc_gym.training.engine_vec_env.EngineVecEnv`) on the last step of an
    episode; the episode's MPC cost is the summary's ``mpc_cost`` if it has one
    (the engine's VecEnv), else the sum of the slots' per-step ``infos[slot]["mpc_cost"]``. Every agent slot of an env copy carries the same summary, so only
    the first slot of each copy counts: copies of ``n_agents`` slots, or, on a VecEnv whose
    ``team_sizes`` / ``team_starts`` say where each team's slots begin and how many there are (the
    mixed-shape VecEnv of the random presets, read through its wrappers), one row per team episode. Appends one row per episode to
    ``csv_path`` (kept across ``--resume``; ``timesteps`` is SB3's
    ``num_timesteps``, i.e. agent-steps) and records rolling means over the
    last ``window`` episodes as ``rollout/success_rate``,
    ``rollout/violation_rate``, ``rollout/intervention_rate``,
    ``rollout/ep_mpc_cost`` (team ``sum F h``).

    Args:
        n_agents: agents per env copy (slots per copy).
        csv_path: where to append episode rows, or ``None``.
        window: episodes in the rolling mean.
    """

    def __init__(self, n_agents: int, csv_path: str | Path | None = None, window: int = 100, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.n_agents = int(n_agents)
        self.csv_path = Path(csv_path) if csv_path else None
        self.window = int(window)
        self._recent: dict[str, deque] = {k: deque(maxlen=self.window) for k in EPISODE_COLUMNS}
        self._returns: np.ndarray | None = None
        self._team_sizes: np.ndarray | None = None
        self._team_starts: np.ndarray | None = None
        self._team_index: np.ndarray | None = None
        self._costs: np.ndarray | None = None
        self._file = None
        self._writer = None

    def _on_training_start(self) -> None:
        n = self.training_env.num_envs
        # teams of different sizes in one VecEnv (the mixed-shape VecEnv, through its wrappers): one row per team
        sizes = getattr(self.training_env, "team_sizes", None)
        starts = getattr(self.training_env, "team_starts", None)
        self._team_sizes = None if sizes is None or starts is None else np.asarray(sizes, dtype=int)
        self._team_starts = None if self._team_sizes is None else np.asarray(starts, dtype=bool)
        self._team_index = None if self._team_starts is None else np.cumsum(self._team_starts) - 1
        self._returns = np.zeros(n)
        self._costs = np.zeros(n)
        if self.csv_path is not None:
            new = not self.csv_path.exists()
            self.csv_path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.csv_path, "a", newline="")  # noqa: SIM115
            self._writer = csv.DictWriter(self._file, fieldnames=EPISODE_COLUMNS)
            if new:
                self._writer.writeheader()

    def _on_step(self) -> bool:
        infos = self.locals["infos"]
        dones = self.locals["dones"]
        rewards = self.locals.get("rewards")
        assert self._returns is not None and self._costs is not None
        if rewards is not None:
            # VecNormalize scales the rewards the algorithm sees; log the raw ones.
            raw = self.model.get_vec_normalize_env()
            raw_r = raw.get_original_reward() if raw is not None else rewards
            self._returns += np.asarray(raw_r, dtype=float)
        self._costs += np.array([float(i.get("mpc_cost", 0.0)) for i in infos])
        for slot in np.flatnonzero(dones):
            base = int(slot)
            if self._team_sizes is not None:
                if not self._team_starts[base]:
                    continue
                size, copy = int(self._team_sizes[base]), int(self._team_index[base])
            else:
                if base % self.n_agents != 0:
                    continue
                size, copy = self.n_agents, base // self.n_agents
            summary = infos[base].get("episode_summary")
            if summary is None:
                continue
            copy_slots = slice(base, base + size)
            # the engine's VecEnv sums the team's cost itself (its per-step slot infos are empty)
            cost = summary.get("mpc_cost")
            row = {
                "timesteps": int(self.num_timesteps),
                "copy": copy,
                "return": float(self._returns[copy_slots].mean()),
                "mpc_cost": float(self._costs[copy_slots].sum()) if cost is None else float(cost),
                **{k: summary.get(k, 0.0) for k in EPISODE_COLUMNS[4:]},
            }
            self._returns[copy_slots] = 0.0
            self._costs[copy_slots] = 0.0
            for k, v in row.items():
                self._recent[k].append(v)
            if self._writer is not None:
                self._writer.writerow(row)
        if self._recent["success"]:
            self.logger.record("rollout/success_rate", float(np.mean(self._recent["success"])))
            self.logger.record("rollout/violation_rate", float(np.mean(self._recent["violated"])))
            self.logger.record("rollout/intervention_rate", float(np.mean(self._recent["interventions"])))
            self.logger.record("rollout/ep_mpc_cost", float(np.mean(self._recent["mpc_cost"])))
        return True

    def _on_training_end(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


class StopOnWallTime(BaseCallback):
    """Stops ``learn`` once ``seconds`` of wall time have passed since ``start`` (``time.time()``).

    The check runs every step; SB3 then finishes cleanly and the caller saves
    the model, so a time budget ("at most 30 minutes on this machine") is met
    whatever the machine's load.
    """

    def __init__(self, seconds: float, start: float | None = None, verbose: int = 0) -> None:
        super().__init__(verbose)
        self.seconds = float(seconds)
        self.start = start
        self.stopped = False

    def _on_training_start(self) -> None:
        if self.start is None:
            self.start = time.time()

    def _on_step(self) -> bool:
        assert self.start is not None
        if time.time() - self.start >= self.seconds:
            self.stopped = True
            return False
        return True
