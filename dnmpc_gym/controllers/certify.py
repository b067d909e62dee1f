"""The round's certificate of every applied input: no input is applied that no check passed.

After a round (and the round's check of :func:`~dnmpc_gym.controllers.recovery.verify_round`
or the filter's ``_verify``), an agent's applied plan can still miss a row of its applied
interval against the plans the others finally published: its fallback chain ended in the
recovery problem (level 3, soft rows), or every solve failed and the chain's best was
chosen by a score, or a re-solve still failed. :func:`certify_round` closes that hole.
For each such agent it checks a set of candidate plans that always holds something cheap
to check, with **the round's check**: the rows of the applied interval (the true specs until
the next sampling time: obstacles, boundary, agents, neighbours and the unseen-agent guard
at its constraint points, with the inter-sample terms of the FHOCP) tightened by the
agent's own tube and the tubes of the final plans of the others (age 0, the pair's tube of
both agents), plus the input ball. The candidates:

- ``"applied"``: the plan the chain chose;
- ``"certified_tail"``: the last plan of this agent that passed the check, shifted to now
  and completed with a stop;
- ``"previous_plan"``: the previous applied plan, shifted (the paper's construction);
- ``"stop"``: ``u = 0`` over the horizon;
- ``"proposal"`` (the safety filter): the projected proposal followed by the proposer's own
  plan, by a stop and by the previous plan's tail;
- ``"failed_iterate"`` / ``"recovery_iterate"``: the last iterates of the FHOCP and of the
  recovery problem in this round, even when their solver reported a failure (checked, not
  trusted or discarded);
- ``"move_away"``: the maximal-escape inputs of :mod:`~dnmpc_gym.controllers.backup` along
  the normals of the nearest constraints (25, 50 and 100 % of ``u~``).

Among the candidates that pass, the one whose first input is nearest the intended one (the
proposal for the filter, the chain's first input for the DNMPC) is applied and published.
If none passes, the agents in its problem whose inputs are certified may yield: the first cheap
escape of one of them (``YIELD_CANDIDATES``) that passes its own check and gives this agent a
passing candidate is applied for both (measured in ``tests/test_dnmpc_round_check.py``: an agent
5 mm from an obstacle with a neighbour 2 cm behind it backs off once the neighbour moves away).
If none does, the **joint escape** (:func:`joint_escape`): the first inputs of this agent and the
agents in its problem (then also the agents in theirs) are found together, by a sequential linear
programme on the exact rows of every member's check, so that every member passes it; needed where
an agent is stretched between neighbours that are themselves stretched (measured: random scenario 5
of ``bench/safety_worst_case.py``, eight single integrators under ``adversarial:away_from_neighbours``,
agent_1 between agent_2 at its connectivity bound and agent_4, itself between agent_1 and agent_6 /
agent_7 at theirs: 4 agent-steps without a certified input before, none with it; and
``tests/test_certify.py``, a stretched star of nine). If that fails too,
the candidate with the best worst-case margin under the check is applied
(the largest smallest row value, m^2 of the squared-distance rows, collision rows first
while any is violated) and the agent's report says so: ``certified=False`` and
``no_certified_input=True``, counted in ``stats()["uncertified_inputs"]``. Never silently.

The agents are taken up highest fallback level first (the chain's leftovers before the plans of
checked solves). Replacing an agent's plan changes what the agents that planned against it see, so
those are checked again (at most ``2N`` replacements per round; then only the flags are updated).
The DNMPC certifies an agent without a numeric check when the round already did: a plan of
levels 0 to 2 (its rows hold against the plans it saw) whose pairs the round's check found
covered by the final plans (:func:`~dnmpc_gym.controllers.recovery.unverified_agents`); so
the happy path costs nothing.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.optimize import linprog

from dnmpc_gym.constraints import Spec
from dnmpc_gym.controllers.exchange import Plan
from dnmpc_gym.controllers.ocp import FAR, AgentOCP
from dnmpc_gym.controllers.recovery import APPLIED_TOL, COLLISION_KINDS, SOFT_KINDS

__all__ = ["Candidate", "check_rows", "certify_round", "joint_escape", "note_iterate", "round_params", "rank_key"]


@dataclass
class Candidate:
    """A candidate plan under the round's check: ``violation`` (m^2, summed over the applied
    interval's rows and the input ball, each less ``APPLIED_TOL``; 0: it passes), ``margin``
    (m^2, the smallest row value) and ``collision_margin`` (the smallest collision row value)."""

    name: str
    inputs: np.ndarray
    violation: float
    margin: float
    collision_margin: float

    @property
    def passes(self) -> bool:
        return self.violation <= 0.0


def check_rows(ocp: AgentOCP) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``ocp``'s rows of the round's check: the applied interval's state and unseen-agent rows, the
    input-ball rows, and which of the applied rows are collision rows (cached per structure)."""
    st = ocp.structure
    rows = getattr(st, "_certify_rows", None)
    if rows is None:
        applied = np.array([r for r, (kind, pt, _) in enumerate(ocp.kinds)
                            if pt < ocp.n_first and (kind in SOFT_KINDS or kind == "unseen")], dtype=int)
        inputs = np.array([r for r, (kind, _, _) in enumerate(ocp.kinds) if kind == "input"], dtype=int)
        collision = np.array([ocp.kinds[r][0] in COLLISION_KINDS for r in applied], dtype=bool)
        rows = (applied, inputs, collision)
        st._certify_rows = rows
    return rows


def round_params(coord: Any, i: int, x: np.ndarray, positions: np.ndarray, t: float) -> tuple[np.ndarray, tuple]:
    """The parameters of agent i's round check against the plans published now (``coord.plans``):
    the tube of both agents over the applied interval, margin eps after it (the rows after it are
    not checked), the unseen-agent guard if its solve held it. Returns ``(p, (q, b_out, b_in))``."""
    ocp = coord.ocps[i]
    h = coord.scenario.sampling_time
    q, bo, bi, _, _ = coord._slot_data(i, positions, t, coord.plans, tube_until=h)
    c0 = np.where(ocp.point_times <= h + 1e-9, coord.c[i], 0.0)
    guard = bool(coord.last_info[coord._names[i]].get("unseen_guard", False))
    delta = float(coord.delta[i]) if guard else FAR
    p = ocp.params(x, coord.reference(i, x, t), q, bo, bi, c0, delta, None)
    return p, (q, bo, bi)


def evaluate(ocp: AgentOCP, name: str, inputs: np.ndarray, p: np.ndarray) -> Candidate:
    """``inputs`` ``(K, m)`` under the round's check with parameters ``p``."""
    applied, input_rows, collision = check_rows(ocp)
    inputs = np.asarray(inputs, dtype=float)
    if inputs.shape != (ocp.K, ocp.nu) or not np.all(np.isfinite(inputs)):
        return Candidate(name, inputs, np.inf, -np.inf, -np.inf)
    g = ocp.constraint_values(inputs, p)
    ga, gi = g[applied], g[input_rows]
    violation = float(np.sum(np.maximum(-ga - APPLIED_TOL, 0.0)) + np.sum(np.maximum(-gi - APPLIED_TOL, 0.0)))
    margin = float(min(ga.min(initial=np.inf), gi.min(initial=np.inf)))
    coll = float(ga[collision].min(initial=np.inf))
    return Candidate(name, inputs, violation, margin, coll)


def rank_key(c: Candidate) -> tuple[float, float, float]:
    """Order of candidates when none passes (larger is better): the worst collision row while any is
    violated (a collision row is never traded for connectivity), then the worst row of all, then the
    smaller summed violation."""
    return (min(c.collision_margin, 0.0), c.margin, -c.violation)


def _shift(inputs: np.ndarray, periods: int) -> np.ndarray:
    """``inputs`` ``(K, m)`` shifted by ``periods`` intervals, completed with a stop."""
    K = len(inputs)
    out = np.zeros_like(inputs)
    k = max(int(periods), 0)
    if k < K:
        out[: K - k] = inputs[k:]
    return out


def candidates(coord: Any, i: int, x: np.ndarray, t: float, slots: tuple, proposed: dict[str, np.ndarray] | None,
               saved: tuple[list[np.ndarray], dict[int, np.ndarray]] | None) -> list[tuple[str, np.ndarray]]:
    """Agent i's candidate plans in the order of preference (see the module docstring)."""
    ocp = coord.ocps[i]
    K, m = ocp.K, ocp.nu
    h = coord.scenario.sampling_time
    name = coord._names[i]
    out: list[tuple[str, np.ndarray]] = [("applied", coord.plans[i].inputs)]
    last = coord.__dict__.get("_certified_plans", {}).get(i)
    if last is not None:
        t_c, u_c = last
        periods = int(round((t - t_c) / h))
        if 0 < periods < K:
            out.append(("certified_tail", _shift(u_c, periods)))
    prev = None if saved is None else saved[1].get(i)
    if prev is not None:
        out.append(("previous_plan", prev))
    out.append(("stop", np.zeros((K, m))))
    if proposed is not None and name in proposed:
        u = np.asarray(proposed[name], dtype=float)
        bound = coord.scenario.agents[i].input_bound
        nrm = float(np.linalg.norm(u))
        u0 = u * (bound / nrm) if nrm > bound else u
        tails = []
        own = coord.__dict__.get("_proposed_tails", {}).get(i)
        if own is not None:
            tails.append(own)
        tails.append(np.zeros((K - 1, m)))
        if prev is not None:
            tails.append(prev[1:])
        out += [("proposal", np.vstack([u0[None], tail])) for tail in tails]
    for label, u in coord.__dict__.get("_round_iterates", {}).get(i, []):
        out.append((label, u))
    q, bo, bi = slots
    out += [(b.name, b.inputs) for b in coord._backups(i, x, q, bo, bi) if b.name != "stop"]
    return out


def _plan_of(coord: Any, i: int, x: np.ndarray, t: float, inputs: np.ndarray) -> Plan:
    """Agent i's plan for ``inputs`` from its state ``x`` at ``t`` (no side effects)."""
    ocp = coord.ocps[i]
    pts, nodes = ocp.trajectory(x, inputs)
    return Plan(times=np.concatenate([[t], t + ocp.point_times]), positions=np.vstack([x[: coord.n], pts]),
                inputs=np.array(inputs, dtype=float), nodes=nodes)


def _replace(coord: Any, i: int, x: np.ndarray, t: float, chosen: Candidate, actions: dict[str, np.ndarray]) -> None:
    """Publish ``chosen`` as agent i's plan and applied input (warm starts, report and counts as the chain's)."""
    names = coord._names
    ocp = coord.ocps[i]
    inputs = chosen.inputs
    coord.plans[i] = _plan_of(coord, i, x, t, inputs)
    coord.warm[i] = np.vstack([inputs[1:], inputs[-1:]])
    coord._prev_inputs[i] = np.vstack([inputs[1:], np.zeros((1, ocp.nu))])
    actions[names[i]] = inputs[0].copy()
    info = coord.last_info[names[i]]
    old = info["applied_plan"]
    coord.sources[old] = coord.sources.get(old, 0) - 1
    if not coord.sources[old]:
        del coord.sources[old]
    new = f"certify:{chosen.name}"
    coord.sources[new] = coord.sources.get(new, 0) + 1
    info["applied_plan"] = new
    info["checked"] = False  # a replacement is checked over the applied interval, not over the horizon
    if "applied" in info:  # the safety filter's report
        u = inputs[0]
        prop = np.asarray(info["proposed"], dtype=float)
        bound = coord.scenario.agents[i].input_bound
        tol = coord.config.intervention_tol * bound
        nrm = float(np.linalg.norm(prop))
        ball = prop * (bound / nrm) if nrm > bound * (1 + 1e-9) else prop
        info["applied"] = u.copy()
        info["correction"] = float(np.linalg.norm(u - prop))
        info["intervened"] = info["correction"] > tol
        info["_beyond_ball"] = float(np.linalg.norm(u - ball)) > tol
        info["pass_through"] = info["held_first_input"] = False
    coord.certify_replacements += 1


def _nearest(coord: Any, i: int, passing: list[Candidate], proposed: dict[str, np.ndarray] | None) -> Candidate:
    """The passing candidate whose first input is nearest the intended one (the proposal, else the chain's)."""
    name = coord._names[i]
    intent = (np.asarray(proposed[name], dtype=float) if proposed is not None and name in proposed
              else coord.plans[i].inputs[0])
    return min(passing, key=lambda c: float(np.linalg.norm(c.inputs[0] - intent)))


#: iterations of the joint escape's sequential linear programme (each: a linearisation of every member's
#: rows, one LP, the exact check of every member)
JOINT_ITERATIONS = 8

#: at most this many agents in one joint escape (the blocked agent, the agents in its problem, then theirs)
JOINT_MEMBERS = 24

#: the joint escape's row target (m^2): each linearised row is asked to hold by this much, so that the exact
#: rows hold despite their curvature between linearisations
JOINT_TARGET = 1e-5


def _rows_of(coord: Any, k: int, inputs: np.ndarray, states: list[np.ndarray], positions: np.ndarray,
             t: float) -> np.ndarray:
    """Agent k's rows of the round's check (applied interval, then input ball) for ``inputs`` against the
    plans published now."""
    ocp = coord.ocps[k]
    applied, input_rows, _ = check_rows(ocp)
    p, _ = round_params(coord, k, states[k], positions, t)
    g = ocp.constraint_values(inputs, p)
    return np.concatenate([g[applied], g[input_rows]])


def joint_escape(coord: Any, members: list[int], blocked: set[int], states: list[np.ndarray],
                 positions: np.ndarray, t: float) -> dict[int, Candidate] | None:
    """First inputs for ``members`` together (each followed by its own plan's tail, a stop for the
    ``blocked`` ones) with which *every* member passes the round's check against the plans published
    then, or ``None`` (the plans are left as they were).

    The cheap candidates are one agent's: when an agent is stretched between neighbours (a chain at its
    keep-in bounds, pushed apart by the disturbance at ``2 w~`` per pair against a pair tube that grows
    as fast), no input of its own meets both rows, and a neighbour's own cheap escapes (stop, move away)
    do not make the chain contract either. Here the members' first inputs are found at once: a
    sequential linear programme on the exact rows of the check (each member's applied-interval rows
    and input ball; the rows against the members' plans depend on their inputs too), each iteration a
    finite-difference linearisation around the current inputs, an LP (HiGHS) that asks every row to hold
    by ``JOINT_TARGET`` with elastic slacks (so it is always feasible and drives the summed violation
    down) and a trust region, the least L1 change of the certified members' first inputs (10x the weight
    of the blocked ones'), and then the exact check of every member. Accepted only if every member passes."""
    saved = {k: coord.plans[k] for k in members}
    base = {}
    for k in members:
        u = coord.plans[k].inputs.copy()
        if k in blocked:
            u[1:] = 0.0
        base[k] = u
    m = [coord.ocps[k].nu for k in members]
    if len(set(m)) != 1:
        return None
    nu = m[0]
    nv = len(members) * nu
    U = np.array([coord.plans[k].inputs[0] for k in members], dtype=float)
    ref = U.copy()
    weights = np.repeat([1.0 if k in blocked else 10.0 for k in members], nu)
    bound = np.array([coord.scenario.agents[k].input_bound for k in members])
    radius = 0.25 * float(bound.max())
    fd = 1e-6 * float(bound.max())
    names = coord._names
    index = {a: k for k, a in enumerate(names)}
    at = {k: r for r, k in enumerate(members)}
    # whose rows a member's input moves: its own and those of the members that hold it in their problem
    seen_by = {k: [k] for k in members}
    for k in members:
        for a in coord.last_info[names[k]].get("in_problem", ()):
            j = index.get(a)
            if j in at and j != k:
                seen_by[j].append(k)

    def publish(r: int, u: np.ndarray) -> np.ndarray:
        k = members[r]
        inputs = base[k].copy()
        inputs[0] = u
        coord.plans[k] = _plan_of(coord, k, states[k], t, inputs)
        return inputs

    def all_rows(U: np.ndarray) -> list[np.ndarray]:
        inputs = [publish(r, U[r]) for r in range(len(members))]
        return [_rows_of(coord, k, inputs[r], states, positions, t) for r, k in enumerate(members)]

    def slp(U: np.ndarray) -> dict[int, Candidate] | None:
        for _ in range(JOINT_ITERATIONS + 1):
            rows = all_rows(U)
            g = np.concatenate(rows)
            if np.all(g >= -APPLIED_TOL):
                return passed(g)
            if _ == JOINT_ITERATIONS:
                return None
            starts = np.concatenate([[0], np.cumsum([len(x) for x in rows])])
            J = np.zeros((len(g), nv))
            for r, k in enumerate(members):
                for c in range(nu):
                    u = U[r].copy()
                    u[c] += fd
                    publish(r, u)
                    for k2 in seen_by[k]:
                        r2 = at[k2]
                        inputs = coord.plans[k2].inputs
                        J[starts[r2]:starts[r2 + 1], r * nu + c] = (
                            _rows_of(coord, k2, inputs, states, positions, t) - rows[r2]) / fd
                publish(r, U[r])
            # variables: d (nv, the change of U), a (nv, |U + d - ref|), s (rows, elastic slack)
            nr = len(g)
            cost = np.concatenate([np.zeros(nv), weights, np.full(nr, 1e4)])
            # -J d - s <= g - target ; d - a <= ref - U ; -d - a <= U - ref
            eye = np.eye(nv)
            A = np.vstack([np.hstack([-J, np.zeros((nr, nv)), -np.eye(nr)]),
                           np.hstack([eye, -eye, np.zeros((nv, nr))]),
                           np.hstack([-eye, -eye, np.zeros((nv, nr))])])
            flat_ref, flat_u = ref.reshape(-1), U.reshape(-1)
            res = linprog(cost, A_ub=A, b_ub=np.concatenate([g - JOINT_TARGET, flat_ref - flat_u, flat_u - flat_ref]),
                          bounds=[(-radius, radius)] * nv + [(0, None)] * (nv + nr), method="highs")
            if res.status != 0 or res.x is None:
                return None
            step = res.x[:nv].reshape(U.shape)
            if float(np.abs(step).max()) < 1e-12:
                return None
            U = U + step
            # the input ball (a row of the check too): shrink radially what the linearisation overshot
            nrm = np.linalg.norm(U, axis=1)
            over = nrm > bound * (1 - 1e-9)
            U[over] *= (bound[over] * (1 - 1e-9) / nrm[over])[:, None]
        return None

    def passed(g: np.ndarray) -> dict[int, Candidate]:
        return {k: Candidate("joint_escape", coord.plans[k].inputs.copy(), 0.0, float(g.min()), 0.0) for k in members}

    def contraction() -> np.ndarray | None:
        # single integrators: every member toward the members' centroid at the rate lambda that closes every
        # keep-in pair at its pair tube (lambda (R_ij - eps) s >= c_i(s) + c_j(s) over the applied interval)
        for k in members:
            dyn = coord.scenario.agents[k].dynamics
            if dyn.angle_indices or not (dyn.input_dim == dyn.position_dim == dyn.state_dim):
                return None
        h = coord.scenario.sampling_time
        rate = {}
        for k in members:
            ocp = coord.ocps[k]
            nf = ocp.n_first
            c0 = np.where(ocp.point_times <= h + 1e-9, coord.c[k], 0.0)
            tube = ocp.own_tube(np.zeros((ocp.K, ocp.nu)), c0)[:nf]
            rate[k] = float(np.max(tube / ocp.point_times[:nf]))
        keep_in = coord.cs.bounds(coord.scenario.margin)[Spec.NEIGHBOURS]
        mask = coord.cs.neighbour_mask
        lam = max([(rate[k] + rate[j]) / keep_in[k] for k in members for j in members if mask[k, j]], default=0.0)
        if lam <= 0.0:
            return None
        pos = np.array([positions[k] for k in members])
        return -1.05 * lam * (pos - pos.mean(axis=0))

    try:
        out = slp(U)
        if out is None:
            Uc = contraction()
            if Uc is not None and np.all(np.linalg.norm(Uc, axis=1) <= bound * (1 - 1e-9)):
                g = np.concatenate(all_rows(Uc))
                if np.all(g >= -APPLIED_TOL):
                    out = passed(g)
        return out
    finally:
        for k in members:
            coord.plans[k] = saved[k]


def _joint(coord: Any, i: int, states: list[np.ndarray], positions: np.ndarray, t: float,
           result: dict[int, Candidate | None], actions: dict[str, np.ndarray], requeue: Any) -> bool:
    """Agent i is blocked (no candidate of its own passes, no neighbour's cheap escape helps): the joint
    escape (:func:`joint_escape`) of i and the agents in its problem, then of those and the agents in
    theirs. On success every changed member's plan is published (``certify:joint_escape``), every member
    is checked again against the final plans (``result``) and the agents that planned against a changed
    member are queued again."""
    names = coord._names
    index = {a: k for k, a in enumerate(names)}

    def ring(group: list[int]) -> list[int]:
        out = list(group)
        for k in group:
            for a in coord.last_info[names[k]].get("in_problem", ()):
                j = index.get(a)
                if j is not None and j not in out and coord.plans[j] is not None:
                    out.append(j)
        return out

    one = ring([i])[:JOINT_MEMBERS]
    tried: list[list[int]] = []
    for members in (one, ring(one)[:JOINT_MEMBERS]):
        if len(members) < 2 or members in tried:
            continue
        tried.append(members)
        blocked = {i}
        for k in members:
            p, _ = round_params(coord, k, states[k], positions, t)
            if not evaluate(coord.ocps[k], "applied", coord.plans[k].inputs, p).passes:
                blocked.add(k)
        joint = joint_escape(coord, members, blocked, states, positions, t)
        if joint is None:
            continue
        changed = [k for k in members if not np.array_equal(joint[k].inputs, coord.plans[k].inputs)]
        for k in changed:
            _replace(coord, k, states[k], t, joint[k], actions)
        for k in members:
            p, _ = round_params(coord, k, states[k], positions, t)
            result[k] = evaluate(coord.ocps[k], "joint_escape", coord.plans[k].inputs, p)
        for k in changed:
            requeue(k)
        return True
    return False


#: cheap escapes a certified neighbour may take so that a blocked agent finds a certified input
YIELD_CANDIDATES = ("stop", "move_away", "previous_plan", "certified_tail")


def certify_round(coord: Any, state: np.ndarray, t: float | None, proposed: dict[str, np.ndarray] | None,
                  actions: dict[str, np.ndarray], saved: tuple[list[np.ndarray], dict[int, np.ndarray]] | None,
                  todo: list[int]) -> None:
    """Certify every agent's applied input against the round's final plans (see the module
    docstring). ``todo``: the agents to check numerically (the others are certified by the round);
    ``actions``, ``coord.plans`` and ``coord.last_info`` are updated in place."""
    if t is None:
        t = float(np.asarray(state)[-1])
    states = coord.split_state(state)
    positions = np.array([x[: coord.n] for x in states])
    names = coord._names
    index = {a: k for k, a in enumerate(names)}
    N = len(names)
    # everyone starts certified by the round; the ones in todo are decided below
    result: dict[int, Candidate | None] = dict.fromkeys(range(N))
    # the chain's leftovers first (highest fallback level): an agent on a checked solve is not pushed
    # aside for a neighbour's unchecked plan when that plan itself can be replaced
    queue = sorted(dict.fromkeys(int(i) for i in todo),
                   key=lambda i: (-int(coord.last_info[names[i]].get("fallback_level", 0)), i))
    replacements = 0
    checks = [0]

    def scored(i: int, labels: tuple[str, ...] | None = None) -> list[Candidate]:
        p, slots = round_params(coord, i, states[i], positions, t)
        out = [evaluate(coord.ocps[i], label, u, p) for label, u in candidates(coord, i, states[i], t, slots,
                                                                                 proposed, saved)
               if labels is None or label in labels]
        checks[0] += len(out)
        return out

    def requeue(i: int) -> None:
        for j in range(N):
            if j != i and j not in queue and names[i] in coord.last_info[names[j]].get("in_problem", ()):
                queue.append(j)

    while queue:
        i = queue.pop(0)
        if coord.plans[i] is None:
            continue
        ocp = coord.ocps[i]
        p, _ = round_params(coord, i, states[i], positions, t)
        cur = evaluate(ocp, "applied", coord.plans[i].inputs, p)
        checks[0] += 1
        if cur.passes or replacements >= 2 * N:
            result[i] = cur
            continue
        cands = scored(i)[1:]
        passing = [c for c in cands if c.passes]
        if not passing:
            # blocked: a neighbour whose input is certified may take a cheap escape that passes its own
            # check, if that gives this agent a certified input (both are then checked again)
            for j in [index[a] for a in coord.last_info[names[i]].get("in_problem", ()) if a in index]:
                if coord.plans[j] is None or (result[j] is not None and not result[j].passes):
                    continue
                old_plan = coord.plans[j]
                for cj in [c for c in scored(j, YIELD_CANDIDATES) if c.passes][:6]:
                    coord.plans[j] = _plan_of(coord, j, states[j], t, cj.inputs)
                    ok = [c for c in scored(i) if c.passes]
                    coord.plans[j] = old_plan
                    if ok:
                        _replace(coord, j, states[j], t, cj, actions)
                        replacements += 1
                        result[j] = cj
                        requeue(j)
                        passing = ok
                        break
                if passing:
                    break
        if not passing and _joint(coord, i, states, positions, t, result, actions, requeue):
            replacements += 1
            continue
        if passing:
            chosen = _nearest(coord, i, passing, proposed)
        else:
            best = max(cands, key=rank_key, default=None)
            chosen = cur if best is None or rank_key(cur) >= rank_key(best) else best
        result[i] = chosen
        if chosen.name == "applied":
            continue
        # publish the replacement; the agents that planned against i's plan are checked again
        replacements += 1
        _replace(coord, i, states[i], t, chosen, actions)
        requeue(i)
    coord.certify_checks += checks[0]
    certified_plans = coord.__dict__.setdefault("_certified_plans", {})
    for i in range(N):
        info = coord.last_info[names[i]]
        c = result[i]
        ok = c is None or c.passes
        info["certified"] = ok
        info["no_certified_input"] = not ok
        if c is not None:
            info["applied_violation"] = c.violation
        else:
            info.setdefault("applied_violation", 0.0)
        if ok and coord.plans[i] is not None:
            certified_plans[i] = (float(t), coord.plans[i].inputs.copy())
        else:
            coord.uncertified_inputs += 1
    coord.__dict__["_round_iterates"] = {}


def note_iterate(coord: Any, i: int, label: str, inputs: np.ndarray, keep: int = 4) -> None:
    """Remember an iterate of agent i's solvers in this round (a candidate of :func:`certify_round`,
    checked there even if its solver reported a failure); the last ``keep`` per agent."""
    inputs = np.asarray(inputs, dtype=float)
    if not np.all(np.isfinite(inputs)):
        return
    lst = coord.__dict__.setdefault("_round_iterates", {}).setdefault(i, [])
    lst.append((label, inputs.copy()))
    del lst[:-keep]
