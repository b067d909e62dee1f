"""FastActor: the same deterministic actions as SB3's predict, bit for bit, with a fallback for the rest."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("torch")

from stable_baselines3 import PPO, SAC  # noqa: E402

from dnmpc_gym.training.fast_actor import FastActor  # noqa: E402


class _Box(gymnasium.Env):
    observation_space = gymnasium.spaces.Box(-5.0, 5.0, (9,), np.float32)
    action_space = gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, seed=None, options=None):
        return np.zeros(9, np.float32), {}

    def step(self, action):
        return np.zeros(9, np.float32), 0.0, True, False, {}


def _trained_ppo(**policy_kwargs) -> PPO:
    model = PPO("MlpPolicy", _Box(), seed=3, device="cpu", policy_kwargs=policy_kwargs or None)
    import torch

    with torch.no_grad():  # weights far from the initialisation, with means beyond the action box
        for p in model.policy.parameters():
            p.add_(0.15 * torch.randn_like(p))
    return model


@pytest.mark.parametrize("policy_kwargs", [{}, {"net_arch": [32], "activation_fn": __import__("torch").nn.ReLU}])
def test_fast_actor_equals_predict_bit_for_bit(policy_kwargs) -> None:
    model = _trained_ppo(**policy_kwargs)
    fast = FastActor(model)
    assert fast._policy is not None  # the fast path is taken
    obs = np.random.default_rng(0).normal(0.0, 2.0, (7, 9)).astype(np.float32)
    ref, _ = model.predict(obs, deterministic=True)
    got, _ = fast.predict(obs, deterministic=True)
    assert got.dtype == ref.dtype and got.shape == ref.shape == (7, 2)
    assert np.array_equal(got, ref)
    assert np.any(np.abs(ref) == 1.0) and np.any(np.abs(ref) < 1.0)  # clipped and unclipped entries compared
    # the policy object itself (what the training-loop forecast gets) and a float64 batch
    got2, _ = FastActor(model.policy).predict(obs.astype(np.float64), deterministic=True)
    assert np.array_equal(got2, ref)


def test_fast_actor_falls_back_to_predict() -> None:
    model = _trained_ppo()
    fast = FastActor(model)
    obs = np.random.default_rng(1).normal(size=(4, 9)).astype(np.float32)
    import torch

    torch.manual_seed(5)
    sampled, _ = fast.predict(obs, deterministic=False)  # a sample: predict itself
    torch.manual_seed(5)
    assert np.array_equal(sampled, model.predict(obs, deterministic=False)[0])
    one, _ = fast.predict(obs[0], deterministic=True)  # a single unbatched observation: predict itself
    assert one.shape == (2,) and np.array_equal(one, model.predict(obs[0], deterministic=True)[0])
    sac = SAC("MlpPolicy", _Box(), seed=0, device="cpu")
    assert FastActor(sac)._policy is None  # squashed Gaussian: predict
    assert np.array_equal(FastActor(sac).predict(obs, True)[0], sac.predict(obs, deterministic=True)[0])
