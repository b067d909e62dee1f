"""numpy's PCG64 generator and the uniform-ball draw in numba, on raw per-copy states.

The ``"ball"`` disturbance (:class:`~dnmpc_gym.disturbances.UniformBall`)
draws, per copy and period, ``S N d`` standard normals (numpy's ziggurat)
and then ``S N`` uniforms from the copy's ``numpy.random.Generator``. Calling
numpy once per copy costs a few microseconds each, which dominates a step of
a thousand copies; :func:`ball_draw_kernel` does the same draws for every
copy in one compiled loop, on the copies' PCG64 states held as ``(B, 4)``
``uint64`` arrays (state and increment, high and low words). Same algorithm
as numpy (PCG64 XSL-RR 128/64, ``next_double = (x >> 11) 2^-53``, the
256-level ziggurat with numpy's tables as numba ships them), same float
operations as ``UniformBall.sample_period``: the results are equal bit for
bit (``tests/test_vector_env.py`` compares them with numpy's own draws).
:func:`load_states` / :func:`store_states` move the states between the
``Generator`` objects and the arrays.
"""

from __future__ import annotations

from collections.abc import Callable

import numba
import numpy as np
from llvmlite import ir
from numba import types
from numba.extending import intrinsic
from numba.np.random._constants import (
    fi_double,
    ki_double,
    wi_double,
    ziggurat_nor_inv_r,
    ziggurat_nor_r,
)

__all__ = ["load_states", "store_states", "ball_draw_kernel", "ball_period", "ball_period_fn", "usable"]

_M64 = (1 << 64) - 1
_MULT = 0x2360ED051FC65DA44385DF649FCCF645
_MULT_HI = np.uint64(_MULT >> 64)
_MULT_LO = np.uint64(_MULT & _M64)
_KI = np.ascontiguousarray(ki_double, dtype=np.uint64)
_WI = np.ascontiguousarray(wi_double, dtype=np.float64)
_FI = np.ascontiguousarray(fi_double, dtype=np.float64)


def usable(rng: np.random.Generator) -> bool:
    """Whether the generator is numpy's PCG64 (what ``default_rng`` gives)."""
    return type(rng.bit_generator) is np.random.PCG64


def load_states(rngs: list[np.random.Generator], idx: np.ndarray, st: np.ndarray) -> None:
    """Copy the PCG64 states of ``rngs[b]`` (``b`` in ``idx``) into ``st[b]``."""
    for b in idx.tolist():
        s = rngs[b].bit_generator.state["state"]
        st[b, 0] = s["state"] >> 64
        st[b, 1] = s["state"] & _M64
        st[b, 2] = s["inc"] >> 64
        st[b, 3] = s["inc"] & _M64


def store_states(rngs: list[np.random.Generator], idx: np.ndarray, st: np.ndarray) -> None:
    """Write ``st[b]`` back into ``rngs[b]`` (the 32-bit buffer of the generator is kept)."""
    for b in idx.tolist():
        bg = rngs[b].bit_generator
        full = bg.state
        row = [int(v) for v in st[b]]
        full["state"] = {"state": (row[0] << 64) | row[1], "inc": (row[2] << 64) | row[3]}
        bg.state = full


@intrinsic
def _mul64(typingctx, a, b):  # pragma: no cover - compiled
    """Full 64 x 64 -> 128 bit product ``(hi, lo)`` of two ``uint64`` (one LLVM ``i128`` multiply)."""
    sig = types.UniTuple(types.uint64, 2)(types.uint64, types.uint64)

    def codegen(context, builder, signature, args):
        i128 = ir.IntType(128)
        p = builder.mul(builder.zext(args[0], i128), builder.zext(args[1], i128))
        hi = builder.trunc(builder.lshr(p, ir.Constant(i128, 64)), ir.IntType(64))
        lo = builder.trunc(p, ir.IntType(64))
        return context.make_tuple(builder, signature.return_type, (hi, lo))

    return sig, codegen


@numba.njit(cache=True, inline="always")
def _advance(s_hi, s_lo, i_hi, i_lo):  # pragma: no cover - jitted
    """One PCG64 step from the state ``(s_hi, s_lo)`` with increment ``(i_hi, i_lo)``:
    ``(s_hi, s_lo, output)`` (the state is held in locals by the callers, not re-read from memory)."""
    hi, lo = _mul64(s_lo, _MULT_LO)
    hi = hi + s_lo * _MULT_HI + s_hi * _MULT_LO
    lo2 = lo + i_lo
    carry = np.uint64(1) if lo2 < lo else np.uint64(0)
    hi = hi + i_hi + carry
    x = hi ^ lo2
    rot = hi >> np.uint64(58)
    return hi, lo2, (x >> rot) | (x << ((np.uint64(64) - rot) & np.uint64(63)))


@numba.njit(cache=True, inline="always")
def _to_double(r):  # pragma: no cover - jitted
    return np.float64(r >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True, inline="always")
def _standard_normal(s_hi, s_lo, i_hi, i_lo):  # pragma: no cover - jitted
    """numpy's ziggurat standard normal: ``(x, s_hi, s_lo)``."""
    while True:
        s_hi, s_lo, r = _advance(s_hi, s_lo, i_hi, i_lo)
        idx = np.int64(r & np.uint64(0xFF))
        r = r >> np.uint64(8)
        sign = r & np.uint64(1)
        rabs = (r >> np.uint64(1)) & np.uint64(0x000FFFFFFFFFFFFF)
        x = np.float64(rabs) * _WI[idx]
        if sign & np.uint64(1):
            x = -x
        if rabs < _KI[idx]:
            return x, s_hi, s_lo
        if idx == 0:
            while True:
                s_hi, s_lo, r1 = _advance(s_hi, s_lo, i_hi, i_lo)
                xx = -ziggurat_nor_inv_r * np.log1p(-_to_double(r1))
                s_hi, s_lo, r2 = _advance(s_hi, s_lo, i_hi, i_lo)
                yy = -np.log1p(-_to_double(r2))
                if yy + yy > xx * xx:
                    if (rabs >> np.uint64(8)) & np.uint64(1):
                        return -(ziggurat_nor_r + xx), s_hi, s_lo
                    return ziggurat_nor_r + xx, s_hi, s_lo
        else:
            s_hi, s_lo, r1 = _advance(s_hi, s_lo, i_hi, i_lo)
            if (_FI[idx - 1] - _FI[idx]) * _to_double(r1) + _FI[idx] < np.exp(-0.5 * x * x):
                return x, s_hi, s_lo


@numba.njit(cache=True, nogil=True)
def ball_draw_kernel(st, g, u):  # pragma: no cover - jitted
    """The random numbers of ``UniformBall.sample_period`` for every copy: standard normals
    ``g`` ``(B, S, N, d)`` then uniforms ``u`` ``(B, S, N)``, in numpy's order; ``st`` advanced."""
    B, S, N, d = g.shape
    for b in range(B):
        s_hi = st[b, 0]
        s_lo = st[b, 1]
        i_hi = st[b, 2]
        i_lo = st[b, 3]
        for s in range(S):
            for i in range(N):
                for k in range(d):
                    x, s_hi, s_lo = _standard_normal(s_hi, s_lo, i_hi, i_lo)
                    g[b, s, i, k] = x
        for s in range(S):
            for i in range(N):
                s_hi, s_lo, r = _advance(s_hi, s_lo, i_hi, i_lo)
                u[b, s, i] = _to_double(r)
        st[b, 0] = s_hi
        st[b, 1] = s_lo


@numba.njit(cache=True, nogil=True)
def _ball_low_dim(st, w_tilde, g, u, out):  # pragma: no cover - jitted
    """d = 1, 2: the arithmetic compiled as well (numpy's ``u ** 0.5`` is its ``sqrt``, ``u ** 1.0`` is ``u``,
    and its ``einsum`` over 1 or 2 terms adds them in order)."""
    ball_draw_kernel(st, g, u)
    B, S, N, d = g.shape
    for b in range(B):
        for s in range(S):
            for i in range(N):
                acc = 0.0
                for k in range(d):
                    acc = acc + g[b, s, i, k] * g[b, s, i, k]
                nrm = max(np.sqrt(acc), 1e-300)
                radius = w_tilde[b, i] * (np.sqrt(u[b, s, i]) if d == 2 else u[b, s, i])
                for k in range(d):
                    out[b, s, i * d + k] = (g[b, s, i, k] / nrm) * radius


@numba.njit(cache=True, nogil=True)
def _ball_finish(g, p, w_tilde, out):  # pragma: no cover - jitted
    """d >= 3: ``out = (g / max(||g||, 1e-300)) * (w~ p)`` with ``p = u ** (1 / d)`` computed by numpy, and
    ``||g||^2`` summed as numpy's ``einsum`` sums ``d`` squares here: two accumulators, the even and the
    odd components in order, then their sum (checked against ``einsum`` by :func:`_two_lane_einsum`)."""
    B, S, N, d = g.shape
    for b in range(B):
        for s in range(S):
            for i in range(N):
                ev = g[b, s, i, 0] * g[b, s, i, 0]
                for k in range(2, d, 2):
                    ev = ev + g[b, s, i, k] * g[b, s, i, k]
                od = g[b, s, i, 1] * g[b, s, i, 1]
                for k in range(3, d, 2):
                    od = od + g[b, s, i, k] * g[b, s, i, k]
                nrm = max(np.sqrt(ev + od), 1e-300)
                radius = w_tilde[b, i] * p[b, s, i]
                for k in range(d):
                    out[b, s, i * d + k] = (g[b, s, i, k] / nrm) * radius


_FINISH_OK: dict[tuple[int, int, int], bool] = {}


def _numpy_finish(g: np.ndarray, u: np.ndarray, w_tilde: np.ndarray, out: np.ndarray) -> None:
    """The arithmetic of ``UniformBall.sample_period`` on a batch, numpy's own operations."""
    d = g.shape[3]
    ss = np.einsum("bsnd,bsnd->bsn", g, g)
    g /= np.maximum(np.sqrt(ss)[..., None], 1e-300)
    radius = w_tilde[:, None, :] * u ** (1.0 / d)
    np.multiply(g, radius[..., None], out=out.reshape(g.shape))


def _two_lane_einsum(S: int, N: int, d: int) -> bool:
    """Whether :func:`_ball_finish` (after ``numpy.power``) gives exactly what ``UniformBall.sample_period``
    computes with this numpy build on this machine, copy by copy (``einsum``'s order of summation is
    numpy's implementation detail): checked once per shape on 64 random copies, else numpy's arithmetic."""
    key = (S, N, d)
    ok = _FINISH_OK.get(key)
    if ok is None:
        rng = np.random.default_rng(20261215)
        C = 64
        g = rng.standard_normal((C, S, N, d))
        u = rng.random((C, S, N))
        wt = rng.uniform(0.01, 1.0, (C, N))
        expect = np.empty((C, S, N, d))
        for c in range(C):  # as sample_period, one fresh array per copy
            gc = g[c].copy()
            gc /= np.maximum(np.sqrt(np.einsum("snd,snd->sn", gc, gc))[..., None], 1e-300)
            expect[c] = gc * (np.asarray(wt[c]) * u[c].copy() ** (1.0 / d))[..., None]
        got = np.empty((C, S, N * d))
        p = u.copy()
        np.power(p, 1.0 / d, out=p)
        _ball_finish(g, p, wt, got)
        ok = _FINISH_OK[key] = bool(np.array_equal(got.reshape(expect.shape), expect))
    return ok


def ball_period(st: np.ndarray, w_tilde: np.ndarray, g: np.ndarray, u: np.ndarray, out: np.ndarray) -> None:
    """``UniformBall.sample_period`` for every copy into ``out`` ``(B, S, N d)``: the draws compiled; for
    d > 2 the power ``u ** (1 / d)`` is numpy's own (its SIMD ``power`` may round differently from the
    C library's), in place on ``u``, and the rest compiled where :func:`_two_lane_einsum` confirms it
    equals numpy's arithmetic (else numpy's operations, vectorised over the copies)."""
    B, S, N, d = g.shape
    if d <= 2:
        _ball_low_dim(st, w_tilde, g, u, out)
        return
    ball_draw_kernel(st, g, u)
    if _two_lane_einsum(S, N, d):
        np.power(u, 1.0 / d, out=u)
        _ball_finish(g, u, w_tilde, out)
    else:  # pragma: no cover - another numpy's einsum
        _numpy_finish(g, u, w_tilde, out)


def ball_period_fn(st: np.ndarray, w_tilde: np.ndarray, g: np.ndarray, u: np.ndarray,
                   out: np.ndarray) -> Callable[[], None]:
    """:func:`ball_period` on these arrays (updated in place between calls) as a callable without
    arguments, through the kernels' compiled entry points (no type dispatch: a step of one copy)."""
    from dnmpc_gym.envs._accel import entry

    d = g.shape[3]
    if d <= 2:
        low = entry(_ball_low_dim, st, w_tilde, g, u, out)
        return lambda: low(st, w_tilde, g, u, out)
    if not _two_lane_einsum(g.shape[1], g.shape[2], d):  # pragma: no cover - another numpy's einsum
        return lambda: ball_period(st, w_tilde, g, u, out)
    draw = entry(ball_draw_kernel, st, g, u)
    finish = entry(_ball_finish, g, u, w_tilde, out)
    power = np.power
    e = 1.0 / d

    def run() -> None:
        draw(st, g, u)
        power(u, e, out=u)
        finish(g, u, w_tilde, out)

    return run
