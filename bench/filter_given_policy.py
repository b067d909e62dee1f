"""Where an episode behind the filter given an observation-based policy goes, and the policy-side speed-ups.

Usage::

    PYTHONPATH=. python bench/filter_given_policy.py                       # the random preset's prior alone
    PYTHONPATH=. python bench/filter_given_policy.py --run runs/sweep/random/seed0   # a trained residual run

Runs the same held-out random-team episodes (``reset(seed=555000 + i)`` on ``random_team(555000 + i)``,
the uniform ball) behind ``SafetyFilterWrapper(env, policy=...)`` twice in one process, alternating:
``reference`` (the prior's numpy definition, SB3's ``predict``) and ``fast`` (the compiled prior,
:class:`~dnmpc_gym.training.fast_actor.FastActor`), and prints per episode the wall time split into the
policy calls (the proposal and the K - 1 forecast calls per step), the rest of the forecast (the nominal
model, its policy calls included), the filter (its solves separately), with the ratio reference / fast.
The applied actions are the same in both (the state trajectories' hashes are printed). The filter's own
change (the round's check computing each agent's applied violation once per set of plans) is in both. Figures on a shared
machine are noisy: read the ratios, not the seconds.
"""

from __future__ import annotations

import argparse
import hashlib
import time

import numpy as np
import torch

from dnmpc_gym.controllers import ocp as ocp_module
from dnmpc_gym.controllers import policy_forecast, safety_filter
from dnmpc_gym.envs import navigation_v0
from dnmpc_gym.envs.wrappers import SafetyFilterWrapper
from dnmpc_gym.training import residual, sweep
from dnmpc_gym.training.policies import SB3Policy
from dnmpc_gym.training.presets import random_team

T: dict[str, float] = {}


def _timed(cls, name: str, key: str) -> None:
    f = getattr(cls, name)

    def g(*a, **k):
        t = time.perf_counter()
        try:
            return f(*a, **k)
        finally:
            T[key] = T.get(key, 0.0) + time.perf_counter() - t

    setattr(cls, name, g)


class _Predict:
    """SB3's predict itself (the reference of FastActor)."""

    def __init__(self, model) -> None:
        self.model = model

    def predict(self, obs, deterministic=True):
        return self.model.predict(obs, deterministic=deterministic)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", default=None, help="a trained residual run directory (default: the prior alone)")
    p.add_argument("--episodes", default="0,1,2", help="held-out episode indices")
    args = p.parse_args()
    torch.set_num_threads(1)
    if args.run:
        pol = SB3Policy(args.run)
        fast_actor = pol.actor
    else:
        pol = sweep._prior_policy(sweep.prior_rows_spec("random", "unused"))
        fast_actor = None
    fast_call = residual.PotentialFieldPrior.__call__
    _timed(type(pol), "__call__", "policy")
    _timed(policy_forecast.PolicyForecast, "plans", "forecast")
    _timed(safety_filter.SafetyFilter, "filter", "filter")
    _timed(ocp_module.AgentOCP, "solve", "solves")
    for i in [int(x) for x in args.episodes.split(",")]:
        s = 555000 + i
        walls = {}
        for variant in ("reference", "fast"):
            residual.PotentialFieldPrior.__call__ = fast_call if variant == "fast" else \
                residual.PotentialFieldPrior.reference
            if fast_actor is not None:
                pol.actor = fast_actor if variant == "fast" else _Predict(pol.model)
            env = SafetyFilterWrapper(navigation_v0.parallel_env(scenario=random_team(s), disturbance="ball"),
                                      policy=pol)
            obs, _ = env.reset(seed=s, options={"scenario": random_team(s)})
            T.clear()
            h = hashlib.sha256()
            t0 = time.perf_counter()
            while env.agents:
                obs, *_ = env.step(pol(obs, env))
                h.update(np.asarray(env.unwrapped.state()).tobytes())
            wall = time.perf_counter() - t0
            walls[variant] = wall
            st = env.episode_stats()
            print(f"episode {i} (N = {env.unwrapped.scenario.n_agents}) {variant:9s} {wall:6.1f} s: "
                  f"policy calls {T.get('policy', 0):5.1f} s (the proposal and the forecast's), forecast "
                  f"{T.get('forecast', 0):5.1f} s (its policy calls included), filter "
                  f"{T.get('filter', 0):5.1f} s (of it solves {T.get('solves', 0):5.1f} s), "
                  f"held {st['held_first_inputs']}, corrected {st['interventions']}, states {h.hexdigest()[:12]}",
                  flush=True)
        print(f"episode {i}: reference / fast = {walls['reference'] / walls['fast']:.2f}", flush=True)


if __name__ == "__main__":
    main()
