"""The qpth layer: a batched SQP whose every iteration is ONE ``qpth`` call (internal).

Each agent is solved in the exact solver's scaled coordinates ``e`` (``_scale.Scaled``: the
target at ``e = 0``, every row normalised, nothing overflows)::

    minimise   e^T F e + phi.e
    subject to c_j(e) = e^T Q_j e + a_j.e + d_j <= 0     (the convexified rule; the norm ball)
               G e <= h                                  (box rows, extra rows)

Iteration ``k`` solves, for all agents not yet converged, in one batched ``QPFunction`` call,
the QP with the Lagrangian's Hessian ``W = 2F + 2 sum_j z_j Q_j`` (``2(I + lambda H)`` in the
original units, plus ``mu I`` for the ball), the quadratic rows linearised at ``e_k`` and the
linear rows exact. The multipliers ``z`` of the next iteration are fitted by least squares on
the QP's active rows at its solution. A step is accepted only if it decreases the l1 merit
``objective + rho * violation`` (Armijo), tried in order: the full step, the full step with a
second-order correction (a least-squares projection back onto the curved rows, no qpth call),
then halvings; an agent whose QP answer is not finite or whose step decreases nothing stops
(unconverged). Each agent stops on its own step length and violation, so its iterates do not
wait for the others. At most ``min(max_iter, MAX_CALLS)`` calls.

Converged agents are polished and certified by ``_certify.refine`` (the exact path's Newton
polish and KKT certificate); every other agent gets the exact answer (``Fallback.EXACT``, or
``Fallback.INFEASIBLE`` where the exact solver finds the rule infeasible), counted in ``info``.
qpth is imported lazily (inside :func:`_qp_function`), so importing :mod:`netalt.qp` does not
require it.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import torch

from ._common import Problem
from ._ipm import Conic, jacobian, polish, values

__all__ = ["QpthStats", "qp_call", "sqp", "MAX_CALLS"]

#: hard cap on the batched qpth calls of one solve (``max_iter`` can only lower it)
MAX_CALLS = 8
_PDIPM_EPS = 1e-14
_PDIPM_ITERS = 60
_FAR = 1e3  # padding rows e_1.x <= far (qpth goes wrong on an all-zero row: tests/test_qp.py)
# converged: an accepted step |d| <= STEP_TOL (1 + |e|) (scaled units, |e*| ~ 1) and no row
# violated by more than FEAS_TOL (rows are normalised); qpth's answers are accurate to ~1e-8
# there (measured), so the last digits come from a Newton polish on the active set of the
# last QP (quadratic: 1e-4 -> 1e-8 -> 1e-16), and the certificate decides
STEP_TOL = 1e-4
FEAS_TOL = 1e-6
KKT_TOL = 1e-6
_QP_TOL = 1e-7  # a qpth answer is its QP's KKT point to this (relative), else it is solved again
_ACT_TOL = 1e-7  # a QP row within this of equality counts as active for the multiplier fit
_ARMIJO = 1e-4
_HALVINGS = 10
_STALL = 2
_ROUND = 1e-13  # merit decreases below this (relative) are rounding, not progress
_SLACK_EPS = 1.0  # curvature of the slacks: qpth needs Q positive definite (no bias at t = 0; 1e-8 made
# its Schur complement overflow to NaN on simple feasible QPs, and a NaN agent stops the batch)
_M0 = 1e4  # price of a slack (rows normalised, |e*| ~ 1: multipliers ~ 1); fixed, as a price
# growing on one agent degraded qpth's batch-wide interior point for all (measured)


@dataclass
class QpthStats:
    """Counters of one qpth-layer solve: batched calls, SQP iterations, qpth exceptions."""

    calls: int = 0
    iterations: int = 0
    errors: list = field(default_factory=list)


def _qp_function():
    try:
        from qpth.qp import QPFunction  # noqa: WPS433 (lazy import on purpose)
    except ImportError as exc:  # pragma: no cover - depends on environment
        raise ImportError(
            "solver='qpth' needs the optional dependency qpth (pip install 'netalt[qpth]' or "
            "pip install qpth==0.0.18); solver='exact' works without it for H = h I and no extra rows"
        ) from exc
    return QPFunction


def qp_call(Q, q, G, h, stats: QpthStats) -> torch.Tensor:
    """ONE batched qpth call: ``min 1/2 x^T Q x + q.x s.t. G x <= h``, ``Q: (N, m, m)``,
    ``q: (N, m)``, ``G: (N, L, m)``, ``h: (N, L)``; returns ``x: (N, m)``, NaN rows on failure."""
    QPFunction = _qp_function()
    e = torch.empty(0, dtype=Q.dtype, device=Q.device)
    stats.calls += 1
    try:
        with torch.no_grad():
            x = QPFunction(verbose=-1, eps=_PDIPM_EPS, maxIter=_PDIPM_ITERS, check_Q_spd=False)(
                Q, q, G, h, e, e)
    except Exception as exc:  # qpth raises on singular KKT systems etc.
        stats.errors.append(repr(exc))
        return torch.full_like(q, float("nan"))
    if x is None or tuple(x.shape) != tuple(q.shape):
        return torch.full_like(q, float("nan"))
    return x


def _objective(K: Conic, e: torch.Tensor) -> torch.Tensor:
    return torch.einsum("nij,ni,nj->n", K.F, e, e) + (K.phi * e).sum(-1)


def _subproblem(K: Conic, e: torch.Tensor, z: torch.Tensor, M: torch.Tensor, hard: int):
    """The elastic QP of one SQP iteration at ``e: (N, m)``, as qpth data ``(W, q, G, h)`` in
    ``(x, t)``: ``x = e + step`` and one slack ``t >= 0`` per soft row, with ``z: (N, Cq)`` the
    multipliers of the quadratic rows and ``M: (N,)`` the price of a slack::

        min 1/2 x^T W x + q.x + M sum t + 1/2 EPS |t|^2
        s.t. linearised quadratic rows and the linear rows after the first ``hard``: row - t <= 0,
             the first ``hard`` linear rows (the box) exact, t >= 0.

    The slacks make every QP feasible: one agent's empty QP would stall qpth's batch-wide
    interior point for all (measured: 27 of 57 feasible agents wrong in one call). It is the
    quadratic model of the l1 merit with ``rho = M``. Also returns ``jn: (N, Cq)``, the norms the
    linearised rows were divided by (0: row left out)."""
    N, m = e.shape
    Cq = K.Q.shape[1]
    W = 2 * K.F + 2 * torch.einsum("nc,ncij->nij", z, K.Q)
    q = 2 * torch.einsum("nij,nj->ni", K.F, e) + K.phi - torch.einsum("nij,nj->ni", W, e)
    c, J = values(K, e)[:, :Cq], jacobian(K, e)[:, :Cq]
    jn = torch.linalg.vector_norm(J, dim=-1)
    use = jn > 1e-14
    safe = torch.where(use, jn, torch.ones_like(jn))
    # a row without gradient cannot be linearised: a far padding row e_1.x <= e_1.e + far instead
    # (left to its slack alone, 0.x - t <= -c, it was parallel to t >= 0: qpth's KKT matrix went
    # singular as the agent converged, and torch's LU raised for the whole batch); an agent whose
    # violated row has no gradient is stopped by the caller (the exact solver decides)
    far = _FAR * (1 + torch.linalg.vector_norm(e, dim=-1) + torch.linalg.vector_norm(q, dim=-1))
    e1 = torch.zeros(m, dtype=e.dtype, device=e.device)
    e1[0] = 1.0
    Gq = torch.where(use[..., None], J / safe[..., None], e1.expand(N, Cq, m))
    hq = torch.where(use, ((J * e[:, None]).sum(-1) - c) / safe, (e[:, :1] + far[:, None]).expand(N, Cq))
    Gs = torch.cat([Gq, K.G[:, hard:]], 1)
    hs = torch.cat([hq, K.h[:, hard:]], 1)
    ns = Gs.shape[1]
    dt, dev = e.dtype, e.device
    eye_s = torch.eye(ns, dtype=dt, device=dev).expand(N, ns, ns)
    Wt = torch.zeros(N, m + ns, m + ns, dtype=dt, device=dev)
    Wt[:, :m, :m] = W
    Wt[:, m:, m:] = _SLACK_EPS * eye_s
    qt = torch.cat([q, torch.ones(N, ns, dtype=dt, device=dev)], 1)
    zeros_h = torch.zeros(N, hard, ns, dtype=dt, device=dev)
    G = torch.cat([torch.cat([K.G[:, :hard], zeros_h], -1),
                   torch.cat([Gs, -eye_s / M[:, None, None]], -1),
                   torch.cat([torch.zeros(N, ns, m, dtype=dt, device=dev), -eye_s], -1)], 1)
    h = torch.cat([K.h[:, :hard], hs, torch.zeros(N, ns, dtype=dt, device=dev)], 1)
    return Wt, qt, G, h, torch.where(use, jn, torch.zeros_like(jn))


def _qp_multipliers(W, q, G, h, x):
    """Least-squares multipliers ``(N, L)`` of the QP's rows active at its solution ``x``:
    ``W x + q + G_act^T z = 0``, clipped at 0 (inactive rows get 0)."""
    act = (torch.einsum("nlm,nm->nl", G, x) - h) >= -_ACT_TOL * (1 + torch.linalg.vector_norm(x, dim=-1))[:, None]
    A = (G * act[..., None].to(G.dtype)).transpose(-1, -2)
    r = -(torch.einsum("nij,nj->ni", W, x) + q)
    z = torch.linalg.lstsq(A, r.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    return torch.where(act, z.clamp(min=0), torch.zeros_like(z)), act


def _qp_solved(W, q, G, h, x) -> torch.Tensor:
    """(N,) bool: ``x`` is a KKT point of its QP to ``_QP_TOL`` (primal rows, least-squares
    multipliers >= 0 with stationarity, complementarity), relative to the terms' size."""
    fin = torch.isfinite(x).all(-1)
    xs = torch.where(fin[:, None], x, torch.zeros_like(x))
    scale = 1 + torch.linalg.vector_norm(xs, dim=-1) + torch.linalg.vector_norm(q, dim=-1)
    slack = torch.einsum("nlm,nm->nl", G, xs) - h
    z, _ = _qp_multipliers(W, q, G, h, xs)
    stat = torch.einsum("nij,nj->ni", W, xs) + q + torch.einsum("nlm,nl->nm", G, z)
    ok = (slack.amax(-1) <= _QP_TOL * scale) & (torch.linalg.vector_norm(stat, dim=-1) <= _QP_TOL * scale)
    return fin & ok & ((z * slack.abs()).sum(-1) <= _QP_TOL * scale * scale)


def _solve_qps(W, q, G, h, stats: QpthStats) -> torch.Tensor:
    """The QPs in one batched qpth call, and once more (a second call) for the agents whose
    answer is not a KKT point of their QP while others' are: qpth returns the whole batch's
    current iterates when torch's LU fails on one agent's KKT matrix (a degenerate vertex as
    that agent converges; measured: 18 of 95 feasible agents of one batch left unconverged)."""
    x = qp_call(W, q, G, h, stats)
    ok = _qp_solved(W, q, G, h, x)
    if bool(ok.any()) and not bool(ok.all()):
        idx = (~ok).nonzero().squeeze(-1)
        x2 = qp_call(W[idx], q[idx], G[idx], h[idx], stats)
        ok2 = _qp_solved(W[idx], q[idx], G[idx], h[idx], x2) | ~torch.isfinite(x[idx]).all(-1)
        x = x.clone()
        x[idx] = torch.where(ok2[:, None], x2, x[idx])
    return x


def _merit(K: Conic, e: torch.Tensor, rho: torch.Tensor):
    """l1 merit ``objective + rho * sum of violations`` (N,) and the violation sum (N,)."""
    v = values(K, e).clamp(min=0).sum(-1)
    return _objective(K, e) + rho * v, v


def _model_decrease(K: Conic, e, d, W, rho):
    """Decrease ``(N,)`` of the merit predicted by the QP's model (objective to second order
    with ``W``, rows linearised) for the step ``d``: what an accepted step must partly achieve."""
    gf = 2 * torch.einsum("nij,nj->ni", K.F, e) + K.phi
    lin = values(K, e) + torch.einsum("ncm,nm->nc", jacobian(K, e), d)
    model = (gf * d).sum(-1) + 0.5 * torch.einsum("ni,nij,nj->n", d, W, d) + rho * lin.clamp(min=0).sum(-1)
    return rho * values(K, e).clamp(min=0).sum(-1) - model


def _correction(K: Conic, x: torch.Tensor, zq: torch.Tensor, act_lin: torch.Tensor) -> torch.Tensor:
    """Second-order correction at the full step ``x``: the least-norm ``delta`` with
    ``c_j(x) + J_j delta = 0`` on the quadratic rows active in the QP (or violated at ``x``) and
    on the linear rows active there (it removes the O(step^2) violation of the curved rows
    that makes an l1 merit reject good full steps near the solution)."""
    Cq = K.Q.shape[1]
    c, J = values(K, x), jacobian(K, x)
    rows = torch.cat([(zq > 0) | (c[:, :Cq] > 0), act_lin], 1).to(x.dtype)
    A = J * rows[..., None]
    delta = torch.linalg.lstsq(A, -(c * rows).unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    return x + delta


def _accept(K: Conic, e, d, x, xc, rho, pred):
    """The first of ``x`` (full step), ``xc`` (corrected) and ``e + 2^-k d`` whose merit
    decrease is at least ``_ARMIJO`` times the model's (rounding-level changes count as none).
    Returns ``(e_new, accepted)``."""
    phi0, v0 = _merit(K, e, rho)
    pred = torch.nan_to_num(pred, nan=0.0).clamp(min=0)
    slack = _ROUND * (1 + phi0.abs() + rho * v0)
    out, ok = e.clone(), torch.zeros_like(phi0, dtype=torch.bool)
    cands = [(x, 1.0), (xc, 1.0)] + [(e + 0.5 ** k * d, 0.5 ** k) for k in range(1, _HALVINGS + 1)]
    for cand, a in cands:
        ph, _ = _merit(K, cand, rho)
        good = ~ok & torch.isfinite(cand).all(-1) & (ph <= phi0 - _ARMIJO * a * pred - slack)
        out = torch.where(good[:, None], cand, out)
        ok |= good
    return out, ok


def _kkt_residual(K: Conic, x: torch.Tensor, zk: torch.Tensor) -> torch.Tensor:
    """|grad objective + J^T z| at ``x`` for multipliers ``zk: (N, C)`` (N,), scaled units."""
    r = 2 * torch.einsum("nij,nj->ni", K.F, x) + K.phi + torch.einsum("ncm,nc->nm", jacobian(K, x), zk)
    return torch.linalg.vector_norm(r, dim=-1)


def _iterate(K: Conic, e, z, M, hard: int, stats: QpthStats):
    """One SQP iteration for all agents of ``K`` (one qpth call).

    Returns ``(e, z, done, alive, zk, act)``: the new iterate and quadratic-row multipliers,
    ``done`` (converged), ``alive`` (a step was accepted or the agent converged), and the
    multipliers ``zk: (N, C)`` and active rows ``act: (N, C)`` of all rows of ``K`` in its order."""
    N, m = e.shape
    Cq, L = K.Q.shape[1], K.G.shape[1]
    W, q, G, h, jn = _subproblem(K, e, z, M, hard)
    xt = _solve_qps(W, q, G, h, stats)
    fin = torch.isfinite(xt).all(-1) & (xt.abs() < 1e150).all(-1)
    xt = torch.where(fin[:, None], xt, torch.cat([e, torch.zeros_like(xt[:, m:])], 1))
    zl, act = _qp_multipliers(W, q, G, h, xt)
    x = xt[:, :m]
    zq = zl[:, hard:hard + Cq] / torch.where(jn > 0, jn, torch.ones_like(jn))
    zk = torch.cat([zq, zl[:, :hard], zl[:, hard + Cq:Cq + L]], 1)
    act = torch.cat([act[:, hard:hard + Cq], act[:, :hard], act[:, hard + Cq:Cq + L]], 1)
    d = x - e
    xc = _correction(K, x, zq, act[:, Cq:])
    e_new, ok = _accept(K, e, d, x, xc, M, _model_decrease(K, e, d, W[:, :m, :m], M))
    # converged at the QP's answer x: KKT of the original problem there to KKT_TOL (an exact
    # model, e.g. a linear rule, stops after one call), or an accepted step so short that the
    # next Newton-like one would be at qpth's noise level; no row violated beyond FEAS_TOL. The
    # polish finishes it.
    en = 1 + torch.linalg.vector_norm(e, dim=-1)
    dn = torch.linalg.vector_norm(d, dim=-1)
    done = fin & ((ok & (dn <= STEP_TOL * en)) | (_kkt_residual(K, x, zk) <= KKT_TOL * en))
    done &= values(K, x).amax(-1) <= FEAS_TOL
    e_new = torch.where(done[:, None], x, e_new)
    # the linearised rows contain the convex rows they linearise: a QP that needs a slack means
    # an empty feasible set (or a multiplier above M): stop, the exact solver decides
    elastic = xt[:, m:].amax(-1) > FEAS_TOL * M
    elastic |= ((jn == 0) & (values(K, e)[:, :Cq] > FEAS_TOL)).any(-1)  # a violated row without gradient
    alive = fin & (ok | done) & ~elastic
    done &= ~elastic
    z = torch.where(alive[:, None], zq, z)
    run = alive & ~done
    if bool(run.any()):  # the EQP phase on the agents still running (no qpth call)
        e2, z2 = _newton_on_active_set(K, e_new, x, zk, act, M)
        e_new = torch.where(run[:, None], e2, e_new)
        z = torch.where(run[:, None], z2[:, :Cq], z)
    return e_new, z, done, alive, zk, act


def _newton_on_active_set(K: Conic, e_acc, x, zk, act, rho):
    """Newton on the KKT equations of the rows active in the QP (as equalities), from its
    answer ``x`` with its multipliers ``zk: (N, C)`` (``_ipm.polish``, no qpth call): once the
    QP has found the active set this converges quadratically whatever the multipliers of the
    QP's Hessian were, so the next call only confirms it. Kept where every multiplier stays
    >= 0 and the merit is no worse than at the accepted step ``e_acc``; else ``e_acc``.

    Returns ``(e (N, m), z (N, C))``."""
    ep, zp, okp = polish(K, x, zk, act, iters=3)
    okp &= torch.isfinite(ep).all(-1) & torch.isfinite(zp).all(-1)
    okp &= (zp >= -1e-12 * (1 + zp.abs().amax(-1, keepdim=True))).all(-1)
    ep = torch.where(okp[:, None], ep, e_acc)
    phi_a, v_a = _merit(K, e_acc, rho)
    phi_p, _ = _merit(K, ep, rho)
    use = okp & (phi_p <= phi_a + _ROUND * (1 + phi_a.abs() + rho * v_a))
    return torch.where(use[:, None], ep, e_acc), torch.where(use[:, None], zp.clamp(min=0), zk)


def sqp(K: Conic, e0: torch.Tensor, max_calls: int, stats: QpthStats, *, hard: int = 0):
    """The SQP from ``e0: (N, m)``, one batched qpth call per iteration for the agents still
    running, at most ``max_calls`` calls; the first ``hard`` linear rows of ``K`` (the box)
    are kept exact in every QP, the other rows get slacks. Converged agents are polished by
    Newton on the KKT equations of the rows active in their last QP (``_ipm.polish``).

    Returns ``(e (N, m), converged (N,) bool, iterations (N,) long)``.
    """
    N = e0.shape[0]
    dev, dt = e0.device, e0.dtype
    C = K.C
    e = e0.clone()
    z = torch.zeros(N, K.Q.shape[1], dtype=dt, device=dev)
    zk = torch.zeros(N, C, dtype=dt, device=dev)
    act = torch.zeros(N, C, dtype=torch.bool, device=dev)
    M = torch.full((N,), _M0, dtype=dt, device=dev)
    conv = torch.zeros(N, dtype=torch.bool, device=dev)
    alive = torch.isfinite(e0).all(-1)
    its = torch.zeros(N, dtype=torch.long, device=dev)
    best = values(K, e0).clamp(min=0).amax(-1)
    stall = torch.zeros(N, dtype=torch.long, device=dev)
    for _ in range(max_calls):
        idx = (alive & ~conv).nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        Ki = K.subset(idx)
        ei, zi, di, ai, zki, acti = _iterate(Ki, e[idx], z[idx], M[idx], hard, stats)
        e[idx], z[idx], zk[idx], act[idx] = ei, zi, zki, acti
        # an agent whose violation has not halved in _STALL iterations is most likely infeasible
        # (the exact solver decides): it would hold every later batched call
        v = values(Ki, ei).clamp(min=0).amax(-1)
        better = v <= 0.5 * best[idx]
        stall[idx] = torch.where(better, torch.zeros_like(stall[idx]), stall[idx] + 1)
        best[idx] = torch.minimum(best[idx], v)
        conv[idx], alive[idx] = di, ai & (di | (stall[idx] < _STALL))
        its[idx] += 1
    stats.iterations = max(stats.iterations, int(its.max()) if N else 0)
    idx = conv.nonzero().squeeze(-1)
    if idx.numel():
        ep, _, okp = polish(K.subset(idx), e[idx], zk[idx], act[idx], iters=3)
        okp &= torch.isfinite(ep).all(-1)
        e[idx] = torch.where(okp[:, None], ep, e[idx])
    return e, conv, its


def _attempt(P: Problem, max_calls: int, stats: QpthStats):
    """SQP, then the exact path's polish and certificate, on all agents of ``P``.

    Returns ``(u (N, m), certified (N,) bool, converged (N,) bool)``.
    """
    from ._certify import certificate, refine
    from ._general import CERT_TOL
    from ._scale import Scaled

    S = Scaled(P)
    e0 = S.to_e(P.project_U(P.u_nom))
    e, conv, _ = sqp(S.conic, e0, max_calls, stats, hard=2 * P.m if P.kind == "box" else 0)
    u = torch.where(conv[:, None], S.to_u(e), P.project_U(P.u_nom))
    ok = torch.zeros(P.N, dtype=torch.bool, device=u.device)
    idx = (conv & torch.isfinite(u).all(-1)).nonzero().squeeze(-1)
    if idx.numel():
        Pi = P.subset(idx)
        ur, oki = refine(Pi, u[idx], CERT_TOL)
        us = Pi.project_U(ur)  # undo rounding outside U, then certify what is returned
        moved = (us != ur).any(-1)
        if bool(moved.any()):
            oki = oki & (~moved | certificate(Pi, us, CERT_TOL)[0])
        u[idx], ok[idx] = us, oki
    return u, ok, conv


def run(P: Problem, acc, tol: float, max_iter: int) -> None:
    """The qpth path for all agents of ``P`` into the accumulator ``acc``: SQP answers that
    pass the KKT certificate are kept; the others get the exact answer (fallback 2, or 1
    where the exact solver finds the rule infeasible), counted in ``acc.info``."""
    from .solvers import exact_answers
    from .types import Fallback

    if P.N == 0:
        return
    stats = QpthStats()
    u, ok, conv = _attempt(P, min(int(max_iter), MAX_CALLS), stats)
    feasible = ok.clone()
    fallback = torch.zeros(P.N, dtype=torch.int8, device=u.device)
    if bool((~ok).any()):
        fidx = (~ok).nonzero().squeeze(-1)
        ue, fe, fbe, its = exact_answers(P.subset(fidx), tol)
        acc.iterations = its
        u[fidx] = ue
        feasible[fidx] = fe
        fallback[fidx] = torch.where(fbe == int(Fallback.NONE), int(Fallback.EXACT), fbe).to(torch.int8)
    acc.u, acc.feasible, acc.fallback = u, feasible, fallback
    acc.qpth_calls = stats.calls
    acc.cut_iters = stats.iterations
    acc.info["qpth_errors"] = list(stats.errors)
    acc.info["qpth_check_failed"] = int((~ok).sum())
    acc.info["qpth_not_converged"] = int((~conv).sum())
    acc.info["qpth_sqp_iterations"] = stats.iterations
