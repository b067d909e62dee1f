"""Disturbance draws for a batch of copies, each from its own RNG stream.

Copy ``b`` draws exactly what :class:`~dnmpc_gym.envs.simulator.Simulator`
draws for a single env from the same generator state, so copy b of a vector
env equals a single env with the same seed, bit for bit. The paper's
sinusoid and zero disturbance use no RNG and are evaluated for all copies at
once (same element-wise operations as their ``sample_period``); other models
are sampled copy by copy. :func:`sinusoid_kept` is the compiled engine's
sinusoid, its values kept per period start (copies at the same step share them).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym._jit import njit_cached
from dnmpc_gym.disturbances import Disturbance, PaperSinusoid, ZeroDisturbance

__all__ = ["draw_period", "draw_substep", "sinusoid_kernel", "sinusoid_kept"]


def draw_period(dist: Disturbance, rngs: list[np.random.Generator], t0: np.ndarray, offsets_t: np.ndarray,
                X: np.ndarray, w_tilde: np.ndarray, xo: np.ndarray, names: tuple[str, ...],
                homogeneous: bool, out: np.ndarray, sinusoid: Any = None) -> None:
    """Disturbances of every sub-step of the period starting at ``t0`` ``(B,)`` into ``out`` ``(B, S, sum n_x)``.

    ``sinusoid``: the compiled twin of the paper sinusoid's vectorised draw (numba back-end), or ``None``.
    """
    B, S, nxt = out.shape
    N = len(names)
    if type(dist) is ZeroDisturbance:
        out[...] = 0.0
        return
    if type(dist) is PaperSinusoid and homogeneous:
        if sinusoid is not None:
            sinusoid(t0, offsets_t, dist.frequency, w_tilde, nxt // N, out)
            return
        times = t0[:, None] + offsets_t[None, :]  # (B, S), as t + offsets in Simulator
        s = np.sin(dist.frequency * times)
        amp = s[:, :, None] * w_tilde[:, None, :]  # (B, S, N)
        out[...] = np.repeat(amp, nxt // N, axis=2)
        return
    for b in range(B):
        times = t0[b] + offsets_t
        if homogeneous:
            x = X[b].reshape(N, -1)
            out[b] = dist.sample_period(rngs[b], times, x, w_tilde[b], names).reshape(S, -1)
            continue
        for i in range(N):
            xi = X[b, xo[i] : xo[i + 1]][None, :]
            out[b, :, xo[i] : xo[i + 1]] = dist.sample_period(rngs[b], times, xi, w_tilde[b, i : i + 1],
                                                              names[i : i + 1])[:, 0]


def draw_substep(dist: Disturbance, rngs: list[np.random.Generator], t: np.ndarray, X: np.ndarray,
                 w_tilde: np.ndarray, xo: np.ndarray, names: tuple[str, ...], homogeneous: bool,
                 out: np.ndarray) -> None:
    """A state-dependent disturbance at times ``t`` ``(B,)`` and states ``X`` ``(B, sum n_x)`` into ``out``."""
    N = len(names)
    for b in range(X.shape[0]):
        if homogeneous:
            out[b] = dist.sample(rngs[b], float(t[b]), X[b].reshape(N, -1), w_tilde[b], names).reshape(-1)
            continue
        for i in range(N):
            xi = X[b, xo[i] : xo[i + 1]][None, :]
            out[b, xo[i] : xo[i + 1]] = dist.sample(rngs[b], float(t[b]), xi, w_tilde[b, i : i + 1],
                                                    names[i : i + 1])[0]


@njit_cached
def sinusoid_kept(t0, offsets_t, frequency, w_tilde, d, out, steps, sin_t, sin_v):  # pragma: no cover - jitted
    """:func:`sinusoid_kernel` with its ``sin(omega (t0 + s dt))`` kept per period start:
    slot ``steps % C`` of ``sin_t`` ``(C,)`` holds the start time its row of ``sin_v`` ``(C, S)`` was computed
    for (the same expression of the same numbers: the same values; copies at the same step share them)."""
    C = sin_t.shape[0]
    for b in range(out.shape[0]):
        tb = t0[b]
        slot = steps[b] % C
        if not sin_t[slot] == tb:  # (nan: never equal, computed)
            for s in range(out.shape[1]):
                sin_v[slot, s] = np.sin(frequency * (tb + offsets_t[s]))
            sin_t[slot] = tb
        for s in range(out.shape[1]):
            v = sin_v[slot, s]
            for i in range(w_tilde.shape[1]):
                a = v * w_tilde[b, i]
                for k in range(d):
                    out[b, s, i * d + k] = a


@njit_cached
def sinusoid_kernel(t0, offsets_t, frequency, w_tilde, d, out):  # pragma: no cover
    """The paper's ``w~_i sin(omega t) [1, ..., 1]`` for every copy, sub-step and agent (``d`` = n_x)."""
    for b in range(out.shape[0]):
        for s in range(out.shape[1]):
            v = np.sin(frequency * (t0[b] + offsets_t[s]))
            for i in range(w_tilde.shape[1]):
                a = v * w_tilde[b, i]
                for k in range(d):
                    out[b, s, i * d + k] = a
