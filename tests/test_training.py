"""End to end: train a few thousand steps, reload, evaluate; resume; demos + BC; filter/DNMPC when present."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from dnmpc_gym.cli import main  # noqa: E402
from dnmpc_gym.training.policies import GreedyPolicy, SB3Policy, has_dnmpc  # noqa: E402
from dnmpc_gym.training.train import TrainConfig, has_safety_filter, latest_checkpoint, train  # noqa: E402

SHORT = {"max_steps": 40}


def _cfg(tmp_path, **kw) -> TrainConfig:
    base = dict(algo="ppo", scenario="paper", timesteps=3072, seed=0, n_envs=2, out=str(tmp_path / "run"),
                env_kwargs=SHORT, checkpoint_freq=1536, progress_bar=False,
                hyperparams={"n_steps": 256, "batch_size": 256, "n_epochs": 2})
    base.update(kw)
    return TrainConfig(**base)


def test_train_saves_a_model_that_evaluate_loads_and_scores(tmp_path, monkeypatch) -> None:
    import tempfile

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp))  # where SB3's default logger would make SB3-<date>
    rec = train(_cfg(tmp_path))
    assert not list(tmp.glob("SB3-*"))  # train() logs to its run directory only
    run = tmp_path / "run"
    for name in ("model.zip", "vecnormalize.pkl", "config.json", "episodes.csv"):
        assert (run / name).exists(), name
    assert rec["num_timesteps"] >= 3072 and rec["status"] == "done"
    import csv

    with open(run / "episodes.csv") as f:  # the engine path (the default): MPC cost from the engine's infos
        rows = list(csv.DictReader(f))
    assert rows and all(float(r["mpc_cost"]) > 0 for r in rows)
    saved = json.loads((run / "config.json").read_text())
    assert saved["config"]["algo"] == "ppo" and saved["hyperparams"]["n_steps"] == 256
    assert saved["num_envs"] == 2 * 3 and saved["n_agents"] == 3
    ckpt = latest_checkpoint(run)
    assert ckpt is not None and ckpt[1] is not None and ckpt[2] >= 1536
    assert list((run / "tb").rglob("events.out.tfevents*"))

    out = tmp_path / "eval"
    rc = main(["evaluate", "--policies", f"ppo:{run},random,greedy", "--scenarios", "paper",
               "--episodes", "2", "--seed", "3", "--out", str(out), "--env-config", json.dumps(SHORT)])
    assert rc == 0
    res = json.loads((out / "results.json").read_text())
    rows = {r["policy"]: r for r in res["summary"]}
    assert set(rows) == {f"ppo:{run}", "random", "greedy"}
    ppo = rows[f"ppo:{run}"]["summary"]
    assert ppo["success"]["n"] == 2 and 0.0 <= ppo["success"]["value"] <= 1.0
    assert ppo["compute_ms"]["value"] > 0
    eps = [e for e in res["episodes"] if e["policy"] == f"ppo:{run}"]
    assert [e["seed"] for e in eps] == [3, 4]
    for f in ("summary.md", "summary.csv", "rates.png", "trajectories_paper.png", "learning_curves.png"):
        assert (out / f).exists(), f
    # a second evaluation merges into one table without re-running
    out2 = tmp_path / "eval2"
    assert main(["evaluate", "--policies", "greedy", "--scenarios", "random", "--episodes", "2", "--seed", "3",
                 "--out", str(out2), "--env-config", json.dumps({"max_steps": 3}), "--no-plots"]) == 0
    merged = tmp_path / "merged"
    assert main(["evaluate", "--merge", f"{out},{out2}", "--out", str(merged)]) == 0
    mres = json.loads((merged / "results.json").read_text())
    assert [(r["scenario"], r["policy"]) for r in mres["summary"]] == [
        ("paper", f"ppo:{run}"), ("paper", "random"), ("paper", "greedy"), ("random", "greedy")]
    assert mres["summary"][0]["summary"]["success"] == ppo["success"]
    assert (merged / "trajectories_random.png").exists() and (merged / "summary.md").exists()
    with pytest.raises(ValueError, match="in both"):
        main(["evaluate", "--merge", f"{out},{out}", "--out", str(tmp_path / "bad")])
    # a checkpoint loads as a policy too (with its own VecNormalize statistics)
    pol = SB3Policy(ckpt[0])
    from dnmpc_gym.envs import navigation_v0

    env = navigation_v0.parallel_env(scenario="paper")
    obs, _ = env.reset(seed=0)
    acts = pol(obs, env)
    assert all(np.all(np.abs(a) <= 4.0 + 1e-9) for a in acts.values())


def test_resume_continues_from_the_last_checkpoint(tmp_path) -> None:
    cfg = _cfg(tmp_path, timesteps=1536, checkpoint_freq=768)
    train(cfg)
    rc = main(["train", "--out", cfg.out, "--resume", "--timesteps", "3072", "--no-progress"])
    assert rc == 0
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["num_timesteps"] >= 3072
    assert len(saved["segments"]) == 2
    assert saved["segments"][1]["start_timesteps"] >= 1536


def test_sac_short_run(tmp_path) -> None:
    rec = train(_cfg(tmp_path, algo="sac", timesteps=600, n_envs=1,
                     hyperparams={"learning_starts": 300, "batch_size": 64, "buffer_size": 5000}))
    assert rec["num_timesteps"] >= 600
    assert SB3Policy(tmp_path / "run").algo == "sac"


def test_demos_and_behaviour_cloning(tmp_path) -> None:
    from dnmpc_gym.training.bc import load_demos, pretrain, record_demos
    from dnmpc_gym.training.train import build_model, make_vec_env

    path = tmp_path / "demos.npz"
    meta = record_demos(path, episodes=20, scenario="paper", seed=0, policy=GreedyPolicy(),
                        env_kwargs={**SHORT, "disturbance": "ball"}, verbose=False)
    d = load_demos(path)
    assert d["obs"].shape[0] == meta["samples"] == d["actions"].shape[0] > 0
    assert np.all(np.abs(d["actions"]) <= 1.0)
    assert d["meta"]["policy"] == "greedy" and len(d["success"]) == 20

    cfg = _cfg(tmp_path)
    venv, _, _ = make_vec_env(cfg)
    model = build_model(cfg, venv)
    info = pretrain(model, path, venv=venv, epochs=15, seed=0)
    venv.close()
    assert info["samples"] == meta["samples"]
    # held-out episodes (other disturbance draws): the clone generalises
    assert info["train_mse"] < 0.5 * info["val_mse_before"]
    assert info["val_mse"] < 0.5 * info["val_mse_before"]

    # and through the CLI: train --init bc:FILE records the BC result in config.json
    out = tmp_path / "bc_run"
    rc = main(["train", "--scenario", "paper", "--timesteps", "1536", "--n-envs", "2", "--out", str(out),
               "--init", f"bc:{path}", "--bc-epochs", "2", "--env-config", json.dumps(SHORT), "--no-progress",
               "--hp", "n_steps=256", "--hp", "batch_size=256", "--hp", "n_epochs=1"])
    assert rc == 0
    saved = json.loads((out / "config.json").read_text())
    assert saved["bc"]["samples"] == meta["samples"]
    assert saved["bc"]["critic_warmup"] == 30_000  # default, capped by the 1536 timesteps here
    # the observation statistics stay those of the demos (frozen after BC), not those of PPO's rollouts
    assert saved["bc"]["freeze_normalization"] is True
    with np.load(out / "vecnormalize.npz") as stats:
        np.testing.assert_allclose(stats["obs_mean"], d["obs"].astype(np.float64).mean(axis=0), atol=1e-6)
        np.testing.assert_allclose(stats["obs_var"], d["obs"].astype(np.float64).var(axis=0), rtol=1e-4, atol=1e-6)

    # --timesteps 0 saves the behaviour-cloned policy as it is, loadable by evaluate
    out0 = tmp_path / "bc_only"
    assert main(["train", "--scenario", "paper", "--timesteps", "0", "--n-envs", "1", "--out", str(out0),
                 "--init", f"bc:{path}", "--bc-epochs", "1", "--bc-log-std", "-2.0", "--no-progress"]) == 0
    pol = SB3Policy(out0)
    assert float(pol.model.policy.log_std.detach().mean()) == pytest.approx(-2.0)


def test_demos_cli_with_greedy(tmp_path) -> None:
    out = tmp_path / "d.npz"
    assert main(["demos", "--policy", "greedy", "--episodes", "1", "--out", str(out),
                 "--env-config", json.dumps({"max_steps": 5})]) == 0
    assert load_meta(out)["episodes"] == 1


def load_meta(path):
    from dnmpc_gym.training.bc import load_demos

    return load_demos(path)["meta"]


def test_dnmpc_demos_when_available(tmp_path) -> None:
    if not has_dnmpc():
        pytest.skip("dnmpc_gym.controllers.DNMPC not available yet")
    from dnmpc_gym.training.bc import record_demos

    meta = record_demos(tmp_path / "dnmpc.npz", episodes=2, scenario="paper", env_kwargs={"max_steps": 3},
                        action_noise=0.05, verbose=False)
    assert meta["samples"] == 2 * 3 * 3 and meta["policy"] == "dnmpc" and meta["action_noise"] == 0.05
    from dnmpc_gym.training.bc import load_demos

    d = load_demos(tmp_path / "dnmpc.npz")
    # labels are the reference's clean actions (scaled, clipped), not the noisy executed ones
    np.testing.assert_allclose(d["actions"], np.clip(d["raw_actions"] / 4.0, -1, 1), atol=1e-6)


def test_filter_in_the_loop_when_available(tmp_path) -> None:
    if not has_safety_filter():
        pytest.skip("dnmpc_gym.envs.wrappers.SafetyFilterWrapper not available yet")
    rec = train(_cfg(tmp_path, timesteps=256, n_envs=1, safety_filter=True, env_kwargs={"max_steps": 10},
                     reward_kwargs={"correction_penalty": 0.5}, hyperparams={"n_steps": 64, "batch_size": 64,
                                                                              "n_epochs": 1}))
    assert rec["num_timesteps"] >= 256
    out = tmp_path / "eval"
    assert main(["evaluate", "--policies", "filter:random", "--scenarios", "paper", "--episodes", "1",
                 "--out", str(out), "--env-config", json.dumps({"max_steps": 5}), "--no-plots"]) == 0
    res = json.loads((out / "results.json").read_text())
    ep = res["episodes"][0]
    assert ep["interventions"] is not None and 0.0 <= ep["interventions"] <= 1.0
    assert ep["correction"] is not None and ep["correction"] >= 0.0


def test_wall_time_budget_stops_and_saves(tmp_path) -> None:
    rec = train(_cfg(tmp_path, timesteps=10**7, max_minutes=0.05))
    assert rec["status"] == "stopped at max_minutes"
    assert 0 < rec["num_timesteps"] < 10**7
    assert (tmp_path / "run" / "model.zip").exists()


def test_dagger_demos_record_reference_labels_on_student_states(tmp_path) -> None:
    from dnmpc_gym.training.bc import load_demos, merge_demos, record_demos
    from dnmpc_gym.training.policies import RandomPolicy

    a = tmp_path / "a.npz"
    b = tmp_path / "b.npz"
    record_demos(a, episodes=2, policy=GreedyPolicy(), env_kwargs={"max_steps": 5}, verbose=False)
    meta = record_demos(b, episodes=2, policy=GreedyPolicy(), student=RandomPolicy(), student_prob=1.0,
                        env_kwargs={"max_steps": 5}, verbose=False)
    assert meta["student"] == "random" and meta["student_prob"] == 1.0
    da, db = load_demos(a), load_demos(b)
    # same first observation, then the random student takes the agents elsewhere
    np.testing.assert_allclose(da["obs"][:3], db["obs"][:3])
    assert not np.allclose(da["obs"][3:6], db["obs"][3:6])
    merged = merge_demos([a, b], tmp_path / "m.npz")
    dm = load_demos(tmp_path / "m.npz")
    assert merged["samples"] == len(da["obs"]) + len(db["obs"]) == len(dm["obs"])
    assert sorted(set(dm["episode"].tolist())) == [0, 1, 2, 3]


def test_an_sb3_model_in_memory_answers_the_policy_protocol(tmp_path) -> None:
    """SB3Policy.from_model: the model's mean action on normalised observations, times the action cap."""
    from dnmpc_gym.envs import navigation_v0
    from dnmpc_gym.policies import Policy
    from dnmpc_gym.rollout import rollout
    from dnmpc_gym.training.train import build_model, make_vec_env

    cfg = _cfg(tmp_path)
    venv, _, _ = make_vec_env(cfg)
    venv.reset()
    model = build_model(cfg, venv)
    pol = SB3Policy.from_model(model, vecnorm=venv, action_limit=4.0)
    assert isinstance(pol, Policy)
    env = navigation_v0.parallel_env(scenario="paper", max_steps=5)
    ep = rollout(env, pol, seed=0)
    ref = navigation_v0.parallel_env(scenario="paper", max_steps=5)
    obs, _ = ref.reset(seed=0)
    x = venv.normalize_obs(np.stack([obs[a] for a in ref.possible_agents]))
    mean, _ = model.predict(x, deterministic=True)
    np.testing.assert_allclose(ep.actions[0], np.clip(mean, -1, 1) * 4.0, rtol=1e-6)
    assert ep.length == 5 and np.all(np.abs(ep.actions) <= 4.0)
    venv.close()
