"""The qpth layer: a batched SQP whose every iteration is ONE ``qpth`` call (internal).

Each agent is solved in the exact solver's scaled coordinates (``_scale.Scaled``).
Iteration ``k`` (``_sqp.iterate``) solves, for all agents not yet done, in one batched
``QPFunction`` call, the QP with the Lagrangian's Hessian ``2(I + lambda H+ (+ mu I))``, the
rule (and ball) linearised, the box and extra rows exact, slacks on the soft rows; a step must
decrease the l1 merit; then Newton on the QP's active set. Each agent stops on its own tests;
at most ``min(max_iter, MAX_CALLS)`` calls in all.

Converged agents are polished and certified by ``_certify.refine`` (the exact path's Newton
polish and KKT certificate); every other agent gets the exact answer (``Fallback.EXACT``, or
``Fallback.INFEASIBLE`` where the exact solver finds the rule infeasible), counted in ``info``.
qpth is imported lazily (inside :func:`_qp_function`), so importing :mod:`netalt.qp` does not
require it.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field

import torch

from ._common import Problem
from . import _sqp
from ._ipm import Conic, polish, values

__all__ = ["QpthStats", "qp_call", "sqp", "MAX_CALLS"]

#: hard cap on the batched qpth calls of one solve (``max_iter`` can only lower it)
MAX_CALLS = 8
_PDIPM_ITERS = 30
_STALL = 2  # iterations without halving the violation before an agent is stopped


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
            # qpth's stopping rules are batch-wide (every agent's residual below eps, no agent
            # improved in notImprovedLim iterations): an agent's answer, its best iterate, then
            # depended on the other agents of the batch. Every call runs _PDIPM_ITERS iterations.
            x = QPFunction(verbose=-1, eps=0.0, notImprovedLim=_PDIPM_ITERS + 1, maxIter=_PDIPM_ITERS,
                           check_Q_spd=False)(Q, q, G, h, e, e)
    except Exception as exc:  # qpth raises on singular KKT systems etc.
        stats.errors.append(repr(exc))
        return torch.full_like(q, float("nan"))
    if x is None or tuple(x.shape) != tuple(q.shape):
        return torch.full_like(q, float("nan"))
    return x


def sqp(K: Conic, e0: torch.Tensor, max_calls: int, stats: QpthStats, *, hard: int = 0):
    """The SQP from ``e0: (N, m)``, one batched qpth call per iteration for the agents still
    running, at most ``max_calls`` iterations (and calls); the first ``hard`` linear rows of ``K``
    (the box) exact in every QP. Converged agents are polished by Newton on the rows active in
    their last QP. Whether an agent runs, stops or converges is decided on its own data only.

    Returns ``(e (N, m), converged (N,) bool, iterations (N,) long)``.
    """
    N, dev, dt = e0.shape[0], e0.device, e0.dtype
    e, z = e0.clone(), torch.zeros(N, K.Q.shape[1], dtype=dt, device=dev)
    zk, act = torch.zeros(N, K.C, dtype=dt, device=dev), torch.zeros(N, K.C, dtype=torch.bool, device=dev)
    M = torch.full((N,), _sqp.M0, dtype=dt, device=dev)
    conv = torch.zeros(N, dtype=torch.bool, device=dev)
    alive, its = torch.isfinite(e0).all(-1), torch.zeros(N, dtype=torch.long, device=dev)
    best, stall = values(K, e0).clamp(min=0).amax(-1), torch.zeros(N, dtype=torch.long, device=dev)
    qp, start = functools.partial(qp_call, stats=stats), stats.calls
    while stats.calls - start < max_calls:
        # each agent at most max_calls iterations of its own (one that stays where it is because
        # its QP was not solved still spends one), whatever its batch
        idx = (alive & ~conv & (its < max_calls)).nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        Ki = K.subset(idx)
        ei, zi, di, ai, _, zki, acti = _sqp.iterate(Ki, e[idx], z[idx], M[idx], hard, qp)
        e[idx], z[idx], zk[idx], act[idx] = ei, zi, zki, acti
        # an agent whose violation has not halved in _STALL iterations is most likely infeasible
        # (the exact solver decides): it would hold every later batched call
        v = values(Ki, ei).clamp(min=0).amax(-1)
        stall[idx] = torch.where(v <= 0.5 * best[idx], torch.zeros_like(stall[idx]), stall[idx] + 1)
        best[idx] = torch.minimum(best[idx], v)
        conv[idx], alive[idx] = di, ai & (di | (stall[idx] < _STALL))
        its[idx] += 1
    stats.iterations = max(stats.iterations, int(its.max()) if N else 0)
    idx = conv.nonzero().squeeze(-1)
    if idx.numel():
        ep, _, okp = polish(K.subset(idx), e[idx], zk[idx], act[idx], iters=3)
        e[idx] = torch.where((okp & torch.isfinite(ep).all(-1))[:, None], ep, e[idx])
    return e, conv, its


def _attempt(P: Problem, max_calls: int, stats: QpthStats):
    """SQP, then the exact path's polish and certificate, on all agents of ``P``.

    Returns ``(u (N, m), certified (N,) bool, converged (N,) bool)``.
    """
    from ._certify import certificate, refine
    from ._general import CERT_TOL
    from ._scale import Scaled

    S = Scaled(P)
    start = P.project_U(P.u_nom)
    e, conv, _ = sqp(S.conic, S.to_e(start), max_calls, stats, hard=2 * P.m if P.kind == "box" else 0)
    u = torch.where(conv[:, None], S.to_u(e), start)
    ok = torch.zeros(P.N, dtype=torch.bool, device=u.device)
    idx = (conv & torch.isfinite(u).all(-1)).nonzero().squeeze(-1)
    if idx.numel():
        Pi = P.subset(idx)
        ur, oki = refine(Pi, u[idx], CERT_TOL)
        us = Pi.project_U(ur)  # undo rounding outside U, then certify what is returned
        shifted = (us != ur).any(-1)
        if bool(shifted.any()):
            oki = oki & (~shifted | certificate(Pi, us, CERT_TOL)[0])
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
