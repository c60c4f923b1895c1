"""The convexified rule without bounds or rows, solved in its eigenbasis (internal).

``min |u - u_t|^2  s.t.  u^T H+ u + p.u + s <= 0`` over ``R^m`` (``H+`` the PSD part, made from
``eigh(H)`` with the eigenvalues clipped at 0, as ``_common.convexify`` makes it): with
``y = V^T u``, ``a = V^T u_t``, ``q = V^T p``, ``y(lam) = (a - lam q/2) / (1 + lam d)`` and
``g(y(lam))`` decreases on ``lam >= 0``; its root is bisected (binary exponent of ``lam`` in
scaled units, ``2^-1000 .. 2^500``, then ``lam`` within its octave; only ``+ * /``, so an
agent's answer does not depend on its batch). Where ``g`` stays positive the rule's least value
is attained (``q`` has no component on the null space of ``H+``) and the violation minimiser
closest to ``u_t`` is in closed form: ``y_i = -q_i / (2 d_i)`` on ``d_i > 0`` and ``y_i = a_i``
on the null space.

Why: the interior point measures its distances in units of the first-order distance
``g(u_t)/|grad g(u_t)|``; with a rank-deficient ``H+`` and a tiny ``p`` the feasible set can be
2e4-4e7 away while that estimate is 0.04, and the interior point gave up (false "infeasible",
``docs/solvers.md``). Every answer is still certified by the general KKT certificate; the
infeasible ones by the rule's gradient vanishing at them (relative 1e-10) and by lying within the
documented trust ball; the rest are left to the interior point.
"""
from __future__ import annotations

import torch

from ._common import Problem
from ._gtrs import fixed_sum, scaled_eig, smallest_feasible, smallest_feasible_newton
from ._scale import times_pow2 as _ld

__all__ = ["solve_convex_unbounded", "kkt_ok"]

_EXP_LO, _EXP_HI = -1000, 500
_BISECTIONS = 56


def _y_of(lam, d, a, q):
    return (a - 0.5 * lam.unsqueeze(-1) * q) / (1 + lam.unsqueeze(-1) * d)


def _g(y, d, q, s):
    return fixed_sum(d * y * y) + fixed_sum(q * y) + s


def _g_at(lam, d, a, q, s):
    """The rule's value at ``y(lam)``, ``(N,)``."""
    return _g(_y_of(lam, d, a, q), d, q, s)


def _g_and_slope(lam, d, a, q, s):
    """``g(y(lam))`` (the numbers of :func:`_g_at`), ``dg/dlam = -sum_i grad_i^2 / (2 (1 + lam
    d_i))`` and the size of g's terms (for ``_gtrs.smallest_feasible_newton``)."""
    y = _y_of(lam, d, a, q)
    grad = 2 * d * y + q
    slope = -0.5 * fixed_sum(grad * grad / (1 + lam.unsqueeze(-1) * d))
    return _g(y, d, q, s), slope, fixed_sum(d.abs() * y * y) + fixed_sum((q * y).abs()) + s.abs()


def _root(d, a, q, s):
    """Smallest scaled multiplier with ``g(y(lam)) <= 0`` (``2^_EXP_HI`` if none): by Newton
    (``_gtrs.smallest_feasible_newton``) where every scaled eigenvalue is at least ``2^-20``
    (``y`` stays within ``2^20`` of the scale), by bisection elsewhere (a rank-deficient or
    nearly so ``H+`` whose feasible set lies 1e15 away is certified only at the bisection's
    last-bit root). Each agent's own eigenvalues decide: no dependence on the batch."""
    lam = torch.empty_like(s)
    pd = d[:, 0] >= 2.0**-20
    for mask, newton in ((pd, True), (~pd, False)):
        idx = mask.nonzero().squeeze(-1)
        if idx.numel():
            args = (d[idx], a[idx], q[idx], s[idx])
            lam[idx] = (smallest_feasible_newton(_g_at, _g_and_slope, args, exp_lo=_EXP_LO, exp_hi=_EXP_HI,
                                                 max_steps=_BISECTIONS) if newton else
                        smallest_feasible(_g_at, args, exp_lo=_EXP_LO, exp_hi=_EXP_HI, bisections=_BISECTIONS))
    return lam


def kkt_ok(P: Problem, u: torch.Tensor, tol: float) -> torch.Tensor:
    """``(N,)`` bool: KKT of the convexified rule at ``u`` in the matrix form, every residual
    against the rounding scale of its own terms (so that ``eps |H+| |u|`` counts, which the
    general certificate leaves out of stationarity: at ``|u| ~ 4e7`` with a multiplier of 5e10
    it alone is 1e-6 of the gradient): rule value vs ``|u|^T |H+| |u| + |p|.|u| + |s|``,
    ``lam >= 0`` fitted from stationarity, ``|2 (u - u_t) + lam grad g|`` vs ``2 |u - u_t| +
    lam (2 |H+| |u| + |p|)``, ``lam |g|`` vs ``|u - u_t|^2 + lam terms``."""
    r = 2 * (u - P.u_nom)
    G = 2 * torch.einsum("nij,nj->ni", P.Hc, u) + P.p
    Gs = 2 * torch.einsum("nij,nj->ni", P.Hc.abs(), u.abs()) + P.p.abs()
    g = P.rule(u, convex=True)
    terms = (u.abs() * torch.einsum("nij,nj->ni", P.Hc.abs(), u.abs())).sum(-1) + (P.p * u).abs().sum(-1) + P.s.abs()
    gg = (G * G).sum(-1)
    lam = torch.where(gg > 0, -(r * G).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg)), torch.zeros_like(gg))
    lp = lam.clamp(min=0)
    stat = (r + lp.unsqueeze(-1) * G).abs().amax(-1) <= tol * (r.abs().amax(-1) + lp * Gs.amax(-1))
    f = 0.25 * (r * r).sum(-1)
    comp = lp * g.abs() <= tol * (f + lp * terms)
    ok = (g <= tol * terms) & (lam >= -tol * lp.clamp(min=1)) & stat & comp
    return ok & torch.isfinite(u).all(-1)


def polish(P: Problem, u: torch.Tensor, active: torch.Tensor, iters: int = 2) -> torch.Tensor:
    """Newton on the matrix-form KKT equations ``2 (u - u_t) + lam grad g(u) = 0``, ``g(u) = 0``
    from ``u`` (agents ``active``): the eigenbasis root carries the rounding of ``V`` (``eps |H+|
    |u|``), which at ``|u| ~ 4e7`` put the answer 1e-6 (relative distance) behind Clarabel's on
    the matrix-form rule. A step is kept where it makes the KKT residuals smaller."""
    if not bool(active.any()):  # no step is taken where no agent is active
        return u
    m = u.shape[-1]
    eye = torch.eye(m, dtype=u.dtype, device=u.device)
    res = _residual(P, u)
    for _ in range(iters):
        r = 2 * (u - P.u_nom)
        G = 2 * torch.einsum("nij,nj->ni", P.Hc, u) + P.p
        gg = (G * G).sum(-1)
        lam = torch.where(gg > 0, -(r * G).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg)),
                          torch.zeros_like(gg)).clamp(min=0)
        K = torch.cat([torch.cat([2 * eye + 2 * lam[:, None, None] * P.Hc, G.unsqueeze(-1)], -1),
                       torch.cat([G.unsqueeze(-2), torch.zeros_like(G[:, :1, None])], -1)], -2)
        F = torch.cat([r + lam.unsqueeze(-1) * G, P.rule(u, convex=True).unsqueeze(-1)], -1)
        sol, info = torch.linalg.solve_ex(K, -F.unsqueeze(-1))
        step = sol.squeeze(-1)[:, :m]
        good = active & (info == 0) & torch.isfinite(step).all(-1)
        un = u + torch.where(good.unsqueeze(-1), step, torch.zeros_like(step))
        res_n = _residual(P, un)
        keep = good & (res_n <= res)
        u = torch.where(keep.unsqueeze(-1), un, u)
        res = torch.where(keep, res_n, res)  # the residual of the point kept (row by row the same numbers)
    return u


def _residual(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """Worst relative KKT residual (stationarity with the fitted multiplier, rule value)."""
    r = 2 * (u - P.u_nom)
    G = 2 * torch.einsum("nij,nj->ni", P.Hc, u) + P.p
    Gs = 2 * torch.einsum("nij,nj->ni", P.Hc.abs(), u.abs()) + P.p.abs()
    gg = (G * G).sum(-1)
    lam = torch.where(gg > 0, -(r * G).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg)),
                      torch.zeros_like(gg)).clamp(min=0)
    stat = (r + lam.unsqueeze(-1) * G).abs().amax(-1) / (r.abs().amax(-1) + lam * Gs.amax(-1) + 1e-300)
    terms = (u.abs() * torch.einsum("nij,nj->ni", P.Hc.abs(), u.abs())).sum(-1) + (P.p * u).abs().sum(-1) + P.s.abs()
    return torch.maximum(stat, P.rule(u, convex=True).abs() / (terms + 1e-300))


def solve_convex_unbounded(P: Problem, tol: float):
    """Answers for agents of ``P`` (``kind='none'``, no rows, any symmetric ``H``; the
    convexified rule). Returns ``(u (N, m), feasible (N,), infeasible (N,))``: ``feasible``
    marks certified optima, ``infeasible`` certified violation minimisers (fallback 1); the
    other agents are undecided."""
    from ._certify import certificate, primal_ok
    from ._general import CERT_TOL
    from ._scale import Scaled

    ev, V = torch.linalg.eigh(P.H)
    ev = ev.clamp(min=0)  # H+ exactly as _common.convexify builds it (tiny eigenvalues kept:
    # at |u| ~ 1e7 an eigenvalue of 1e-17 moves stationarity by 1e-7)
    d, V, a, q, s, es, _ = scaled_eig(P, (ev, V))
    inactive = _g(a, d, q, s) <= 0
    lam = _root(d, a, q, s)
    y = _y_of(lam, d, a, q)
    found = inactive | (_g(y, d, q, s) <= 0)
    y = torch.where(inactive.unsqueeze(-1), a, y)
    pos = d > 0
    yv = torch.where(pos, -q / torch.where(pos, 2 * d, torch.ones_like(d)), a)
    y = torch.where(found.unsqueeze(-1), y, yv)
    u = _ld(fixed_sum(V * y.unsqueeze(-2)), es)
    u = torch.where(inactive.unsqueeze(-1), P.u_nom, u)
    u = polish(P, u, found & ~inactive)
    feas = found & certificate(P, u, CERT_TOL)[0]
    # the matrix-form check for the agents the general certificate rejects (computed for
    # those only: the same verdicts, row by row)
    redo = (found & ~feas).nonzero().squeeze(-1)
    if redo.numel():
        feas[redo] = kkt_ok(P.subset(redo), u[redo], CERT_TOL)
    if bool(found.all()):  # the infeasible verdict below needs ~found
        return u, feas, torch.zeros_like(feas)
    # infeasible: the rule's least value exceeds tol at its (closed-form) minimiser, whose
    # gradient vanishes there, within the trust ball of docs/solvers.md
    gv = P.rule(u, convex=True)
    grad = 2 * torch.einsum("nij,nj->ni", P.Hc, u) + P.p
    gsz = 2 * torch.einsum("nij,nj->ni", P.Hc.abs(), u.abs()) + P.p.abs()
    flat = (grad.abs() <= 1e-10 * gsz.amax(-1, keepdim=True)).all(-1)
    near = (u - P.u_nom).norm(dim=-1) <= Scaled(P).trust_radius()
    infeas = ~found & flat & near & (gv > tol) & ~primal_ok(P, u, CERT_TOL) & torch.isfinite(u).all(-1)
    return u, feas, infeas
