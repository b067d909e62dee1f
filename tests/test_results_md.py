"""results_md: RESULTS.md's generated section from the sweep's tables, the targets checked row by row."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from dnmpc_gym.training import results_md, sweep


def _episodes(successes: list[int], violated: int = 0, interventions: float = 0.0) -> list[dict]:
    return [{"success": float(s), "violated": float(violated), "interventions": interventions, "mpc_cost": 1.0,
             "compute_ms": 2.0, "final_position_error": 0.05} for s in successes]


def _results() -> list[dict]:
    """Five seeds of the paper preset and of random; random-filter not run (its rows are missing)."""
    out = []
    for seed in range(5):
        paper = {"ppo|paper": _episodes([1] * 20), "ppo|ball": _episodes([1] * 20),
                 # behind the filter: all succeed but every other seed intervenes on 20 % of agent-steps
                 "ppo+filter|paper": _episodes([1] * 5, interventions=0.2 if seed % 2 else 0.0),
                 "ppo+filter|ball": _episodes([1] * 20, interventions=0.05),
                 "ppo+filter|worst_case": _episodes([1] * 5)}
        # random: seeds 0-3 succeed on every episode, seed 4 on 11 of 20 (mean over seeds 0.91, the
        # interval reaching below 0.9); one violating episode of PPO alone on seed 2
        ok = [1] * 20 if seed < 4 else [1] * 11 + [0] * 9
        rnd = {"ppo+filter|ball": _episodes(ok), "ppo|ball": _episodes([0] * 10 + [1] * 10, violated=int(seed == 2)),
               "ppo+filter|worst_case": _episodes([1] * 10, violated=int(seed == 3))}
        for preset, eps in (("paper", paper), ("random", rnd)):
            out.append({"spec": {"preset": preset, "seed": seed}, "episodes": eps, "num_timesteps": 1000 + seed,
                        "train_wall_time_s": 300.0 + 60 * seed})
    return out


def test_targets_checked_on_hand_built_rows(tmp_path: Path) -> None:
    table = sweep.aggregate(_results(), tmp_path)
    status = {r["target"].what: r for r in results_md.check_targets(table)}
    assert status["paper scenario, PPO, sinusoid: success >= 95 %"]["status"] == "met"
    assert status["paper scenario, PPO + filter, ball: interventions <= 10 % of agent-steps"]["status"] == "met"
    # mean intervention rate (0 + 0.2 + 0 + 0.2 + 0) / 5 = 0.08 <= 0.10, but the interval reaches 0.2
    s = status["paper scenario, PPO + filter, sinusoid: interventions <= 10 % of agent-steps"]
    assert s["value"] == pytest.approx(0.08) and s["status"] == "met by the mean only"
    s = status["random teams (random), PPO + filter, ball: success >= 90 %"]
    assert s["value"] == pytest.approx((4 * 1.0 + 11 / 20) / 5) and s["status"] == "met by the mean only"
    assert status["random teams (random), PPO alone, ball: success >= 80 %"]["status"] == "missed"
    # one violating episode in one seed is a miss of "0 violations", however small the mean
    assert status["random, PPO + filter, worst case at the bound: 0 violations"]["status"] == "missed"
    assert status["paper, PPO + filter, worst case at the bound: 0 violations"]["status"] == "met"
    # rows that were not run are missing, never met
    for what, r in status.items():
        if "random-filter" in what:
            assert r["status"] == "missing" and r["n_seeds"] == 0


def test_the_section_replaces_only_itself_and_refuses_broken_markers(tmp_path: Path) -> None:
    res = tmp_path / "results"
    sweep.aggregate(_results(), res)
    steps = tmp_path / "steps"
    steps.mkdir()
    (steps / "seed_sweep.json").write_text(json.dumps({"command": ["sweep", "--seeds", "0-4"], "exit": 0,
                                                       "wall_time_s": 5400.0}))
    out = tmp_path / "RESULTS.md"
    out.write_text("# RL\n\nintro\n\n## 0. Earlier\n\nkept text\n")
    results_md.write(res, steps, out, tmp_path / "docs")
    first = out.read_text()
    assert first.startswith("# RL\n\nintro\n\n" + results_md.BEGIN) and first.endswith("## 0. Earlier\n\nkept text\n")
    assert "| seed_sweep | 0 | 90.0 min |" in first
    assert "| paper | 0, 1, 2, 3, 4 | 1000, 1001, 1002, 1003, 1004 | 5.0, 6.0, 7.0, 8.0, 9.0 | 9.0 |" in first
    assert "| random teams (random), PPO alone, ball: success >= 80 % | 5 x 20 | 50.0 % [" in first
    # a rerun rewrites the section in place: the same file, the text around it untouched
    results_md.write(res, steps, out, tmp_path / "docs")
    assert out.read_text() == first
    out.write_text(first + "\n" + results_md.BEGIN + "\n")
    broken = out.read_text()
    with pytest.raises(ValueError, match="2 begin and 1 end markers"):
        results_md.write(res, steps, out, tmp_path / "docs")
    assert out.read_text() == broken
    with pytest.raises(FileNotFoundError, match="run the seed sweep first"):
        results_md.write(tmp_path / "nothing", steps, out, tmp_path / "docs")


def test_rl_results_runs_the_report_after_the_sweep_and_never_marks_it() -> None:
    from dnmpc_gym.training import rl_results

    names = [n for n, _ in rl_results.STEPS]
    assert names[-1] == "results_md" and names.index("seed_sweep") < names.index("results_md")
    assert rl_results.REPORT_STEPS == {"results_md"}
    assert "results_md" not in rl_results.estimate()["steps"]
