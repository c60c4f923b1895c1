"""Second-campaign invariants of ``scripts/fuzz.py`` (issue 12), kept apart from the generator.

* **no finite divergence reported as success**: an uncut run stays within ``1e6 (1 + t)^2``
  times its own scale ``1 + max(|x0|, |goals|)`` (independent of, and far looser than, the
  run-health monitor's own limits), and a scenario the monitor flagged is cut;
* **QP answers against an independent solver** on sampled agents of the last step: the rule's
  QP ``min |u - target|^2 s.t. u^T H u + p.u + s <= 0, u in U`` solved by cvxpy + Clarabel;
  netalt's answer must be as good (objective within ``1e-6`` relative) where both say
  feasible, and netalt must not call infeasible a problem Clarabel solves with margin.

Hook for the CLI / TOML fuzz (engineer "spec"): :data:`EXTRA_CHECKS` is a list of functions
``(case, filt, traj) -> list[str]`` that ``run_case`` calls after these.
"""
from __future__ import annotations

import numpy as np

#: extra invariants ``(case, filt, traj) -> list of error strings``; appended to by other campaigns
EXTRA_CHECKS: list = []

QP_OBJ_RTOL = 1e-6


def check_divergence(case, traj) -> list[str]:
    """An uncut run whose states left ``1e6 (1 + t)^2`` times its scale is a silent divergence."""
    errs = []
    x0 = np.asarray(traj.x[0])
    scale = 1.0 + max(float(np.abs(x0).max()), float(np.abs(traj.goals).max()) if traj.goals is not None else 0.0)
    t = float(traj.t[-1] - traj.t[0])
    # A scenario the health monitor ended in a batch is reported (meta["scenario_cuts"]) and keeps
    # its flagged step as evidence: only the scenarios still running can diverge silently.
    ended = {int(b) for b in (traj.meta or {}).get("scenario_cuts", {})}
    live = [b for b in range(traj.x.shape[1]) if b not in ended]
    xs = np.asarray(traj.x)[:, live]
    big = float(np.abs(xs).max()) if xs.size else 0.0
    if not traj.cut and big > 1e6 * scale * (1 + t) ** 2:
        errs.append(f"finite divergence reported as success: |x| = {big:.3g} with scale {scale:.3g}")
    h = traj.steps.get("health")
    if h is not None and len(h) and bool(np.any(h)) and not traj.cut and traj.x.shape[1] == 1:
        errs.append("run health flagged the scenario but the run is not cut")
    return errs


def check_qp(case, last, *, samples: int = 4, seed: int = 0) -> tuple[list[str], int]:
    """Cross-check up to ``samples`` agents of one filter call against cvxpy + Clarabel.

    ``last``: dict with ``H (N, m, m)``, ``p (N, m)``, ``s (N,)``, ``target (N, m)``,
    ``u (N, m)``, ``feasible (N,)``, ``fallback (N,)``, optionally ``c (N, m)`` (the induced
    command where ``U`` bounds ``u + c``) as numpy arrays. Returns the errors and
    the number of agents checked.

    Clarabel's point is not trusted as it comes (it may sit ``1e-8`` outside the constraints
    and so beat a correct answer): it is projected onto ``U`` exactly and, where it still
    breaks the rule, pulled back towards netalt's answer until it meets it. A mismatch is
    reported only with such a certified feasible point.
    """
    rng = np.random.default_rng(seed)
    N, m = last["p"].shape
    errs, checked = [], 0
    for j in rng.permutation(N)[:samples]:
        H = 0.5 * (last["H"][j] + last["H"][j].T)
        if np.linalg.eigvalsh(H).min() < -1e-12 * (1 + np.abs(H).max()):
            continue  # non-convex: netalt convexifies it (a different, documented problem)
        k = max(1.0, np.abs(H).max(), np.abs(last["p"][j]).max(), abs(last["s"][j]))
        qp = dict(H=H / k, p=last["p"][j] / k, s=last["s"][j] / k, t=last["target"][j], c=c_j(last, j, m),
                  case=case, j=j)
        status, w = _clarabel(qp)
        if status is None:
            continue
        checked += 1
        u, feas, fb = last["u"][j], bool(last["feasible"][j]), int(last["fallback"][j])
        if w is None:  # Clarabel: infeasible; netalt's own claim is still checked
            w = u
        errs += [f"QP agent {j}: {e}" for e in _compare(qp, u, feas, fb, w)]
    return errs, checked


def _rule(qp, u) -> float:
    return float(u @ qp["H"] @ u + qp["p"] @ u + qp["s"])


def _clarabel(qp):
    """Clarabel's status (``None``: no answer) and minimiser (``None`` unless optimal),
    projected onto ``U`` exactly."""
    import cvxpy as cp

    m = qp["t"].shape[0]
    v = cp.Variable(m)
    # U bounds the command u + c (c = u_N in command mode, 0 otherwise), the rule bounds u.
    cons = [cp.quad_form(v, cp.psd_wrap(qp["H"])) + qp["p"] @ v + qp["s"] <= 0] + _bounds(qp["case"], v + qp["c"], qp["j"])
    prob = cp.Problem(cp.Minimize(cp.sum_squares(v - qp["t"])), cons)
    try:
        prob.solve(solver=cp.CLARABEL)
    except cp.SolverError:
        return None, None
    if prob.status == cp.OPTIMAL and v.value is not None:
        return prob.status, project_u(qp, np.asarray(v.value, dtype=float))
    return (prob.status, None) if prob.status == cp.INFEASIBLE else (None, None)


def project_u(qp, u):
    """The nearest ``u`` with ``u + c`` in ``U`` (exact: clip to the box, scale into the ball)."""
    bd, n, j = qp["case"]["bounds"], qp["case"]["n"], qp["j"]
    v = u + qp["c"]
    if bd["kind"] == "box":
        v = np.clip(v, _row(bd["lower"], n, j, v.size), _row(bd["upper"], n, j, v.size))
    elif bd["kind"] == "norm":
        r = float(_row(bd["radius"], n, j, 1)[0])
        nv = float(np.linalg.norm(v))
        v = v * (r / nv) if nv > r else v
    return v - qp["c"]


def _compare(qp, u, feasible: bool, fallback: int, w) -> list[str]:
    """netalt's ``u`` against Clarabel's projected point ``w``."""
    errs, t = [], qp["t"]
    ours, lhs = float(np.sum((u - t) ** 2)), _rule(qp, u)
    if feasible and fallback == 0 and lhs > 1e-8:
        errs.append(f"netalt says feasible but its u breaks the rule by {lhs:.3g} (normalised)")
    if not feasible and _rule(qp, w) < -1e-6:
        errs.append(f"netalt says infeasible, Clarabel finds u in U with rule {_rule(qp, w):.3g} < 0")
    if feasible and lhs <= 1e-8:
        lo, hi = 0.0, 1.0  # largest step from u towards w that meets the rule (both in the convex U)
        if _rule(qp, w) > max(lhs, 0.0):
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if _rule(qp, u + mid * (w - u)) <= max(lhs, 0.0) else (lo, mid)
            hi = lo
        better = float(np.sum((u + hi * (w - u) - t) ** 2))
        if ours > better * (1 + QP_OBJ_RTOL) + 1e-12:
            errs.append(f"netalt objective {ours:.9g} > {better:.9g} at a certified feasible point (Clarabel's)")
    return errs


def c_j(last, j, m):
    """Agent ``j``'s induced command ``u_N`` where U bounds the command (zeros otherwise)."""
    return last["c"][j] if "c" in last else np.zeros(m)


def _row(a, n: int, j: int, width: int):
    """Agent ``j``'s row of a bound (``j`` indexes ``B * n``; per-agent bounds are ``(n, width)``)."""
    a = np.asarray(a, dtype=float)
    if a.size == width:  # shared, or the one kept agent's own row ((1, width): per agent, n = 1)
        return a.reshape(width)
    return a.reshape(-1, width)[j % n] if a.size == n * width else np.broadcast_to(a, (width,))


def _bounds(case, v, j) -> list:
    """Agent ``j``'s input set as cvxpy constraints on ``v``."""
    import cvxpy as cp

    bd, n, m = case["bounds"], case["n"], v.shape[0]
    if bd["kind"] == "box":
        return [v >= _row(bd["lower"], n, j, m), v <= _row(bd["upper"], n, j, m)]
    if bd["kind"] == "norm":
        return [cp.norm(v, 2) <= float(_row(bd["radius"], n, j, 1)[0])]
    return []
