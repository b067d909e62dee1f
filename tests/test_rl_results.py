"""rl_results: the current steps, resumable step by step, never rerunning a finished step silently."""

from __future__ import annotations

import json

import pytest

pytest.importorskip("stable_baselines3")

from dnmpc_gym.training import rl_results  # noqa: E402


def test_current_steps_cover_the_three_presets_and_the_reference_rows() -> None:
    names = [n for n, _ in rl_results.STEPS]
    assert names == ["seed_sweep_paper", "seed_sweep_random", "seed_sweep_random_filter", "random_reference"]
    presets = {step[step.index("--presets") + 1] for _, step in rl_results.STEPS}
    assert presets == {"paper", "random", "random-filter"}
    for _, step in rl_results.STEPS[1:]:  # the random presets: 100 held-out episodes per seed, filtered too
        assert step[step.index("--episodes") + 1] == "100" and step[step.index("--filter-episodes") + 1] == "100"
        assert "worst_case" in step[step.index("--disturbances") + 1]
    assert not set(names) & {n for n, _ in rl_results.LEGACY_STEPS}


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
