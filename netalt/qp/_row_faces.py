"""Extra rows without bounds: the convexified problem solved on every face of its rows, in the
eigenbasis of its rule (internal).

``min |u - u_t|^2`` s.t. ``u^T H+ u + p.u + s <= 0``, ``A u <= b`` (``kind='none'``, k rows) is a
convex problem, so a KKT point is its global optimum. In the eigenbasis ``u = V w`` of
``_rotate`` (rounding-level eigenvalues of ``H+`` at zero) the rule is ``sum d_i w_i^2 + q.w +
s`` and the rows ``A V w <= b``. For each subset ``S`` of rows taken as equalities (``2^k``
faces, ``|S| < m``), ``w = w0 + N x`` (``N`` an orthonormal basis of the null space of ``A_S V``,
``w0`` the least-norm point of the face) turns the face's problem into the rule alone in
``m - |S|`` unknowns, which ``_spectral.solve_convex_unbounded`` solves by its monotone
multiplier search. The face answer is then certified on the whole problem in the eigenbasis:
the multipliers of the rule and of the rows of ``S`` fitted from stationarity by least squares,
every multiplier ``>= 0``, every row and the rule met, stationarity and complementarity, all
relative (``CERT_TOL``) to the size of their own terms. Among certified faces the closest
answer is taken.

Why: with a rank-deficient ``H+``, ``|p| ~ 1e-6`` and three rows the optimum lay 4e6 .. 5e12
from ``u_t`` with a rule multiplier of 1e12 .. 2e18; the interior point, which measures every
direction in one unit, certified nothing there, and the answers were the safe input although a
certified optimum exists (campaign seed 1 agents 23, 39, 118, 167, seed 2 agent 123, seed 12
agents 124 and 242; ``docs/solvers.md``). The eigenbasis measures each direction on its own.
"""
from __future__ import annotations

import itertools

import torch

from ._common import Problem, scalar_part
from ._rotate import eigenbasis, to_original

__all__ = ["solve_row_faces", "face_basis", "kkt_rows", "MAX_ROWS"]

#: faces are enumerated up to this many rows (2^k faces)
MAX_ROWS = 4


def face_basis(Pr: Problem, S: tuple):
    """The face ``A_S w = b_S`` (``|S| < m`` rows of ``Pr``, unit rows): ``(w0 (N, m), Nb (N, m,
    m - |S|), Qr (N, m, |S|), Rs (N, |S|, |S|), good (N,))``: its least-norm point, an
    orthonormal basis of its directions, the QR factors ``A_S^T = Qr Rs`` and where the rows of
    ``S`` are independent (elsewhere ``Rs`` is the identity and the face is not used)."""
    N, m = Pr.N, Pr.m
    r = len(S)
    dt, dev = Pr.u_nom.dtype, Pr.u_nom.device
    if r == 0:
        return (torch.zeros_like(Pr.u_nom), torch.eye(m, dtype=dt, device=dev).expand(N, m, m),
                torch.zeros(N, m, 0, dtype=dt, device=dev), torch.zeros(N, 0, 0, dtype=dt, device=dev),
                torch.ones(N, dtype=torch.bool, device=dev))
    AS = Pr.A[:, list(S), :]
    Qf, R = torch.linalg.qr(AS.transpose(-1, -2), mode="complete")
    Rr = R[:, :r, :r]
    good = (torch.diagonal(Rr, dim1=-2, dim2=-1).abs() > 1e-12).all(-1)  # rows of S independent
    Rs = torch.where(good[:, None, None], Rr, torch.eye(r, dtype=dt, device=dev).expand_as(Rr))
    y = torch.linalg.solve_triangular(Rs.transpose(-1, -2), Pr.b[:, list(S)].unsqueeze(-1), upper=False)
    return (Qf[:, :, :r] @ y).squeeze(-1), Qf[:, :, r:], Qf[:, :, :r], Rs, good


def _face(Pr: Problem, S: tuple, tol: float):
    """The rule alone on the face ``A_S w = b_S`` of every agent of ``Pr`` (eigenbasis, diagonal
    ``Hc``): ``(w (N, m), found (N,), lam (N,), z (N, |S|))``, ``found`` where the face's solve
    certified its answer; ``lam`` the rule's multiplier fitted in the face's own eigenbasis (each
    coordinate there computed on its own, free of the lift's rounding) and ``z`` the rows'
    from the stationarity across the face."""
    from ._spectral import solve_convex_unbounded

    N, m = Pr.N, Pr.m
    r = len(S)
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    w0, Nb, Qr, Rs, good = face_basis(Pr, S)
    Nt = Nb.transpose(-1, -2)
    Hf = Nt @ (d.unsqueeze(-1) * Nb)
    Hf = 0.5 * (Hf + Hf.transpose(-1, -2))
    g0 = (d * w0 * w0).sum(-1) + (Pr.p * w0).sum(-1) + Pr.s
    pf = (Nt @ (2 * d * w0 + Pr.p).unsqueeze(-1)).squeeze(-1)
    tf = (Nt @ (Pr.u_nom - w0).unsqueeze(-1)).squeeze(-1)
    # the face's rule in its own eigenbasis, its rounding-level eigenvalues at zero as in
    # ``_rotate`` (kept, 1e-14 of a rule of 235 moved the answer 4e6 away by 0.4 %)
    ev, U = torch.linalg.eigh(Hf)
    eps = torch.finfo(ev.dtype).eps
    ev = torch.where(ev.abs() <= m * eps * ev.abs().amax(-1, keepdim=True), torch.zeros_like(ev), ev).clamp(min=0)
    Nb = Nb @ U
    Ut = U.transpose(-1, -2)
    pf = (Ut @ pf.unsqueeze(-1)).squeeze(-1)
    # as in _rotate: on the face's flat directions a gradient at the rounding level of the
    # rotation is zero
    flat = (ev == 0) & (pf.abs() <= m * eps * (2 * d * w0 + Pr.p).abs().amax(-1, keepdim=True))
    pf = torch.where(flat, torch.zeros_like(pf), pf)
    tf = (Ut @ tf.unsqueeze(-1)).squeeze(-1)
    Hc = torch.diag_embed(ev)
    h, is_scalar = scalar_part(Hc)
    Pf = Problem(H=Hc, Hc=Hc.clone(), p=pf, s=g0, u_nom=tf, kind="none", lo=None, hi=None, r=None, A=None, b=None,
                 convexified=torch.zeros_like(good), h_scalar=h, is_scalar=is_scalar)
    x, feas, _ = solve_convex_unbounded(Pf, tol)
    w = w0 + (Nb @ x.unsqueeze(-1)).squeeze(-1)
    Gf, rf = 2 * ev * x + pf, 2 * (x - tf)
    gg = (Gf * Gf).sum(-1)
    lam = (-(rf * Gf).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg))).clamp(min=0)
    if r == 0:
        z = torch.zeros(N, 0, dtype=d.dtype, device=d.device)
    else:
        across = (Qr.transpose(-1, -2) @ (2 * (w - Pr.u_nom) + lam.unsqueeze(-1) * (2 * d * w + Pr.p)).unsqueeze(-1))
        z = -torch.linalg.solve_triangular(Rs, across, upper=True).squeeze(-1)
    return w, feas & good & torch.isfinite(w).all(-1), lam, z


def _w_of(Pr: Problem, lam: torch.Tensor, z: torch.Tensor, S: tuple) -> torch.Tensor:
    """``(N, m)``: the minimiser of the Lagrangian ``|w - a|^2 + lam g(w) + z.(A_S w - b_S)``,
    coordinate by coordinate (``d`` diagonal): ``w_i = (2 a_i - lam q_i - (A_S^T z)_i) / (2 + 2
    lam d_i)``."""
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    Az = torch.einsum("nkm,nk->nm", Pr.A[:, list(S), :], z) if S else torch.zeros_like(Pr.u_nom)
    return (2 * Pr.u_nom - lam.unsqueeze(-1) * Pr.p - Az) / (2 + 2 * lam.unsqueeze(-1) * d)


def _dual_start(Pr: Problem, w: torch.Tensor, S: tuple):
    """``(lam (N,), z (N, |S|))`` fitted to the stationarity of the face answer ``w`` by least
    squares on the null coordinates of ``d`` where there are enough of them (their gradient is
    ``q_i`` exactly; on a curved coordinate it is the difference ``2 d_i w_i + q_i`` of two
    numbers 1e3 times larger, so the lift's rounding decides it), else on all."""
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    G = 2 * d * w + Pr.p
    J = torch.stack([G] + [Pr.A[:, j, :] for j in S], -1)
    enough = (d == 0).sum(-1) >= 1 + len(S)
    wt = torch.where(enough.unsqueeze(-1) & (d != 0), torch.zeros_like(d), torch.ones_like(d)).unsqueeze(-1)
    mu = torch.linalg.lstsq(J * wt, -(2 * (w - Pr.u_nom)).unsqueeze(-1) * wt, driver="gelsd").solution.squeeze(-1)
    return mu[:, 0].clamp(min=0), mu[:, 1:]


def _dual_residual(Pr: Problem, w: torch.Tensor, S: tuple) -> torch.Tensor:
    """``(N, 1 + |S|)``: the rule's value and the rows of ``S`` at ``w``, each over its terms."""
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    g = (d * w * w).sum(-1) + (Pr.p * w).sum(-1) + Pr.s
    gt = (d * w * w).sum(-1) + (Pr.p * w).abs().sum(-1) + Pr.s.abs() + 1e-300
    out = [(g / gt).unsqueeze(-1)]
    if S:
        AS = Pr.A[:, list(S), :]
        v = torch.einsum("nkm,nm->nk", AS, w) - Pr.b[:, list(S)]
        out.append(v / (torch.einsum("nkm,nm->nk", AS.abs(), w.abs()) + Pr.b[:, list(S)].abs() + 1e-300))
    return torch.cat(out, -1)


def _polish(Pr: Problem, lam: torch.Tensor, z: torch.Tensor, S: tuple, iters: int = 8):
    """``(w, lam, z)``: Newton on the face's dual, ``g(w(lam, z)) = 0`` and ``A_S w(lam, z) =
    b_S`` with :func:`_w_of`, from the multipliers ``lam (N,)``, ``z (N, |S|)``; a step (halved up
    to 3 times) is kept where it lowers the worst relative residual. Why: the lift ``w0 + N x`` carries ``eps |w|``
    of rounding in every coordinate, and on a curved coordinate the rule's multiplier (2.7e12
    at ``|w| = 4e6``, 2.5e18 at 5e12) turns it into 3e-3 .. 1 of the stationarity (seed 1 agents
    39 and 23); :func:`_w_of` sets each coordinate by its own balance, stationarity holds by
    construction to rounding, and only ``1 + |S|`` numbers are solved for."""
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    AS = Pr.A[:, list(S), :]
    w = _w_of(Pr, lam, z, S)
    res = _dual_residual(Pr, w, S).abs().amax(-1)
    for _ in range(iters):
        G = 2 * d * w + Pr.p
        C = torch.cat([G.unsqueeze(-2), AS], -2)  # (N, 1 + r, m): the residuals' gradients in w
        Dw = 1 / (2 + 2 * lam.unsqueeze(-1) * d)  # dw / d(multiplier . row) per coordinate
        Jd = -(C * Dw.unsqueeze(-2)) @ C.transpose(-1, -2)
        F = torch.cat([((d * w * w).sum(-1) + (Pr.p * w).sum(-1) + Pr.s).unsqueeze(-1),
                       torch.einsum("nkm,nm->nk", AS, w) - Pr.b[:, list(S)]], -1)
        sol, info = torch.linalg.solve_ex(Jd, -F.unsqueeze(-1))
        step = sol.squeeze(-1)
        good = (info == 0) & torch.isfinite(step).all(-1)
        step = torch.where(good.unsqueeze(-1), step, torch.zeros_like(step))
        kept = torch.zeros_like(good)
        for _h in range(4):
            ln = (lam + step[:, 0]).clamp(min=0)
            zn = z + step[:, 1:]
            wn = _w_of(Pr, ln, zn, S)
            rn = _dual_residual(Pr, wn, S).abs().amax(-1)
            keep = good & ~kept & (rn < res)
            lam, z = torch.where(keep, ln, lam), torch.where(keep.unsqueeze(-1), zn, z)
            w, res = torch.where(keep.unsqueeze(-1), wn, w), torch.where(keep, rn, res)
            kept = kept | keep
            step = 0.5 * step
    return w, lam, z


def kkt_rows(Pr: Problem, w: torch.Tensor, lam: torch.Tensor, z: torch.Tensor, S: tuple, tol: float) -> torch.Tensor:
    """``(N,)`` bool: the KKT conditions of the whole problem at ``w`` (eigenbasis ``Pr``) with the
    rule's multiplier ``lam (N,)`` and those ``z (N, |S|)`` of the rows of ``S`` (the other rows'
    are 0), every residual relative to the size of its own terms: stationarity, the rule and
    every row met, ``lam, z >= 0``, complementarity. A KKT point of this convex problem is its
    global optimum."""
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    g = (d * w * w).sum(-1) + (Pr.p * w).sum(-1) + Pr.s
    gt = (d * w * w).sum(-1) + (Pr.p * w).abs().sum(-1) + Pr.s.abs()
    G = 2 * d * w + Pr.p
    Gs = (2 * d * w).abs() + Pr.p.abs()
    AS = Pr.A[:, list(S), :]
    r = 2 * (w - Pr.u_nom)
    Az = torch.einsum("nkm,nk->nm", AS, z) if S else torch.zeros_like(r)
    scale = r.abs().amax(-1) + lam.abs() * Gs.amax(-1) + torch.einsum("nkm,nk->nm", AS.abs(), z.abs()).amax(-1)
    stat = (r + lam.unsqueeze(-1) * G + Az).abs().amax(-1) <= tol * scale
    vals = torch.einsum("nkm,nm->nk", Pr.A, w) - Pr.b
    vsz = torch.einsum("nkm,nm->nk", Pr.A.abs(), w.abs()) + Pr.b.abs()
    f = (w - Pr.u_nom).pow(2).sum(-1)
    ok = stat & (g <= tol * gt) & (vals <= tol * vsz).all(-1) & (lam >= 0)
    ok = ok & (lam * g.abs() <= tol * (f + lam * gt))
    if S:
        vS, sS = vals[:, list(S)], vsz[:, list(S)]
        ok = ok & (z >= 0).all(-1) & (z * vS.abs() <= tol * (f.unsqueeze(-1) + z * sS)).all(-1)
    return ok & torch.isfinite(w).all(-1)


def solve_row_faces(P: Problem, tol: float, cert_tol: float):
    """Agents of ``P`` (``kind='none'``, ``1 <= k <= MAX_ROWS`` rows): ``(u (N, m), ok (N,))``,
    ``ok`` where a face's answer is certified on the whole problem (the global optimum; module
    docstring); elsewhere ``u`` is ``u_t`` and the agent is undecided."""
    Pr, V = eigenbasis(P)
    N, m = P.N, P.m
    if Pr.A is None:  # no rows: the one face R^m
        Pr.A = torch.zeros(N, 0, m, dtype=Pr.u_nom.dtype, device=Pr.u_nom.device)
        Pr.b = torch.zeros(N, 0, dtype=Pr.u_nom.dtype, device=Pr.u_nom.device)
    best_w = Pr.u_nom.clone()
    best_f = torch.full((N,), float("inf"), dtype=P.u_nom.dtype, device=P.u_nom.device)
    for r in range(0, min(P.k, m - 1) + 1):
        for S in itertools.combinations(range(P.k), r):
            wf, found, lam0, z0 = _face(Pr, S, tol)
            # two starts for the dual Newton: the face's multipliers, and those fitted on the
            # null coordinates of the rule (where the rows reach them)
            w, lam, z = _polish(Pr, lam0, z0, S)
            ok = found & kkt_rows(Pr, w, lam, z, S, cert_tol)
            lam1, z1 = _dual_start(Pr, wf, S)
            w1, lam1, z1 = _polish(Pr, lam1, z1, S)
            ok1 = found & ~ok & kkt_rows(Pr, w1, lam1, z1, S, cert_tol)
            w = torch.where(ok1.unsqueeze(-1), w1, w)
            ok = ok | ok1
            f = (w - Pr.u_nom).pow(2).sum(-1)
            take = ok & (f < best_f)
            best_w = torch.where(take.unsqueeze(-1), w, best_w)
            best_f = torch.where(take, f, best_f)
    ok = torch.isfinite(best_f)
    return torch.where(ok.unsqueeze(-1), to_original(V, best_w), P.u_nom), ok
