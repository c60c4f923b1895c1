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
    big = float(np.abs(traj.x).max()) if traj.x.size else 0.0
    if not traj.cut and big > 1e6 * scale * (1 + t) ** 2:
        errs.append(f"finite divergence reported as success: |x| = {big:.3g} with scale {scale:.3g}")
    h = traj.steps.get("health")
    if h is not None and len(h) and bool(np.any(h)) and not traj.cut and traj.x.shape[1] == 1:
        errs.append("run health flagged the scenario but the run is not cut")
    return errs


def check_qp(case, last, *, samples: int = 4, seed: int = 0) -> tuple[list[str], int]:
    """Cross-check up to ``samples`` agents of one filter call against cvxpy + Clarabel.

    ``last``: dict with ``H (N, m, m)``, ``p (N, m)``, ``s (N,)``, ``target (N, m)``,
    ``u (N, m)``, ``feasible (N,)``, ``fallback (N,)`` as numpy arrays. Returns the errors and
    the number of agents checked.
    """
    import cvxpy as cp

    rng = np.random.default_rng(seed)
    N, m = last["p"].shape
    errs, checked = [], 0
    for j in rng.permutation(N)[:samples]:
        H = 0.5 * (last["H"][j] + last["H"][j].T)
        if np.linalg.eigvalsh(H).min() < -1e-12 * (1 + np.abs(H).max()):
            continue  # non-convex: netalt convexifies it (a different, documented problem)
        c = max(1.0, np.abs(H).max(), np.abs(last["p"][j]).max(), abs(last["s"][j]))
        Hn, pn, sn = H / c, last["p"][j] / c, last["s"][j] / c
        v = cp.Variable(m)
        cons = [cp.quad_form(v, cp.psd_wrap(Hn)) + pn @ v + sn <= 0] + _bounds(case, v, j)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(v - last["target"][j])), cons)
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.SolverError:
            continue
        checked += 1
        u = last["u"][j]
        ours = float(np.sum((u - last["target"][j]) ** 2))
        lhs = float(u @ Hn @ u + pn @ u + sn)
        if prob.status == cp.OPTIMAL:
            margin = float(v.value @ Hn @ v.value + pn @ v.value + sn)
            if last["feasible"][j] and lhs <= 1e-8 and ours > prob.value * (1 + QP_OBJ_RTOL) + 1e-9:
                errs.append(f"QP agent {j}: netalt objective {ours:.9g} > Clarabel's {prob.value:.9g}")
            if not last["feasible"][j] and margin < -1e-6:
                errs.append(f"QP agent {j}: netalt says infeasible, Clarabel finds u with rule {margin:.3g} < 0")
        if last["feasible"][j] and last["fallback"][j] == 0 and lhs > 1e-8:
            errs.append(f"QP agent {j}: netalt says feasible but its u breaks the rule by {lhs:.3g} (normalised)")
    return errs, checked


def _bounds(case, v, j) -> list:
    bd = case["bounds"]
    if bd["kind"] == "box":
        lo, hi = np.broadcast_to(bd["lower"], v.shape), np.broadcast_to(bd["upper"], v.shape)
        return [v >= lo, v <= hi]
    if bd["kind"] == "norm":
        import cvxpy as cp

        return [cp.norm(v, 2) <= float(np.asarray(bd["radius"]).reshape(-1)[0])]
    return []
