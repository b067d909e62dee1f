"""Matplotlib (Agg) rendering of navigation_v0 (placeholder, replaced by the full renderer)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


class Renderer:
    def __init__(self, scenario, human: bool = False) -> None:
        self.scenario = scenario
        self.fig, self.ax = plt.subplots(figsize=(6, 6), dpi=80)

    def draw(self, env) -> np.ndarray:
        ax = self.ax
        ax.clear()
        cs = env.constraints
        ax.add_patch(plt.Circle(cs.workspace_centre[:2], cs.workspace_radius, fill=False))
        for c, r in zip(cs.obstacle_centres, cs.obstacle_radii, strict=True):
            ax.add_patch(plt.Circle(c[:2], r, color="0.6"))
        for p, r in zip(env.positions(), cs.radii, strict=True):
            ax.add_patch(plt.Circle(p[:2], r, alpha=0.6))
        ax.set_aspect("equal")
        ax.set_xlim(cs.workspace_centre[0] - cs.workspace_radius, cs.workspace_centre[0] + cs.workspace_radius)
        ax.set_ylim(cs.workspace_centre[1] - cs.workspace_radius, cs.workspace_centre[1] + cs.workspace_radius)
        self.fig.canvas.draw()
        return np.asarray(self.fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self) -> None:
        plt.close(self.fig)
