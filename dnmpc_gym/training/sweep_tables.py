"""The sweep's tables and figures: results aggregated across seeds (``summary.json``, ``summary.md``) and learning curves.

See :mod:`dnmpc_gym.training.sweep`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from dnmpc_gym.training.sweep_runs import _write_json

__all__ = ["METRICS", "aggregate", "plot_seed_curves"]

#: metrics aggregated across seeds (per-episode values from dnmpc_gym.training.evaluate.run_episode).
METRICS = ("success", "violated", "interventions", "mpc_cost", "compute_ms", "final_position_error")


def aggregate(results: list[dict[str, Any]], out: str | Path | None = None) -> dict[str, Any]:
    """Across-seed summaries per (preset, setting|disturbance, metric); writes summary.json/.md to ``out``."""
    from dnmpc_gym.training.stats import across_seeds

    table: dict[str, dict[str, Any]] = {}
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in results:
        for key, eps in r["episodes"].items():
            groups.setdefault((r["spec"]["preset"], key), []).append({"seed": r["spec"]["seed"], "episodes": eps,
                                                                      "timesteps": r.get("num_timesteps"),
                                                                      "train_s": r.get("train_wall_time_s")})
    for (preset, key), runs in sorted(groups.items()):
        row: dict[str, Any] = {"seeds": [g["seed"] for g in runs], "timesteps": [g["timesteps"] for g in runs],
                               "train_wall_time_s": [g["train_s"] for g in runs]}
        for m in METRICS:
            row[m] = across_seeds([[e.get(m, float("nan")) for e in g["episodes"]] for g in runs])
        table[f"{preset}|{key}"] = row
    if out is not None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        _write_json(out / "summary.json", table)
        lines = ["| preset | setting | eval disturbance | seeds x episodes | success | violations | "
                 "interventions | MPC cost | compute (ms/step) |", "|" + "---|" * 9]

        def f(s: dict[str, Any], pct: bool = False) -> str:
            if s["n_seeds"] == 0 or s["value"] != s["value"]:
                return "–"
            k = 100.0 if pct else 1.0
            fmt = "{:.0f}" if pct else "{:.3g}"
            return f"{fmt.format(k * s['value'])} [{fmt.format(k * s['low'])}, {fmt.format(k * s['high'])}]" + (
                " %" if pct else "")

        for name, row in table.items():
            preset, setting, dist = name.split("|")
            s = row["success"]
            lines.append(f"| {preset} | {setting} | {dist} | {s['n_seeds']} x {s['n_episodes'] // max(s['n_seeds'], 1)} "
                         f"| {f(s, True)} | {f(row['violated'], True)} | {f(row['interventions'], True)} "
                         f"| {f(row['mpc_cost'])} | {f(row['compute_ms'])} |")
        lines.append("")
        lines.append("Across-seed mean of per-seed means, 95 % stratified bootstrap interval (seeds, then "
                     "episodes within seeds; dnmpc_gym.training.stats.across_seeds).")
        (out / "summary.md").write_text("\n".join(lines) + "\n")
    return table


def plot_seed_curves(runs: dict[str, list[str | Path]], path: str | Path, window: int = 200,
                     grid: int = 100) -> Path | None:
    """Learning curves across seeds: per label, the mean over seeds of each run's rolling mean (window in
    episodes of ``episodes.csv``) on a common timestep grid, with the band from the lowest to the highest
    seed; panels success, violations, filter interventions, MPC cost. ``None`` if no run has episodes."""
    import numpy as np

    from dnmpc_gym.training.plots import plt, read_episodes, rolling, style_curve_axes

    panels = [("success", "success rate"), ("violated", "violation rate"),
              ("interventions", "filter intervention rate"), ("mpc_cost", "MPC cost (team sum F h)")]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.2))
    drawn = False
    for label, dirs in runs.items():
        datas = [d for d in (read_episodes(r) for r in dirs if (Path(r) / "episodes.csv").exists()) if d]
        if not datas:
            continue
        top = min(float(d["timesteps"][-1]) for d in datas)
        xs = np.linspace(0.0, top, grid)
        for ax, (key, _) in zip(axes, panels, strict=True):
            curves = np.array([np.interp(xs, d["timesteps"], rolling(d.get(key, np.zeros(len(d["timesteps"]))),
                                                                     window)) for d in datas])
            line, = ax.plot(xs, curves.mean(axis=0), lw=1.2, label=f"{label} ({len(datas)} seeds)")
            ax.fill_between(xs, curves.min(axis=0), curves.max(axis=0), color=line.get_color(), alpha=0.2)
        drawn = True
    if not drawn:
        plt.close(fig)
        return None
    style_curve_axes(axes, panels)
    fig.suptitle(f"training curves across seeds (rolling mean over {window} episodes; band: min-max over seeds)",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
