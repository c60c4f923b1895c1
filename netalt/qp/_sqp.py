"""One iteration of the qpth layer's SQP on scaled problems (internal; ``_qpth`` drives it).

Per agent, in scaled coordinates ``e`` (``_scale.Scaled``)::

    minimise   e^T F e + phi.e
    subject to c_j(e) = e^T Q_j e + a_j.e + d_j <= 0     (the convexified rule; the norm ball)
               G e <= h                                  (box rows, extra rows)

:func:`iterate` builds the elastic QP of the iteration (Lagrangian Hessian, quadratic rows
linearised, slacks), has it solved by the batched QP solver it is given (qpth), accepts a step
on the l1 merit and takes a Newton step on the QP's active set. See docs/solvers.md, "The qpth
layer".
"""
from __future__ import annotations

import torch

from ._ipm import Conic, jacobian, polish, values

__all__ = ["iterate", "FEAS_TOL", "M0"]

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
_ROUND = 1e-13  # merit decreases below this (relative) are rounding, not progress
# curvature of the slacks: qpth needs Q positive definite (no bias at t = 0); 1e-8 made its
# Schur complement overflow to NaN on simple feasible QPs, and a NaN agent stops the batch
_SLACK_EPS = 1.0
#: price of a slack (rows normalised, |e*| ~ 1: multipliers ~ 1), fixed: a price growing on
#: one agent degraded qpth's batch-wide interior point for all (measured)
M0 = 1e4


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


def _solve_qps(W, q, G, h, qp):
    """The QPs in one batched qpth call; returns ``(x, solved)``, ``solved`` where ``x`` is its
    QP's KKT point (:func:`_qp_solved`). qpth returns the whole batch's current iterates when
    torch's LU fails on one agent's KKT matrix (a degenerate vertex as that agent converges;
    measured: 18 of 95 feasible agents of one batch left unconverged); such an agent is solved
    again in the next call (:func:`iterate`). It used to be solved again in a second call of the
    same iteration, but only where other agents' QPs were solved: its answer depended on them."""
    x = qp(W, q, G, h)
    return x, _qp_solved(W, q, G, h, x)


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


def iterate(K: Conic, e, z, M, hard: int, qp):
    """One SQP iteration for all agents of ``K``: one call of the batched QP solver
    ``qp(W, q, G, h) -> x``; ``e: (N, m)``, ``z: (N, Cq)`` the quadratic rows' multipliers,
    ``M: (N,)`` the slacks' price, the first ``hard`` linear rows (the box) exact in the QP.
    Every decision is the agent's own (its QP, its step), never the batch's.

    Returns ``(e, z, done, alive, solved, zk, act)``: the new iterate and multipliers, ``done``
    (converged), ``alive`` (a step was accepted, the agent converged, or its QP was not solved
    and it stays where it is for the next call), ``solved`` (the QP's answer is its KKT point),
    and the multipliers ``zk: (N, C)`` and active rows ``act: (N, C)`` of all rows of ``K`` in
    its order."""
    N, m = e.shape
    Cq, L = K.Q.shape[1], K.G.shape[1]
    W, q, G, h, jn = _subproblem(K, e, z, M, hard)
    xt, solved = _solve_qps(W, q, G, h, qp)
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
    # a QP qpth did not solve and whose step is not accepted: the agent stays where it is and is
    # solved again in the next call (its budget and stall count are its own, see _qpth.sqp)
    again = ~solved & ~ok & ~done & torch.isfinite(e).all(-1)
    e_new = torch.where(again[:, None], e, e_new)
    return e_new, z, done, alive | again, solved, zk, act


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
