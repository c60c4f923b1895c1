"""Extra rows without bounds, infeasible rule: the violation minimiser closest to ``u_t``, on the
faces of the rows in the rule's eigenbasis (internal).

In the eigenbasis ``u = V w`` of ``_rotate`` the rule is ``g(w) = sum d_i w_i^2 + q.w + s``.

1. ``f* = min g`` over the rows: on each face ``A_S w = b_S`` (all subsets ``S``, vertices
   included) the face's least value of ``g`` in closed form (its own eigenbasis: ``x_i =
   -p_i / (2 e_i)`` on curved coordinates, the target's coordinate on flat ones), certified as
   the minimum over all the rows by the KKT conditions of ``min g`` s.t. ``A w <= b`` (row
   multipliers ``>= 0`` fitted from ``grad g + A_S^T z = 0``, the other rows met, relative 1e-10);
2. the minimisers of a convex quadratic over a polyhedron share its gradient, so they are the
   rows intersected with ``{w_i = w*_i on d_i > 0, q_N.w_N = q_N.w*_N}``: the one closest to
   ``a = V^T u_t`` is a projection onto a polyhedron, solved on the faces of the rows again and
   certified by its KKT conditions (rows' multipliers ``>= 0``).

Only agents whose least violation exceeds ``tol`` and the rounding of the rule's terms, and
whose answer lies in the documented trust ball, are answered here (fallback 1); the rest go on.
Why: with three rows, a rank-three ``H+`` of a 5 x 5 indefinite ``H`` and ``s = 1.4e5`` the
violation minimisers form a segment (a flat of ``g`` cut by the rows) and the interior point's
violation problem certified none; the answer was the safe input, 108 above the least violation
(campaign seed 1 agent 239, ``docs/solvers.md``).
"""
from __future__ import annotations

import itertools

import torch

from ._certify import primal_ok
from ._common import Problem
from ._rotate import eigenbasis, to_original
from ._row_faces import face_basis
from ._scale import Scaled

__all__ = ["violation_row_faces"]


def _face_minimiser(Pr: Problem, S: tuple):
    """``(w (N, m), good (N,))``: the least value of ``g`` on the face ``S`` closest to the target
    (a vertex where ``|S| = m``)."""
    m = Pr.m
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    if len(S) == m:
        AS = Pr.A[:, list(S), :]
        w, info = torch.linalg.solve_ex(AS, Pr.b[:, list(S)])
        return w, (info == 0) & torch.isfinite(w).all(-1)
    w0, Nb, _, _, good = face_basis(Pr, S)
    Nt = Nb.transpose(-1, -2)
    Hf = Nt @ (d.unsqueeze(-1) * Nb)
    ev, U = torch.linalg.eigh(0.5 * (Hf + Hf.transpose(-1, -2)))
    eps = torch.finfo(ev.dtype).eps
    ev = torch.where(ev.abs() <= m * eps * ev.abs().amax(-1, keepdim=True), torch.zeros_like(ev), ev).clamp(min=0)
    M = Nb @ U
    Mt = M.transpose(-1, -2)
    pf = (Mt @ (2 * d * w0 + Pr.p).unsqueeze(-1)).squeeze(-1)
    tf = (Mt @ (Pr.u_nom - w0).unsqueeze(-1)).squeeze(-1)
    curved = ev > 0
    x = torch.where(curved, -pf / torch.where(curved, 2 * ev, torch.ones_like(ev)), tf)
    return w0 + (M @ x.unsqueeze(-1)).squeeze(-1), good


def _kkt_min_g(Pr: Problem, w: torch.Tensor, S: tuple, tol: float) -> torch.Tensor:
    """``(N,)`` bool: ``w`` minimises ``g`` over the rows (KKT, rows of ``S`` active)."""
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    G = 2 * d * w + Pr.p
    Gs = (2 * d * w).abs() + Pr.p.abs()
    vals = torch.einsum("nkm,nm->nk", Pr.A, w) - Pr.b
    vsz = torch.einsum("nkm,nm->nk", Pr.A.abs(), w.abs()) + Pr.b.abs()
    ok = (vals <= tol * vsz).all(-1) & torch.isfinite(w).all(-1)
    if not S:
        return ok & (G.abs().amax(-1) <= tol * Gs.amax(-1))
    AS = Pr.A[:, list(S), :]
    z = torch.linalg.lstsq(AS.transpose(-1, -2), -G.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    res = (G + (AS.transpose(-1, -2) @ z.unsqueeze(-1)).squeeze(-1)).abs().amax(-1)
    return ok & (res <= tol * (Gs.amax(-1) + z.abs().sum(-1))) & (z >= 0).all(-1)


def _closest_on(Pr: Problem, C: torch.Tensor, c: torch.Tensor, tol: float):
    """``(w (N, m), ok (N,))``: the point closest to the target of ``{C w = c} ∩ {A w <= b}``
    (``C (N, l, m)``), on the faces of the rows, certified by its KKT conditions."""
    N, m = Pr.N, Pr.m
    k = Pr.k
    a = Pr.u_nom
    best = a.clone()
    best_f = torch.full((N,), float("inf"), dtype=a.dtype, device=a.device)
    for r in range(0, min(k, m) + 1):
        for S in itertools.combinations(range(k), r):
            E = torch.cat([C, Pr.A[:, list(S), :]], 1)
            e = torch.cat([c, Pr.b[:, list(S)]], 1)
            # min |w - a|^2 s.t. E w = e: w = a - E^T mu / 2, (E E^T) mu / 2 = E a - e
            mu = 2 * torch.linalg.lstsq(E @ E.transpose(-1, -2), ((E @ a.unsqueeze(-1)).squeeze(-1) - e).unsqueeze(-1),
                                        driver="gelsd").solution.squeeze(-1)
            w = a - 0.5 * (E.transpose(-1, -2) @ mu.unsqueeze(-1)).squeeze(-1)
            eq = (E @ w.unsqueeze(-1)).squeeze(-1) - e
            esz = (E.abs() @ w.abs().unsqueeze(-1)).squeeze(-1) + e.abs()
            vals = torch.einsum("nkm,nm->nk", Pr.A, w) - Pr.b
            vsz = torch.einsum("nkm,nm->nk", Pr.A.abs(), w.abs()) + Pr.b.abs()
            ok = (eq.abs() <= tol * esz).all(-1) & (vals <= tol * vsz).all(-1) & torch.isfinite(w).all(-1)
            z = mu[:, C.shape[1]:]
            ok = ok & (z >= -tol * mu.abs().amax(-1, keepdim=True).clamp(min=1e-300)).all(-1)
            f = (w - a).pow(2).sum(-1)
            take = ok & (f < best_f)
            best = torch.where(take.unsqueeze(-1), w, best)
            best_f = torch.where(take, f, best_f)
    return best, torch.isfinite(best_f)


def violation_row_faces(P: Problem, tol: float, cert_tol: float):
    """Agents of ``P`` (``kind='none'``, rows): ``(u (N, m), ok (N,))``, ``ok`` where the rule is
    certified infeasible over the rows and ``u`` is the certified violation minimiser closest to
    ``u_t`` within the trust ball (module docstring); elsewhere ``u_t`` and undecided."""
    Pr, V = eigenbasis(P)
    N, m, k = P.N, P.m, P.k
    if Pr.A is None:  # no rows: the one face R^m
        Pr.A = torch.zeros(N, 0, m, dtype=Pr.u_nom.dtype, device=Pr.u_nom.device)
        Pr.b = torch.zeros(N, 0, dtype=Pr.u_nom.dtype, device=Pr.u_nom.device)
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    ws = Pr.u_nom.clone()
    found = torch.zeros(N, dtype=torch.bool, device=d.device)
    for r in range(0, min(k, m) + 1):
        for S in itertools.combinations(range(k), r):
            w, good = _face_minimiser(Pr, S)
            ok = good & ~found & _kkt_min_g(Pr, w, S, cert_tol)
            ws = torch.where(ok.unsqueeze(-1), w, ws)
            found = found | ok
    curved = d > 0
    eye = torch.eye(m, dtype=d.dtype, device=d.device).expand(N, m, m)
    C = torch.cat([eye * curved.unsqueeze(-1).to(d.dtype), (Pr.p * (~curved).to(d.dtype)).unsqueeze(-2)], 1)
    c = torch.cat([ws * curved.to(d.dtype), (Pr.p * ws * (~curved).to(d.dtype)).sum(-1, keepdim=True)], 1)
    w, okc = _closest_on(Pr, C, c, cert_tol)
    u = to_original(V, w)
    g = (d * w * w).sum(-1) + (Pr.p * w).sum(-1) + Pr.s
    gs = (d * ws * ws).sum(-1) + (Pr.p * ws).sum(-1) + Pr.s
    terms = (d * w * w).sum(-1) + (Pr.p * w).abs().sum(-1) + Pr.s.abs()
    same = (g - gs).abs() <= 1e-12 * terms  # on the minimisers' set
    near = (u - P.u_nom).norm(dim=-1) <= Scaled(P, trust=True).trust_radius()
    infeasible = (g > tol) & (g > cert_tol * terms) & ~primal_ok(P, u, cert_tol)
    ok = found & okc & same & near & infeasible
    return torch.where(ok.unsqueeze(-1), u, P.u_nom), ok
