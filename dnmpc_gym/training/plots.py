"""Evaluation and training figures (matplotlib, Agg backend; no display needed)."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = ["plot_rates", "plot_trajectories", "plot_learning_curves", "read_episodes", "rolling",
           "style_curve_axes"]

_SPECS = ("agents", "neighbours", "obstacles", "boundary")


def plot_rates(rows: list[dict[str, Any]], path: str | Path) -> Path:
    """Success and violation rates (any spec and per spec) per policy, with 95 % CIs.

    ``rows`` as in ``results.json["summary"]``; one panel row per scenario.
    """
    scenarios = list(dict.fromkeys(r["scenario"] for r in rows))
    metrics = ["success", "violated", *(f"violated_{s}" for s in _SPECS)]
    labels = ["success", "any violation", *_SPECS]
    fig, axes = plt.subplots(len(scenarios), 1, figsize=(max(6, 1.6 * len(metrics) + 2), 3.2 * len(scenarios)),
                             squeeze=False)
    for ax, scenario in zip(axes[:, 0], scenarios, strict=True):
        sub = [r for r in rows if r["scenario"] == scenario]
        width = 0.8 / max(len(sub), 1)
        x = np.arange(len(metrics))
        for k, r in enumerate(sub):
            vals = np.array([r["summary"][m]["value"] for m in metrics], dtype=float)
            lo = np.array([r["summary"][m]["low"] for m in metrics], dtype=float)
            hi = np.array([r["summary"][m]["high"] for m in metrics], dtype=float)
            err = np.vstack([np.nan_to_num(vals - lo), np.nan_to_num(hi - vals)])
            ax.bar(x + (k - (len(sub) - 1) / 2) * width, 100 * vals, width, yerr=100 * err, capsize=2,
                   label=_short(r["policy"]))
        ax.set_xticks(x, labels)
        ax.set_ylim(0, 105)
        ax.set_ylabel("% of episodes")
        ax.set_title(f"{scenario}: success and violations (95 % Wilson CI, n = {sub[0]['episodes']})")
        ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def _short(policy: str, width: int = 32) -> str:
    return policy if len(policy) <= width else policy[: width // 2 - 1] + "…" + policy[-width // 2:]


def plot_trajectories(trajs: dict[str, dict[str, Any]], path: str | Path, title: str = "") -> Path:
    """One panel per policy: the agents' paths of one episode over obstacles, starts and goals.

    ``trajs[policy] = {"trajectory": (T+1, N, 2) positions, "scenario": Scenario.to_dict()}``.
    """
    n = len(trajs)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ax, (policy, data) in zip(axes.ravel(), trajs.items(), strict=False):
        sc = data["scenario"]
        P = np.asarray(data["trajectory"], dtype=float)
        for o in sc["obstacles"]:
            ax.add_patch(plt.Circle(o["centre"][:2], o["radius"], color="0.6"))
        ws = sc["workspace"]
        ax.add_patch(plt.Circle(ws["centre"][:2], ws["radius"], fill=False, ls=":", color="0.5"))
        for i, a in enumerate(sc["agents"]):
            c = colours[i % len(colours)]
            ax.plot(P[:, i, 0], P[:, i, 1], color=c, lw=1.2, label=a["name"])
            ax.add_patch(plt.Circle(P[-1, i, :2], a["radius"], fill=False, color=c, lw=1))
            ax.plot(*a["start"][:2], "o", color=c, ms=4)
            ax.plot(*a["goal"][:2], "x", color=c, ms=6)
        pts = np.vstack([P.reshape(-1, P.shape[-1])[:, :2],
                         [a["goal"][:2] for a in sc["agents"]], [a["start"][:2] for a in sc["agents"]]])
        lo, hi = pts.min(axis=0) - 1.0, pts.max(axis=0) + 1.0
        for o in sc["obstacles"]:  # show obstacles near the paths in full
            c, r = np.asarray(o["centre"][:2], float), float(o["radius"])
            if np.all(c + r > lo - 2.0) and np.all(c - r < hi + 2.0):
                lo, hi = np.minimum(lo, c - r - 0.3), np.maximum(hi, c + r + 0.3)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"{_short(policy)} ({len(P) - 1} steps)", fontsize=9)
        ax.tick_params(labelsize=7)
    axes.ravel()[0].legend(fontsize=7, loc="lower left")
    if title:
        fig.suptitle(f"{title}: episode 0 per policy (o start, x goal, circle final position)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)


def read_episodes(run_dir: str | Path) -> dict[str, np.ndarray]:
    """Columns of ``run_dir/episodes.csv`` (written by the training callback) as arrays."""
    with open(Path(run_dir) / "episodes.csv") as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return {}
    return {k: np.array([float(r[k]) for r in rows]) for k in rows[0]}


def rolling(x: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (same length as ``x``)."""
    c = np.cumsum(np.insert(np.asarray(x, dtype=float), 0, 0.0))
    idx = np.arange(1, len(x) + 1)
    start = np.maximum(idx - window, 0)
    return (c[idx] - c[start]) / (idx - start)


#: the learning-curve panels that are rates (drawn on [0, 1]).
RATE_PANELS = ("success", "violated", "interventions")


def style_curve_axes(axes: Any, panels: list[tuple[str, str]]) -> None:
    """The learning curves' panels: rates on [0, 1], titles, the timestep axis, grid, the legend on the first."""
    for ax, (key, name) in zip(axes, panels, strict=True):
        if key in RATE_PANELS:
            ax.set_ylim(-0.03, 1.03)
        ax.set_title(name, fontsize=10)
        ax.set_xlabel("SB3 timesteps (agent-steps)")
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)


def plot_learning_curves(runs: dict[str, str | Path], path: str | Path, window: int = 200,
                         x: str = "timesteps") -> Path:
    """Rolling success and violation rates, return, MPC cost, episode length (and filter
    interventions, if any) vs SB3 timesteps.

    ``runs`` maps a label to a run directory holding ``episodes.csv``. The
    rolling window is in episodes (all env copies pooled).
    """
    datas = {label: read_episodes(run) for label, run in runs.items()}
    panels = [("success", "success rate"), ("violated", "violation rate"),
              ("return", "training return (per agent)"), ("mpc_cost", "MPC cost (team sum F h)"),
              ("length", "episode length (steps)")]
    if any(d and np.any(d.get("interventions", 0) > 0) for d in datas.values()):
        panels.append(("interventions", "filter intervention rate"))
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2))
    for label, data in datas.items():
        if not data:
            continue
        xs = data[x]
        for ax, (key, _) in zip(axes, panels, strict=True):
            ax.plot(xs, rolling(data[key], window), label=_short(label), lw=1.2)
    style_curve_axes(axes, panels)
    fig.suptitle(f"training curves (rolling mean over {window} episodes)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
