"""Seed sweeps: resumable, never overwriting, and the same results on Ray as one after the other."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dnmpc_gym.training.stats import across_seeds
from dnmpc_gym.training.sweep import aggregate, run_one, run_spec, run_sweep

TINY = {"init": "none", "timesteps": 256, "n_envs": 1, "max_minutes": None,
        "hyperparams": {"n_steps": 64, "batch_size": 64, "n_epochs": 1}}


def tiny_specs(root, seeds=(0, 1)):
    return [run_spec("paper", s, root, episodes=2, eval_seed=900, disturbances=["ball"],
                     settings=("ppo", "ppo+filter"), **TINY) for s in seeds]


def strip(result):
    keep = {k: v for k, v in result.items() if k in ("spec", "num_timesteps")}
    keep["episodes"] = {k: [{m: e[m] for m in ("success", "violated", "mpc_cost", "return", "length",
                                                "interventions", "min_clearance")} for e in eps]
                        for k, eps in result["episodes"].items()}
    return json.loads(json.dumps(keep).replace("NaN", '"nan"'))  # NaN == NaN for the comparison


def test_across_seeds_interval_covers_seed_spread_and_is_deterministic():
    per_seed = [[1, 1, 1, 1], [0, 0, 0, 0], [1, 1, 0, 1]]
    a = across_seeds(per_seed)
    assert a["value"] == pytest.approx((1 + 0 + 0.75) / 3)
    assert a["low"] < a["value"] < a["high"] and a["n_seeds"] == 3 and a["n_episodes"] == 12
    assert across_seeds(per_seed) == a
    same = across_seeds([[1, 1], [1, 1]])
    assert same["low"] == same["high"] == 1.0
    iqm = across_seeds([[0.0], [1.0], [1.0], [1.0], [10.0]], statistic="iqm")
    assert iqm["value"] == pytest.approx(1.0)  # the outer seeds are trimmed


def test_sequential_run_is_resumable_and_never_overwrites(tmp_path):
    spec = tiny_specs(tmp_path, seeds=(3,))[0]
    first = run_one(spec)
    assert not first.get("skipped") and first["num_timesteps"] >= 256
    again = run_one(spec)
    assert again["skipped"] and strip(again) == strip(first)
    # more held-out episodes of the same run: the finished ones from the cache, the old result kept beside
    other = json.loads(json.dumps(spec))
    other["eval"]["episodes"] = 3
    more = run_one(other)
    assert not more.get("skipped") and more["num_timesteps"] == first["num_timesteps"]
    for key, eps in strip(first)["episodes"].items():
        assert strip(more)["episodes"][key][:2] == eps and len(strip(more)["episodes"][key]) == 3
    assert json.loads((tmp_path / "paper" / "seed3" / "sweep_result.previous.json").read_text())["spec"] == spec
    fewer = json.loads(json.dumps(spec))  # a second change while the previous result is still there: refused
    fewer["eval"]["episodes"] = 1
    with pytest.raises(FileExistsError, match="already extended once"):
        run_one(fewer)
    assert run_one(other)["skipped"]
    changed = json.loads(json.dumps(spec))  # an edited preset: its old result is not reused
    changed["recipe"]["reward_kwargs"] = {}
    with pytest.raises(FileExistsError, match="different spec"):
        run_one(changed)
    table = aggregate([more], tmp_path / "res")
    assert (tmp_path / "res" / "summary.md").exists()
    assert table["paper|ppo+filter|ball"]["violated"]["value"] == 0.0
    assert np.isfinite(table["paper|ppo|ball"]["mpc_cost"]["value"])


@pytest.mark.slow
def test_ray_sweep_gives_the_sequential_results(tmp_path):
    seq = run_sweep(tiny_specs(tmp_path / "seq"), backend="sequential")
    par = run_sweep(tiny_specs(tmp_path / "ray"), backend="ray", num_cpus=2)
    for a, b in zip(seq, par, strict=True):
        sa, sb = strip(a), strip(b)
        sa["spec"].pop("out"), sb["spec"].pop("out")
        assert sa == sb
    assert len({r["pid"] for r in par}) >= 1


def test_reference_spec_is_one_per_preset_and_not_trained(tmp_path):
    from dnmpc_gym.training.sweep import reference_spec

    ref = reference_spec("random", tmp_path, episodes=3, eval_seed=555000, disturbances=["ball"], filter_episodes=1)
    assert ref["reference"] and ref["seed"] == -1 and "recipe" not in ref and "train" not in ref
    assert ref["out"] == str(tmp_path / "random" / "reference")
    assert ref["eval"] == {"episodes": 3, "eval_seed": 555000, "disturbances": ["ball"],
                           "settings": ["dnmpc", "dnmpc+filter"], "filter_episodes": 1}
    bad = json.loads(json.dumps(ref))
    bad["eval"]["settings"] = ["ppo"]  # a reference spec has no trained model
    with pytest.raises(ValueError, match="unknown evaluation setting 'ppo'"):
        run_one(bad)


@pytest.mark.slow
def test_reference_rows_run_the_dnmpc_on_the_held_out_teams(tmp_path):
    from dnmpc_gym.training.presets import random_team
    from dnmpc_gym.training.sweep import reference_spec

    ref = reference_spec("random", tmp_path, episodes=1, eval_seed=555000, disturbances=["ball"],
                         settings=("dnmpc",))
    res = run_one(ref)
    (ep,) = res["episodes"]["dnmpc|ball"]
    assert ep["seed"] == 555000 and ep["n_agents"] == random_team(555000).n_agents
    assert ep["violated"] == 0.0
    assert run_one(ref)["skipped"]
    table = aggregate([res])
    assert table["random|dnmpc|ball"]["success"]["n_seeds"] == 1
