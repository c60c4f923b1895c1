"""Campaign: netalt.qp against independent solvers on random per-agent problems.

Run:  OMP_NUM_THREADS=1 .venv/bin/python scripts/qp_campaign.py --problems 10000 [--seed 0]
      [--solver auto] [--batch 250]

Every problem: m in 1..6, H PSD / rank-deficient / indefinite / h I / 0 / negative, bounds
none / box / norm, 0-3 extra rows, |p| and |s| from 1e-6 to 1e12, |u_t| from 1e-3 to 1e3; each
batch mixes all of them. An agent with an indefinite H that the solver answers on the ORIGINAL
rule (``convexified`` False) is judged against the original problem: the S-lemma SDP of the
rule alone (cvxpy + Clarabel; its value bounds the whole problem's optimum from below, so an
answer in U ∩ rows at that value is optimal; not for answers on a face of the box, which are
not the rule's own optimum, nor on the sphere of a norm bound) and multistart SLSQP on the whole original problem (an upper
bound: no feasible point of it may beat the answer); its feasibility with H as given. Every other agent: the reference is cvxpy + Clarabel on the convexified problem (the
problem docs/solvers.md says is solved there), refined by SLSQP from Clarabel's point; infeasible
verdicts are checked against Clarabel's, and infeasible answers against the reference minimum
of the violation (Clarabel on ``min rule`` over U ∩ rows, within the documented trust ball when
U is unbounded). Batch independence: every batch is solved again reversed and in chunks of 7
(``--qpth-batch``: the same for ``solver='qpth'``, counted in ``batch_dependent_qpth``).
Prints the counts; exit status 1 if any criterion fails.
"""
from __future__ import annotations

import argparse
import sys
import time

import numpy as np
import torch

import netalt.qp as Q
from netalt.qp._scale import TRUST_FACTOR
from qp_exact_reference import exact_optimum

SUB_TOL = 1e-8  # relative suboptimality allowed
SDP_TOL = 1e-6  # relative accuracy of Clarabel's S-lemma SDP value (a lower bound)
FEAS_TOL = 1e-9  # relative feasibility of a reference point


def random_problem(rng, N, m, kind, k):
    """One batch of N agents of input dimension m (numpy arrays)."""
    H = np.zeros((N, m, m))
    for i in range(N):
        t = rng.integers(6)
        M = rng.normal(size=(m, m))
        if t == 0:  # PSD full rank
            H[i] = M @ M.T / m
        elif t == 1:  # PSD rank one (the unicycle case)
            v = rng.normal(size=m)
            H[i] = np.outer(v, v)
        elif t == 2:  # indefinite
            H[i] = (M + M.T) / 2
        elif t == 3:
            H[i] = rng.uniform(0, 2) * np.eye(m)
        elif t == 4:
            H[i] = 0.0
        else:  # negative semidefinite
            H[i] = -M @ M.T / m
        H[i] *= 10.0 ** rng.uniform(-6, 6) if rng.random() < 0.3 else 1.0
    p = rng.normal(size=(N, m)) * (10.0 ** rng.uniform(-6, 12, size=(N, 1)))
    s = rng.normal(size=N) * 10.0 ** rng.uniform(-6, 12, size=N)
    u0 = rng.normal(size=(N, m)) * 10.0 ** rng.uniform(-3, 3, size=(N, 1))
    b = dict(kind=kind)
    if kind == "box":
        sc = 10.0 ** rng.uniform(-2, 2, size=(N, 1))
        b.update(lower=-rng.uniform(0.1, 2, size=(N, m)) * sc, upper=rng.uniform(0.1, 2, size=(N, m)) * sc)
    elif kind == "norm":
        b.update(radius=rng.uniform(0.1, 2, size=N) * 10.0 ** rng.uniform(-2, 2, size=N))
    A = bb = None
    if k:
        A = rng.normal(size=(N, k, m))
        # rows through a random point of U (so U ∩ rows is not empty), shifted outward
        x = rng.normal(size=(N, m)) * 0.3
        if kind == "box":
            x = np.clip(x, b["lower"], b["upper"])
        elif kind == "norm":
            x = x * np.minimum(1, b["radius"] / np.maximum(np.linalg.norm(x, axis=1), 1e-300))[:, None]
        bb = np.einsum("nkm,nm->nk", A, x) + rng.uniform(0, 1, size=(N, k))
    return H, p, s, u0, b, A, bb


def _bounds(b, N):
    kw = {key: torch.tensor(v) for key, v in b.items() if key != "kind"}
    return Q.InputBounds(b["kind"], **kw)


def _psd(H):
    ev, V = np.linalg.eigh(H)
    sc = max(np.abs(ev).max(), 1e-300)
    ev = np.where(ev < -1e-13 * (1 + np.abs(H).max()), 0.0, ev)
    ev = np.clip(ev, 0, None)
    return V, ev, sc


def reference(Hi, pi, si, ui, b, i, Ai, bi, objective="distance", trust=None):
    """cvxpy + Clarabel on the convexified problem (rule normalised by its largest
    coefficient, a plain conditioning step). ``objective='violation'``: min rule over U ∩ rows.
    Returns (x or None, status)."""
    import cvxpy as cp

    m = ui.size
    V, ev, _ = _psd(Hi)
    c = max(np.abs(Hi).max(), np.abs(pi).max(), abs(si), 1e-300)
    L = V * np.sqrt(ev / c)
    u = cp.Variable(m)
    rule = cp.sum_squares(L.T @ u) + (pi / c) @ u + si / c
    cons = []
    if b["kind"] == "box":
        cons += [u >= b["lower"][i], u <= b["upper"][i]]
    elif b["kind"] == "norm":
        cons += [cp.norm(u) <= b["radius"][i]]
    if Ai is not None:
        cons += [Ai @ u <= bi]
    if trust is not None:
        cons += [cp.norm(u - ui) <= trust]
    if objective == "distance":
        pr = cp.Problem(cp.Minimize(cp.sum_squares(u - ui) / max(1.0, float(ui @ ui))), cons + [rule <= 0])
    else:
        pr = cp.Problem(cp.Minimize(rule), cons)
    try:
        pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=400)
    except Exception as exc:  # noqa: BLE001 - a reference failure is counted, not fatal
        return None, f"error {type(exc).__name__}"
    if u.value is None:
        return None, pr.status
    return np.asarray(u.value), pr.status


def conv_rule(Hi, pi, si, x):
    V, ev, _ = _psd(Hi)
    y = V.T @ x
    terms = np.abs(ev) @ (y * y) + np.abs(pi) @ np.abs(x) + abs(si)
    return (ev @ (y * y) + pi @ x + si), terms


def mat_rule(Hi, pi, si, x, original=False):
    """The convexified rule in the matrix form ``x^T H+ x + p.x + s`` and the size of its
    terms ``|x|^T |H+| |x| + |p|.|x| + |s|``: the rounding scale of the rule as given (a
    float64 matrix). The eigenbasis form of ``conv_rule`` leaves the ``eps |H| |x|^2`` of
    the matrix out of its terms: at |x| = 6e5 along a null direction the two forms differ by
    1e-5 on a rule whose eigenbasis terms are 752 (both of the solver's and the reference's
    points: ``docs/solvers.md``)."""
    if original:
        Hc = Hi
    else:
        V, ev, _ = _psd(Hi)
        Hc = (V * ev) @ V.T
    g = x @ Hc @ x + pi @ x + si
    t = np.abs(x) @ np.abs(Hc) @ np.abs(x) + np.abs(pi) @ np.abs(x) + abs(si)
    return g, t, Hc


def pull_back(Hi, pi, si, x, Ai=None, bi=None, iters=8, original=False):
    """``x`` moved along the rule's gradient (projected onto the extra rows active at ``x``,
    so that they stay active) until the matrix-form rule is <= 0: Clarabel's points meet the
    rule to its own 1e-12 slack, which can put them 1e-2 beyond the boundary as the float64
    matrix defines it, and such a point is not allowed to beat a feasible answer."""
    act = None
    if Ai is not None:
        act = Ai[np.abs(Ai @ x - bi) <= 1e-8 * (np.abs(bi) + np.abs(Ai) @ np.abs(x) + 1e-300)]
    for _ in range(iters):
        g, _, Hc = mat_rule(Hi, pi, si, x, original)
        if g <= 0:
            break
        d = 2 * Hc @ x + pi
        if act is not None and len(act):
            d = d - act.T @ np.linalg.lstsq(act.T, d, rcond=None)[0]
        gd = float((2 * Hc @ x + pi) @ d)
        if not gd > 0:
            break
        # the rule along -d is the quadratic g - a gd + a^2 q: its smaller root, or where it
        # has none its minimiser along the line (then the next gradient points elsewhere),
        # not the Newton step g / gd, which on a rule whose curvature dominates (rank-one H
        # of 563, |p| ~ 1e-5, |x| ~ 2e4) overshot and raised a violation of 1.2e-3 to 4.4e-3
        # (that point, 1.3e-3 closer than the optimum, then passed FEAS_TOL and judged a
        # certified answer "suboptimal": seed 1 agent 117)
        q = float(d @ Hc @ d)
        disc = gd * gd - 4 * g * q
        a = 2 * g / (gd + np.sqrt(disc)) * (1 + 1e-12) if disc >= 0 else gd / (2 * q)
        x = x - a * d
    return x


def toward_feasible(Hi, pi, si, cands):
    """Candidates (in U ∩ rows) still outside the matrix-form rule after ``pull_back`` moved
    along the segment to a candidate meeting it (``g <= 0``) as far as needed, by bisection:
    the convexified rule is convex along the segment and U ∩ rows contains it. Why: across a
    rank-one rule's thin slab the gradient points along the curvature, and no step along it
    reaches the rule (SLSQP's point of seed 1 agent 117 stayed 1.2e-3 outside, within
    FEAS_TOL of terms 7e10, and beat the optimum by 1.3e-3)."""
    anchors = [c for c in cands if mat_rule(Hi, pi, si, c)[0] <= 0]
    if not anchors:
        return cands
    out = []
    for c in cands:
        if mat_rule(Hi, pi, si, c)[0] <= 0:
            out.append(c)
            continue
        a = min(anchors, key=lambda y: float(np.linalg.norm(y - c)))
        lo, hi = 0.0, 1.0  # fraction of the way from c to a
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            if mat_rule(Hi, pi, si, c + mid * (a - c))[0] <= 0:
                hi = mid
            else:
                lo = mid
        out.append(c + hi * (a - c))
    return out


def trust_radius(Hi, pi, si, ui, Ai=None, bi=None):
    """The trust ball of an infeasible agent without bounds, as ``netalt/qp/_scale.py`` documents
    it: ``TRUST_FACTOR * max(|u_t|, d)``, ``d`` the largest first-order distance from ``u_t`` to a
    violated constraint: the rule (``g / |grad g|``) and every extra row (its violation over
    its norm). The rows count: where ``u_t`` violates a row by 0.5 and ``|u_t| = 0.05``, a ball
    of ten times the rule's distance alone held almost no point of the rows, and the solver's
    violation minimisers 1.3 .. 11.5 of those radii away (seed 1, three agents) were counted
    "unbounded" against a ball the solver does not use."""
    gy, _ = conv_rule(Hi, pi, si, ui)
    V, ev, _ = _psd(Hi)
    grad = 2 * (V * ev) @ V.T @ ui + pi
    d = max(gy / max(np.linalg.norm(grad), 1e-300), 0.0)
    if Ai is not None:
        d = max(d, float(((Ai @ ui - bi) / np.linalg.norm(Ai, axis=1)).max()))
    return TRUST_FACTOR * max(np.linalg.norm(ui), d)


def rounding_floor(Hi, pi, si, ui, x, fr, original=False):
    """Relative change of the optimal distance that the rounding of the rule as given allows:
    the rule is evaluated to ``m eps`` times its matrix-form terms, and the optimum moves by
    the rule's multiplier (``|2 (x - u_t)| / |grad g|``, the rule alone active) per unit of
    rule value. At |x| ~ 7e5 on a null direction of H+ this is 2e-8 (``docs/solvers.md``)."""
    g, t, Hc = mat_rule(Hi, pi, si, x, original)
    gn = np.linalg.norm(2 * Hc @ x + pi)
    if not gn > 0:
        return 0.0
    z = 2 * np.linalg.norm(x - ui) / gn
    return x.size * np.finfo(float).eps * t * z / max(fr, 1e-300)


def feasible_rel(Hi, pi, si, x, b, i, Ai, bi, tol=FEAS_TOL, original=False):
    g, t, _ = mat_rule(Hi, pi, si, x, original)
    ok = g <= tol * t
    if b["kind"] == "box":
        sc = np.abs(b["lower"][i]).max() + np.abs(b["upper"][i]).max()
        ok &= (x >= b["lower"][i] - tol * sc).all() and (x <= b["upper"][i] + tol * sc).all()
    elif b["kind"] == "norm":
        ok &= np.linalg.norm(x) <= b["radius"][i] * (1 + tol)
    if Ai is not None:
        ok &= (Ai @ x - bi <= tol * (np.abs(bi) + np.abs(Ai) @ np.abs(x) + 1e-300)).all()
    return bool(ok)


def refine(Hi, pi, si, ui, b, i, Ai, bi, x0, original=False):
    """SLSQP from Clarabel's point (an independent second opinion, kept if better and feasible);
    ``original``: on the rule with H as given."""
    from scipy.optimize import minimize

    V, ev, _ = _psd(Hi)
    c = max(np.abs(Hi).max(), np.abs(pi).max(), abs(si), 1e-300)
    Hc = (Hi if original else (V * ev) @ V.T) / c
    sc = max(1.0, float(ui @ ui))
    cons = [{"type": "ineq", "fun": lambda u: -(u @ Hc @ u + pi / c @ u + si / c), "jac": lambda u: -(2 * Hc @ u + pi / c)}]
    if b["kind"] == "box":
        cons += [{"type": "ineq", "fun": lambda u: u - b["lower"][i]}, {"type": "ineq", "fun": lambda u: b["upper"][i] - u}]
    elif b["kind"] == "norm":
        cons += [{"type": "ineq", "fun": lambda u: b["radius"][i] ** 2 - u @ u}]
    if Ai is not None:
        cons += [{"type": "ineq", "fun": lambda u: bi - Ai @ u, "jac": lambda u: -Ai}]
    try:
        r = minimize(lambda u: (u - ui) @ (u - ui) / sc, x0, jac=lambda u: 2 * (u - ui) / sc, method="SLSQP",
                     constraints=cons, options={"ftol": 1e-16, "maxiter": 200})
        return r.x
    except Exception:  # noqa: BLE001
        return None


def sdp_bound(Hi, pi, si, ui, x):
    """The optimal value of ``min |u - u_t|^2`` s.t. the rule with H as given (no U, no rows)
    by the S-lemma SDP (the Lagrangian dual, exact for one quadratic constraint): ``max gamma``
    s.t. ``[[I + lam Q, lam c/2], [lam c^T/2, lam d - gamma]] >= 0``, ``lam >= 0``, in
    coordinates ``u = u_t + delta z`` (``delta ~ |x - u_t|``, x the answer judged: a scale
    only) and the rule divided by its largest coefficient. ``None`` if Clarabel fails."""
    import cvxpy as cp

    m = ui.size
    delta = max(float(np.linalg.norm(x - ui)), 1e-300)
    Qm = Hi * delta ** 2
    cv = (2 * Hi @ ui + pi) * delta
    d = float(ui @ Hi @ ui + pi @ ui + si)
    k = max(np.abs(Qm).max(), np.abs(cv).max(), abs(d), 1e-300)
    Qm, cv, d = Qm / k, cv / k, d / k
    lam, gam = cp.Variable(nonneg=True), cp.Variable()
    M = cp.bmat([[np.eye(m) + lam * Qm, cp.reshape(lam * cv / 2, (m, 1), order="C")],
                 [cp.reshape(lam * cv / 2, (1, m), order="C"), cp.reshape(lam * d - gam, (1, 1), order="C")]])
    pr = cp.Problem(cp.Maximize(gam), [(M + M.T) / 2 >> 0])
    try:
        pr.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12, max_iter=400)
    except Exception:  # noqa: BLE001 - counted as a reference failure
        return None
    if gam.value is None or pr.status not in ("optimal", "optimal_inaccurate"):
        return None
    return float(gam.value) * delta ** 2


def original_upper(Hi, pi, si, ui, b, i, Ai, bi, rng, starts):
    """Feasible points of the whole original problem (U, rows, rule with H as given) from
    SLSQP started at ``starts`` and 6 random points around u_t, each pulled back onto the
    rule; the best distance (``inf`` if none)."""
    best = np.inf
    scale = max(float(np.linalg.norm(ui)), max((float(np.linalg.norm(c - ui)) for c in starts), default=1.0), 1e-3)
    pts = list(starts) + [ui + rng.normal(size=ui.size) * scale * 10.0 ** rng.uniform(-1, 1) for _ in range(6)]
    for x0 in pts:
        y = refine(Hi, pi, si, ui, b, i, Ai, bi, x0, original=True)
        if y is None or not np.isfinite(y).all():
            continue
        y = pull_back(Hi, pi, si, y, Ai, bi, original=True)
        if feasible_rel(Hi, pi, si, y, b, i, Ai, bi, original=True):
            best = min(best, float((y - ui) @ (y - ui)))
    return best


def judge_original(counts, record, H, p, s, u0, u, b, i, Ai, bi, m, kind, k, rng):
    """An indefinite agent answered on the original rule: feasible with H as given, not above
    the SDP bound (its lower bound) beyond the SDP's accuracy, not beaten by any feasible SLSQP
    point (1e-8 relative, beyond the rule's rounding floor)."""
    counts["original"] += 1
    counts["feasible"] += 1
    if not feasible_rel(H[i], p[i], s[i], u[i], b, i, Ai, bi, tol=1e-9, original=True):
        g, _, _ = mat_rule(H[i], p[i], s[i], u[i], original=True)
        if g > 1e-9:
            counts["false_feasible"] += 1
            record(i, ("false_feasible_original", m, kind, k, i))
            return
    f = float((u[i] - u0[i]) @ (u[i] - u0[i]))
    # Proj_U(u_t) where it meets the rule is optimal by construction, and with U active the
    # rule alone has a smaller optimum: the SDP bound judges the other answers only
    pu = u0[i].copy()
    if kind == "box":
        pu = np.clip(pu, b["lower"][i], b["upper"][i])
    elif kind == "norm":
        pu = pu * min(1.0, b["radius"][i] / max(np.linalg.norm(pu), 1e-300))
    projected = np.linalg.norm(pu - u0[i]) > 0 and np.linalg.norm(u[i] - pu) <= 1e-12 * (1 + np.linalg.norm(pu))
    # an answer on a face of the box or on the sphere of a norm bound (netalt/qp/_faces.py) is
    # not the rule's own optimum, which the SDP bounds: it is judged by SLSQP below only
    on_face = False
    if kind == "box" and not projected:
        sc = 1e-12 * (np.abs(b["lower"][i]) + np.abs(b["upper"][i]))
        on_face = bool(((np.abs(u[i] - b["lower"][i]) <= sc) | (np.abs(u[i] - b["upper"][i]) <= sc)).any())
    elif kind == "norm" and not projected:  # on the sphere (_faces.ball_sphere)
        on_face = bool(np.linalg.norm(u[i]) >= b["radius"][i] * (1 - 1e-12))
    lb = None if projected or on_face else sdp_bound(H[i], p[i], s[i], u0[i], u[i])
    if on_face:
        counts["original_on_bound"] += 1
    elif projected:
        counts["original_projected"] += 1
    elif lb is None:
        counts["reference_failed"] += 1
    elif f > lb * (1 + SDP_TOL) + 1e-300:
        counts["original_above_sdp"] += 1
        record(i, ("original_above_sdp", (f - lb) / max(lb, 1e-300), m, kind, k, i))
    elif f < lb * (1 - SDP_TOL):
        counts["original_below_sdp"] += 1
        record(i, ("original_below_sdp", (f - lb) / max(lb, 1e-300), m, kind, k, i))
    fr = original_upper(H[i], p[i], s[i], u0[i], b, i, Ai, bi, rng, [u[i], u0[i]])
    if np.isfinite(fr):
        rel = (f - fr) / max(fr, 1e-300) if fr > 0 else (0.0 if f == 0 else np.inf)
        counts["worst_rel_sub_original"] = max(counts["worst_rel_sub_original"], rel)
        if rel > SUB_TOL:
            counts["suboptimal"] += 1
            record(i, ("suboptimal_original", rel, m, kind, k, i))


def qpth_batch_dependent(H, p, s, u0, b, A, bb, nonconvex="exact") -> int:
    """Agents whose ``solver='qpth'`` answer changes (beyond 1e-12 relative) when their batch is
    solved reversed or in chunks of 7, as the check in :func:`collect` does for ``--solver``."""
    N = len(s)

    def qsolve(sel):
        return Q.solve(torch.tensor(H[sel]), torch.tensor(p[sel]), torch.tensor(s[sel]), torch.tensor(u0[sel]),
                       bounds=_bounds({kk: (v[sel] if kk != "kind" else v) for kk, v in b.items()}, N),
                       A=None if A is None else torch.tensor(A[sel]), b=None if bb is None else torch.tensor(bb[sel]),
                       solver="qpth", nonconvex=nonconvex).u.numpy()

    u = qsolve(np.arange(N))
    rev = np.arange(N)[::-1].copy()
    alt = np.empty_like(u)
    alt[rev] = qsolve(rev)
    parts = [qsolve(np.arange(c0, min(N, c0 + 7))) for c0 in range(0, N, 7)]
    scale = 1 + np.linalg.norm(u, axis=1)
    dep = (np.linalg.norm(alt - u, axis=1) > 1e-12 * scale) | (np.linalg.norm(np.concatenate(parts) - u, axis=1) > 1e-12 * scale)
    return int(dep.sum())


def collect(args) -> dict:
    """Run the campaign; the counts (``examples``: the first failures)."""
    rng = np.random.default_rng(args.seed)
    counts = dict(problems=0, feasible=0, infeasible=0, suboptimal=0, false_infeasible=0,
                  false_feasible=0, not_violation_minimiser=0, batch_dependent=0, reference_failed=0,
                  unbounded_answer=0, safe=0, suboptimal_within_rounding=0, worst_rel_sub=0.0,
                  original=0, original_projected=0, original_on_bound=0, original_above_sdp=0, original_below_sdp=0, worst_rel_sub_original=0.0,
                  indefinite_convexified=0, convexified_beaten_by_original=0, batch_dependent_qpth=0,
                  exact_reference=0, clarabel_infeasible_exact_feasible=0, exact_infeasible_clarabel_feasible=0, ill_posed=0)
    rng_ref = np.random.default_rng(args.seed + 1000)
    t_solve = 0.0
    examples = []
    dumps = []
    while counts["problems"] < args.problems:
        N = args.batch
        m = int(rng.integers(1, 7))
        kind = ["none", "box", "norm"][int(rng.integers(3))]
        k = int(rng.choice([0, 0, 1, 3]))
        H, p, s, u0, b, A, bb = random_problem(rng, N, m, kind, k)
        bt = _bounds(b, N)
        At = None if A is None else torch.tensor(A)
        bbt = None if bb is None else torch.tensor(bb)
        t0 = time.perf_counter()
        r = Q.solve(torch.tensor(H), torch.tensor(p), torch.tensor(s), torch.tensor(u0), bounds=bt, A=At, b=bbt,
                    solver=args.solver, nonconvex=getattr(args, "nonconvex", "exact"))
        t_solve += time.perf_counter() - t0
        u = r.u.numpy()
        # batch independence: reversed, and in chunks of 7
        rev = np.arange(N)[::-1].copy()
        dep_idx = []  # agents whose answer changed with their batch (recorded below)
        bt_r = _bounds({kk: (v[rev] if kk != "kind" else v) for kk, v in b.items()}, N)
        rr = Q.solve(torch.tensor(H[rev]), torch.tensor(p[rev]), torch.tensor(s[rev]), torch.tensor(u0[rev]),
                     bounds=bt_r, A=None if A is None else torch.tensor(A[rev]),
                     b=None if bb is None else torch.tensor(bb[rev]), solver=args.solver, nonconvex=getattr(args, "nonconvex", "exact"))
        u_alt = np.empty_like(u)
        u_alt[rev] = rr.u.numpy()
        for c0 in range(0, N, 7):
            sl = slice(c0, min(N, c0 + 7))
            bc = _bounds({kk: (v[sl] if kk != "kind" else v) for kk, v in b.items()}, N)
            rc = Q.solve(torch.tensor(H[sl]), torch.tensor(p[sl]), torch.tensor(s[sl]), torch.tensor(u0[sl]),
                         bounds=bc, A=None if A is None else torch.tensor(A[sl]),
                         b=None if bb is None else torch.tensor(bb[sl]), solver=args.solver, nonconvex=getattr(args, "nonconvex", "exact"))
            dep = np.linalg.norm(rc.u.numpy() - u[sl], axis=1) > 1e-12 * (1 + np.linalg.norm(u[sl], axis=1))
            counts["batch_dependent"] += int(dep.sum())
            dep_idx += [c0 + int(j) for j in np.nonzero(dep)[0]]
        dep = np.linalg.norm(u_alt - u, axis=1) > 1e-12 * (1 + np.linalg.norm(u, axis=1))
        counts["batch_dependent"] += int(dep.sum())
        dep_idx += [int(j) for j in np.nonzero(dep)[0]]
        if getattr(args, "qpth_batch", False) and args.solver != "qpth":  # the same check for the qpth layer
            counts["batch_dependent_qpth"] += qpth_batch_dependent(H, p, s, u0, b, A, bb, getattr(args, "nonconvex", "exact"))
        feas = r.feasible.numpy()
        fb = r.fallback.numpy()
        conv = r.convexified.numpy()
        indef = np.array([np.linalg.eigvalsh(H[i])[0] < -1e-13 * (1 + np.abs(H[i]).max()) for i in range(N)])

        def record(i, info, example=True):
            if info[0] in ("false_infeasible", "not_violation_minimiser"):
                info = info + ("safe" if fb[i] == Q.FALLBACK_SAFE else "certified",)
            if example:  # informational disagreements of the references go to --dump only
                examples.append(info)
            dumps.append((info, dict(H=H[i], p=p[i], s=s[i], u0=u0[i], fb=int(fb[i]),
                                     b={kk: (v[i] if kk != "kind" else v) for kk, v in b.items()},
                                     A=None if A is None else A[i], bb=None if bb is None else bb[i])))

        for i in sorted(set(dep_idx)):
            record(i, ("batch_dependent", m, kind, k, i))
        for i in range(N):
            counts["problems"] += 1
            Ai = None if A is None else A[i]
            bi = None if bb is None else bb[i]
            counts["safe"] += int(fb[i] == Q.FALLBACK_SAFE)
            if not np.isfinite(u[i]).all():
                counts["unbounded_answer"] += 1
                continue
            if indef[i] and not conv[i]:
                judge_original(counts, record, H, p, s, u0, u, b, i, Ai, bi, m, kind, k, rng_ref)
                continue
            if indef[i] and feas[i] and getattr(args, "original_check", False):
                # informational: how often the original problem has a better point than the
                # convexified answer where the solver could not prove the original optimum
                counts["indefinite_convexified"] += 1
                f = float((u[i] - u0[i]) @ (u[i] - u0[i]))
                fo = original_upper(H[i], p[i], s[i], u0[i], b, i, Ai, bi, rng_ref, [u[i], u0[i]])
                counts["convexified_beaten_by_original"] += int(fo < f * (1 - SUB_TOL))
            x, st = reference(H[i], p[i], s[i], u0[i], b, i, Ai, bi)
            ref_feasible = x is not None and st in ("optimal", "optimal_inaccurate")
            if ref_feasible:
                cand = [x]
                y = refine(H[i], p[i], s[i], u0[i], b, i, Ai, bi, x)
                if y is not None:
                    cand.append(y)
                cand = toward_feasible(H[i], p[i], s[i], [pull_back(H[i], p[i], s[i], c, Ai, bi) for c in cand])
                cand = [c for c in cand if feasible_rel(H[i], p[i], s[i], c, b, i, Ai, bi)]
                if not cand:
                    ref_feasible = None  # the reference could not produce a feasible point
            ill = False
            if kind == "none" and (Ai is not None or not feas[i] or not ref_feasible):
                # no bounds: the exact optimum in 50 digits (qp_exact_reference), a candidate
                # besides Clarabel's and the verdict where Clarabel cannot scale the problem
                # (optimum 4e6 .. 5e12 from u_t: "infeasible")
                xe, _ = exact_optimum(H[i], p[i], s[i], u0[i], Ai, bi)
                counts["exact_reference"] += 1
                if (xe is not None) != bool(feas[i]) or fb[i] == Q.FALLBACK_SAFE:
                    # ill-posed in float64: the verdict changes when H's eigenvalues within
                    # m eps |H| of 0 (their size and sign are H's rounding) are set to 0
                    xz, _ = exact_optimum(H[i], p[i], s[i], u0[i], Ai, bi, zero_rounding=True)
                    ill = (xz is None) != (xe is None)
                if ill:
                    counts["ill_posed"] += 1
                    record(i, ("ill_posed", bool(feas[i]), int(fb[i]), m, kind, k, i))
                elif xe is not None and feasible_rel(H[i], p[i], s[i], np.array(xe), b, i, Ai, bi):
                    if not ref_feasible:
                        counts["clarabel_infeasible_exact_feasible"] += 1
                        record(i, ("clarabel_infeasible_exact_feasible", m, kind, k, i), example=False)
                        cand, ref_feasible = [], True
                    cand.append(np.array(xe))
                elif xe is None and ref_feasible:
                    counts["exact_infeasible_clarabel_feasible"] += 1
                    record(i, ("exact_infeasible_clarabel_feasible", m, kind, k, i), example=False)
            if ill:
                # neither verdict is the data's: the answer is judged on what holds for both
                # (U and rows by construction, the rule where it is labelled feasible, the
                # trust ball where it is labelled infeasible)
                counts["feasible" if feas[i] else "infeasible"] += 1
                if feas[i] and not feasible_rel(H[i], p[i], s[i], u[i], b, i, Ai, bi, tol=1e-9):
                    counts["false_feasible"] += 1
                    record(i, ("false_feasible", m, kind, k, i))
                if not feas[i]:
                    trust = trust_radius(H[i], p[i], s[i], u0[i], Ai, bi)
                    counts["unbounded_answer"] += int(np.linalg.norm(u[i] - u0[i]) > trust * (1 + 1e-9))
                continue
            if feas[i]:
                counts["feasible"] += 1
                if not feasible_rel(H[i], p[i], s[i], u[i], b, i, Ai, bi, tol=1e-9):
                    # within the caller's absolute tol: allowed (documented); else a false feasible
                    g, _, _ = mat_rule(H[i], p[i], s[i], u[i])
                    if g > 1e-9:
                        counts["false_feasible"] += 1
                        record(i, ("false_feasible", m, kind, k, i))
                        continue
                if ref_feasible:
                    f = float((u[i] - u0[i]) @ (u[i] - u0[i]))
                    fr = min(float((c - u0[i]) @ (c - u0[i])) for c in cand)
                    rel = (f - fr) / max(fr, 1e-300)
                    if fr == 0.0:
                        rel = 0.0 if f == 0.0 else np.inf
                    counts["worst_rel_sub"] = max(counts["worst_rel_sub"], rel)
                    if rel > SUB_TOL:
                        best = min(cand, key=lambda c: float((c - u0[i]) @ (c - u0[i])))
                        if rel <= SUB_TOL + rounding_floor(H[i], p[i], s[i], u0[i], best, fr):
                            counts["suboptimal_within_rounding"] += 1
                            record(i, ("suboptimal_within_rounding", rel, m, kind, k, i))
                        else:
                            counts["suboptimal"] += 1
                            record(i, ("suboptimal", rel, m, kind, k, i))
                elif ref_feasible is None:
                    counts["reference_failed"] += 1
            else:
                counts["infeasible"] += 1
                if ref_feasible:
                    counts["false_infeasible"] += 1
                    record(i, ("false_infeasible", m, kind, k, i, st))
                    continue
                if ref_feasible is None:
                    counts["reference_failed"] += 1
                    continue
                trust = None
                if kind == "none":
                    trust = trust_radius(H[i], p[i], s[i], u0[i], Ai, bi)
                xv, stv = reference(H[i], p[i], s[i], u0[i], b, i, Ai, bi, objective="violation", trust=trust)
                if xv is None:
                    counts["reference_failed"] += 1
                    continue
                gv, tv = conv_rule(H[i], p[i], s[i], xv)
                go, to = conv_rule(H[i], p[i], s[i], u[i])
                if go > gv + 1e-8 * max(tv, to):
                    counts["not_violation_minimiser"] += 1
                    record(i, ("not_violation_minimiser", go, gv, m, kind, k, i))
                if trust is not None and np.linalg.norm(u[i] - u0[i]) > trust * (1 + 1e-9):
                    counts["unbounded_answer"] += 1
                    record(i, ("unbounded_answer", float(np.linalg.norm(u[i] - u0[i]) / trust), m, kind, k, i))
        if args.verbose:
            print(counts, flush=True)
    counts["solve_seconds"] = round(t_solve, 2)
    if args.dump:
        import pickle

        with open(args.dump, "wb") as fh:
            pickle.dump(dumps, fh)
    counts["examples"] = examples
    return counts


def run(args) -> int:
    counts = collect(args)
    examples = counts.pop("examples")
    for key, v in counts.items():
        print(f"{key}: {v}")
    for ex in examples[:20]:
        print("example:", ex)
    bad = sum(counts[c] for c in ("suboptimal", "false_infeasible", "false_feasible", "not_violation_minimiser",
                                   "batch_dependent", "batch_dependent_qpth", "unbounded_answer", "original_above_sdp",
                                   "original_below_sdp"))
    return 1 if bad else 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--problems", type=int, default=10000)
    ap.add_argument("--batch", type=int, default=250)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--solver", default="auto")
    ap.add_argument("--verbose", action="store_true")
    ap.add_argument("--dump", default="", help="pickle the failing problems to this file")
    ap.add_argument("--nonconvex", default="exact", help="qp.solve's nonconvex option")
    ap.add_argument("--qpth-batch", action="store_true",
                    help="also check batch independence of solver='qpth' (reversed, chunks of 7): batch_dependent_qpth")
    ap.add_argument("--original-check", action="store_true",
                    help="also count the convexified answers of indefinite agents that the original problem beats")
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    return run(a)


if __name__ == "__main__":
    sys.exit(main())
