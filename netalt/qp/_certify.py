"""KKT certificate of a candidate answer in the original coordinates, and the implicit
derivative of a certified answer (internal).

Both work for any agent: the candidate is mapped to the scaled coordinates of ``_scale``,
the multipliers of the constraints active there are fitted by least squares, and
``_ipm.certify`` checks primal feasibility, ``z >= 0``, stationarity and complementarity,
all relative to the size of the terms involved.
"""
from __future__ import annotations

import torch

from ._common import Problem
from ._ipm import certify, jacobian, polish, values
from ._scale import Scaled

__all__ = ["certificate", "refine", "attach", "restore", "primal_ok", "ACTIVE_TOL"]

#: a constraint whose relative value is above ``-ACTIVE_TOL`` counts as active
ACTIVE_TOL = 1e-9


def _terms(K, e):
    t = torch.cat([
        torch.einsum("ncij,ni,nj->nc", K.Q.abs(), e.abs(), e.abs())
        + torch.einsum("nci,ni->nc", K.a.abs(), e.abs()) + K.d.abs(),
        torch.einsum("nli,ni->nl", K.G.abs(), e.abs()) + K.h.abs()], 1) + 1e-300
    return t if K.size is None else t + K.size


def _rows(P: Problem, skip_rule: bool):
    """Untranslated scaled problem (values without cancellation) and the rows to use."""
    Sv = Scaled(P, translate=False)
    use = torch.ones(Sv.conic.C, dtype=torch.bool, device=P.u_nom.device)
    if skip_rule:
        use[0] = False
    return Sv, use


def primal_ok(P: Problem, u: torch.Tensor, tol: float, *, skip_rule: bool = False) -> torch.Tensor:
    """(N,) bool: every constraint (the rule too unless ``skip_rule``) holds at ``u`` to ``tol``
    times the size of its terms, evaluated in scaled but untranslated coordinates."""
    Sv, use = _rows(P, skip_rule)
    v = Sv.to_e(u)
    rel = values(Sv.conic, v) / _terms(Sv.conic, v)
    return torch.isfinite(u).all(-1) & ((rel <= tol) | ~use).all(-1)


def restore(P: Problem, u: torch.Tensor, *, skip_rule: bool = False, iters: int = 2) -> torch.Tensor:
    """Least-norm Gauss-Newton correction making the violated and the (nearly) active
    constraints hold with equality in untranslated coordinates: removes the rounding that the
    translated coordinates of the interior point leave in constraint values (a relative
    change of u at the rounding level of the translation). Kept only where it helps."""
    Sv, use = _rows(P, skip_rule)
    K = Sv.conic
    v = Sv.to_e(u)
    fin = torch.isfinite(v).all(-1)
    v = torch.where(fin[:, None], v, torch.zeros_like(v))
    for _ in range(iters):
        c, J = values(K, v), jacobian(K, v)
        t = _terms(K, v)
        act = ((c >= -1e-12 * t) & use).to(v.dtype)
        Js = J * act[..., None]
        M = Js @ Js.transpose(-1, -2) + torch.diag_embed(1 - act)
        lam, info = torch.linalg.solve_ex(M, (c * act).unsqueeze(-1))
        step = (Js.transpose(-1, -2) @ lam).squeeze(-1)
        good = (info == 0) & torch.isfinite(step).all(-1)
        vn = v - torch.where(good[:, None], step, torch.zeros_like(step))
        worse = ((values(K, vn) / _terms(K, vn)) * use).amax(-1) > ((c / t) * use).amax(-1)
        v = torch.where(worse[:, None], v, vn)
    return torch.where(fin[:, None], Sv.to_u(v), u)


def _centred(P: Problem, u: torch.Tensor, act_tol: float = ACTIVE_TOL):
    """The problem in coordinates centred on ``u`` (values at ``e = 0`` without the
    cancellation of any other centre), the active constraints there and their least-squares
    multipliers."""
    fin = torch.isfinite(u).all(-1)
    uc = torch.where(fin[:, None], u, P.u_nom)
    S = Scaled(P, centre=uc)
    K = S.conic
    e = torch.zeros_like(uc)
    c = values(K, e)
    active = c >= -act_tol * _terms(K, e)
    J = jacobian(K, e) * active.unsqueeze(-1).to(e.dtype)
    rhs = -K.phi  # grad of |e + off|^2 at 0, + J^T z = 0
    if K.C:
        z = torch.linalg.lstsq(J.transpose(-1, -2), rhs.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    else:
        z = torch.zeros(P.N, 0, dtype=e.dtype, device=e.device)
    return S, K, e, z * active.to(e.dtype), active, fin


def certificate(P: Problem, u: torch.Tensor, tol: float):
    """``(ok (N,), active (N, C))`` for candidates ``u: (N, m)`` of the main problem of ``P``.

    ``ok`` is the KKT certificate of ``_ipm.certify`` at relative tolerance ``tol``, in
    coordinates centred on ``u``; ``active`` the constraints (rule, ball, box rows ``+e_i``
    then ``-e_i``, extra rows) taken as active.
    """
    _, K, e, z, active, fin = _centred(P, u)
    return certify(K, e, z, tol=tol)[0] & fin, active


def refine(P: Problem, u: torch.Tensor, tol: float):
    """Newton polish of ``u`` on the KKT equations of the constraints active at it, in
    coordinates centred on ``u``, and the certificate. Returns ``(u, ok)``: the polished
    point where certified, else ``u`` where it is certified itself."""
    S, K, e, z, active, fin = _centred(P, u)
    ok0 = certify(K, e, z, tol=tol)[0] & fin
    e1, z1, okp = polish(K, e, z, active, iters=2)
    ok1 = certify(K, e1, z1, tol=tol)[0] & okp & fin
    out = torch.where(ok1[:, None], S.to_u(e1), u)
    ok = ok1 | ok0
    # an interior point stopped early leaves active rows at a small negative value: guess
    # the active set more loosely for those agents
    for act_tol in (1e-6, 1e-4):
        if bool(ok.all()):
            break
        idx = (~ok).nonzero().squeeze(-1)
        Pi = P.subset(idx)
        S2, K2, e2, z2, a2, f2 = _centred(Pi, u[idx], act_tol)
        e3, z3, okp3 = polish(K2, e2, z2, a2, iters=3)
        ok3 = certify(K2, e3, z3, tol=tol)[0] & okp3 & f2
        out[idx] = torch.where(ok3[:, None], S2.to_u(e3), out[idx])
        ok[idx] = ok3
    return out, ok


def attach(P: Problem, u: torch.Tensor, active: torch.Tensor, use: torch.Tensor) -> torch.Tensor:
    """``u`` (returned bit for bit) carrying the implicit derivative of the optimum with
    respect to the data of ``P`` (H, p, s, u_nom, A, b; the bounds are constants) for agents
    ``use: (N,)``; the others get none.

    One Newton step on the KKT equations of the active set, with the data on the graph and
    the KKT matrix detached: ``u_c = u - [K^{-1} F(u, lam; data)]_u``. At the optimum
    ``F = 0``, so ``u_c = u`` in value and ``d u_c = -[K^{-1} dF]_u`` is the implicit function
    theorem's derivative (valid off active-set switches, where a one-sided one is returned).
    """
    ud = u.detach()
    N, m = ud.shape
    dt, dev = ud.dtype, ud.device
    eye = torch.eye(m, dtype=dt, device=dev)
    # u-space constraints: rule, [ball], [box +/-], [rows]; their values and gradients
    vals, gr = [], []
    Hu = torch.einsum("nij,nj->ni", P.Hc, ud)
    vals.append((ud * Hu).sum(-1) + (P.p * ud).sum(-1) + P.s)
    gr.append(2 * Hu + P.p)
    if P.kind == "norm":
        vals.append((ud * ud).sum(-1) - P.r * P.r)
        gr.append(2 * ud)
    if P.kind == "box":
        for i in range(m):
            vals.append(ud[:, i] - P.hi[:, i])
            gr.append(eye[i].expand(N, m))
        for i in range(m):
            vals.append(P.lo[:, i] - ud[:, i])
            gr.append(-eye[i].expand(N, m))
    for j in range(P.k):
        vals.append((P.A[:, j] * ud).sum(-1) - P.b[:, j])
        gr.append(P.A[:, j])
    c = torch.stack(vals, 1)
    J = torch.stack(gr, 1)
    Sm = (active & use[:, None]).to(dt)
    r = 2 * (ud - P.u_nom)
    with torch.no_grad():
        Jd = J.detach() * Sm.unsqueeze(-1)
        lam = torch.linalg.lstsq(Jd.transpose(-1, -2), -r.detach().unsqueeze(-1),
                                 driver="gelsd").solution.squeeze(-1) * Sm
        Hl = 2 * eye + 2 * lam[:, :1, None] * P.Hc.detach()
        if P.kind == "norm":
            Hl = Hl + 2 * lam[:, 1, None, None] * eye
        top = torch.cat([Hl, Jd.transpose(-1, -2)], -1)
        bot = torch.cat([Jd, torch.diag_embed(1 - Sm)], -1)
        Km = torch.cat([top, bot], 1)
    F = torch.cat([r + torch.einsum("ncm,nc->nm", J, lam), Sm * c], 1)
    sol = torch.linalg.solve_ex(Km, F.unsqueeze(-1))[0].squeeze(-1)
    u_c = ud - sol[:, :m]
    delta = u_c - u_c.detach()
    delta = torch.where(use[:, None] & torch.isfinite(delta), delta, torch.zeros_like(delta))
    return ud + delta
