"""A sweep run whose training was already done elsewhere (the same config but ``out``) is copied, not retrained.

The ``random-filter`` preset's warm start is the ``random`` preset itself with the same seed; the sweep trains
both. Checked: the premise (the same config trained twice gives byte-identical weights and statistics), the
copy (the ``random`` run takes a finished warm start of the same config, its evaluation runs on the copied
model), and what is never a twin (another config, an unfinished run, an ``out`` that holds files).
"""

from __future__ import annotations

import json
import zipfile

import pytest

pytest.importorskip("stable_baselines3")

from dnmpc_gym.training.presets import preset_config  # noqa: E402
from dnmpc_gym.training.run_files import copy_finished_twin  # noqa: E402
from dnmpc_gym.training.sweep import run_one, run_spec  # noqa: E402
from dnmpc_gym.training.train import TrainConfig, train  # noqa: E402

TINY = {"timesteps": 256, "n_envs": 1, "max_minutes": None,
        "hyperparams": {"n_steps": 16, "batch_size": 64, "n_epochs": 1}}


def _config(out, **kw) -> TrainConfig:
    return TrainConfig(**preset_config("random", seed=0, out=str(out), progress_bar=False, **{**TINY, **kw}))


def _weights(run) -> tuple[bytes, bytes, bytes]:
    with zipfile.ZipFile(run / "model.zip") as z:
        return z.read("policy.pth"), z.read("policy.optimizer.pth"), (run / "vecnormalize.npz").read_bytes()


@pytest.fixture(scope="module")
def twin(tmp_path_factory):
    root = tmp_path_factory.mktemp("sweep")
    run = root / "random-filter" / "seed0" / "warm_start"  # where the random-filter preset's warm start lives
    train(_config(run))
    return root, run


def test_the_same_config_trained_twice_gives_the_same_weights(twin, tmp_path) -> None:
    _, run = twin
    train(_config(tmp_path / "again"))
    assert _weights(tmp_path / "again") == _weights(run)


def test_sweep_run_copies_a_finished_twin_and_evaluates_it(twin) -> None:
    root, run = twin
    spec = run_spec("random", 0, root, episodes=1, eval_seed=900, disturbances=["ball"], settings=("ppo",), **TINY)
    result = run_one(spec)
    out = root / "random" / "seed0"
    assert result["copied_from"] == str(run) and not result["trained_now"]
    assert _weights(out) == _weights(run)
    rec = json.loads((out / "config.json").read_text())
    assert rec["config"]["out"] == spec["out"] and rec["copied_from"] == str(run)
    assert len(result["episodes"]["ppo|ball"]) == 1
    assert run_one(spec)["skipped"]  # finished now, as if trained here


def test_no_twin_of_another_config_an_unfinished_run_or_into_a_used_out(twin, tmp_path) -> None:
    _, run = twin
    assert copy_finished_twin(_config(tmp_path / "a", timesteps=512).to_dict(), [run]) is None  # another config
    assert not (tmp_path / "a").exists()
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    for f in ("model.zip", "vecnormalize.npz"):
        (unfinished / f).write_bytes((run / f).read_bytes())
    rec = json.loads((run / "config.json").read_text())
    (unfinished / "config.json").write_text(json.dumps({**rec, "status": "running"}))
    assert copy_finished_twin(_config(tmp_path / "b").to_dict(), [unfinished]) is None
    used = tmp_path / "c"
    used.mkdir()
    (used / "notes.txt").write_text("mine")
    assert copy_finished_twin(_config(used).to_dict(), [run]) is None
    assert [p.name for p in used.iterdir()] == ["notes.txt"]
    assert copy_finished_twin(_config(tmp_path / "d").to_dict(), [unfinished, run]) == run  # the finished one
    assert _weights(tmp_path / "d") == _weights(run)
