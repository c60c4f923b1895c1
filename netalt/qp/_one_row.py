"""Exact solve of the one-row problems of the interior point (the rule without bounds or
extra rows) by Newton on the rule's multiplier (internal; used by :func:`netalt.qp._ipm.ipm`).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

import torch

if TYPE_CHECKING:  # the interior point's problem type; imported for annotations only
    from ._ipm import Conic

__all__ = ["one_row_dual", "matvec", "EPS", "DIVERGED", "DUAL_ITERS", "GROW"]

EPS = 1e-13  # relative residuals at which the interior point (and this solve) stops
DIVERGED = 1e10  # a multiplier beyond this (rows are normalised): most likely infeasible
DUAL_ITERS = 40  # Newton steps on the multiplier of a one-row problem
GROW = 8.0  # least growth of that multiplier while its root is not bracketed


def matvec(A: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product ``A (N, ..., r, m) @ x (N, m) -> (N, ..., r)`` (one
    ``matmul``: einsum's per-call planning costs more than these small products)."""
    xs = x.reshape(x.shape[0], *([1] * (A.dim() - 3)), x.shape[1], 1)
    return torch.matmul(A, xs).squeeze(-1)


def one_row_dual(K: "Conic", *, iters: int = DUAL_ITERS):
    """Exact solve of the agents of ``K`` with one constraint, a curved row (``C = Cq = 1``:
    the rule without bounds), by Newton on its multiplier.

    With ``M(lam) = 2 (F + lam Q)`` positive definite, stationarity gives
    ``e(lam) = -M^{-1} (phi + lam a)``, and ``phi(lam) = c(e(lam))`` decreases
    (``phi' = -grad c^T M^{-1} grad c``, the derivative of the concave dual function):
    ``lam = 0`` where ``c(e(0)) <= 0``, else the root of ``phi``, bracketed (Newton steps that
    leave the bracket are replaced by bisection, geometric once the lower end is positive;
    while no upper end is known and a step does not halve the row's value, the multiplier
    grows at least ``GROW`` times).
    An agent whose multiplier passes ``DIVERGED`` is stopped (most likely infeasible: the
    violation problem decides, as for the interior point). The polish and the certificate
    judge every answer as they judge the interior point's.

    Returns ``(e (N, m), z (N, 1), w (N, 1), done (N,), stopped (N,), iters (N,))``; agents
    neither done nor stopped (``M(0)`` not positive definite, or no convergence in ``iters``
    Newton steps) are left to the interior point.
    """
    N, m = K.phi.shape
    dt, dev = K.phi.dtype, K.phi.device
    e = torch.zeros(N, m, dtype=dt, device=dev)
    c = torch.zeros(N, dtype=dt, device=dev)
    lam_out = torch.zeros_like(c)
    done = torch.zeros(N, dtype=torch.bool, device=dev)
    stopped = torch.zeros_like(done)
    n_it = torch.full((N,), iters, dtype=torch.long, device=dev)
    # the working set (compacted when it has shrunk by a quarter): agents still iterating
    act = torch.arange(N, device=dev)
    F, phi, Q, a, d = K.F, K.phi, K.Q[:, 0], K.a[:, 0], K.d[:, 0]
    lam = torch.zeros_like(c)
    lo = torch.zeros_like(c)
    hi = torch.full_like(c, float("inf"))
    c_prev = torch.full_like(c, float("inf"))
    live = torch.ones_like(done)
    for k in range(iters + 1):
        if 4 * int(live.sum()) < 3 * act.numel():
            keep = live.nonzero().squeeze(-1)
            act, F, phi, Q, a, d = act[keep], F[keep], phi[keep], Q[keep], a[keep], d[keep]
            lam, lo, hi, c_prev, live = lam[keep], lo[keep], hi[keep], c_prev[keep], live[keep]
        L, info = torch.linalg.cholesky_ex(2 * (F + lam[:, None, None] * Q))
        ek = -torch.cholesky_solve((phi + lam[:, None] * a).unsqueeze(-1), L).squeeze(-1)
        Qe = matvec(Q, ek)
        ck = ((Qe + a) * ek).sum(-1) + d
        ea = ek.abs()
        size = ((matvec(Q.abs(), ea) + a.abs()) * ea).sum(-1) + d.abs() + 1e-300
        # M(lam) not positive definite, or a non-finite point: left to the interior point
        live = live & (info == 0) & torch.isfinite(ck) & torch.isfinite(ek).all(-1)
        fin = live & ((ck.abs() <= EPS * size) | ((lam == 0) & (ck <= 0)))
        run = live & ~fin
        last = k == iters or not bool(run.any())
        if bool(fin.any()):
            fi = fin.nonzero().squeeze(-1)
            ids = act[fi]
            e[ids], c[ids], lam_out[ids] = ek[fi], ck[fi], lam[fi]
            done[ids] = True
            n_it[ids] = k
        if last:
            break
        g = 2 * Qe + a
        dphi = -(g * torch.cholesky_solve(g.unsqueeze(-1), L).squeeze(-1)).sum(-1)
        lam_new, lo, hi = _next_multiplier(lam, lo, hi, ck, c_prev, dphi, run)
        c_prev = ck
        # a multiplier beyond 1e10 (the row is normalised): stopped at the last point reached
        div = run & (lam_new > DIVERGED)
        if bool(div.any()):
            di = div.nonzero().squeeze(-1)
            ids = act[di]
            e[ids], c[ids], lam_out[ids] = ek[di], ck[di], lam_new[di]
            stopped[ids] = True
            n_it[ids] = k + 1
        live = run & ~div
        lam = torch.where(live, lam_new, lam)
    skip = ~(done | stopped)
    z = torch.where(skip, torch.zeros_like(lam_out), lam_out).clamp(min=1e-300).unsqueeze(-1)
    w = torch.where(lam_out > 0, c.abs(), -c).clamp(min=1e-300).unsqueeze(-1)
    return e, z, w, done, stopped, n_it


def _next_multiplier(lam, lo, hi, ck, c_prev, dphi, run):
    """The next multiplier of the agents ``run``: the bracket ``[lo, hi]`` updated with the
    row's value ``ck`` at ``lam``, the Newton step ``lam - ck / dphi`` where it stays inside,
    else bisection (geometric once ``lo > 0``). Returns ``(lam_new, lo, hi)``, all ``(N,)``."""
    lo = torch.where(run & (ck > 0), lam, lo)
    hi = torch.where(run & (ck < 0), lam, hi)
    newton = lam - ck / dphi
    # no upper end known and the row's value not halved by the last step (an infeasible
    # agent: the value levels off at the row's least value > 0): at least GROW times
    # further, so that its multiplier passes DIVERGED in about 12 steps (a root
    # overshot is bracketed)
    slow = ~torch.isfinite(hi) & (lo > 0) & (ck > 0.5 * c_prev)
    newton = torch.where(slow, torch.maximum(newton, GROW * lam), newton)
    inside = torch.isfinite(newton) & (newton > lo) & (newton < hi)
    bisect = torch.where(torch.isfinite(hi), torch.where(lo > 0, torch.sqrt(lo * hi), 0.5 * hi),
                         GROW * lo + 1)
    return torch.where(inside, newton, bisect), lo, hi
