"""``navigation_v0``: safe multi-agent navigation, as a PettingZoo parallel env and as a batched vector env.

Usage::

    from dnmpc_gym.envs import navigation_v0
    env = navigation_v0.parallel_env(scenario="paper", render_mode="rgb_array")
    observations, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        observations, rewards, terminations, truncations, infos = env.step(actions)

    venv = navigation_v0.vector_env(num_envs=1024, scenario="paper")
    obs, infos = venv.reset(seed=0)                    # (B, N, obs_dim) float32
    obs, rew, term, trunc, infos = venv.step(actions)  # actions (B, N, m)

Both are views of one batched engine (:mod:`dnmpc_gym.envs.engine`): the
parallel env is B = 1, the vector env B copies. The true system (paper
Sec. III) is integrated with RK4 at ``substeps`` per control period ``h``;
the four safety specs (agent-agent, connectivity to N_i, obstacles,
workspace boundary, untightened) are checked at every sub-step from the flat
clearance layout of :mod:`dnmpc_gym.constraints` and then decided over the
continuous period (:mod:`dnmpc_gym.envs.continuous`: the exact motion between
the sub-steps, with the input and the sub-step's disturbance held, bounded by
chords and refined to 1e-6 m), so nothing slips between samples. Models
without a closed-form sub-step motion (user ``Dynamics`` subclasses) are
checked at the sub-steps only (``env.engine.continuous_time`` is ``False``).

**Arguments** (both creators): ``scenario`` (``"paper"``, ``"random"`` — a new
random scenario at every reset from :func:`dnmpc_gym.scenarios.random` with
``random_kwargs`` and a seed drawn from the env's RNG — a JSON path or a
:class:`~dnmpc_gym.scenario.Scenario`), ``render_mode`` (parallel env),
``max_steps`` (alias ``max_cycles``; default ``duration / h``), ``substeps``
(10), ``disturbance`` (``"paper"``, ``"ball"``, ``"zero"``, ``"worst_case"``,
``"adversarial:<mode>"`` (:data:`~dnmpc_gym.disturbances.ADVERSARIAL_MODES`),
a callable ``w(x_i, t, agent)`` or a
:class:`~dnmpc_gym.disturbances.Disturbance`; default the scenario's), ``terminate_on`` (``"any"``, ``None``/``"none"`` or spec names),
``violation_penalty`` (100), ``accelerator`` (``"numba"``, the default, or
``"numpy"``, the bit-identical reference), ``normalize_actions`` (False).

**Actions** (:mod:`dnmpc_gym.envs.actions`): ``Box(-u~, u~, (m,))`` per agent
(``[v, omega]`` for the unicycle, a velocity for the single integrator), or
``Box(-1, 1, (m,))`` scaled by ``u~`` with ``normalize_actions=True``. The
input set is the ball ``||u|| <= u~``: an action outside it is projected
radially onto it and ``infos[agent]["action_projected"]`` is ``True``. NaN/inf,
a wrong shape or an action for an agent that is not alive raises
``ValueError`` naming the agent (and the copy in the vector env).

**Observations** (:mod:`dnmpc_gym.envs.observations`): a float32 vector per
agent, local to it (own state, the agents within sensing range, the
obstacles, the boundary), with honest per-component bounds; values beyond
them (an agent that left the workspace with terminations off) are clipped.

**State.** ``state()`` is the flat float64 vector of all agents' states
(angles wrapped), in ``possible_agents`` order, followed by the time in
seconds (vector env: ``(B, state_dim)``).

**Reward.** Minus the MPC running cost over the period, ``-F_i(e_i, u_i) h``
with ``F = e'Q e + u'R u`` (the agent's ``Q``, ``R``, ``e`` with angles
wrapped) at the start of the period with the applied input, minus
``violation_penalty`` for each agent with a violated spec during the step.
``infos[agent]["mpc_cost"]`` is ``F_i h``.

**Terminations.** A violated spec in ``terminate_on`` ends the episode for
all agents; every agent within ``scenario.goal_tolerance`` metres of its goal
position is success and ends it; a non-finite state (e.g. from a user
disturbance) ends it with ``numerical_error`` set in the infos (reward
``-violation_penalty``, ``mpc_cost`` nan, observations zeroed where not
finite). ``max_steps`` truncates.

**Infos** (:mod:`dnmpc_gym.envs.infos`): the same keys at reset and step,
numbers and fixed-shape arrays only; ``env.last_violations`` has the
detailed list, ``env.episode_violations`` the counts per spec.

**Seeding and copies.** ``reset(seed=s)`` (numpy integers accepted; a bad
seed raises before anything changes) reproduces an episode exactly. A
pickled or deep-copied env gets fresh, independent RNG streams, so copies
(e.g. SuperSuit's) draw different disturbances and random scenarios unless
seeded. The vector env seeds copy b with ``s + b``: copy b equals
``parallel_env`` reset with seed ``s + b``, bit for bit, over whole episodes
and auto-resets (see :mod:`dnmpc_gym.envs.vector`).

**Rendering.** ``rgb_array`` and ``human`` with matplotlib, see
:mod:`dnmpc_gym.envs.rendering`; wrappers and controllers draw plans and
arrows on top by setting ``env.render_overlays``. ``env.trails`` holds the
positions at every control sample of the episode, ``env.last_actions`` the
applied actions of the last step.

**Speed.** Disturbances, RK4 (compiled from each model's single ``rhs``),
checks, observations and costs of all copies take one draw and two numba
calls per step; figures from ``bench/env_speed.py`` and
``bench/vector_speed.py``.
"""

from __future__ import annotations

from typing import Any

from pettingzoo.utils.conversions import parallel_to_aec_wrapper
from pettingzoo.utils.wrappers import OrderEnforcingWrapper

from dnmpc_gym.envs.parallel import NavigationEnv
from dnmpc_gym.envs.vector import NavigationVectorEnv

__all__ = ["env", "parallel_env", "raw_env", "vector_env", "NavigationEnv", "NavigationVectorEnv"]


def parallel_env(**kwargs: Any) -> NavigationEnv:
    """The parallel environment; keyword arguments as the module docstring lists."""
    return NavigationEnv(**kwargs)


def raw_env(**kwargs: Any):
    """The AEC version without wrappers (PettingZoo's ``parallel_to_aec_wrapper``)."""
    return parallel_to_aec_wrapper(NavigationEnv(**kwargs))


def env(**kwargs: Any):
    """The AEC version, order enforcing (what ``pettingzoo.utils.conversions.parallel_to_aec`` gives)."""
    return OrderEnforcingWrapper(raw_env(**kwargs))


def vector_env(num_envs: int = 1, **kwargs: Any) -> NavigationVectorEnv:
    """``num_envs`` copies in one batched env (see :class:`~dnmpc_gym.envs.vector.NavigationVectorEnv`)."""
    return NavigationVectorEnv(num_envs=num_envs, **kwargs)
