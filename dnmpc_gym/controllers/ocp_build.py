"""Building the FHOCP's NLP and its solver: :class:`FHOCPBuilder`, the half of
:class:`~dnmpc_gym.controllers.ocp.AgentOCP` that writes the CasADi expressions (the rows of
:mod:`dnmpc_gym.constraints` at the constraint points, the slots' rows mapped over the slots, the
cost, the solver's options). See :mod:`dnmpc_gym.controllers.ocp` for what the rows are."""

from __future__ import annotations

import time
from typing import Any

import casadi as ca
import numpy as np

from dnmpc_gym.constraints import Spec, tighten
from dnmpc_gym.controllers.ocp_parts import FHOCPStructure, quiet_stdout
from dnmpc_gym.dynamics import SmoothCasadiOps

__all__ = ["FHOCPBuilder"]


class FHOCPBuilder:
    """The NLP and solver construction of :class:`~dnmpc_gym.controllers.ocp.AgentOCP` (a mixin: it
    reads the agent's attributes set by ``AgentOCP.__init__``)."""

    def _build(self, K, points_first, points_later, slots, cost, terminal_set, eps_omega, terminal_penalty,
               solver, solver_options, filter_regularisation, max_iter, obstacle_slots=None,
               neighbour_slots=None, mapped_slots=True) -> FHOCPStructure:
        """Build the NLP (agent constants as parameters) and its solver."""
        t0 = time.perf_counter()
        dyn, cs = self.dyn, self.scenario.constraint_set()
        nx, nu, n, S, P = self.nx, self.nu, self.n, slots, self.n_points
        h = self.scenario.sampling_time
        L = len(cs.obstacle_radii)
        U = ca.SX.sym("u", nu, K)
        x0 = ca.SX.sym("x0", nx)
        ref = ca.SX.sym("ref", nx, K + 1)
        Pq = P + 1  # "now" (column 0) and the constraint points
        q = ca.SX.sym("q", n, S * Pq)  # slot s, point p (0 = now) at column s * (P + 1) + p
        b_out = ca.SX.sym("b_out", S, Pq)  # slot s's keep-out bound at point p (0: now, untightened), metres
        S_n = S if neighbour_slots is None else int(neighbour_slots)  # slots with a keep-in row
        b_in = ca.SX.sym("b_in", S_n, Pq)  # and its keep-in bound (parked slots: far, inactive)
        c = ca.SX.sym("c", 2, P)  # own tube at point p: c[0, p] + c[1, p] * (speed integral of the plan)
        delta = ca.SX.sym("delta")
        if obstacle_slots is None:  # every obstacle, its centre a constant
            obst_c = [cs.obstacle_centres[l_i] for l_i in range(L)]
        else:  # obstacle slots: centre (n) and bound per slot are parameters
            L = int(obstacle_slots)
            obst_cm = ca.SX.sym("obstacle_centres", n, L)
            obst_c = [obst_cm[:, l_i] for l_i in range(L)]
        obst_b = ca.SX.sym("b_obstacles", L)
        bnd_b = ca.SX.sym("b_boundary")
        ub = ca.SX.sym("u_bound")
        Q, R, Pm = ca.SX.sym("Q", nx, nx), ca.SX.sym("R", nu, nu), ca.SX.sym("P", nx, nx)
        u_prop = ca.SX.sym("u_prop", nu)
        u_tail = ca.SX.sym("u_tail", nu, K - 1)  # the filter's reference of u_1 .. u_{K-1}
        eps = self.scenario.margin

        x = x0
        J = 0
        pts = []
        nodes = [x0]
        for k in range(K):
            m = points_first if k == 0 else points_later
            if cost == "track":
                e = x - ref[:, k]
                J += (ca.bilin(Q, e, e) + ca.bilin(R, U[:, k], U[:, k])) * h
            for _ in range(m):
                x = dyn.rk4_casadi(x, U[:, k], h / m, 1)
                pts.append(x[:n])
            nodes.append(x)
        e_T = x - ref[:, K]
        V = ca.bilin(Pm, e_T, e_T)
        if cost == "track":
            J += V
        else:
            J = ca.sumsqr(U[:, 0] - u_prop) + filter_regularisation * ca.sumsqr(U[:, 1:] - u_tail)

        # The own tube (DynamicsTube: c = w s + w int g(u) tau dtau, the plan's gains as CasADi terms;
        # a fixed tube has c[1] = 0) and the inter-sample terms of each interval between points:
        # the nominal arc is within dt^2 / 8 max|p''| of its chord, and a chord of length l between two
        # points of squared distance >= rho^2 + l^2 / 4 from a centre stays rho away from it.
        times = self.point_times
        k_of = np.minimum((times - 1e-12) // h, K - 1).astype(int)  # control interval of each point
        lo = np.arange(K) * h
        hi = np.minimum(times[:, None], (np.arange(K) + 1) * h)
        Jt = np.where(hi > lo, 0.5 * (hi * hi - lo * lo), 0.0)  # (P, K): int over interval k up to t_p of tau
        smooth = SmoothCasadiOps
        gain = [dyn.tube_gain([U[j, k] for j in range(nu)], smooth) for k in range(K)]
        acc = [dyn.path_acceleration([U[j, k] for j in range(nu)], smooth) for k in range(K)]
        gain = [0 if g_ is None else g_ for g_ in gain]
        acc = [0 if a_ is None else a_ for a_ in acc]
        c_own = []
        for p_i in range(P):
            integral = sum(float(Jt[p_i, k]) * gain[k] for k in range(K) if Jt[p_i, k] > 0)
            c_own.append(c[0, p_i] + c[1, p_i] * integral)
        prev_t = np.concatenate([[0.0], times[:-1]])
        dts = times - prev_t
        dev = [float(dts[p_i]) ** 2 / 8.0 * acc[int(k_of[p_i])] for p_i in range(P)]  # interval ending at p
        chain = [x0[:n], *pts]
        step = [chain[p_i + 1] - chain[p_i] for p_i in range(P)]  # own chord of the interval ending at p

        def keep_in(rho, d):
            return rho * ca.fabs(rho) - ca.sumsqr(d)  # rho |rho| >= |d|^2: also refuses rho < 0

        g = []
        kinds = []
        point_data = []  # per point (now first): position, inter-sample term, own tube
        for p_i in range(-1, P):  # -1: now (the first interval's left end, untightened: the true specs)
            if p_i < 0:
                pt, dv, ln, c_p = x0[:n], dev[0], [step[0]], 0
            else:
                pt = pts[p_i]
                right = p_i + 1 < P
                dv = dev[p_i] + (dev[p_i + 1] if right else 0)
                ln = [step[p_i], step[p_i + 1]] if right else [step[p_i]]
                c_p = c_own[p_i]
            l2 = sum(ca.sumsqr(v) for v in ln) / 4.0
            point_data.append((pt, dv, c_p))
            for l_i in range(L):
                b = tighten(Spec.OBSTACLES, obst_b[l_i], -eps if p_i < 0 else c_p)
                g.append(ca.sumsqr(pt - obst_c[l_i]) - l2 - (b + dv) ** 2)
                kinds.append((Spec.OBSTACLES, p_i, l_i))
            b = tighten(Spec.BOUNDARY, bnd_b, -eps if p_i < 0 else c_p)
            g.append(keep_in(b - dv, pt - cs.workspace_centre))
            kinds.append((Spec.BOUNDARY, p_i, -1))
            for s in range(0 if mapped_slots else S):
                col = s * Pq + p_i + 1
                rel = pt - q[:, col]
                if p_i < 0:
                    lr = [step[0] - (q[:, col + 1] - q[:, col])]
                else:
                    lr = [step[p_i] - (q[:, col] - q[:, col - 1])]
                    if p_i + 1 < P:
                        lr.append(step[p_i + 1] - (q[:, col + 1] - q[:, col]))
                l2r = sum(ca.sumsqr(v) for v in lr) / 4.0
                g.append(ca.sumsqr(rel) - l2r - (tighten(Spec.AGENTS, b_out[s, p_i + 1], c_p) + dv) ** 2)
                kinds.append((Spec.AGENTS, p_i, s))
                if s < S_n:
                    g.append(keep_in(tighten(Spec.NEIGHBOURS, b_in[s, p_i + 1], c_p) - dv, rel))
                    kinds.append((Spec.NEIGHBOURS, p_i, s))
        slot_rows = None
        if mapped_slots and S > 0:  # every slot's rows at once, slot-major (put in order below)
            slot_rows = self._slot_rows(point_data, step, q, b_out, b_in, P, S, S_n, keep_in)
            for s_ in range(S):
                for p_i in range(-1, P):
                    kinds.append((Spec.AGENTS, p_i, s_))
                    if s_ < S_n:
                        kinds.append((Spec.NEIGHBOURS, p_i, s_))
        n_main = len(g)
        # Unseen agents (Assumption 2 gives no information about them): bound the
        # displacement over the applied interval, see DNMPC docs.
        for p_i in range(points_first):
            g.append(delta * delta - ca.sumsqr(pts[p_i] - x0[:n]))
            kinds.append(("unseen", p_i, -1))
        for k in range(K):
            g.append(ub * ub - ca.sumsqr(U[:, k]))
            kinds.append(("input", k, -1))
        w = [ca.vec(U)]
        n_slack = 0
        if terminal_set == "hard":
            g.append(eps_omega - V)
            kinds.append(("terminal", K, -1))
        elif terminal_set == "soft":
            sigma = ca.SX.sym("sigma")
            w.append(sigma)
            n_slack = 1
            g.append(eps_omega + sigma - V)
            kinds.append(("terminal", K, -1))
            g.append(sigma)
            kinds.append(("slack", K, -1))
            J += terminal_penalty * sigma
        wv = ca.vertcat(*w)
        obst_p = [obst_b] if obstacle_slots is None else [ca.vec(obst_cm), obst_b]
        pv = ca.vertcat(x0, ca.vec(ref), ca.vec(q), ca.vec(b_out), ca.vec(b_in), ca.vec(c), delta,
                        *obst_p, bnd_b, ub, ca.vec(Q), ca.vec(R), ca.vec(Pm), u_prop, ca.vec(u_tail))
        if slot_rows is None:
            gv = ca.vertcat(*g)
        else:
            # the unrolled rows' order: per point its obstacle and boundary rows, then per slot its
            # keep-out and keep-in rows; then the rest
            gv = ca.vertcat(*g[:n_main], slot_rows, *g[n_main:])
            at = {k: r for r, k in enumerate(kinds)}
            order = []
            for p_i in range(-1, P):
                order += [at[(Spec.OBSTACLES, p_i, l_i)] for l_i in range(L)] + [at[(Spec.BOUNDARY, p_i, -1)]]
                for s_ in range(S):
                    order.append(at[(Spec.AGENTS, p_i, s_)])
                    if s_ < S_n:
                        order.append(at[(Spec.NEIGHBOURS, p_i, s_)])
            order += list(range(n_main + slot_rows.numel(), len(kinds)))
            kinds = [kinds[r] for r in order]
            gv = gv[order]
        keep = np.array([k[0] not in ("terminal", "slack") for k in kinds])
        nlp = {"x": wv, "p": pv, "f": J, "g": gv}
        name = f"fhocp_{self.agent.name}"
        if solver == "ipopt":
            opts = {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.max_iter": int(max_iter),
                    "ipopt.tol": 1e-6, "ipopt.warm_start_init_point": "yes"}
            plugin, opts = "ipopt", {**opts, **(solver_options or {})}
            nlp_solver = ca.nlpsol(name, "ipopt", nlp, opts)
        elif solver == "sqp":
            opts = {
                "qpsol": "qpoases",
                "qpsol_options": {"printLevel": "none", "error_on_fail": False},
                "print_header": False,
                "print_iteration": False,
                "print_time": 0,
                "print_status": False,
                "error_on_fail": False,
                # the filter's cost has a tiny Hessian on u_1.. (reg I): reflected eigenvalues of
                # the Lagrangian's curvature made qpOASES fail on most of its QPs (measured on
                # the paper scenario behind a PPO policy: 165 of 300 agent-steps fell back to
                # the previous plan and the team stalled); "regularize" solved them
                "convexify_strategy": "regularize" if cost == "filter" else "eigen-reflect",
                "tol_du": 1e-3,
                "tol_pr": 1e-6,
                "max_iter": max_iter,
            }
            plugin, opts = "sqpmethod", {**opts, **(solver_options or {})}
            with quiet_stdout():  # qpOASES' licence banner
                nlp_solver = ca.nlpsol(name, "sqpmethod", nlp, opts)
        else:
            raise ValueError(f"solver must be 'sqp' or 'ipopt', got {solver!r}")
        g_fun = ca.Function("g", [wv, pv], [gv])
        traj_fun = ca.Function("traj", [x0, ca.vec(U)], [ca.horzcat(*pts), ca.horzcat(*nodes)])
        #: the agent's own tube at the constraint points (P,) for inputs and the c parameter
        self_tube = ca.Function("own_tube", [ca.vec(U), ca.vec(c)], [ca.vertcat(*c_own)])
        return FHOCPStructure(nlp_solver, plugin, opts, g_fun, traj_fun, kinds, keep, self.point_times,
                              int(gv.numel()), int(pv.numel()), n_slack, time.perf_counter() - t0, tube_fun=self_tube)

    @staticmethod
    def _slot_rows(point_data: list, step: list, q: Any, b_out: Any, b_in: Any, P: int, S: int, S_n: int,
                   keep_in: Any) -> Any:
        """Every slot's rows, slot-major (slot s: per point, now first, its keep-out row and, for
        ``s < S_n``, its keep-in row), as one SX column. The rows of one slot are written once, as an
        SX function of the own trajectory's terms (positions ``(n, P+1)`` now first, inter-sample
        terms ``(P+1,)``, own tube ``(P,)``, chords ``(n, P)``) and the slot's parameters (positions
        ``(n, P+1)``, keep-out and keep-in bounds ``(1, P+1)``), and called for all slots at once
        (``Function.map``, evaluated on SX: CasADi writes out the same expressions in C++), instead
        of once per slot and point in Python: the same rows, built in a time that hardly grows with
        ``S``."""
        n, Pq = point_data[0][0].numel(), P + 1
        pt = ca.SX.sym("pt", n, Pq)
        dv = ca.SX.sym("dv", Pq)
        cp = ca.SX.sym("cp", P)
        st = ca.SX.sym("st", n, P)
        qs = ca.SX.sym("q", n, Pq)
        bo = ca.SX.sym("b_out", 1, Pq)
        bi = ca.SX.sym("b_in", 1, Pq)
        out_rows, in_rows = [], []
        for p_i in range(-1, P):  # the expressions of the unrolled rows (see _build), one slot
            col = p_i + 1
            c_p = 0 if p_i < 0 else cp[p_i]
            rel = pt[:, col] - qs[:, col]
            if p_i < 0:
                lr = [st[:, 0] - (qs[:, col + 1] - qs[:, col])]
            else:
                lr = [st[:, p_i] - (qs[:, col] - qs[:, col - 1])]
                if p_i + 1 < P:
                    lr.append(st[:, p_i + 1] - (qs[:, col + 1] - qs[:, col]))
            l2r = sum(ca.sumsqr(v) for v in lr) / 4.0
            out_rows.append(ca.sumsqr(rel) - l2r - (tighten(Spec.AGENTS, bo[col], c_p) + dv[col]) ** 2)
            in_rows.append(keep_in(tighten(Spec.NEIGHBOURS, bi[col], c_p) - dv[col], rel))
        terms = [ca.horzcat(*[ca.SX(d[0]) for d in point_data]), ca.vertcat(*[ca.SX(d[1]) for d in point_data]),
                 ca.vertcat(*[ca.SX(d[2]) for d in point_data[1:]]), ca.horzcat(*[ca.SX(v) for v in step])]
        parts = []
        if S_n:
            both = [r for pair in zip(out_rows, in_rows, strict=True) for r in pair]
            f_in = ca.Function("slot_rows", [pt, dv, cp, st, qs, bo, bi], [ca.vertcat(*both)])
            parts.append(ca.vec(f_in.map(S_n)(*terms, q[:, : S_n * Pq], ca.reshape(b_out[:S_n, :].T, 1, S_n * Pq),
                                              ca.reshape(b_in.T, 1, S_n * Pq))))
        if S > S_n:
            f_out = ca.Function("slot_rows_out", [pt, dv, cp, st, qs, bo], [ca.vertcat(*out_rows)])
            parts.append(ca.vec(f_out.map(S - S_n)(*terms, q[:, S_n * Pq:],
                                                   ca.reshape(b_out[S_n:, :].T, 1, (S - S_n) * Pq))))
        return ca.vertcat(*parts)
