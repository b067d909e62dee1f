"""Bad input is refused loudly and early, with the field, the agent and the numbers; nothing is written or lost."""

from __future__ import annotations

import json
import pickle

import numpy as np
import pytest

from dnmpc_gym import scenarios
from dnmpc_gym.cli import main
from dnmpc_gym.controllers import DNMPC
from dnmpc_gym.controllers.ocp import AgentOCP
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.scenario import Scenario, ScenarioError


@pytest.fixture(scope="module")
def paper():
    return scenarios.paper()


@pytest.fixture(scope="module")
def ctrl(paper):
    return DNMPC(paper)


def _state(sc: Scenario) -> np.ndarray:
    return np.concatenate([np.concatenate([a.start for a in sc.agents]), [0.0]])


# -- DNMPC.act -------------------------------------------------------------------------
def test_act_refuses_a_state_without_the_trailing_time(ctrl, paper):
    with pytest.raises(ValueError, match=r"then the time, shape \(10,\); got shape \(9,\)"):
        ctrl.act(_state(paper)[:-1])


def test_act_refuses_a_state_that_is_too_long(ctrl, paper):
    with pytest.raises(ValueError, match=r"shape \(10,\); got shape \(11,\)"):
        ctrl.act(np.concatenate([_state(paper), [1.0]]))


def test_act_refuses_a_non_finite_agent_state_naming_the_agent(ctrl, paper):
    s = _state(paper)
    s[4] = np.nan  # agent_1's y
    with pytest.raises(ValueError, match="state of agent_1 is not finite"):
        ctrl.act(s)


@pytest.mark.parametrize("field, value", [("slots", -1), ("points_first", 0), ("points_later", 0), ("max_iter", 0)])
def test_dnmpc_refuses_impossible_problem_sizes(paper, field, value):
    with pytest.raises(ValueError, match=rf"{field} must be a .*integer.*got {value}"):
        DNMPC(paper, **{field: value})


def test_ipopt_honours_max_iter(paper):
    ocp = AgentOCP(paper, 0, 6, solver="ipopt", max_iter=2, slots=2)
    x0 = paper.agents[0].start
    q = np.full((2, ocp.n_points + 1, 2), 1e3)  # parked slots, now and at every constraint point
    p = ocp.params(x0, np.tile(paper.agents[0].goal, (7, 1)), q, np.ones((2, ocp.n_points + 1)),
                   np.full((2, ocp.n_points + 1), 1e4), np.zeros(ocp.n_points), 1e3)
    res = ocp.solve(p, np.tile([1.0, 0.0], (6, 1)))
    assert res.iterations <= 2 and not res.success and "Maximum_Iterations" in res.status


# -- scenarios -------------------------------------------------------------------------
def _paper_dict(paper) -> dict:
    return json.loads(json.dumps(paper.to_dict()))


def test_a_repeated_neighbour_is_refused_naming_the_agent(paper):
    d = _paper_dict(paper)
    d["neighbours"]["agent_1"] = ["agent_0", "agent_0"]
    with pytest.raises(ScenarioError, match=r"agent_1's neighbours name \['agent_0'\] more than once"):
        Scenario.from_dict(d)


def test_the_disturbance_field_is_checked_when_the_scenario_is_built(paper):
    with pytest.raises(ScenarioError, match="disturbance: unknown disturbance 'balll'"):
        paper.replace(disturbance="balll")
    d = _paper_dict(paper)
    d["disturbance"] = 3
    with pytest.raises(ScenarioError, match="disturbance must be a model name"):
        Scenario.from_dict(d)


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.pop("workspace"), r"scenario is missing required key\(s\) \['workspace'\]"),
    (lambda d: d["agents"][1].pop("goal"), r"agents\[1\] \('agent_1'\) is missing required key\(s\) \['goal'\]"),
    (lambda d: d["obstacles"][0].pop("radius"), r"obstacles\[0\] is missing required key\(s\) \['radius'\]"),
    (lambda d: d.update(agnets=[]), r"scenario has unknown key\(s\) \['agnets'\]"),
    (lambda d: d["agents"][0].update(radius="big"), r"agents\[0\] \('agent_0'\): could not convert"),
    (lambda d: d.update(agents={"agent_0": {}}), "'agents' must be a list"),
    (lambda d: d["agents"].__setitem__(2, ["agent_2"]), r"agents\[2\] must be a JSON object"),
])
def test_malformed_scenario_dicts_raise_scenario_errors(paper, edit, message):
    d = _paper_dict(paper)
    edit(d)
    with pytest.raises(ScenarioError, match=message):
        Scenario.from_dict(d)


def test_loading_deep_or_broken_json_raises_scenario_errors(tmp_path):
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ScenarioError, match="nested too deeply"):
        Scenario.load(deep)
    listed = tmp_path / "list.json"
    listed.write_text("[1, 2]")
    with pytest.raises(ScenarioError, match="must be a JSON object"):
        Scenario.load(listed)
    broken = tmp_path / "broken.json"
    broken.write_text('{"agents": ')
    with pytest.raises(ScenarioError, match="not valid JSON"):
        Scenario.load(broken)


# -- env --------------------------------------------------------------------------------
@pytest.mark.parametrize("value", [np.nan, np.inf, -1.0])
def test_env_refuses_a_non_finite_or_negative_violation_penalty(value):
    with pytest.raises(ValueError, match="violation_penalty must be a finite reward >= 0"):
        navigation_v0.parallel_env(scenario="paper", violation_penalty=value)


# -- command line: never overwrite, refuse nonsense counts -------------------------------
def _snapshot(root):
    return {p: p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_reproduce_refuses_to_overwrite_results(tmp_path, capsys):
    out = tmp_path / "paper"
    out.mkdir()
    (out / "results.json").write_text('{"earlier": true}')
    before = _snapshot(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(["reproduce", "paper", "--out", str(out), "--no-video"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "reproduce: would overwrite earlier results" in err and "pass --overwrite" in err
    assert _snapshot(tmp_path) == before


def test_simulate_refuses_to_overwrite_results(tmp_path, capsys):
    (tmp_path / "results.json").write_text("{}")
    before = _snapshot(tmp_path)
    with pytest.raises(SystemExit):
        main(["simulate", "--out", str(tmp_path)])
    assert str(tmp_path / "results.json") in capsys.readouterr().err
    assert _snapshot(tmp_path) == before


def test_train_without_resume_refuses_an_earlier_run(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "model.zip").write_bytes(b"earlier model")
    (run / "config.json").write_text('{"config": {}}')
    before = _snapshot(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(["train", "--out", str(run), "--timesteps", "64", "--no-progress"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "train: would overwrite earlier results" in err and "model.zip" in err
    assert _snapshot(tmp_path) == before


def test_demos_refuse_to_overwrite(tmp_path, capsys):
    demos = tmp_path / "demos.npz"
    demos.write_bytes(b"earlier demos")
    with pytest.raises(SystemExit):
        main(["demos", "--episodes", "1", "--out", str(demos)])
    assert "demos: would overwrite" in capsys.readouterr().err
    assert demos.read_bytes() == b"earlier demos"


def test_evaluate_refuses_to_overwrite(tmp_path, capsys):
    (tmp_path / "summary.md").write_text("earlier")
    with pytest.raises(SystemExit):
        main(["evaluate", "--policies", "random", "--episodes", "1", "--out", str(tmp_path)])
    assert "evaluate: would overwrite" in capsys.readouterr().err
    assert (tmp_path / "summary.md").read_text() == "earlier"


@pytest.mark.parametrize("command", [["demos", "--out", "x.npz"], ["evaluate", "--policies", "random"]])
def test_a_negative_episode_count_is_refused(tmp_path, capsys, command, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main([*command, "--episodes", "-1"])
    assert exc.value.code == 2
    assert "--episodes: expected a positive integer, got -1" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# -- evaluate never unpickles the normalisation statistics -------------------------------
class _Bomb:
    """Unpickling this writes a marker file (what a hostile pickle could do)."""

    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_sb3_policy_never_loads_a_vecnormalize_pickle(tmp_path):
    pytest.importorskip("stable_baselines3")
    from dnmpc_gym.training.policies import SB3Policy

    marker = tmp_path / "pwned"
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"config": {"algo": "ppo", "normalize": True}}))
    (run / "model.zip").write_bytes(b"not loaded either: the statistics are checked first")
    (run / "vecnormalize.pkl").write_bytes(pickle.dumps(_Bomb(str(marker))))
    with pytest.raises(FileNotFoundError, match=r"vecnormalize.npz is missing; only the pickle .* never loaded"):
        SB3Policy(run)
    assert not marker.exists()
