"""RL baselines against the DNMPC reference: SB3 adapters, training, behaviour cloning, evaluation.

Modules (imported lazily; they need the ``train`` extra: torch, stable-baselines3, scipy):

* :mod:`~dnmpc_gym.training.engine_vec_env` — ``EngineVecEnv``, the batched engine as an SB3
  VecEnv with one slot per agent (parameter sharing; what ``train`` uses without the filter);
* :mod:`~dnmpc_gym.training.vec_env` — ``MultiAgentVecEnv``, the same slots over per-copy
  PettingZoo envs (the filter in the loop), and why not SuperSuit's;
* :mod:`~dnmpc_gym.envs.wrappers` (not here: they wrap the env) — action scaling, the
  training reward, episode summaries;
* :mod:`~dnmpc_gym.training.train` — ``TrainConfig`` and ``train`` (``dnmpc-gym train``);
* :mod:`~dnmpc_gym.training.bc` — DNMPC demonstrations and behaviour cloning
  (``dnmpc-gym demos``, ``train --init bc:FILE``);
* :mod:`~dnmpc_gym.training.policies` — policies by name, and learned SB3 policies (all answer
  :class:`dnmpc_gym.policies.Policy`; episodes run through :func:`dnmpc_gym.rollout.rollout`);
* :mod:`~dnmpc_gym.training.run_files` — a run directory's ``config.json`` and checkpoints;
* :mod:`~dnmpc_gym.training.evaluate` — ``dnmpc-gym evaluate``: seeded episodes, tables, plots;
* :mod:`~dnmpc_gym.training.stats` — Wilson and BCa-bootstrap confidence intervals;
* :mod:`~dnmpc_gym.training.plots` — figures;
* :mod:`~dnmpc_gym.training.commands` — the CLI subcommands.
"""
