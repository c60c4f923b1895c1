"""Batched primal-dual interior point for small convex QCQPs, with an active-set Newton polish
and a KKT certificate (internal).

Every agent's problem, in its own scaled coordinates ``e`` (see ``_general``)::

    minimize   e^T F e + phi.e
    subject to e^T Q_j e + a_j.e + d_j <= 0     j < Cq   (the rule, the norm ball, a trust ball)
               G e <= h                                 (box rows, extra rows)

``F`` is PSD and the problem bounded (a ball row or ``F`` PD). One Newton system of size ``m``
per iteration for all agents at once (batched Cholesky); agents stop individually, so an agent's
iterates never depend on the others in its batch.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

__all__ = ["Conic", "ipm", "polish", "certify", "values", "jacobian", "MAX_ITERS"]

MAX_ITERS = 150
_STEP = 0.99  # fraction to the boundary
_EPS = 1e-13  # relative residuals at which the interior point stops
_DIVERGED = 1e10
_STALL = 5  # iterations without a tenfold gain in the worst relative residual ...
_STALL_RES = 1e-6  # ... at which an agent below this residual stops


@dataclass
class Conic:
    """Scaled problem data, all batch first: F (N,m,m), phi (N,m), Q (N,Cq,m,m), a (N,Cq,m),
    d (N,Cq), G (N,L,m), h (N,L)."""

    F: torch.Tensor
    phi: torch.Tensor
    Q: torch.Tensor
    a: torch.Tensor
    d: torch.Tensor
    G: torch.Tensor
    h: torch.Tensor
    f0: Optional[torch.Tensor] = None  # (N,) objective constant: only the size of the terms
    size: Optional[torch.Tensor] = None  # (N, C) rounding scale of each row's value at e = 0

    @property
    def C(self) -> int:
        return self.Q.shape[1] + self.G.shape[1]

    def subset(self, idx: torch.Tensor) -> "Conic":
        return Conic(*(t[idx] for t in (self.F, self.phi, self.Q, self.a, self.d, self.G, self.h)),
                     f0=None if self.f0 is None else self.f0[idx],
                     size=None if self.size is None else self.size[idx])

    def const(self) -> torch.Tensor:
        return torch.zeros_like(self.phi[:, 0]) if self.f0 is None else self.f0.abs()


def values(K: Conic, e: torch.Tensor) -> torch.Tensor:
    """Constraint values ``(N, C)`` at ``e: (N, m)`` (quadratic rows first)."""
    cq = torch.einsum("ncij,ni,nj->nc", K.Q, e, e) + torch.einsum("nci,ni->nc", K.a, e) + K.d
    cl = torch.einsum("nli,ni->nl", K.G, e) - K.h
    return torch.cat([cq, cl], 1)


def jacobian(K: Conic, e: torch.Tensor) -> torch.Tensor:
    """Constraint gradients ``(N, C, m)``."""
    return torch.cat([2 * torch.einsum("ncij,nj->nci", K.Q, e) + K.a, K.G], 1)


def _lagrangian_hessian(K: Conic, z: torch.Tensor) -> torch.Tensor:
    Cq = K.Q.shape[1]
    return 2 * K.F + 2 * torch.einsum("nc,ncij->nij", z[:, :Cq], K.Q)


def _objective_grad(K: Conic, e: torch.Tensor) -> torch.Tensor:
    return 2 * torch.einsum("nij,nj->ni", K.F, e) + K.phi


def _grad_terms(K: Conic, e: torch.Tensor) -> torch.Tensor:
    """Size of the terms of the objective's gradient (its value can vanish at an interior
    minimiser: relative tests need the size of what cancelled)."""
    return (2 * torch.einsum("nij,nj->ni", K.F.abs(), e.abs()) + K.phi.abs()).amax(-1)


def _max_step(x: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Largest ``a`` in (0, 1] with ``x + a dx >= 0`` (per agent)."""
    ratio = torch.where(dx < 0, -x / torch.where(dx < 0, dx, -torch.ones_like(dx)), torch.full_like(x, 2.0))
    return ratio.amin(-1).clamp(max=1.0)


def _backtrack(K: Conic, e, w, de, dw, rp, alpha, *, halvings: int = 3):
    """Step length per agent with the primal residual ``c(e) + w`` not growing: a curved row's
    residual after a step is ``(1 - a) rp + a^2 de^T Q de``, not the linear model's
    ``(1 - a) rp``, and a full step from far outside a small ball can multiply it (the iterates
    then wander by 1e3 for 150 iterations). Halve ``a`` until the residual is at most
    ``(1 - a / 2)`` times the old one, or at the rounding level of the row, at most
    ``halvings`` times (3: the campaign's failures are fixed as with 10, and an infeasible
    agent's multipliers still reach the divergence cut as fast as without the safeguard; with
    10 the general-H benchmark took twice as long)."""
    r0 = rp.abs().amax(-1)
    floor = 1e-14 * (1 + w.abs().amax(-1))
    for _ in range(halvings):
        r1 = (values(K, e + alpha[:, None] * de) + w + alpha[:, None] * dw).abs().amax(-1)
        bad = (r1 > (1 - 0.5 * alpha) * r0) & (r1 > floor) & (alpha > 0)
        if not bool(bad.any()):
            break
        alpha = torch.where(bad, 0.5 * alpha, alpha)
    return alpha


def _residuals(K: Conic, e, w, z):
    """Jacobian ``(N, C, m)``, dual residual ``rd (N, m)``, primal residual ``rp (N, C)``,
    ``mu (N,)`` and the worst relative residual ``(N,)``; the scales are those of the terms
    summed."""
    C = w.shape[1]
    c, J = values(K, e), jacobian(K, e)
    rd = _objective_grad(K, e) + torch.einsum("ncm,nc->nm", J, z)
    rp = c + w
    mu = (w * z).sum(-1) / C
    sd = _grad_terms(K, e) + (z.unsqueeze(-1) * J).abs().amax((-1, -2)) + 1e-300
    sp = 1 + w.abs().amax(-1)
    fscale = (torch.einsum("nij,ni,nj->n", K.F, e, e).abs() + (K.phi * e).sum(-1).abs()
              + (z * (c.abs() + w)).sum(-1) + K.const() + 1e-300)
    res = torch.maximum(torch.maximum(rd.abs().amax(-1) / sd, rp.abs().amax(-1) / sp), mu * C / fscale)
    return J, rd, rp, mu, res


def _direction(J, L, rd, rp, w, z, rc):
    """Newton direction ``(de, dw, dz)`` for the complementarity target ``rc`` (Cholesky
    factor ``L`` of the reduced system)."""
    rhs = -rd - torch.einsum("ncm,nc->nm", J, (rc + z * rp) / w)
    de = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
    dw = -rp - torch.einsum("ncm,nm->nc", J, de)
    dz = (rc - z * dw) / w
    return de, dw, dz


def _step(K: Conic, e, w, z, J, rd, rp, mu):
    """One Mehrotra predictor-corrector step: ``(de, dw, dz, alpha)`` (NaN-free, ``alpha``
    0 where a direction is not finite)."""
    N, m = e.shape
    C = w.shape[1]
    M = _lagrangian_hessian(K, z) + torch.einsum("ncm,nc,nck->nmk", J, z / w, J)
    L, info = torch.linalg.cholesky_ex(M)
    bad = info != 0
    if bool(bad.any()):  # rounding made M indefinite: regularise those agents only
        eye = torch.eye(m, dtype=e.dtype, device=e.device)
        reg = 1e-14 * M.diagonal(dim1=-2, dim2=-1).abs().amax(-1) + 1e-300
        L2, _ = torch.linalg.cholesky_ex(M + reg[:, None, None] * eye)
        L = torch.where(bad[:, None, None], L2, L)
    de, dw, dz = _direction(J, L, rd, rp, w, z, -w * z)
    a_aff = torch.minimum(_max_step(w, dw), _max_step(z, dz))
    mu_aff = ((w + a_aff[:, None] * dw) * (z + a_aff[:, None] * dz)).sum(-1) / C
    sigma = (mu_aff / torch.clamp(mu, min=1e-300)).clamp(0, 1) ** 3
    de, dw, dz = _direction(J, L, rd, rp, w, z, sigma[:, None] * mu[:, None] - w * z - dw * dz)
    alpha = (_STEP * torch.minimum(_max_step(w, dw), _max_step(z, dz))).clamp(max=1.0)
    fin = torch.isfinite(de).all(-1) & torch.isfinite(dw).all(-1) & torch.isfinite(dz).all(-1)
    alpha = torch.where(fin, alpha, torch.zeros_like(alpha))
    de, dw, dz = torch.nan_to_num(de), torch.nan_to_num(dw), torch.nan_to_num(dz)
    return de, dw, dz, _backtrack(K, e, w, de, dw, rp, alpha)


def ipm(K: Conic, e0: torch.Tensor, *, max_iters: int = MAX_ITERS):
    """Mehrotra predictor-corrector from ``e0: (N, m)`` (infeasible start through slacks
    ``w``); only the agents still running are computed at each iteration.

    Returns
    -------
    e : (N, m); z : (N, C) multipliers; w : (N, C) slacks; done : (N,) bool (residuals met);
    iters : (N,) int (iterations each agent ran)
    """
    N, m = e0.shape
    dt, dev = e0.dtype, e0.device
    e = e0.clone()
    w = torch.clamp(-values(K, e), min=1.0)
    z = torch.ones_like(w)
    done = torch.zeros(N, dtype=torch.bool, device=dev)
    iters = torch.zeros(N, dtype=torch.long, device=dev)
    stopped = torch.zeros(N, dtype=torch.bool, device=dev)
    best = torch.full((N,), float("inf"), dtype=dt, device=dev)
    since = torch.zeros(N, dtype=torch.long, device=dev)
    for _ in range(max_iters):
        act = (~done & ~stopped).nonzero().squeeze(-1)
        if act.numel() == 0:
            break
        Ka = K.subset(act)
        ea, wa, za = e[act], w[act], z[act]
        Ja, rd, rp, mu, res = _residuals(Ka, ea, wa, za)
        # stalled at the rounding floor (the stationarity of a row with a large multiplier
        # stops near 1e-9): no tenfold gain in _STALL iterations; the polish and the
        # certificate decide on the point reached
        gain = res < 0.1 * best[act]
        best[act] = torch.where(gain, res, best[act])
        since[act] = torch.where(gain, torch.zeros_like(since[act]), since[act] + 1)
        conv = (res <= _EPS) | ((since[act] >= _STALL) & (res <= _STALL_RES))
        done[act] = conv
        # multipliers beyond 1e10 (rows are normalised): most likely infeasible, stop it (the
        # violation problem decides; a feasible one is solved there too)
        diverged = za.amax(-1) > _DIVERGED
        stopped[act] = diverged & ~conv
        keep = ~conv & ~diverged
        if not bool(keep.any()):
            break
        sel = keep.nonzero().squeeze(-1)
        act = act[sel]
        Ka = Ka.subset(sel)
        ea, wa, za = ea[sel], wa[sel], za[sel]
        de, dw, dz, alpha = _step(Ka, ea, wa, za, Ja[sel], rd[sel], rp[sel], mu[sel])
        e[act] = ea + alpha[:, None] * de
        w[act] = torch.clamp(wa + alpha[:, None] * dw, min=1e-300)
        z[act] = torch.clamp(za + alpha[:, None] * dz, min=1e-300)
        iters[act] += 1
    return e, z, w, done, iters


def polish(K: Conic, e: torch.Tensor, z: torch.Tensor, active: torch.Tensor, *, iters: int = 3):
    """Newton on the KKT equations of the active set ``active: (N, C)`` (its constraints as
    equalities, the others' multipliers 0), from an interior-point answer.

    Returns ``(e, z, ok)``; ``ok`` is False where a KKT matrix was singular or a step not finite.
    """
    N, m = e.shape
    C = z.shape[1]
    S = active.to(e.dtype)
    ok = torch.ones(N, dtype=torch.bool, device=e.device)
    z = z * S
    eye_c = torch.diag_embed(1 - S)
    for _ in range(iters):
        c, J = values(K, e), jacobian(K, e)
        Hl = _lagrangian_hessian(K, z)
        rd = _objective_grad(K, e) + torch.einsum("ncm,nc->nm", J, z)
        top = torch.cat([Hl, (J * S[..., None]).transpose(-1, -2)], -1)
        bot = torch.cat([S[..., None] * J, eye_c], -1)
        Km = torch.cat([top, bot], 1)
        rhs = -torch.cat([rd, S * c + (1 - S) * z], 1)
        sol, info = torch.linalg.solve_ex(Km, rhs)
        good = (info == 0) & torch.isfinite(sol).all(-1)
        ok &= good
        sol = torch.where(good[:, None], sol, torch.zeros_like(sol))
        e = e + sol[:, :m]
        z = z + sol[:, m:]
    return e, z, ok


def certify(K: Conic, e: torch.Tensor, z: torch.Tensor, *, tol: float = 1e-10, primal: bool = True):
    """KKT certificate of ``e`` with multipliers ``z`` (clipped at 0), all relative:
    constraint values ``<= tol`` times their terms' size, stationarity ``<= tol`` times the
    size of the terms summed, and ``sum z_j |c_j| <= tol`` times the objective's terms (a
    bound on the suboptimality of a convex problem). ``primal=False`` leaves the primal test
    to the caller (translated coordinates add cancellation to constraint values: the primal
    test belongs in untranslated ones, see ``_certify.primal_ok``).

    Returns ``(ok (N,), stationarity (N,), complementarity (N,), primal (N,))`` (relative).
    """
    zp = z.clamp(min=0)
    c, J = values(K, e), jacobian(K, e)
    gobj = _objective_grad(K, e)
    rd = gobj + torch.einsum("ncm,nc->nm", J, zp)
    sd = _grad_terms(K, e) + (zp[..., None] * J).abs().amax((-1, -2)) + 1e-300
    stat = rd.abs().amax(-1) / sd
    Cq = K.Q.shape[1]
    cterms = torch.cat([
        torch.einsum("ncij,ni,nj->nc", K.Q.abs(), e.abs(), e.abs()) + torch.einsum(
            "nci,ni->nc", K.a.abs(), e.abs()) + K.d.abs(),
        torch.einsum("nli,ni->nl", K.G.abs(), e.abs()) + K.h.abs()], 1) + 1e-300
    if K.size is not None:
        cterms = cterms + K.size
    prim = (c / cterms).amax(-1).clamp(min=0)
    fterms = (torch.einsum("nij,ni,nj->n", K.F.abs(), e.abs(), e.abs()) + (K.phi * e).abs().sum(-1)
              + K.const() + 1e-300)
    comp = (zp * c.abs()).sum(-1) / fterms
    dual_ok = (z >= -tol * (1 + zp.amax(-1, keepdim=True))).all(-1)
    finite = torch.isfinite(e).all(-1) & torch.isfinite(z).all(-1)
    ok = finite & dual_ok & (stat <= tol) & (comp <= tol)
    if primal:
        ok &= prim <= tol
    del Cq
    return ok, stat, comp, prim
