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
If none does, the candidate with the best worst-case margin under the check is applied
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

from dnmpc_gym.controllers.exchange import Plan
from dnmpc_gym.controllers.ocp import FAR, AgentOCP
from dnmpc_gym.controllers.recovery import APPLIED_TOL, COLLISION_KINDS, SOFT_KINDS

__all__ = ["Candidate", "check_rows", "certify_round", "note_iterate", "round_params", "rank_key"]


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
