"""RESULTS.md's generated section: the seed sweep's tables and the RL targets checked, from files only.

``dnmpc-gym results-md`` (the last step of :mod:`dnmpc_gym.training.rl_results`)
reads what the sweep wrote (``results/rl/seeds/summary.json``, its
``learning_curves.png``) and the step markers (``results/rl/steps/*.json``: the
command, exit code and wall time of each step), and writes one section of
RESULTS.md between :data:`BEGIN` and :data:`END`:

- the targets of the RL issue, each checked on its row: the across-seed mean
  against the target, and whether the lower end of the 95 % interval clears it too
  (:data:`TARGETS`; a row that is missing is reported missing, never met);
- the training wall time per seed of every preset (the recipes promise 10 minutes
  on one core);
- the whole table (every preset, setting and disturbance; across-seed means with
  95 % stratified bootstrap intervals);
- the learning curves, copied to ``docs/rl/seeds_curves.png``.

Nothing outside the two markers is touched; the first run inserts the section
before the first ``## `` heading. It runs nothing and trains nothing, so it can be
rerun at any time on the finished part of a sweep (``dnmpc-gym sweep ... --collect``
first for a partial one).
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["BEGIN", "END", "TARGETS", "Target", "check_targets", "render", "write", "add_arguments", "main"]

BEGIN = "<!-- rl_results: generated section, begin (written by `dnmpc-gym results-md`; do not edit by hand) -->"
END = "<!-- rl_results: generated section, end -->"


@dataclass(frozen=True)
class Target:
    """One target of the RL issue on one row of the sweep's table.

    ``metric`` is a key of the row (``success``, ``violated`` or ``interventions``:
    per-episode values, so the row's value is a fraction); the row meets the target
    when its across-seed mean satisfies ``op`` against ``bound`` (``">="`` or
    ``"<="``); ``violated`` is met only at exactly 0 (no violating episode in any seed).
    """

    what: str
    preset: str
    setting: str
    disturbance: str
    metric: str
    op: str
    bound: float

    @property
    def key(self) -> str:
        return f"{self.preset}|{self.setting}|{self.disturbance}"


def _targets() -> tuple[Target, ...]:
    out: list[Target] = []
    for dist, name in (("paper", "sinusoid"), ("ball", "ball")):
        out.append(Target(f"paper scenario, PPO, {name}: success >= 95 %", "paper", "ppo", dist, "success", ">=", 0.95))
        out.append(Target(f"paper scenario, PPO + filter, {name}: success >= 95 %", "paper", "ppo+filter", dist,
                          "success", ">=", 0.95))
        out.append(Target(f"paper scenario, PPO + filter, {name}: 0 violations", "paper", "ppo+filter", dist,
                          "violated", "<=", 0.0))
        out.append(Target(f"paper scenario, PPO + filter, {name}: interventions <= 10 % of agent-steps", "paper",
                          "ppo+filter", dist, "interventions", "<=", 0.10))
    for preset in ("random", "random-filter"):
        out.append(Target(f"random teams ({preset}), PPO + filter, ball: success >= 90 %", preset, "ppo+filter",
                          "ball", "success", ">=", 0.90))
        out.append(Target(f"random teams ({preset}), PPO + filter, ball: 0 violations", preset, "ppo+filter", "ball",
                          "violated", "<=", 0.0))
        out.append(Target(f"random teams ({preset}), PPO alone, ball: success >= 80 %", preset, "ppo", "ball",
                          "success", ">=", 0.80))
    for preset in ("paper", "random", "random-filter"):
        out.append(Target(f"{preset}, PPO + filter, worst case at the bound: 0 violations", preset, "ppo+filter",
                          "worst_case", "violated", "<=", 0.0))
    return tuple(out)


#: the RL issue's targets, row by row (the DNMPC rows are reported beside them in the table, not targets).
TARGETS: tuple[Target, ...] = _targets()


def _meets(value: float, op: str, bound: float) -> bool:
    if value != value:
        return False
    return value >= bound if op == ">=" else value <= bound


def check_targets(table: dict[str, dict[str, Any]], targets: tuple[Target, ...] = TARGETS) -> list[dict[str, Any]]:
    """Each target on its row of ``table`` (``summary.json``): the figure, its interval, met by the mean, met
    by the interval's conservative end (the low end for ``>=``, the high end for ``<=``); a missing row or
    one without episodes is ``"missing"``."""
    rows = []
    for t in targets:
        row = table.get(t.key)
        s = None if row is None else row.get(t.metric)
        if not s or not s.get("n_seeds"):
            rows.append({"target": t, "status": "missing", "value": math.nan, "low": math.nan, "high": math.nan,
                         "n_seeds": 0, "n_episodes": 0})
            continue
        value, low, high = float(s["value"]), float(s["low"]), float(s["high"])
        by_mean = _meets(value, t.op, t.bound)
        by_interval = _meets(low if t.op == ">=" else high, t.op, t.bound)
        status = "met" if by_mean and by_interval else ("met by the mean only" if by_mean else "missed")
        rows.append({"target": t, "status": status, "value": value, "low": low, "high": high,
                     "n_seeds": int(s["n_seeds"]), "n_episodes": int(s["n_episodes"])})
    return rows


def _pct(x: float) -> str:
    return "–" if x != x else f"{100.0 * x:.1f} %"


def render(table: dict[str, dict[str, Any]], summary_md: str, steps: dict[str, dict[str, Any]],
           curves: str | None) -> str:
    """The generated section (between the markers) as Markdown."""
    lines = [BEGIN, "", "## Current results (generated by `python -m dnmpc_gym.training.rl_results`)", ""]
    if steps:
        lines.append("The steps behind these figures (`results/rl/steps/*.json`; the wall time is the step's last run, "
                     "which reuses the trainings and episodes finished before it):")
        lines.append("")
        lines.append("| step | exit | wall time (last run) | command |")
        lines.append("|---|---|---|---|")
        for name, st in sorted(steps.items()):
            cmd = " ".join(str(c) for c in st.get("command", []))
            lines.append(f"| {name} | {st.get('exit')} | {st.get('wall_time_s', math.nan) / 60:.1f} min | "
                         f"`dnmpc-gym {cmd}` |")
        lines.append("")
    lines += ["### The targets", "",
              "Met: the across-seed mean meets the target and so does the conservative end of its 95 % interval; "
              "\"met by the mean only\": the interval reaches past the target.", "",
              "| target | seeds x episodes | figure [95 % interval] | status |", "|---|---|---|---|"]
    for r in check_targets(table):
        t = r["target"]
        n = f"{r['n_seeds']} x {r['n_episodes'] // max(r['n_seeds'], 1)}" if r["n_seeds"] else "–"
        fig = "–" if r["status"] == "missing" else f"{_pct(r['value'])} [{_pct(r['low'])}, {_pct(r['high'])}]"
        lines.append(f"| {t.what} | {n} | {fig} | **{r['status']}** |")
    lines.append("")
    walls = {}
    for key, row in table.items():
        preset = key.split("|")[0]
        secs = [s for s in row.get("train_wall_time_s") or [] if s is not None]
        if secs and preset not in walls:
            walls[preset] = (row.get("seeds"), secs, row.get("timesteps"))
    if walls:
        lines += ["### Training wall time per seed (one core each; the recipes promise <= 10 minutes)", "",
                  "| preset | seeds | timesteps | wall time per seed (min) | longest |", "|---|---|---|---|---|"]
        for preset, (seeds, secs, steps_) in sorted(walls.items()):
            lines.append(f"| {preset} | {', '.join(str(s) for s in seeds or [])} | "
                         f"{', '.join(str(s) for s in steps_ or [])} | {', '.join(f'{s / 60:.1f}' for s in secs)} | "
                         f"{max(secs) / 60:.1f} |")
        lines.append("")
    lines += ["### Every row", "", summary_md.strip(), ""]
    if curves:
        lines += ["### Learning curves (success, violations, interventions, MPC cost against timesteps; "
                  "band: min-max over seeds)", "", f"![learning curves across seeds]({curves})", ""]
    lines.append(END)
    return "\n".join(lines) + "\n"


def write(results: str | Path = "results/rl/seeds", steps_dir: str | Path = "results/rl/steps",
          out: str | Path = "RESULTS.md", docs: str | Path = "docs/rl") -> Path:
    """Write the generated section of ``out`` from ``results`` (see the module docstring); returns ``out``."""
    results, out = Path(results), Path(out)
    summary = results / "summary.json"
    if not summary.exists():
        raise FileNotFoundError(f"{summary} does not exist: run the seed sweep first "
                                "(python -m dnmpc_gym.training.rl_results) or `dnmpc-gym sweep ... --collect`")
    table = json.loads(summary.read_text())
    summary_md = (results / "summary.md").read_text() if (results / "summary.md").exists() else ""
    steps = {p.stem: json.loads(p.read_text()) for p in sorted(Path(steps_dir).glob("*.json"))}
    curves = None
    if (results / "learning_curves.png").exists():
        Path(docs).mkdir(parents=True, exist_ok=True)
        shutil.copyfile(results / "learning_curves.png", Path(docs) / "seeds_curves.png")
        curves = (Path(docs) / "seeds_curves.png").as_posix()
    section = render(table, summary_md, steps, curves)
    text = out.read_text() if out.exists() else "# RL baselines against the DNMPC reference\n\n"
    if text.count(BEGIN) > 1 or text.count(END) > 1 or (BEGIN in text) != (END in text):
        raise ValueError(f"{out} has {text.count(BEGIN)} begin and {text.count(END)} end markers of the generated "
                         "section, not one of each: mend it by hand; nothing was written")
    if BEGIN in text:
        head, rest = text.split(BEGIN, 1)
        text = head + section.rstrip("\n") + rest.split(END, 1)[1]
    else:
        at = text.find("\n## ")
        text = text + "\n" + section if at < 0 else text[: at + 1] + section + "\n" + text[at + 1:]
    out.write_text(text)
    return out


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--results", default="results/rl/seeds", help="the seed sweep's --results directory")
    p.add_argument("--steps", default="results/rl/steps", help="rl_results' step markers")
    p.add_argument("--out", default="RESULTS.md", help="the Markdown file whose generated section is written")
    p.add_argument("--docs", default="docs/rl", help="where the learning curves are copied")


def main(args: argparse.Namespace) -> int:
    path = write(args.results, args.steps, args.out, args.docs)
    print(f"{path}: generated section written from {args.results} (the rest of the file unchanged)")
    return 0
