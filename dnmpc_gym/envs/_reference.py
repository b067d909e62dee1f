"""The numpy reference back-end of the engine's per-period geometry.

:func:`post_numpy` has the signature and the results of
:func:`dnmpc_gym.envs._accel.post_kernel`, bit for bit (same operations in
the same order, vectorised over the agents of one copy); the tests compare
the two with ``np.array_equal``.
"""

from __future__ import annotations

import numpy as np

from dnmpc_gym.envs.checks import period_check

__all__ = ["post_numpy", "finish_numpy"]

_TWO_PI = 2 * np.pi


def _wrap(v: np.ndarray) -> np.ndarray:
    return (v + np.pi) % _TWO_PI - np.pi


def _clip32(v: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return np.where(v < lo, lo, np.where(v > hi, hi, v)).astype(np.float32)


def post_numpy(
    idx, traj, U,
    cidx, sign, source, starts, ends, party,
    xidx, nxs, angf, angl, nas, restf, nrs, npos, uidx, ms, lo, hi,
    offset, targets, sensing, mask, nb_idx, nb_off, nvalid, goals, Wc,
    X, clear_o, sfirst_o, who_o, obs_o, err_o, perr_o, herr_o, F_o, finite_o,
) -> None:
    """See :func:`dnmpc_gym.envs._accel.post_kernel`."""
    N = cidx.shape[1]
    K = N - 1
    S = traj.shape[1] - 1
    L = targets.shape[1] - 1
    rows = np.arange(N)
    nxmax = xidx.shape[1]
    kx = np.arange(nxmax)
    xvalid = kx[None, :] < nxs[:, None]
    amax = angf.shape[1]
    avalid = np.arange(amax)[None, :] < nas[:, None]
    for j, b in enumerate(np.asarray(idx).tolist()):
        # -- running cost at the start state
        e0 = np.where(xvalid, traj[j, 0][xidx] - goals[b], 0.0)
        for q in range(amax):
            k = angl[:, q]
            sel = avalid[:, q]
            e0[rows[sel], k[sel]] = _wrap(e0[rows[sel], k[sel]])
        zmax = Wc.shape[2]
        z = np.zeros((N, zmax))
        for i in range(N):  # z = [e_i, u_i]
            z[i, : nxs[i]] = e0[i, : nxs[i]]
            z[i, nxs[i] : nxs[i] + ms[i]] = U[j][uidx[i, : ms[i]]]
        nz = nxs + ms
        F = np.zeros(N)
        for k in range(zmax):
            acc = Wc[b, :, k, 0] * z[:, 0]
            for m in range(1, zmax):
                acc = np.where(m < nz, acc + Wc[b, :, k, m] * z[:, m], acc)
            F = np.where(k < nz, (z[:, k] * acc) if k == 0 else (F + z[:, k] * acc), F)
        F_o[b] = F
        # -- the spec check
        clear, s_first, who, finite, D_last, P = period_check(
            traj[j], cidx, targets[b], offset[b], sign, source, starts, ends, party
        )
        clear_o[b] = clear
        sfirst_o[b] = s_first
        who_o[b] = who
        finite_o[b] = finite
        # -- end state, wrapped
        end = traj[j, S]
        x = end.copy()
        af = angf[avalid]
        x[af] = _wrap(x[af])
        X[b] = x
        e = np.where(xvalid, x[xidx] - goals[b], 0.0)
        for q in range(amax):
            k = angl[:, q]
            sel = avalid[:, q]
            e[rows[sel], k[sel]] = _wrap(e[rows[sel], k[sel]])
        err_o[b] = e
        ep = e[:, :npos]
        acc = np.zeros(N)
        for k in range(npos):
            acc = acc + ep[:, k] * ep[:, k]
        perr_o[b] = np.sqrt(acc)
        absang = np.where(avalid, np.abs(np.take_along_axis(e, np.where(avalid, angl, 0), axis=1)), 0.0)
        hmax = absang.max(axis=1) if amax else np.zeros(N)
        herr_o[b] = np.where(np.isnan(hmax), np.nan, hmax)  # (one NaN, positive)
        # -- the dynamics-independent part (others, neighbours, obstacles, boundary)
        # the other agents of each agent (ascending), nearest first, NaN last (stable: ties by index)
        others = np.arange(K)[None, :] + (np.arange(K)[None, :] >= rows[:, None])  # (N, K): j != i
        pair = np.take_along_axis(D_last[:, :N], others, axis=1)
        rank = np.argsort(pair, axis=1, kind="stable")
        order = np.take_along_axis(others, rank, axis=1)
        dsel = np.take_along_axis(pair, rank, axis=1)
        present = dsel < sensing[b][:, None]
        pres_f = present.astype(float)
        rel = (P[:, order] - P[:, :, None]) * pres_f + 0.0  # (n, N, K); out of range: +0.0
        nflag = (np.take_along_axis(mask[b], order, axis=1) & (pres_f > 0.0)).astype(float)
        slots = np.concatenate([rel.transpose(1, 2, 0), nflag[..., None], pres_f[..., None]], axis=2)
        neigh = (nb_off[b] - np.take_along_axis(D_last, nb_idx[b], axis=1)) * nvalid[b] + 0.0  # padding: +0.0
        obst = np.concatenate(
            [targets[b, None, :L, :] - P.T[:, None, :],
             (D_last[:, N : N + L] + offset[b][:, starts[2] : starts[2] + L])[..., None]],
            axis=2,
        )
        bnd = offset[b][:, starts[3]] - D_last[:, N + L]
        common = np.concatenate([slots.reshape(N, -1), neigh, obst.reshape(N, -1), bnd[:, None]], axis=1)
        C = common.shape[1]
        pos = P.T - targets[b, L][None, :]
        for i in range(N):
            parts = [pos[i], np.cos(end[angf[i, : nas[i]]]), np.sin(end[angf[i, : nas[i]]]),
                     x[restf[i, : nrs[i]]], e[i, : nxs[i]], common[i]]
            vec = np.concatenate(parts)
            w = vec.size
            obs_o[b, i, :w] = _clip32(vec, lo[i, :w], hi[i, :w])
            obs_o[b, i, w:] = 0.0
        del C
        if not finite:  # one NaN (positive) in the state and errors, as the compiled kernel
            for a in (X[b], perr_o[b], err_o[b]):
                a[np.isnan(a)] = np.nan


def finish_numpy(
    t0, h, dt, penalty, terminating, goal_tol, max_steps, F, clear, sfirst, finite, perr, obs,
    steps, t, ep_viol, vt, mpc, rewards, violated, arrived, success, numerr, terminated, truncated,
) -> None:
    """See :func:`dnmpc_gym.envs._accel.finish_kernel`."""
    steps += 1
    t[...] = steps * h
    vt[...] = np.where(sfirst > 0, t0[:, None, None] + sfirst * dt, np.inf)
    bad = clear <= 0.0  # (B, 4, N)
    ep_viol += bad.sum(axis=2)
    violated[...] = bad.any(axis=1)
    mpc[...] = F * h
    r = F * -h
    r[violated] -= penalty
    rewards[...] = r
    arrived[...] = perr <= goal_tol[:, None]
    success[...] = arrived.all(axis=1)
    numerr[...] = ~finite
    if numerr.any():
        rewards[numerr] = -penalty
        mpc[numerr] = np.nan
        obs[numerr] = np.nan_to_num(obs[numerr], nan=0.0)
    terminated[...] = (bad & terminating[None, :, None]).any(axis=(1, 2)) | success | numerr
    truncated[...] = ~terminated & (steps >= max_steps)
