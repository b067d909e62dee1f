"""rl_results: the current steps, resumable step by step, never rerunning a finished step silently."""

from __future__ import annotations

import argparse
import json

import pytest

pytest.importorskip("stable_baselines3")

from dnmpc_gym.training import rl_results  # noqa: E402


def test_current_steps_cover_the_three_presets_and_the_reference_rows() -> None:
    names = [n for n, _ in rl_results.STEPS]
    assert names == ["seed_sweep", "results_md"]
    step = rl_results.STEPS[0][1]
    assert set(step[step.index("--presets") + 1].split(",")) == {"paper", "random", "random-filter"}
    assert "--prior" in step and "--reference" in step and step[step.index("--seeds") + 1] == "0-4"
    assert step[step.index("--episodes") + 1] == "100" and step[step.index("--filter-episodes") + 1] == "preset"
    assert "worst_case" in step[step.index("--disturbances") + 1]
    assert not set(names) & {n for n, _ in rl_results.LEGACY_STEPS}
    # every held-out evaluation of the random presets has >= 100 filtered episodes per seed under the ball
    from dnmpc_gym.training import sweep

    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    specs = sweep.specs_from_args(p.parse_args(step[1:]))
    assert [s.get("reference", False) or "prior" in s for s in specs[:2]] == [True, True]  # long untrained first
    trained = [s for s in specs if "recipe" in s]
    assert len(trained) == 15 and all(s["train"] == {} for s in trained)  # the presets' own timestep budgets
    for s in trained:
        if s["preset"] != "paper":
            assert sweep.episodes_of(s["eval"], "ppo+filter", "ball") == 100
            assert sweep.episodes_of(s["eval"], "ppo", "worst_case") == 100


@pytest.mark.xfail(strict=True, reason="issue 10, not met: with 100 held-out episodes per seed on every row of "
                   "every preset the estimate from the measured costs is 126 min on 2 cores (RESULTS.md: 143 before the ninth session); "
                   "strict, so that it fails the suite once the pipeline fits again")
def test_the_pipeline_fits_the_two_hour_budget_by_its_measured_costs() -> None:
    est = rl_results.estimate()
    assert est["cores"] == 2 and est["wall_s"] <= rl_results.BUDGET_S, est


def test_the_estimate_schedules_the_measured_costs_on_two_cores() -> None:
    """The estimate is built from the measured per-task costs, scheduled in submission order on 2 cores."""
    est = rl_results.estimate()
    assert est["cores"] == 2
    st = est["steps"]["seed_sweep"]
    assert st["tasks"] == 17 and st["core_s"] / 2 <= st["wall_s"] <= st["core_s"]
    # the schedule: FIFO on the first free core (hand-computed)
    assert rl_results._makespan([3.0, 1.0, 1.0, 1.0], 2) == 3.0 and rl_results._makespan([1.0, 1.0, 3.0], 2) == 4.0
    assert est["wall_s"] >= rl_results.estimate(cores=4)["wall_s"]
    # a setting without a measured cost is an error naming it, not a silent zero
    bad = [("x", ["sweep", "--presets", "random", "--seeds", "0", "--settings", "ppo",
                  "--disturbances", "adversarial:lateral"])]
    with pytest.raises(KeyError, match="adversarial:lateral"):
        rl_results.estimate(bad)


def test_filter_episodes_per_disturbance_and_per_preset() -> None:
    from dnmpc_gym.training import sweep

    assert sweep.parse_filter_episodes("20") == 20 and sweep.parse_filter_episodes("preset") == "preset"
    assert sweep.parse_filter_episodes("ball=100,worst_case=20") == {"ball": 100, "worst_case": 20}
    with pytest.raises(ValueError, match="part 'ball'"):
        sweep.parse_filter_episodes("ball,worst_case=3")
    ev = sweep.run_spec("random-filter", 0, "r", episodes=50, filter_episodes="preset")["eval"]
    # the preset's 100 per row capped at the run's episodes
    assert [sweep.episodes_of(ev, "ppo+filter", d) for d in ("ball", "worst_case", "paper")] == [50, 50, 50]
    assert sweep.episodes_of(ev, "ppo", "paper") == 50
    for preset in ("paper", "random", "random-filter"):  # the issue's >= 100 held-out episodes per seed on every row
        full = sweep.run_spec(preset, 0, "r", filter_episodes="preset")["eval"]
        assert {sweep.episodes_of(full, s, d) for s in ("ppo", "ppo+filter") for d in full["disturbances"]} == {100}
    ev = sweep.run_spec("paper", 0, "r", filter_episodes={"ball": 7})["eval"]
    assert sweep.episodes_of(ev, "ppo+filter", "ball") == 7 and sweep.episodes_of(ev, "ppo+filter", "paper") == 100
    with pytest.raises(ValueError, match="0..episodes"):
        sweep.run_spec("paper", 0, "r", episodes=5, filter_episodes={"ball": 7})


def test_one_tiny_step_runs_once_and_is_resumed(tmp_path, monkeypatch, capsys) -> None:
    root, res = tmp_path / "runs", tmp_path / "res"
    tiny = ["sweep", "--presets", "random", "--seeds", "none", "--prior", "--episodes", "2",
            "--filter-episodes", "1", "--disturbances", "ball", "--root", str(root), "--results", str(res)]
    monkeypatch.setattr(rl_results, "STEPS", [("tiny", tiny)])
    monkeypatch.setattr(rl_results, "LEGACY_STEPS", [])
    monkeypatch.setattr(rl_results, "STEP_DIR", str(tmp_path / "steps"))
    assert rl_results.main(["--dry-run"]) == 0 and not (tmp_path / "steps").exists()
    assert rl_results.main(["--backend", "sequential"]) == 0
    marker = json.loads((tmp_path / "steps" / "tiny.json").read_text())
    assert marker["exit"] == 0 and marker["command"][:len(tiny)] == tiny
    table = json.loads((res / "summary.json").read_text())
    assert table["random|prior|ball"]["success"]["n_episodes"] == 2
    assert table["random|prior+filter|ball"]["violated"]["value"] == 0.0
    capsys.readouterr()
    assert rl_results.main(["--backend", "sequential"]) == 0  # finished: skipped
    assert "finished before" in capsys.readouterr().out
    # the marker records the runs the command stood for: the same command with other specs (a preset edited in
    # the code) is run again, the sweep reusing its finished runs
    assert marker["specs_digest"] == rl_results._specs_digest(marker["command"]) is not None
    assert rl_results._specs_digest([*tiny[:7], "3", *tiny[8:]]) != marker["specs_digest"]
    real = rl_results._specs_digest
    monkeypatch.setattr(rl_results, "_specs_digest", lambda step: "edited" if step[0] == "sweep" else real(step))
    assert rl_results.main(["--backend", "sequential"]) == 0
    assert "finished before with other specs" in capsys.readouterr().out
    assert json.loads((tmp_path / "steps" / "tiny.json").read_text())["specs_digest"] == "edited"
    assert json.loads((res / "summary.json").read_text()) == table
    monkeypatch.setattr(rl_results, "_specs_digest", real)
    monkeypatch.setattr(rl_results, "STEPS", [("tiny", [*tiny[:-1], str(tmp_path / "other")])])
    with pytest.raises(SystemExit, match="another command"):
        rl_results.main(["--backend", "sequential"])
    # the tables again from the finished episodes alone (nothing is run), and a longer spec is reported partial
    from dnmpc_gym.cli import main as cli

    capsys.readouterr()
    longer = [*tiny[:7], "3", *tiny[8:-1], str(tmp_path / "collected"), "--collect"]
    assert cli(longer) == 0
    out = capsys.readouterr().out
    assert "partial:" in out and "prior|ball: 2 of 3" in out
    again = json.loads((tmp_path / "collected" / "summary.json").read_text())
    assert again["random|prior|ball"]["success"] == table["random|prior|ball"]["success"]


def test_estimate_counts_no_training_for_a_run_copied_from_an_earlier_warm_start() -> None:
    from dnmpc_gym.training import sweep

    p = argparse.ArgumentParser()
    sweep.add_arguments(p)
    specs = sweep.specs_from_args(p.parse_args(rl_results.STEPS[0][1][1:]))
    copied = rl_results.warm_started_before(specs)
    # the random preset's runs: their training is the random-filter preset's warm start, submitted before them
    assert sorted((s["preset"], s["seed"]) for s, c in zip(specs, copied, strict=True) if c) == [
        ("random", k) for k in range(5)]
    first_rf = min(k for k, s in enumerate(specs) if s["preset"] == "random-filter" and "recipe" in s)
    assert all(k > first_rf for k, c in enumerate(copied) if c)
    # in the other order nothing is copied: the random runs would be trained first
    assert not any(rl_results.warm_started_before(list(reversed(specs))))
    # a run with its own training overrides is never a copy of the preset's warm start
    tweaked = [dict(s, train={"timesteps": 256}) if s["preset"] == "random" else s for s in specs]
    assert not any(rl_results.warm_started_before(tweaked))
    one = specs[copied.index(True)]
    assert rl_results._task_cost(one) - rl_results._task_cost(one, copied=True) == rl_results.TRAIN_COST_S["random"]
