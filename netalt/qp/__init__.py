"""Batched per-agent QP filter for Hamilton's-rule altruism constraints.

For each of ``N`` independent agents (input dimension ``m``)::

    minimize   |u - u_nom|^2
    subject to u^T H u + p.u + s <= 0      (the rule)
               u in U                       (InputBounds: none, box, norm ball)
               A u <= b                     (optional extra rows)

Solvers (``SOLVERS``): ``'exact'`` (vectorised dual bisection, needs ``H = h I``, no
extra rows), ``'qpth'`` (batched qpth + cutting planes, every answer verified) and
``'auto'`` (exact where it applies, qpth elsewhere). See ``docs/solvers.md``.
"""
from __future__ import annotations

import difflib
import warnings

import torch

from ._common import Problem, validate
from ._exact import attach_gradients, detached, solve_exact_problem, violation_minimiser, wants_grad
from .types import (
    FALLBACK_EXACT,
    FALLBACK_INFEASIBLE,
    FALLBACK_NAMES,
    FALLBACK_NONE,
    FALLBACK_SAFE,
    SOLVER_EXACT,
    SOLVER_NAMES,
    SOLVER_QPTH,
    InputBounds,
    QPResult,
)

__all__ = [
    "solve",
    "solve_exact",
    "solve_qpth",
    "solve_auto",
    "SOLVERS",
    "InputBounds",
    "QPResult",
    "SOLVER_EXACT",
    "SOLVER_QPTH",
    "SOLVER_NAMES",
    "FALLBACK_NONE",
    "FALLBACK_INFEASIBLE",
    "FALLBACK_EXACT",
    "FALLBACK_SAFE",
    "FALLBACK_NAMES",
]

DEFAULT_MAX_ITER = 50
#: tolerance for accepting a qpth answer against the exact one (where exact applies)
EXACT_AGREE_TOL = 2e-9
#: SQP polishing iterations (batched qpth calls) after the cutting planes
POLISH_ITERS = 3


class _Acc:
    """Per-agent output accumulator."""

    def __init__(self, P: Problem):
        N, m = P.N, P.m
        dev = P.u_nom.device
        self.u = torch.full((N, m), float("nan"), dtype=torch.float64, device=dev)
        self.feasible = torch.zeros(N, dtype=torch.bool, device=dev)
        self.solver = torch.zeros(N, dtype=torch.int8, device=dev)
        self.fallback = torch.zeros(N, dtype=torch.int8, device=dev)
        self.cut_iters = 0
        self.qpth_calls = 0
        self.bisect = 0
        self.info = {}

    def finish(self, P: Problem) -> QPResult:
        rv = P.rule(self.u, convex=False)
        res = torch.maximum(P.bounds_residual(self.u), rv.clamp(min=0))
        res = torch.where(self.feasible, res, P.bounds_residual(self.u))
        self.info["bisection_iterations"] = self.bisect
        return QPResult(
            u=self.u, feasible=self.feasible, rule_value=rv, solver=self.solver,
            fallback=self.fallback, convexified=P.convexified.clone(), primal_residual=res,
            max_primal_residual=float(res.detach().max()) if res.numel() else 0.0,
            cutting_plane_iterations=self.cut_iters, qpth_calls=self.qpth_calls, info=self.info,
        )


def _run_exact(P: Problem, idx: torch.Tensor, acc: _Acc, tol: float) -> None:
    if idx.numel() == 0:
        return
    Q = P.subset(idx)
    if wants_grad(Q):
        # Solve without a graph (same numbers), then attach the implicit derivative.
        with torch.no_grad():
            u, feas, infeas, nb = solve_exact_problem(detached(Q), tol)
        u = attach_gradients(Q, u, feas, infeas)
    else:
        u, feas, infeas, nb = solve_exact_problem(Q, tol)
    acc.u[idx] = u
    acc.feasible[idx] = feas
    acc.solver[idx] = SOLVER_EXACT
    acc.fallback[idx] = torch.where(infeas, FALLBACK_INFEASIBLE, FALLBACK_NONE).to(torch.int8)
    acc.bisect = max(acc.bisect, nb)


def _check(Pq: Problem, x: torch.Tensor, conv: torch.Tensor, tol: float, Q_):
    """Per-agent verification of a qpth answer: finite, bounds, rule, KKT."""
    finite = torch.isfinite(x).all(-1)
    xs = torch.where(finite.unsqueeze(-1), x, torch.zeros_like(x))
    ok = finite & conv
    ok &= Pq.bounds_residual(xs) <= max(tol, 1e-9)
    ok &= Pq.rule(xs, convex=True) <= tol
    ok &= Q_.kkt_ok(Pq, xs)
    return ok, xs


def _run_qpth(P: Problem, idx: torch.Tensor, acc: _Acc, tol: float, max_iter: int) -> None:
    """qpth path for agents idx, with verification and fallbacks 1/2/3."""
    from . import _qpth as Q_

    if idx.numel() == 0:
        return
    Pq = P.subset(idx)
    if wants_grad(Pq):
        warnings.warn("netalt.qp: the qpth path is not differentiable; its answers carry no gradient "
                      "(use solver='exact', i.e. H = h I and no extra rows, for gradients)",
                      RuntimeWarning, stacklevel=4)
        Pq = detached(Pq)
    n, m = Pq.N, Pq.m
    stats = Q_.QpthStats()
    eye = torch.eye(m, dtype=torch.float64, device=Pq.u_nom.device)
    Qm = (2 * eye).expand(n, m, m).contiguous()
    q = -2 * Pq.u_nom
    Glin, hlin = Q_.linear_rows(Pq)
    x0 = Pq.project_U(Pq.u_nom)
    x, conv, it = Q_.cutting_plane(Qm, q, Glin, hlin, [(Pq.Hc, Pq.p, Pq.s)], x0, tol, max_iter,
                                   stats, ball_r=Pq.r if Pq.kind == "norm" else None)
    acc.cut_iters = max(acc.cut_iters, it)
    if Pq.kind == "box":  # qpth is accurate to ~1e-12: snap into the box
        x = torch.where(torch.isfinite(x), torch.minimum(torch.maximum(x, Pq.lo), Pq.hi), x)
    x = Q_.sqp_polish(Pq, x, conv & torch.isfinite(x).all(-1), tol, POLISH_ITERS, stats)
    ok, xs = _check(Pq, x, conv, tol, Q_)
    # qpth's batched interior point stops on batch-wide criteria, so an agent's answer
    # depends on the others in the batch: retry the failed agents once, on their own batch.
    if bool((~ok).any()) and bool(ok.any()):
        ridx = (~ok).nonzero().squeeze(-1)
        Pr = Pq.subset(ridx)
        Glr, hlr = Q_.linear_rows(Pr)
        xr, cr, itr = Q_.cutting_plane(Qm[ridx], q[ridx], Glr, hlr, [(Pr.Hc, Pr.p, Pr.s)],
                                       Pr.project_U(Pr.u_nom), tol, max_iter, stats,
                                       ball_r=Pr.r if Pr.kind == "norm" else None)
        acc.cut_iters = max(acc.cut_iters, it + itr)
        if Pr.kind == "box":
            xr = torch.where(torch.isfinite(xr), torch.minimum(torch.maximum(xr, Pr.lo), Pr.hi), xr)
        xr = Q_.sqp_polish(Pr, xr, cr & torch.isfinite(xr).all(-1), tol, POLISH_ITERS, stats)
        okr, xsr = _check(Pr, xr, cr, tol, Q_)
        ok = ok.clone()
        xs = xs.clone()
        ok[ridx] = okr
        xs[ridx] = xsr
    emask = Pq.exact_mask()
    have_exact = bool(emask.any())
    if have_exact:
        eidx = emask.nonzero().squeeze(-1)
        ue, fe, ie, nb = solve_exact_problem(Pq.subset(eidx), tol)
        acc.bisect = max(acc.bisect, nb)
        u_ex = torch.full_like(x, float("nan"))
        u_ex[eidx] = ue
        inf_ex = torch.zeros(n, dtype=torch.bool, device=x.device)
        inf_ex[eidx] = ie
        agree = torch.linalg.vector_norm(xs - u_ex, dim=-1) <= EXACT_AGREE_TOL * (
            1 + torch.linalg.vector_norm(u_ex, dim=-1))
        ok = torch.where(emask, ok & agree, ok)
    u = xs.clone()
    feasible = ok.clone()
    fallback = torch.zeros(n, dtype=torch.int8, device=x.device)
    failed = ~ok
    # exact-applicable failures: fallback 1 (infeasible) or 2 (exact answer)
    if have_exact:
        fe_ = failed & emask
        u = torch.where(fe_.unsqueeze(-1), u_ex, u)
        feasible = torch.where(fe_, ~inf_ex, feasible)
        fallback = torch.where(fe_ & inf_ex, FALLBACK_INFEASIBLE,
                               torch.where(fe_, FALLBACK_EXACT, fallback)).to(torch.int8)
        failed = failed & ~emask
    if bool(failed.any()):
        fidx = failed.nonzero().squeeze(-1)
        Pf = Pq.subset(fidx)
        uv, fstar = Q_.violation_minimiser_qpth(Pf, tol, max_iter, stats)
        good = torch.isfinite(fstar)
        infeasible = good & (fstar > tol)
        safe = good & ~infeasible
        u_f = torch.where(good.unsqueeze(-1), uv, Pf.project_U(Pf.u_nom))
        fb = torch.where(infeasible, FALLBACK_INFEASIBLE, FALLBACK_SAFE).to(torch.int8)
        u[fidx] = u_f
        feasible[fidx] = safe
        fallback[fidx] = fb
    acc.u[idx] = u
    acc.feasible[idx] = feasible
    acc.solver[idx] = SOLVER_QPTH
    acc.fallback[idx] = fallback
    acc.qpth_calls += stats.calls
    acc.info.setdefault("qpth_errors", []).extend(stats.errors)
    acc.info["qpth_check_failed"] = acc.info.get("qpth_check_failed", 0) + int((~ok).sum())


_DOC_PARAMS = """
    Parameters
    ----------
    H : array_like, shape (N, m, m)
        Symmetric quadratic term of each agent's rule (may be 0 or indefinite; an indefinite
        H is replaced by its PSD part, see ``QPResult.convexified``).
    p : array_like, shape (N, m)
        Linear term of the rule.
    s : array_like, shape (N,)
        Constant term of the rule.
    u_nom : array_like, shape (N, m)
        Nominal inputs.
    bounds : InputBounds, keyword-only
        Input set U (default: no bounds).
    A : array_like, shape (N, k, m), optional, keyword-only
        Extra linear rows ``A u <= b`` (rows are normalised internally).
    b : array_like, shape (N, k), optional, keyword-only
    tol : float, keyword-only
        Feasibility tolerance of the rule (``rule_value <= tol`` wherever feasible).
    max_iter : int, keyword-only
        Maximum number of cutting-plane iterations (batched qpth calls) of the qpth path.

    Returns
    -------
    QPResult
"""


def solve_exact(H, p, s, u_nom, *, bounds=InputBounds("none"), A=None, b=None, tol=1e-9,
                max_iter=DEFAULT_MAX_ITER) -> QPResult:
    P = validate(H, p, s, u_nom, bounds, A, b, tol, max_iter)
    if P.k > 0:
        raise ValueError("solver='exact' does not support extra rows A, b; use solver='qpth' or 'auto'")
    mask = P.exact_mask()
    if not bool(mask.all()):
        i = int((~mask).nonzero()[0])
        raise ValueError(
            f"solver='exact' needs H = h I with h >= 0 (after convexification) for every agent; "
            f"H[{i}] = {P.H[i].tolist()} is not; use solver='qpth' or 'auto'")
    acc = _Acc(P)
    _run_exact(P, torch.arange(P.N, device=P.u_nom.device), acc, tol)
    return acc.finish(P)


def solve_qpth(H, p, s, u_nom, *, bounds=InputBounds("none"), A=None, b=None, tol=1e-9,
               max_iter=DEFAULT_MAX_ITER) -> QPResult:
    P = validate(H, p, s, u_nom, bounds, A, b, tol, max_iter)
    acc = _Acc(P)
    _run_qpth(P, torch.arange(P.N, device=P.u_nom.device), acc, tol, max_iter)
    return acc.finish(P)


def solve_auto(H, p, s, u_nom, *, bounds=InputBounds("none"), A=None, b=None, tol=1e-9,
               max_iter=DEFAULT_MAX_ITER) -> QPResult:
    P = validate(H, p, s, u_nom, bounds, A, b, tol, max_iter)
    acc = _Acc(P)
    mask = P.exact_mask()
    _run_exact(P, mask.nonzero().squeeze(-1), acc, tol)
    _run_qpth(P, (~mask).nonzero().squeeze(-1), acc, tol, max_iter)
    return acc.finish(P)


solve_exact.__doc__ = ("Exact vectorised solver (needs H = h I, h >= 0 after convexification, "
                       "and no extra rows).\n" + _DOC_PARAMS)
solve_qpth.__doc__ = ("Batched qpth solver with cutting planes; every answer is verified "
                      "(fallbacks 1/2/3).\n" + _DOC_PARAMS)
solve_auto.__doc__ = "Exact solver where it applies, qpth elsewhere.\n" + _DOC_PARAMS

#: Registry of solvers; all have the signature of :func:`solve` without ``solver``.
SOLVERS = {"exact": solve_exact, "qpth": solve_qpth, "auto": solve_auto}


def solve(H, p, s, u_nom, *, bounds=InputBounds("none"), A=None, b=None, solver="auto", tol=1e-9,
          max_iter=DEFAULT_MAX_ITER) -> QPResult:
    if solver not in SOLVERS:
        close = difflib.get_close_matches(str(solver), list(SOLVERS), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"Invalid value for solver: got {solver!r}, expected one of "
                         f"{sorted(SOLVERS)}{hint}")
    return SOLVERS[solver](H, p, s, u_nom, bounds=bounds, A=A, b=b, tol=tol, max_iter=max_iter)


solve.__doc__ = ("Solve the N per-agent rule-filter QPs in one batch.\n" + _DOC_PARAMS.replace(
    "    tol : float", "    solver : {'auto', 'exact', 'qpth'}, keyword-only\n        Solver (see SOLVERS).\n    tol : float"))
