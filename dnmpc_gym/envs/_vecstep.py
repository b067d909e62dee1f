"""The vector env's step outputs in one compiled call: final rows, auto-reset, observations and infos.

After the engine's step (:mod:`dnmpc_gym.envs._fused`), :func:`outputs_kernel`
writes everything ``NavigationVectorEnv.step`` hands out into three fresh
blocks (float64, bool, float32) allocated in the kernel, and resets the
copies that ended in between:

1. the copies that ended (terminated or truncated), and for them the final
   observations and final infos (the rows of every other copy are zeros);
2. their reset (:func:`~dnmpc_gym.envs._fused.reset_kernel`; with a scenario
   per copy the env resets them in Python between two calls instead);
3. the observations and infos of every copy (a reset copy's: its new
   episode's start, with no projected or applied action).

Each key of the outputs is then a contiguous section of one of the blocks
(:class:`Layout`), so the env hands out fresh arrays with three allocations
per step instead of some forty numpy operations. The numbers are the
engine's, copied: the same as the numpy reference path of
:class:`~dnmpc_gym.envs.vector.NavigationVectorEnv` bit for bit (its
tests compare the two).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from dnmpc_gym.envs import _fused
from dnmpc_gym.envs._accel import entry
from dnmpc_gym.envs.infos import INFO_KEYS

__all__ = ["Layout", "outputs_kernel", "main_kernel"]

#: float64 sections of the step (rows of ``(B, N, width)``); the final infos take the same but ``rewards``
_F64 = ("rewards", "time", "position_error", "heading_error", "clearance", "violation_time", "cost", "mpc_cost",
        "applied_action")
#: bool sections of the step; the final infos take ``arrived`` .. ``numerical_error``
_B1 = ("terminations", "truncations", "arrived", "success", "violated", "action_projected", "numerical_error")


class Layout:
    """Where each output sits in the three blocks, for ``B`` copies of ``N`` agents (``m`` inputs each,
    observations ``W`` wide). ``views(f, q, o, final)`` turns the blocks into the step's arrays."""

    def __init__(self, B: int, N: int, m: int, W: int) -> None:
        self.B, self.N = B, N
        width = {"clearance": 4, "violation_time": 4, "violated": 4, "applied_action": m}
        BN = B * N

        def sections(names: tuple[str, ...], start: int) -> tuple[list[tuple[str, int, tuple]], int]:
            out = []
            for name in names:
                w = width.get(name, 1)
                out.append((name, start, (B, N, w) if name in width else (B, N)))
                start += w * BN
            return out, start

        self.f64_main, self.n64 = sections(_F64, 0)
        self.f64_final, self.n64_all = sections(_F64[1:], self.n64)
        self.b1_main, self.nb1 = sections(_B1, 0)
        fin, end = sections(_B1[2:], self.nb1)
        self.b1_final = fin + [("_final_obs", end, (B,)), ("_final_info", end + B, (B,))]
        self.nb1_all = end + 2 * B
        self.nobs = BN * W
        self.obs_shape = (B, N, W)

        self._main = [(k, 0 if k in _F64 else 1, a, a + int(np.prod(s)), s) for k, a, s in self.f64_main + self.b1_main]
        self._final = [(k, 0 if k in _F64 else 1, a, a + int(np.prod(s)), s) for k, a, s in self.f64_final + self.b1_final]

    def views(self, f: np.ndarray, q: np.ndarray, o: np.ndarray,
              final: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """``(obs, rewards, terminations, truncations, infos)`` as sections of the blocks (fresh arrays)."""
        blocks = (f, q)
        sec = {k: blocks[w][a:e].reshape(s) for k, w, a, e, s in self._main}
        infos = {k: sec[k] for k in INFO_KEYS}
        if final:
            fin = {k: blocks[w][a:e].reshape(s) for k, w, a, e, s in self._final}
            infos["final_obs"] = o[self.nobs:].reshape(self.obs_shape)
            infos["_final_obs"] = fin["_final_obs"]
            infos["final_info"] = {k: fin[k] for k in INFO_KEYS}
            infos["_final_info"] = fin["_final_info"]
        return (o[:self.nobs].reshape(self.obs_shape), sec["rewards"], sec["terminations"], sec["truncations"],
                infos)


def _rows(st, proj, f, q, o, done, final):  # pragma: no cover - jitted
    """Write rows into the blocks: with ``final``, the final sections (zeros, then the observations and infos
    of the copies ``done``), else the step's sections of every copy (a copy of ``done``, just reset: no
    projected or applied action, no numerical error). The state's fields are unpacked once (each array taken
    out of it costs a reference count) and each section is one contiguous slice of its block."""
    obs, perr, herr = st.geo[4], st.geo[6], st.geo[7]
    t, mpc, rewards, arrived, success = st.fin[1], st.fin[4], st.fin[5], st.fin[7], st.fin[8]
    numerr, terminated, truncated = st.fin[9], st.fin[10], st.fin[11]
    cost, spec_rows, spec_violated = st.info
    U = st.dyn[1]
    B, N, W = obs.shape
    BN = B * N
    m = U.shape[1] // N
    # the sections (see Layout): the step's blocks start with the rewards and the termination flags
    fs = (14 + m) * BN if final else BN
    qs = 10 * BN if final else 2 * BN
    ob = o[BN * W:] if final else o[:BN * W]
    ft, fpe, fhe = f[fs:fs + BN], f[fs + BN:fs + 2 * BN], f[fs + 2 * BN:fs + 3 * BN]
    fcl, fvt = f[fs + 3 * BN:fs + 7 * BN], f[fs + 7 * BN:fs + 11 * BN]
    fcost, fmpc, fu = f[fs + 11 * BN:fs + 12 * BN], f[fs + 12 * BN:fs + 13 * BN], f[fs + 13 * BN:fs + (13 + m) * BN]
    qarr, qsuc, qviol = q[qs:qs + BN], q[qs + BN:qs + 2 * BN], q[qs + 2 * BN:qs + 6 * BN]
    qproj, qnum = q[qs + 6 * BN:qs + 7 * BN], q[qs + 7 * BN:qs + 8 * BN]
    if final:
        f[fs:] = 0.0
        q[qs:] = False
        ob[:] = 0.0
        rows = done
    else:
        rows = np.arange(B)
        for b in range(B):
            for i in range(N):
                r = b * N + i
                f[r] = rewards[b, i]
                q[r] = terminated[b]
                q[BN + r] = truncated[b]
    j = 0
    for jj in range(rows.shape[0]):
        b = rows[jj]
        reset = False
        if not final and j < done.shape[0] and done[j] == b:
            reset = True
            j += 1
        if final:
            ok = success[b]  # the finish kernel's; the step's: every agent arrived now (after a reset)
            q[qs + 8 * BN + b] = True  # _final_obs, _final_info
            q[qs + 8 * BN + B + b] = True
        else:
            ok = True
            for i in range(N):
                if not arrived[b, i]:
                    ok = False
        for i in range(N):
            r = b * N + i
            for c in range(W):
                ob[r * W + c] = obs[b, i, c]
            ft[r] = t[b]
            fpe[r] = perr[b, i]
            fhe[r] = herr[b, i]
            for k in range(4):
                fcl[4 * r + k] = spec_rows[b, 0, i, k]
                fvt[4 * r + k] = spec_rows[b, 1, i, k]
                qviol[4 * r + k] = spec_violated[b, i, k]
            fcost[r] = cost[b, i]
            fmpc[r] = mpc[b, i]
            qarr[r] = arrived[b, i]
            qsuc[r] = ok
            if reset:
                for k in range(m):
                    fu[m * r + k] = 0.0
                qproj[r] = False
                qnum[r] = False
            else:
                for k in range(m):
                    fu[m * r + k] = U[b, i * m + k]
                qproj[r] = proj[b, i]
                qnum[r] = numerr[b]


def _outputs(st, proj, phase, n64, n64_all, nb1, nb1_all):  # pragma: no cover - jitted
    """Steps 1 and 2 of the module docstring (``phase`` 1: the final rows only; 2: also the reset and step 3).

    Returns ``(count, done, f, q, o)``: the number of copies that ended, their indices, and the blocks (the
    final sections only where ``count > 0``)."""
    obs = st.geo[4]
    terminated, truncated = st.fin[10], st.fin[11]
    B, N, W = obs.shape
    done = np.empty(B, np.int64)
    nd = 0
    for b in range(B):
        if terminated[b] or truncated[b]:
            done[nd] = b
            nd += 1
    f = np.empty(n64_all if nd else n64)
    q = np.empty(nb1_all if nd else nb1, np.bool_)
    o = np.empty(B * N * W * (2 if nd else 1), np.float32)
    if nd:
        _rows(st, proj, f, q, o, done[:nd], True)
        if phase == 2:
            _fused.reset_kernel(st, done[:nd])
    if phase == 2:
        _rows(st, proj, f, q, o, done[:nd], False)
    return nd, done[:nd], f, q, o


def _main(st, proj, f, q, o, done):  # pragma: no cover - jitted
    """Step 3 of the module docstring into the blocks ``f``, ``q``, ``o``; ``done``: the copies reset."""
    _rows(st, proj, f, q, o, done, False)


_rows = _fused._jit(_rows)
outputs_kernel = _fused._jit(_outputs, "vector_outputs")
main_kernel = _fused._jit(_main, "vector_main")


def bind(engine: Any, layout: Layout) -> tuple[Any, Any]:
    """The compiled entry points ``(outputs(st, proj, phase, ...), main(st, proj, f, q, o, done))`` for this
    engine's state and the layout's sizes."""
    st = engine._state
    proj = np.zeros((engine.B, engine.N), bool)
    lay = (layout.n64, layout.n64_all, layout.nb1, layout.nb1_all)
    out = entry(outputs_kernel, st, proj, 2, *lay)
    main = entry(main_kernel, st, proj, np.empty(1), np.empty(1, bool), np.empty(1, np.float32),
                 np.empty(1, np.int64))
    return out, main
