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

from ._common import Problem, mv
from ._gtrs import eigenbasis_answer, relaxed, smallest_feasible, smallest_feasible_newton
from ._search import ONE, TWO, ZERO

__all__ = ["solve_convex_unbounded", "solve_none", "kkt_ok", "SUBSET_ROWS"]

def kkt_ok(P: Problem, u: torch.Tensor, tol: float) -> torch.Tensor:
    """``(N,)`` bool: KKT of the convexified rule at ``u`` in the matrix form, every residual
    against the rounding scale of its own terms (so that ``eps |H+| |u|`` counts, which the
    general certificate leaves out of stationarity: at ``|u| ~ 4e7`` with a multiplier of 5e10
    it alone is 1e-6 of the gradient): rule value vs ``|u|^T |H+| |u| + |p|.|u| + |s|``,
    ``lam >= 0`` fitted from stationarity, ``|2 (u - u_t) + lam grad g|`` vs ``2 |u - u_t| +
    lam (2 |H+| |u| + |p|)``, ``lam |g|`` vs ``|u - u_t|^2 + lam terms``."""
    r = 2 * (u - P.u_nom)
    G = 2 * mv(P.Hc, u) + P.p
    Gs = 2 * mv(P.Hc.abs(), u.abs()) + P.p.abs()
    g = P.rule(u, convex=True)
    terms = (u.abs() * mv(P.Hc.abs(), u.abs())).sum(-1) + (P.p * u).abs().sum(-1) + P.s.abs()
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
    eye2 = 2 * torch.eye(m, dtype=u.dtype, device=u.device)
    parts = _kkt_parts(P, u)
    res = _residual(P, u, *parts)
    for it in range(iters):
        r, G, lam, g = parts
        K = torch.cat([torch.cat([eye2 + (lam * TWO)[:, None, None] * P.Hc, G.unsqueeze(-1)], -1),
                       torch.cat([G.unsqueeze(-2), torch.zeros_like(G[:, :1, None])], -1)], -2)
        F = torch.cat([r + lam.unsqueeze(-1) * G, g.unsqueeze(-1)], -1)
        sol, info = torch.linalg.solve_ex(K, -F.unsqueeze(-1))
        step = sol.squeeze(-1)[:, :m]
        good = active & (info == 0) & torch.isfinite(step).all(-1)
        un = u + torch.where(good.unsqueeze(-1), step, torch.zeros_like(step))
        parts_n = _kkt_parts(P, un)
        res_n = _residual(P, un, *parts_n)
        keep = good & (res_n <= res)
        u = torch.where(keep.unsqueeze(-1), un, u)
        res = torch.where(keep, res_n, res)  # the residual of the point kept (row by row the same numbers)
        if it + 1 < iters:  # and its KKT parts
            parts = tuple(torch.where(keep.reshape(-1, *([1] * (x.dim() - 1))), xn, x) for xn, x in zip(parts_n, parts))
    return u


def _kkt_parts(P: Problem, u: torch.Tensor):
    """``(r, G, lam, g)`` at ``u``: ``2 (u - u_t)``, the rule's gradient, the multiplier fitted
    from stationarity (at least 0) and the rule's value (convexified rule)."""
    r = (u - P.u_nom) * TWO  # (0-dim constants: see _search.HALF)
    G = mv(P.Hc, u) * TWO + P.p
    gg = (G * G).sum(-1)
    pos = gg > 0
    lam = torch.where(pos, -(r * G).sum(-1) / torch.where(pos, gg, ONE), ZERO).clamp(min=0)
    return r, G, lam, P.rule(u, convex=True)


def _residual(P: Problem, u: torch.Tensor, r, G, lam, g) -> torch.Tensor:
    """Worst relative KKT residual (stationarity with the fitted multiplier, rule value) at
    ``u`` from its :func:`_kkt_parts`."""
    ha = mv(P.Hc.abs(), u.abs())
    Gs = ha * TWO + P.p.abs()
    stat = (r + lam.unsqueeze(-1) * G).abs().amax(-1) / (r.abs().amax(-1) + lam * Gs.amax(-1) + 1e-300)
    terms = (u.abs() * ha).sum(-1) + (P.p * u).abs().sum(-1) + P.s.abs()
    return torch.maximum(stat, g.abs() / (terms + 1e-300))


def _zeroed(ev: torch.Tensor) -> torch.Tensor:
    """The convexified rule's eigenvalues ``(N, m)``: clipped at 0, and those within ``m eps
    max|d|`` of 0 (an exactly singular matrix's, as ``eigh`` returns them) set to 0, as
    ``_rotate`` does: kept, ``y_i = -q_i / (2 d_i)`` on them put an exactly rank-one rule's
    violation minimiser up to 5x farther than the closest one (tests/test_qp_violation_closest.py)."""
    m = ev.shape[-1]
    cut = m * torch.finfo(ev.dtype).eps * ev.abs().amax(-1, keepdim=True)
    return torch.where(ev.abs() <= cut, torch.zeros_like(ev), ev).clamp(min=0)


def solve_convex_unbounded(P: Problem, tol: float):
    """Answers for agents of ``P`` (``kind='none'``, no rows, any symmetric ``H``; the
    convexified rule). Returns ``(u (N, m), feasible (N,), infeasible (N,))``: ``feasible``
    marks certified optima, ``infeasible`` certified violation minimisers (fallback 1); the
    other agents are undecided."""
    from ._certify import certificate
    from ._general import CERT_TOL

    ev, V = torch.linalg.eigh(P.H)
    # H+ as _common.convexify builds it, rounding-level eigenvalues at 0 (_zeroed); the
    # matrix-form polish and certificate below still see the tiny ones (at |u| ~ 1e7 an
    # eigenvalue of 1e-17 moves stationarity by 1e-7)
    u, _, found, inactive = eigenbasis_answer(P, False, newton=smallest_feasible_newton, bisect=smallest_feasible,
                                              eig=(_zeroed(ev), V), flat=torch.ones_like(P.s, dtype=torch.bool))
    u = polish(P, u, found & ~inactive)
    feas = found & certificate(P, u, CERT_TOL)[0]
    return u, *_convex_verdicts(P, u, feas, found, tol)


def _convex_verdicts(P: Problem, u: torch.Tensor, feas: torch.Tensor, found: torch.Tensor, tol: float):
    """``(feasible, infeasible)`` of the convexified rule's answers ``u`` given the general
    certificate's verdicts ``feas``: the matrix-form check for the agents it rejects (computed
    for those only: the same verdicts, row by row); infeasible where no root was ``found``, the
    rule's least value exceeds tol at its (closed-form) minimiser, whose gradient vanishes
    there, within the trust ball of docs/solvers.md."""
    from ._certify import primal_ok
    from ._general import CERT_TOL
    from ._scale import Scaled

    redo = (found & ~feas).nonzero().squeeze(-1)
    if redo.numel():
        feas = feas.clone()
        feas[redo] = kkt_ok(P.subset(redo), u[redo], CERT_TOL)
    if bool(found.all()):  # the infeasible verdict below needs ~found
        return feas, torch.zeros_like(feas)
    gv = P.rule(u, convex=True)
    grad = 2 * mv(P.Hc, u) + P.p
    gsz = 2 * mv(P.Hc.abs(), u.abs()) + P.p.abs()
    flat = (grad.abs() <= 1e-10 * gsz.amax(-1, keepdim=True)).all(-1)
    near = (u - P.u_nom).norm(dim=-1) <= Scaled(P).trust_radius()
    infeas = ~found & flat & near & (gv > tol) & ~primal_ok(P, u, CERT_TOL) & torch.isfinite(u).all(-1)
    return feas, infeas


#: from this many agents on, the joint solve's steps for some of them work on those agents
#: alone (``Problem.subset``); below, on every row with the others masked (fewer calls; each
#: step works row by row, so the numbers are the same)
SUBSET_ROWS = 64


def _certified(P: Problem, u: torch.Tensor, tol: float, want: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: for the agents ``want`` (the others ``False``), the general KKT
    certificate's verdicts (``_certify.certificate``) of agents without bounds and rows,
    computed in closed form where that accepts with room to spare
    (``_certify.one_row_certificate``: the general one then accepts too) and by the general one
    for the others."""
    from ._certify import certificate, one_row_certificate

    if P.N >= SUBSET_ROWS and not bool(want.all()):
        idx = want.nonzero().squeeze(-1)
        ok = _certified(P.subset(idx), u[idx], tol, torch.ones_like(idx, dtype=torch.bool))
        return torch.zeros_like(want).index_put((idx,), ok)
    ok = one_row_certificate(P, u, tol) & want
    rest = (want & ~ok).nonzero().squeeze(-1)
    if rest.numel():
        ok[rest] = certificate(P.subset(rest), u[rest], tol)[0]
    return ok


def _polished(R: Problem, u: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """:func:`polish` of the agents ``active`` (on those alone from :data:`SUBSET_ROWS` agents on)."""
    if R.N < SUBSET_ROWS or bool(active.all()):
        return polish(R, u, active)
    idx = active.nonzero().squeeze(-1)
    return u.index_put((idx,), polish(R.subset(idx), u[idx], torch.ones_like(idx, dtype=torch.bool)))


def _verified(P: Problem, u: torch.Tensor, sel: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: the agents ``sel`` whose ``u`` meets ``_gtrs.second_order`` and is finite."""
    from ._gtrs import second_order

    if P.N < SUBSET_ROWS:
        return sel & second_order(P, u) & torch.isfinite(u).all(-1)
    good = torch.zeros_like(sel)
    if bool(sel.any()):
        ii = sel.nonzero().squeeze(-1)
        good[ii] = second_order(P.subset(ii), u[ii]) & torch.isfinite(u[ii]).all(-1)
    return good


def solve_none(P: Problem, original: torch.Tensor, tol: float):
    """Agents of ``P`` (``kind='none'``, no rows) in one batch: the agents ``original`` (an
    indefinite ``H``) on the original rule, as ``_gtrs.exact_indefinite`` answers them (``u_t``
    where it meets the rule, else the GTRS answer where it is verified), the others (a PSD
    ``H``, whose convexified rule is the rule itself: ``Hc = H`` to the last bit) as
    :func:`solve_convex_unbounded`. One eigendecomposition, one multiplier search and one
    certificate for all of them: each agent's numbers are those of a batch of its own kind
    (every step works row by row), so the answers and verdicts are the same as the two solves
    apart, at the fixed cost of one.

    Returns ``(u (N, m), original_ok (N,), feasible (N,), infeasible (N,))``: the proven global
    optima of the original rule (``original`` agents), the certified optima and violation
    minimisers of the convexified rule (the others).
    """
    from ._general import CERT_TOL

    R = relaxed(P)  # Hc = H: the rule as given
    ev, V = torch.linalg.eigh(P.H)
    ok0 = original & (P.rule(P.u_nom, convex=False) <= 0)  # u_t meets the original rule
    ev = torch.where(original.unsqueeze(-1), ev, _zeroed(ev))
    ind = True if bool(original.all()) else False if not bool(original.any()) else original
    u, _, found, inactive = eigenbasis_answer(P, ind, newton=smallest_feasible_newton, bisect=smallest_feasible,
                                              eig=(ev, V), skip=ok0, flat=~original)
    conv = ~original
    u = _polished(R, u, conv & found & ~inactive)
    cert = _certified(R, u, CERT_TOL, ~ok0)
    good = _verified(P, u, original & ~ok0 & cert)
    u = torch.where((original & ~good).unsqueeze(-1), P.u_nom, u)
    feas, infeas = torch.zeros_like(ok0), torch.zeros_like(ok0)
    if ind is False or (P.N < SUBSET_ROWS and bool(conv.any())):
        # every row (the original agents' verdicts given as found and feasible, then masked)
        feas, infeas = _convex_verdicts(P, u, (found & cert) | original, found | original, tol)
        feas, infeas = feas & conv, infeas & conv
    elif bool(conv.any()):
        ic = conv.nonzero().squeeze(-1)
        fd, nd = _convex_verdicts(P.subset(ic), u[ic], (found & cert)[ic], found[ic], tol)
        feas, infeas = feas.index_put((ic,), fd), infeas.index_put((ic,), nd)
    return u, ok0 | good, feas, infeas
