"""The QP solvers as classes, and their registry (``SOLVERS``).

Every solver takes a validated :class:`~netalt.qp._common.Problem` and returns a
:class:`~netalt.qp.types.QPResult` in which every agent's answer is either certified (KKT,
relative tolerance ``CERT_TOL``) or marked by its ``fallback`` code.
"""
from __future__ import annotations

import torch

from . import _certify, _exact, _faces, _gtrs, _spectral
from ._common import Problem
from ._general import CERT_TOL, solve_general
from .types import Fallback, QPResult, Solver

__all__ = ["QPSolver", "ExactSolver", "QpthSolver", "AutoSolver", "SOLVERS", "NONCONVEX"]

#: what an indefinite H means: ``'exact'`` solves the original rule (globally, by the S-lemma)
#: where the answer can be proven optimal and the convexified rule elsewhere; ``'convexify'``
#: always solves the convexified rule (H replaced by its PSD part)
NONCONVEX = ("exact", "convexify")

#: agents of the scalar closed form (H = h I, no rows) whose data lie within these magnitudes
#: take it; the others (and any it does not certify) go to the interior point
_SCALAR_RANGE = (1e-100, 1e100)


class _Acc:
    """Per-agent output accumulator."""

    def __init__(self, P: Problem):
        N, m = P.N, P.m
        dev = P.u_nom.device
        self.u = torch.full((N, m), float("nan"), dtype=torch.float64, device=dev)
        self.feasible = torch.zeros(N, dtype=torch.bool, device=dev)
        self.solver = torch.zeros(N, dtype=torch.int8, device=dev)
        self.fallback = torch.zeros(N, dtype=torch.int8, device=dev)
        self.iterations = 0
        self.cut_iters = 0
        self.qpth_calls = 0
        self.info = {}

    def finish(self, P: Problem, original=None) -> QPResult:
        with torch.no_grad():
            rv = P.rule(self.u.detach(), convex=False)
            res = torch.maximum(P.bounds_residual(self.u.detach()), rv.clamp(min=0))
            res = torch.where(self.feasible, res, P.bounds_residual(self.u.detach()))
        rv = P.rule(self.u, convex=False) if self.u.requires_grad else rv
        self.info["interior_point_iterations"] = self.iterations
        conv = P.convexified.clone() if original is None else P.convexified & ~original
        self.info["indefinite"] = int(P.convexified.sum())
        self.info["indefinite_exact"] = int(P.convexified.sum()) - int(conv.sum())
        return QPResult(
            u=self.u, feasible=self.feasible, rule_value=rv, solver=self.solver,
            fallback=self.fallback, convexified=conv, primal_residual=res,
            max_primal_residual=float(res.max()) if res.numel() else 0.0,
            cutting_plane_iterations=self.cut_iters, qpth_calls=self.qpth_calls,
            iterations=self.iterations, info=self.info,
        )


def _scalar_ok(P: Problem) -> torch.Tensor:
    """Agents the scalar closed form takes: H = h I, no rows, moderate magnitudes."""
    if P.k > 0:
        return torch.zeros(P.N, dtype=torch.bool, device=P.u_nom.device)
    lo, hi = _SCALAR_RANGE
    mags = [P.h_scalar, P.p.abs().amax(-1), P.s.abs(), P.u_nom.abs().amax(-1)]
    if P.kind == "box":
        mags += [P.lo.abs().amax(-1), P.hi.abs().amax(-1)]
    elif P.kind == "norm":
        mags.append(P.r)
    ok = P.is_scalar
    for x in mags:  # every magnitude below hi, every nonzero one above lo
        ok = ok & (x < hi) & ((x > lo) | (x == 0))
    return ok


def _scalar_certified(Q: Problem, u: torch.Tensor, cand: torch.Tensor, proj: torch.Tensor) -> torch.Tensor:
    """(N,) bool: the candidates ``cand`` whose closed-form answer is optimal: ``Proj_U(u_t)``
    where the rule holds there exactly (``proj``: optimal by construction), else KKT-certified
    by the closed-form certificate, and those it rejects by the general one (which can still
    accept what the closed form cannot decide, e.g. nearly parallel active gradients)."""
    ok = cand & proj
    idx = (cand & ~ok).nonzero().squeeze(-1)
    if idx.numel():
        Qi = Q if idx.numel() == Q.N else Q.subset(idx)
        ok[idx] = _certify.scalar_certificate(Qi, u[idx], CERT_TOL)
    rest = (cand & ~ok).nonzero().squeeze(-1)
    if rest.numel():
        ok[rest] = _certify.certificate(Q.subset(rest), u[rest], CERT_TOL)[0]
    return ok


def _indefinite_exact(P: Problem, nonconvex: str):
    """``(u (N, m), ok (N,))``: the proven global optima of the original rule of the agents
    with an indefinite H (``_gtrs.exact_indefinite``; none with ``nonconvex='convexify'``)."""
    u = torch.zeros(P.N, P.m, dtype=torch.float64, device=P.u_nom.device)
    ok = torch.zeros(P.N, dtype=torch.bool, device=P.u_nom.device)
    if nonconvex == "exact" and bool(P.convexified.any()):
        idx = P.convexified.nonzero().squeeze(-1)
        Pi = P.subset(idx)
        ui, oki = _gtrs.exact_indefinite(Pi)
        if Pi.kind == "box" and Pi.k == 0 and Pi.m <= _faces.MAX_M and not bool(oki.all()):
            # the box cuts the rule's own optimum off: enumerate the faces (certified or left)
            jj = (~oki).nonzero().squeeze(-1)
            uf, okf = _faces.box_faces(Pi.subset(jj))
            ui[jj] = torch.where(okf[:, None], uf, ui[jj])
            oki[jj] = okf
        if Pi.kind == "norm" and Pi.k == 0 and not bool(oki.all()):
            # the ball cuts it off: the ball's multiplier around the GTRS (certified or left)
            jj = (~oki).nonzero().squeeze(-1)
            uf, okf = _faces.ball_sphere(Pi.subset(jj))
            ui[jj] = torch.where(okf[:, None], uf, ui[jj])
            oki[jj] = okf
        u[idx], ok[idx] = ui, oki
    return u, ok


def exact_answers(P: Problem, tol: float):
    """The exact solver's answers for all agents of ``P`` on the convexified rule (no graph;
    the qpth layer's fallback).

    Returns ``(u, feasible, fallback, iterations)``.
    """
    return _answers(P, tol, "convexify")[:4]


def _unbounded_answers(P: Problem, tol: float, nonconvex: str, scalar: torch.Tensor):
    """Without bounds and rows: the agents with an indefinite H (``nonconvex='exact'``) on the
    original rule and those with a PSD H that the scalar closed form does not take, in one
    batch (``_spectral.solve_none``). Returns ``(u, original, feasible, fallback, todo,
    decided)``: ``todo`` the agents left, ``decided`` those the convexified rule's eigenbasis
    solve has answered or left undecided (no second pass). ``scalar``: :func:`_scalar_ok`."""
    dev, N = P.u_nom.device, P.N
    u = torch.zeros(P.N, P.m, dtype=torch.float64, device=dev)
    orig = torch.zeros(N, dtype=torch.bool, device=dev)
    feas, todo, decided = orig.clone(), ~orig, orig.clone()
    fb = torch.zeros(N, dtype=torch.int8, device=dev)
    original = P.convexified & (nonconvex == "exact")
    joint = original | (~P.convexified & ~scalar)
    if bool(joint.any()):
        idx = joint.nonzero().squeeze(-1)
        Q = P if idx.numel() == N else P.subset(idx)
        uj, okj, fj, ij = _spectral.solve_none(Q, original[idx], tol)
        conv = ~original[idx]
        done = okj | fj | ij
        u[idx], orig[idx], feas[idx] = uj, okj, okj | fj
        fb[idx] = torch.where(ij, int(Fallback.INFEASIBLE), int(Fallback.NONE)).to(torch.int8)
        todo[idx], decided[idx] = ~done, conv
    return u, orig, feas, fb, todo, decided


def _answers(P: Problem, tol: float, nonconvex: str):
    """The exact solver's answers for all agents of ``P`` (no graph).

    Returns ``(u, feasible, fallback, iterations, original)``; ``original`` (N,) marks the
    agents with an indefinite H answered on the original rule.
    """
    dev = P.u_nom.device
    N = P.N
    scalar = _scalar_ok(P)
    if P.kind == "none" and P.k == 0:
        u, orig, feas, fb, todo, decided = _unbounded_answers(P, tol, nonconvex, scalar)
    else:
        u, orig = _indefinite_exact(P, nonconvex)
        feas, todo, decided = orig.clone(), ~orig, torch.zeros_like(orig)
        fb = torch.zeros(N, dtype=torch.int8, device=dev)
    sc = scalar & todo
    if bool(sc.any()):
        idx = sc.nonzero().squeeze(-1)
        Q = P if idx.numel() == N else P.subset(idx)
        us, fs, infs, _, proj = _exact.solve_exact_problem(Q, tol)
        ok = _scalar_certified(Q, us, fs & ~infs, proj)
        # infeasible verdicts of the closed form are exact (closed-form minimum over U)
        ok = ok | infs
        u[idx] = us
        feas[idx] = fs & ~infs
        fb[idx] = torch.where(infs, int(Fallback.INFEASIBLE), int(Fallback.NONE)).to(torch.int8)
        todo[idx] = ~ok
    if P.kind == "none" and P.k == 0 and bool((todo & ~decided).any()):
        # no bounds, no rows: the convexified rule in its eigenbasis (the interior point's
        # scaling misjudges far feasible sets of a rank-deficient H+, see _spectral)
        idx = (todo & ~decided).nonzero().squeeze(-1)
        us, fs, ins = _spectral.solve_convex_unbounded(P.subset(idx), tol)
        done = fs | ins
        u[idx] = torch.where(done.unsqueeze(-1), us, u[idx])
        feas[idx] = fs
        fb[idx] = torch.where(ins, int(Fallback.INFEASIBLE), int(Fallback.NONE)).to(torch.int8)
        todo[idx] = ~done
    its = 0
    if bool(todo.any()):
        idx = todo.nonzero().squeeze(-1)
        ug, fg, fbg, its = solve_general(P.subset(idx), tol)
        u[idx] = ug
        feas[idx] = fg
        fb[idx] = fbg
    return u, feas, fb, its, orig


def _with_gradients(P: Problem, u: torch.Tensor, feas: torch.Tensor, fb: torch.Tensor,
                    orig: torch.Tensor) -> torch.Tensor:
    """Attach implicit derivatives: the scalar closed form's own, the general KKT step else
    (on the original rule for the agents ``orig`` answered on it)."""
    from ._exact import detached

    sc = _scalar_ok(P) & ~orig
    out = u.clone()
    oi = orig.nonzero().squeeze(-1)
    if oi.numel():
        R = _gtrs.original_problem(P.subset(oi))  # with U: answers on a face of the box too
        with torch.no_grad():
            _, active = _certify.certificate(detached(R), u[oi], CERT_TOL)
        out = out.index_put((oi,), _certify.attach(R, u[oi], active, torch.ones_like(orig[oi])))
    if bool(sc.any()):
        idx = sc.nonzero().squeeze(-1)
        Q = P.subset(idx)
        infs = fb[idx] == int(Fallback.INFEASIBLE)
        out = out.index_put((idx,), _exact.attach_gradients(Q, u[idx], feas[idx], infs))
    rest = (~sc & ~orig).nonzero().squeeze(-1)
    if rest.numel():
        Q = P.subset(rest)
        with torch.no_grad():
            _, active = _certify.certificate(detached(Q), u[rest], CERT_TOL)
        use = feas[rest] & (fb[rest] == int(Fallback.NONE))
        out = out.index_put((rest,), _certify.attach(Q, u[rest], active, use))
    return out


class QPSolver:
    """Base class: ``solver.solve(P, tol=..., max_iter=...) -> QPResult`` on a validated
    problem; ``name`` is its key in :data:`SOLVERS`, ``code`` its ``Solver`` code."""

    name = ""
    code = Solver.EXACT

    def solve(self, P: Problem, *, tol: float, max_iter: int, nonconvex: str = "exact") -> QPResult:  # pragma: no cover
        raise NotImplementedError

    def __call__(self, H, p, s, u_nom, *, bounds=None, A=None, b=None, tol=1e-9, max_iter=50,
                 nonconvex="exact") -> QPResult:
        from . import solve

        kw = {} if bounds is None else {"bounds": bounds}
        return solve(H, p, s, u_nom, A=A, b=b, solver=self.name, tol=tol, max_iter=max_iter,
                     nonconvex=nonconvex, **kw)

    def __repr__(self) -> str:
        return f"{type(self).__name__}()"


class ExactSolver(QPSolver):
    """Exact for every agent: closed form for ``H = h I`` without rows, else the batched
    interior point with an active-set Newton polish; every answer KKT-certified, the
    infeasible ones replaced by the certified violation minimiser (docs/solvers.md)."""

    name = "exact"
    code = Solver.EXACT

    def solve(self, P: Problem, *, tol: float, max_iter: int, nonconvex: str = "exact") -> QPResult:
        from ._exact import detached, wants_grad

        acc = _Acc(P)
        grad = wants_grad(P)
        Pd = detached(P) if grad else P
        with torch.no_grad():
            u, feas, fb, its, orig = _answers(Pd, tol, nonconvex)
        acc.u = _with_gradients(P, u, feas, fb, orig) if grad else u
        acc.feasible, acc.fallback, acc.iterations = feas, fb, its
        acc.solver[:] = int(Solver.EXACT)
        return acc.finish(P, orig)


class AutoSolver(ExactSolver):
    """The exact solver (it applies to every agent); kept as the default name."""

    name = "auto"


class QpthSolver(QPSolver):
    """The qpth layer: SQP iterations, each one batched qpth call; every answer certified,
    the failures replaced by the exact answer (``Fallback.EXACT``)."""

    name = "qpth"
    code = Solver.QPTH

    def solve(self, P: Problem, *, tol: float, max_iter: int, nonconvex: str = "exact") -> QPResult:
        from ._exact import detached, wants_grad
        from . import _qpth

        grad = wants_grad(P)
        Pd = detached(P) if grad else P
        acc = _Acc(P)
        with torch.no_grad():
            # the SQP solves the convexified rule: the agents with an indefinite H whose original
            # problem the exact solver proves optimal take that answer (solver 0) and are left
            # out of the SQP's batch (its answer for them was discarded)
            ug, orig = _indefinite_exact(Pd, nonconvex)
            rest = (~orig).nonzero().squeeze(-1)
            sub = acc if rest.numel() == P.N else _Acc(Pd.subset(rest))
            _qpth.run(Pd if sub is acc else Pd.subset(rest), sub, tol, max_iter)
            if sub is not acc:
                acc.u, acc.feasible = ug.clone(), orig.clone()
                acc.u[rest], acc.feasible[rest], acc.fallback[rest] = sub.u, sub.feasible, sub.fallback
                acc.iterations, acc.cut_iters, acc.qpth_calls = sub.iterations, sub.cut_iters, sub.qpth_calls
                acc.info.update(sub.info)
            acc.info["qpth_batch"] = int(rest.numel())
        if grad:
            # the derivative belongs to the optimum, not to the method that found it: a
            # certified qpth answer (or the exact answer that replaced it) gets the same
            # implicit derivative as the exact solver's
            fb = torch.where(acc.fallback == int(Fallback.EXACT), int(Fallback.NONE), acc.fallback)
            acc.u = _with_gradients(P, acc.u, acc.feasible, fb.to(acc.fallback.dtype), orig)
        acc.solver[:] = int(Solver.QPTH)
        acc.solver = torch.where(orig, int(Solver.EXACT), acc.solver.long()).to(torch.int8)
        return acc.finish(P, orig)


#: Registry of solvers by name.
SOLVERS = {cls.name: cls() for cls in (ExactSolver, QpthSolver, AutoSolver)}
