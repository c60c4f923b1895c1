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
from ._ipm import certify, jacobian, values
from ._scale import Scaled

__all__ = ["certificate", "attach", "ACTIVE_TOL"]

#: a constraint whose relative value is above ``-ACTIVE_TOL`` counts as active
ACTIVE_TOL = 1e-9


def _terms(K, e):
    return torch.cat([
        torch.einsum("ncij,ni,nj->nc", K.Q.abs(), e.abs(), e.abs())
        + torch.einsum("nci,ni->nc", K.a.abs(), e.abs()) + K.d.abs(),
        torch.einsum("nli,ni->nl", K.G.abs(), e.abs()) + K.h.abs()], 1) + 1e-300


def certificate(P: Problem, u: torch.Tensor, tol: float):
    """``(ok (N,), active (N, C))`` for candidates ``u: (N, m)`` of the main problem of ``P``.

    ``ok`` is the KKT certificate of ``_ipm.certify`` at relative tolerance ``tol``; ``active``
    the constraints (rule, ball, box rows ``+e_i`` then ``-e_i``, extra rows) taken as active.
    """
    S = Scaled(P)
    K = S.conic
    fin = torch.isfinite(u).all(-1)
    e = S.to_e(torch.where(fin[:, None], u, P.u_nom))
    c = values(K, e)
    active = c >= -ACTIVE_TOL * _terms(K, e)
    J = jacobian(K, e) * active.unsqueeze(-1).to(e.dtype)
    rhs = -2 * e  # grad of |e|^2 + J^T z = 0
    if K.C:
        z = torch.linalg.lstsq(J.transpose(-1, -2), rhs.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    else:
        z = torch.zeros(P.N, 0, dtype=e.dtype, device=e.device)
    z = z * active.to(e.dtype)
    ok = certify(K, e, z, tol=tol)[0] & fin
    return ok, active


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
