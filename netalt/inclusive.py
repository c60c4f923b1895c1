"""``HamiltonFilter(objective="inclusive")``: every agent applies the minimiser of its rule over U.

``u_i = argmin_{u in U_i} l_i(u)`` with ``l_i(u) = u^T H_i u + p_i.u + s_i`` (the convexified
``H`` where it is indefinite: the original rule has no minimiser over an unbounded ``U``),
closest to the target where the minimiser is not unique (:func:`netalt.capability.least_values`).
Solved once, by :func:`inclusive_inputs`, which also gives the step its :class:`QPResult`
(the verdict is about the applied input: ``feasible`` where ``l_i(u_i) <= 0`` with the original
``H``, else ``Fallback.INFEASIBLE``: the input is then the rule's violation minimiser).

Differentiable runs (``create_graph=True``, :mod:`netalt.diff`): the minimiser carries the
implicit derivative of its KKT conditions in the active set found (:func:`attach_least`);
where the rule is unbounded below on ``U`` (no minimiser exists) a gradient request raises.
"""
from __future__ import annotations

import dataclasses

import torch

from .capability import least_values, rule_problem
from .qp import Fallback, InputBounds, Problem, QPResult, Solver
from .rule import RuleRows

__all__ = ["inclusive_inputs", "attach_least"]

_ACTIVE = 1e-10  # a bound within this (relative) of the minimiser is active
_FLAT = 1e-10  # curvature below this (relative to the largest) is a flat direction of l


def inclusive_inputs(rows: RuleRows, target: torch.Tensor, *, bounds: InputBounds, tol: float = 1e-9):
    """The inclusive inputs and their :class:`~netalt.qp.QPResult`, in one solve.

    Parameters
    ----------
    rows : RuleRows with ``H: (B, n, m, m)``, ``p: (B, n, m)``, ``s: (B, n)``
    target : (B, n, m) the input the minimiser is chosen closest to where it is not unique
    bounds : InputBounds, the input set ``U`` (per-agent bounds repeated over the batch)
    tol : float, relative tolerance of the verdict ``l_i(u_i) <= 0``

    Returns
    -------
    u : (B, n, m), on the autograd graph of ``rows`` and ``target`` when they carry one
    res : QPResult over the ``B * n`` agents (``solver`` exact, ``fallback`` 0 or 1)
    """
    B, n, m = target.shape
    P = rule_problem(rows, target, bounds, tol)
    grad = torch.is_grad_enabled() and any(t.requires_grad for t in (rows.H, rows.p, rows.s, target))
    Pd = _detached(rows, target, bounds, tol) if grad else P
    with torch.no_grad():
        u, f = least_values(Pd)
    if grad:
        unbounded = torch.isinf(f)
        if bool(unbounded.any()):
            raise ValueError(
                "objective='inclusive' asks for argmin_{u in U} of each rule, which does not exist for agents "
                f"{unbounded.nonzero().flatten()[:10].tolist()} (the rule is unbounded below on U, bounds.kind="
                f"{bounds.kind!r}), so its derivative is undefined: use bounds (InputBounds) or another objective "
                "for a differentiable run")
        u = attach_least(P, u, Pd)
    with torch.no_grad():
        ud = u.detach()
        rv = P.rule(ud, convex=False)
        size = 1 + torch.einsum("ni,nij,nj->n", ud.abs(), P.H.abs(), ud.abs()) + P.p.abs().mul(ud.abs()).sum(-1) + P.s.abs()
        feasible = rv <= tol * size
        resid = torch.where(feasible, torch.maximum(P.bounds_residual(ud), rv.clamp(min=0)), P.bounds_residual(ud))
    N = B * n
    res = QPResult(
        u=u, feasible=feasible, rule_value=P.rule(u, convex=False) if u.requires_grad else rv,
        solver=torch.full((N,), int(Solver.EXACT), dtype=torch.int8, device=ud.device),
        fallback=torch.where(feasible, int(Fallback.NONE), int(Fallback.INFEASIBLE)).to(torch.int8),
        convexified=P.convexified.clone(), primal_residual=resid,
        max_primal_residual=float(resid.max()) if N else 0.0, info={"objective": "inclusive"},
    )
    return u.reshape(B, n, m), res


def _detached(rows: RuleRows, target: torch.Tensor, bounds: InputBounds, tol: float) -> Problem:
    """The problem of :func:`inclusive_inputs` without a graph (same values)."""
    rd = dataclasses.replace(rows, H=rows.H.detach(), p=rows.p.detach(), s=rows.s.detach())
    return rule_problem(rd, target.detach(), bounds, tol)


def _active_rows(P: Problem, u: torch.Tensor):
    """Values ``c (N, C)`` and gradients ``J (N, C, m)`` of the constraints of ``U`` at ``u``
    (ball ``|u|^2 - r^2``; box ``u - hi``, ``lo - u``), and which are active ``(N, C)``."""
    N, m = u.shape
    eye = torch.eye(m, dtype=u.dtype, device=u.device)
    if P.kind == "norm":
        c = ((u * u).sum(-1) - P.r * P.r).unsqueeze(-1)
        J = (2 * u).unsqueeze(1)
        act = (u.norm(dim=-1) >= P.r * (1 - _ACTIVE)).unsqueeze(-1)
    elif P.kind == "box":
        c = torch.cat([u - P.hi, P.lo - u], 1)
        J = torch.cat([eye.expand(N, m, m), -eye.expand(N, m, m)], 1)
        sc = _ACTIVE * (1 + P.lo.abs() + P.hi.abs())
        hi = u >= P.hi - sc
        act = torch.cat([hi, (u <= P.lo + sc) & ~hi], 1)  # lo == hi: one row (two would make K singular)
    else:
        c = u.new_zeros(N, 0)
        J = u.new_zeros(N, 0, m)
        act = torch.zeros(N, 0, dtype=torch.bool, device=u.device)
    return c, J, act


def attach_least(P: Problem, u: torch.Tensor, Pd: Problem | None = None) -> torch.Tensor:
    """``u: (N, m)``, the minimisers of the convexified rules over ``U`` (no graph), returned
    bit for bit but carrying the implicit derivative with respect to ``H, p, u_nom`` of ``P``.

    One Newton step on the KKT equations of the active set with the KKT matrix detached:
    ``u_c = u - [K^{-1} F(u, mu; data)]_u`` with ``F = (2 Hc u + p + J^T mu, c_active)``, so
    ``d u_c = -[K^{-1} dF]_u``, the implicit function theorem's derivative. Along the flat
    directions of ``2 Hc + 2 mu_ball I`` on the active rows' tangent space (where the minimiser is not unique and the one closest
    to ``u_nom`` is taken) the equation is that choice's stationarity ``u - u_nom = 0`` there,
    so the derivative follows ``u_nom`` (and not ``p``'s flat part, which would move ``u`` to a
    bound: no derivative exists there). One-sided at active-set switches. Raises ``ValueError``
    where the KKT system is singular (a derivative is never silently zero). ``Pd``: ``P``
    without its graph (made here from ``P`` when not given).
    """
    ud = u.detach()
    N, m = ud.shape
    eye = torch.eye(m, dtype=ud.dtype, device=ud.device)
    if Pd is None:
        Pd = dataclasses.replace(P, **{f.name: getattr(P, f.name).detach() for f in dataclasses.fields(P)
                                       if isinstance(getattr(P, f.name), torch.Tensor)})
    c, J, act = _active_rows(Pd, ud)
    C = c.shape[1]
    with torch.no_grad():
        Hc = Pd.Hc
        g = 2 * torch.einsum("nij,nj->ni", Hc, ud) + Pd.p
        Sm = act.to(ud.dtype)
        Ja = J * Sm.unsqueeze(-1)
        mu = torch.linalg.lstsq(Ja.transpose(-1, -2), -g.unsqueeze(-1), driver="gelsd").solution.squeeze(-1) * Sm
        M = 2 * Hc
        if P.kind == "norm":
            M = M + 2 * mu[:, :1, None] * eye
        # flat directions: of M on the tangent space of the active rows (T projects onto it;
        # the normal directions get a curvature far above M's so they never count as flat)
        T = eye - torch.linalg.pinv(Ja) @ Ja
        big = 1 + M.abs().flatten(1).amax(-1)[:, None, None]
        e, V = torch.linalg.eigh(T @ M @ T + big * (eye - T))
        flat = (e <= _FLAT * (1 + e.abs().amax(-1, keepdim=True))).to(ud.dtype)
        Pn = V @ torch.diag_embed(flat) @ V.transpose(-1, -2)  # projector onto the flat directions
        curv = torch.ones_like(ud[:, 0])
        if P.kind == "norm":
            # the choice closest to u_nom on a sphere met with no multiplier of l (a circle of
            # minimisers): |u - u_nom|^2 + nu2 (|u|^2 - r^2) on the flat directions of M, whose
            # curvature 1 + nu2 sets how fast u follows u_nom along the circle
            e0, V0 = torch.linalg.eigh(M)
            f0 = (e0 <= _FLAT * (1 + e0.abs().amax(-1, keepdim=True))).to(ud.dtype)
            Pf = V0 @ torch.diag_embed(f0) @ V0.transpose(-1, -2)
            fu = torch.einsum("nij,nj->ni", Pf, ud)
            ft = torch.einsum("nij,nj->ni", Pf, ud - Pd.u_nom)
            nu2 = -(ft * fu).sum(-1) / (fu * fu).sum(-1).clamp(min=1e-300)
            curv = torch.where(act[:, 0] & ((fu * fu).sum(-1) > 0), 1 + nu2.clamp(min=0), curv)
        top = torch.cat([M + 2 * curv[:, None, None] * Pn, Ja.transpose(-1, -2)], -1)
        bot = torch.cat([Ja, torch.diag_embed(1 - Sm)], -1)
        K = torch.cat([top, bot], 1)
    # the data on the graph; the bounds are constants
    # along flat directions l is constant near u (a p component there would have sent u to a
    # bound): only the choice closest to u_nom moves u, so p's flat part is left out
    g = 2 * torch.einsum("nij,nj->ni", P.Hc, ud) + P.p
    stat = g - torch.einsum("nij,nj->ni", Pn, g) + 2 * torch.einsum("nij,nj->ni", Pn, curv[:, None] * ud - P.u_nom)
    stat = stat + torch.einsum("ncm,nc->nm", Ja, mu)
    F = torch.cat([stat, Sm * c.detach()], 1) if C else stat
    sol, info = torch.linalg.solve_ex(K, F.unsqueeze(-1))
    delta = -sol.squeeze(-1)[:, :m]
    delta = delta - delta.detach()
    bad = (info != 0) | ~torch.isfinite(delta).all(-1)
    if bool(bad.any()):  # never a silently missing derivative
        raise ValueError(f"objective='inclusive': the derivative of the rule's minimiser is undefined for agents "
                         f"{bad.nonzero().flatten()[:10].tolist()} (singular KKT system at the minimiser)")
    return ud + delta
