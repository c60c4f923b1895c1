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

from ._one_row import DIVERGED as _DIVERGED, EPS as _EPS, matvec as _mv, one_row_dual

__all__ = ["Conic", "ipm", "polish", "certify", "values", "jacobian", "MAX_ITERS"]

MAX_ITERS = 150
_STEP = 0.99  # fraction to the boundary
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


def _values_jacobian(K: Conic, e: torch.Tensor):
    """Constraint values ``(N, C)`` and gradients ``(N, C, m)`` at ``e: (N, m)`` from one
    product ``Q_j e``."""
    Qe = _mv(K.Q, e)  # (N, Cq, m)
    cq = _mv(Qe, e) + _mv(K.a, e) + K.d
    cl = _mv(K.G, e) - K.h
    return torch.cat([cq, cl], 1), torch.cat([2 * Qe + K.a, K.G], 1)


def values(K: Conic, e: torch.Tensor) -> torch.Tensor:
    """Constraint values ``(N, C)`` at ``e: (N, m)`` (quadratic rows first)."""
    cq = _mv(_mv(K.Q, e), e) + _mv(K.a, e) + K.d
    return torch.cat([cq, _mv(K.G, e) - K.h], 1)


def jacobian(K: Conic, e: torch.Tensor) -> torch.Tensor:
    """Constraint gradients ``(N, C, m)``."""
    return torch.cat([2 * _mv(K.Q, e) + K.a, K.G], 1)


def _lagrangian_hessian(K: Conic, z: torch.Tensor) -> torch.Tensor:
    N, Cq, m = K.a.shape
    zQ = torch.matmul(z[:, None, :Cq], K.Q.reshape(N, Cq, m * m)).reshape(N, m, m)
    return 2 * (K.F + zQ)


def _objective_grad(K: Conic, e: torch.Tensor) -> torch.Tensor:
    return 2 * _mv(K.F, e) + K.phi


def _grad_terms(K: Conic, e: torch.Tensor) -> torch.Tensor:
    """Size of the terms of the objective's gradient (its value can vanish at an interior
    minimiser: relative tests need the size of what cancelled)."""
    return (2 * _mv(K.F.abs(), e.abs()) + K.phi.abs()).amax(-1)


def _max_step(x: torch.Tensor, dx: torch.Tensor) -> torch.Tensor:
    """Largest ``a`` in (0, 1] with ``x + a dx >= 0`` (per agent; ``x > 0``)."""
    return torch.where(dx < 0, -x / dx, 2.0).amin(-1).clamp(max=1.0)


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
        a = alpha[:, None]
        r1 = (values(K, e + a * de) + w + a * dw).abs().amax(-1)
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
    c, J = _values_jacobian(K, e)
    Fe = _mv(K.F, e)
    zJ = z.unsqueeze(-1) * J
    rd = 2 * Fe + K.phi + zJ.sum(1)
    rp = c + w
    wz = w * z
    mu = wz.sum(-1) / C
    sd = _grad_terms(K, e) + zJ.abs().amax((-1, -2)) + 1e-300
    sp = 1 + w.abs().amax(-1)
    fscale = ((Fe * e).sum(-1).abs() + (K.phi * e).sum(-1).abs()
              + (z * (c.abs() + w)).sum(-1) + K.const() + 1e-300)
    res = torch.maximum(torch.maximum(rd.abs().amax(-1) / sd, rp.abs().amax(-1) / sp), wz.sum(-1) / fscale)
    return J, rd, rp, mu, res


def _direction(J, Jt, L, rd, rp, w, z, rc):
    """Newton direction ``(de, dw, dz)`` for the complementarity target ``rc`` (Cholesky
    factor ``L`` of the reduced system; ``Jt`` the transpose of ``J``)."""
    rhs = -rd - _mv(Jt, (rc + z * rp) / w)
    de = torch.cholesky_solve(rhs.unsqueeze(-1), L).squeeze(-1)
    dw = -rp - _mv(J, de)
    dz = (rc - z * dw) / w
    return de, dw, dz


def _step(K: Conic, e, w, z, J, rd, rp, mu):
    """One Mehrotra predictor-corrector step: ``(de, dw, dz, alpha)`` (NaN-free, ``alpha``
    0 where a direction is not finite)."""
    N, m = e.shape
    C = w.shape[1]
    Jt = J.transpose(-1, -2)
    M = _lagrangian_hessian(K, z) + torch.matmul(Jt * (z / w).unsqueeze(1), J)
    L, info = torch.linalg.cholesky_ex(M)
    bad = info != 0
    if bool(bad.any()):  # rounding made M indefinite: regularise those agents only
        eye = torch.eye(m, dtype=e.dtype, device=e.device)
        reg = 1e-14 * M.diagonal(dim1=-2, dim2=-1).abs().amax(-1) + 1e-300
        L2, _ = torch.linalg.cholesky_ex(M + reg[:, None, None] * eye)
        L = torch.where(bad[:, None, None], L2, L)
    wz = torch.cat([w, z], 1)
    de, dw, dz = _direction(J, Jt, L, rd, rp, w, z, -w * z)
    a_aff = _max_step(wz, torch.cat([dw, dz], 1))
    mu_aff = ((w + a_aff[:, None] * dw) * (z + a_aff[:, None] * dz)).sum(-1) / C
    sigma = (mu_aff / torch.clamp(mu, min=1e-300)).clamp(0, 1) ** 3
    de, dw, dz = _direction(J, Jt, L, rd, rp, w, z, sigma[:, None] * mu[:, None] - w * z - dw * dz)
    alpha = (_STEP * _max_step(wz, torch.cat([dw, dz], 1))).clamp(max=1.0)
    # a sum is finite only if each part is (an overflow of the sum itself only stops the agent)
    fin = torch.isfinite(de.sum(-1) + dw.sum(-1) + dz.sum(-1))
    if not bool(fin.all()):
        alpha = torch.where(fin, alpha, torch.zeros_like(alpha))
        de, dw, dz = torch.nan_to_num(de), torch.nan_to_num(dw), torch.nan_to_num(dz)
    return de, dw, dz, _backtrack(K, e, w, de, dw, rp, alpha)


def ipm(K: Conic, e0: torch.Tensor, *, max_iters: int = MAX_ITERS, one_row: bool = True,
        diverged: float = _DIVERGED):
    """Mehrotra predictor-corrector from ``e0: (N, m)`` (infeasible start through slacks
    ``w``); only the agents still running are computed at each iteration (the working set
    is compacted when an agent stops, and only then). Problems with one constraint, a
    curved row (the rule without bounds), are first solved by Newton on its multiplier
    (:func:`netalt.qp._one_row.one_row_dual`, 3-7 steps where the interior point takes 8-14; ``one_row=False``
    skips it); the agents it leaves go through the interior point from ``e0``.
    An agent whose largest multiplier passes ``diverged`` is stopped as most likely
    infeasible; a caller that knows the problem is feasible (a start meeting the rule)
    passes a larger cap, and the agents the one-row Newton stopped at its own cap
    (``DIVERGED``) then go through the interior point too.

    Returns
    -------
    e : (N, m); z : (N, C) multipliers; w : (N, C) slacks; done : (N,) bool (residuals met);
    iters : (N,) int (iterations, or Newton steps, each agent ran)
    """
    N, m = e0.shape
    dt, dev = e0.dtype, e0.device
    e = e0.clone()
    w = torch.clamp(-values(K, e), min=1.0)
    z = torch.ones_like(w)
    done = torch.zeros(N, dtype=torch.bool, device=dev)
    iters = torch.full((N,), max_iters, dtype=torch.long, device=dev)
    # the working set: the agents still running, and their iterates
    act = torch.arange(N, device=dev)
    Ka, ea, wa, za = K, e, w, z
    if one_row and K.Q.shape[1] == 1 and K.G.shape[1] == 0 and N:  # one curved row: Newton on its multiplier
        ed, zd, wd, dd, sd, itd = one_row_dual(K)
        fin = dd | (sd & (diverged <= _DIVERGED))
        e, z, w = torch.where(fin[:, None], ed, e), torch.where(fin[:, None], zd, z), torch.where(fin[:, None], wd, w)
        done, iters = dd, torch.where(fin, itd, iters)
        act = (~fin).nonzero().squeeze(-1)
        if act.numel() < N:
            Ka, ea, wa, za = K.subset(act), e[act], w[act], z[act]
    n = act.numel()
    best = torch.full((n,), float("inf"), dtype=dt, device=dev)
    since = torch.zeros(n, dtype=torch.long, device=dev)
    for k in range(max_iters):
        if act.numel() == 0:
            break
        Ja, rd, rp, mu, res = _residuals(Ka, ea, wa, za)
        # stalled at the rounding floor (the stationarity of a row with a large multiplier
        # stops near 1e-9): no tenfold gain in _STALL iterations; the polish and the
        # certificate decide on the point reached
        gain = res < 0.1 * best
        best = torch.where(gain, res, best)
        since = torch.where(gain, torch.zeros_like(since), since + 1)
        conv = (res <= _EPS) | ((since >= _STALL) & (res <= _STALL_RES))
        # multipliers beyond 1e10 (rows are normalised): most likely infeasible, stop it (the
        # violation problem decides; a feasible one is solved there too)
        stop = conv | (za.amax(-1) > diverged)
        if bool(stop.any()):
            fi = stop.nonzero().squeeze(-1)
            ids = act[fi]
            e[ids], w[ids], z[ids] = ea[fi], wa[fi], za[fi]
            done[ids] = conv[fi]
            iters[ids] = k
            keep = (~stop).nonzero().squeeze(-1)
            act = act[keep]
            if act.numel() == 0:
                break
            Ka = Ka.subset(keep)
            ea, wa, za, Ja, rd, rp, mu = ea[keep], wa[keep], za[keep], Ja[keep], rd[keep], rp[keep], mu[keep]
            best, since = best[keep], since[keep]
        de, dw, dz, alpha = _step(Ka, ea, wa, za, Ja, rd, rp, mu)
        a = alpha[:, None]
        ea = ea + a * de
        wa = torch.clamp(wa + a * dw, min=1e-300)
        za = torch.clamp(za + a * dz, min=1e-300)
    if act.numel():  # out of iterations: the last iterates, not converged
        e[act], w[act], z[act] = ea, wa, za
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
        c, J = _values_jacobian(K, e)
        Hl = _lagrangian_hessian(K, z)
        rd = _objective_grad(K, e) + (z.unsqueeze(-1) * J).sum(1)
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
    c, J = _values_jacobian(K, e)
    gobj = _objective_grad(K, e)
    rd = gobj + (zp.unsqueeze(-1) * J).sum(1)
    sd = _grad_terms(K, e) + (zp[..., None] * J).abs().amax((-1, -2)) + 1e-300
    stat = rd.abs().amax(-1) / sd
    ea = e.abs()
    cterms = torch.cat([_mv(_mv(K.Q.abs(), ea), ea) + _mv(K.a.abs(), ea) + K.d.abs(),
                        _mv(K.G.abs(), ea) + K.h.abs()], 1) + 1e-300
    if K.size is not None:
        cterms = cterms + K.size
    prim = (c / cterms).amax(-1).clamp(min=0)
    fterms = ((_mv(K.F.abs(), ea) * ea).sum(-1) + (K.phi * e).abs().sum(-1)
              + K.const() + 1e-300)
    comp = (zp * c.abs()).sum(-1) / fterms
    dual_ok = (z >= -tol * (1 + zp.amax(-1, keepdim=True))).all(-1)
    finite = torch.isfinite(e).all(-1) & torch.isfinite(z).all(-1)
    ok = finite & dual_ok & (stat <= tol) & (comp <= tol)
    if primal:
        ok &= prim <= tol
    return ok, stat, comp, prim
