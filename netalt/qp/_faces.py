"""The original (indefinite) rule with a box: exact by face enumeration (internal).

``min |u - u_t|^2`` s.t. ``g(u) = u^T H u + p.u + s <= 0`` and ``lo <= u <= hi``, ``H``
indefinite. On a face of the box (coordinates ``X`` fixed at a bound, ``F`` free) the problem
without the free coordinates' bounds is a one-row problem in ``|F|`` unknowns (a generalised
trust-region subproblem where ``H_FF`` is indefinite, a convex one where it is not), solved
globally by ``_gtrs.solve_unbounded`` / ``_spectral.solve_convex_unbounded``. A face's answer
that lies in the box is a candidate; it is **certified** globally optimal for the whole problem
when the box multipliers read off stationarity are ``>= 0`` and ``I + lam H`` is positive
semidefinite on all of ``R^m`` (then the Lagrangian ``|u - u_t|^2 + lam g(u) + nu.(box rows)``
is convex with zero gradient at ``u``, and ``f(v) >= L(v) >= L(u) = f(u)`` for every feasible
``v``). A certifiable optimum is always found: it minimises the Lagrangian on its own face,
where the box terms are constant, so it is that face's global answer. Agents without a
certified candidate keep the convexified answer (``QPResult.convexified``).

All faces of all agents are solved in one batch per face dimension (``3^m`` faces; m <= 6:
729), so there is no per-agent Python loop.
"""
from __future__ import annotations

import dataclasses
import itertools

import torch

from ._common import Problem, convexify, scalar_part

__all__ = ["box_faces", "ball_sphere", "MAX_M"]

#: largest input dimension enumerated (3^6 = 729 faces per agent)
MAX_M = 6
_DUAL_TOL = 1e-10
_PSD_TOL = 1e-9


def _faces(m: int, k: int, dev):
    """Faces with ``k`` free coordinates: ``free (nf, k)``, ``fixed (nf, m-k)`` indices and
    ``upper (nf, m-k)`` (the fixed coordinate sits at its upper bound)."""
    free, fixed, upper = [], [], []
    for F in itertools.combinations(range(m), k):
        X = [i for i in range(m) if i not in F]
        for side in itertools.product((False, True), repeat=m - k):
            free.append(list(F))
            fixed.append(X)
            upper.append(list(side))
    t = lambda x, dt: torch.tensor(x, dtype=dt, device=dev).reshape(len(x), -1)  # noqa: E731
    return t(free, torch.long), t(fixed, torch.long), t(upper, torch.bool)


def _one_row(H, p, s, t):
    """Global answers of ``min |u - t|^2`` s.t. ``u^T H u + p.u + s <= 0`` over ``R^k``:
    ``(u, ok, infeasible)`` (``ok``: certified optimum; ``infeasible``: certified empty)."""
    from ._gtrs import solve_unbounded, verify
    from ._general import CERT_TOL
    from ._spectral import solve_convex_unbounded

    B, k = t.shape
    Hc, neg = convexify(H)
    h, sc = scalar_part(Hc)
    P = Problem(H=H, Hc=Hc, p=p, s=s, u_nom=t, kind="none", lo=None, hi=None, r=None, A=None, b=None,
                convexified=neg, h_scalar=h, is_scalar=sc)
    u = t.clone()
    ok = torch.zeros(B, dtype=torch.bool, device=t.device)
    infeas = torch.zeros_like(ok)
    ii = neg.nonzero().squeeze(-1)
    if ii.numel():
        Pi = P.subset(ii)
        ui, _ = solve_unbounded(Pi)
        u[ii], ok[ii] = ui, verify(Pi, ui, CERT_TOL)
    ic = (~neg).nonzero().squeeze(-1)
    if ic.numel():
        uc, fc, nc = solve_convex_unbounded(P.subset(ic), CERT_TOL)
        u[ic], ok[ic], infeas[ic] = uc, fc, nc
    return u, ok, infeas


def _gather(M, rows, cols):
    """``M[b, rows[b, i], cols[b, j]]``: (B, len(rows), len(cols))."""
    b = torch.arange(M.shape[0], device=M.device)[:, None, None]
    return M[b, rows[:, :, None], cols[:, None, :]]


def _face_group(P: Problem, k: int):
    """Candidates of every agent on every face with ``k`` free coordinates:
    ``(u (N, nf, m), value (N, nf), certified (N, nf))``."""
    N, m = P.N, P.m
    dev, dt = P.u_nom.device, P.u_nom.dtype
    free, fixed, upper = _faces(m, k, dev)
    nf = free.shape[0]
    a = torch.arange(N, device=dev).repeat_interleave(nf)
    fi, xi, up = free.repeat(N, 1), fixed.repeat(N, 1), upper.repeat(N, 1)
    H, p, t = P.H[a], P.p[a], P.u_nom[a]
    bnd = torch.where(up, torch.gather(P.hi[a], 1, xi), torch.gather(P.lo[a], 1, xi))
    HXX, HFX, HFF = _gather(H, xi, xi), _gather(H, fi, xi), _gather(H, fi, fi)
    pX, pF, tF = torch.gather(p, 1, xi), torch.gather(p, 1, fi), torch.gather(t, 1, fi)
    sF = P.s[a] + (bnd * (HXX @ bnd.unsqueeze(-1)).squeeze(-1)).sum(-1) + (pX * bnd).sum(-1)
    u = torch.zeros(N * nf, m, dtype=dt, device=dev)
    u.scatter_(1, xi, bnd)
    ok = torch.ones(N * nf, dtype=torch.bool, device=dev)
    if k:
        qF = pF + 2 * (HFX @ bnd.unsqueeze(-1)).squeeze(-1)
        uF, ok, infeas = _one_row(HFF, qF, sF, tF)
        u.scatter_(1, fi, uF)
        ok = ok & ~infeas
    else:
        ok = sF <= 0  # a vertex: feasible or not
    lo, hi = P.lo[a], P.hi[a]
    slack = 1e-12 * (lo.abs() + hi.abs())
    inside = ((u >= lo - slack) & (u <= hi + slack)).all(-1) & torch.isfinite(u).all(-1)
    u = torch.minimum(torch.maximum(u, lo), hi)
    cert = ok & inside & _lagrangian_ok(H, p, P.s[a], t, u, xi, up)
    value = ((u - t) ** 2).sum(-1)
    return u.reshape(N, nf, m), value.reshape(N, nf), cert.reshape(N, nf)


def _lagrangian_ok(H, p, s, t, u, xi, up):
    """``(B,)``: the box multipliers ``>= 0`` and ``I + lam H >= 0`` with the rule's multiplier
    ``lam >= 0`` fitted from the free coordinates' stationarity (0 where the rule is
    inactive)."""
    B, m = u.shape
    r = 2 * (u - t)
    G = 2 * (H @ u.unsqueeze(-1)).squeeze(-1) + p
    at_upper = torch.zeros(B, m, dtype=torch.bool, device=u.device)
    free = torch.ones_like(at_upper)
    if xi.shape[1]:
        free = free.scatter(1, xi, torch.zeros_like(up))
        at_upper = at_upper.scatter(1, xi, up)
    fm = free.to(u.dtype)
    g = (u * (H @ u.unsqueeze(-1)).squeeze(-1)).sum(-1) + (p * u).sum(-1) + s
    terms = (u.abs() * (H.abs() @ u.abs().unsqueeze(-1)).squeeze(-1)).sum(-1) + (p * u).abs().sum(-1) + s.abs()
    active = g >= -1e-9 * terms
    gg = (G * G * fm).sum(-1)
    lam = torch.where(active & (gg > 0), -(r * G * fm).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg)),
                      torch.zeros_like(gg)).clamp(min=0)
    grad = r + lam.unsqueeze(-1) * G
    scale = (r.abs() + lam.unsqueeze(-1) * (2 * (H.abs() @ u.abs().unsqueeze(-1)).squeeze(-1) + p.abs())).amax(-1)
    # nu_hi = -grad_i >= 0 at an upper bound, nu_lo = grad_i >= 0 at a lower one; free: grad_i = 0
    sign = torch.where(at_upper, -torch.ones_like(grad), torch.ones_like(grad))
    dual = ((sign * grad >= -_DUAL_TOL * scale[:, None]) | free).all(-1)
    stat = (grad * fm).abs().amax(-1) <= 1e-9 * scale
    eye = torch.eye(m, dtype=u.dtype, device=u.device)
    d = torch.linalg.eigvalsh(eye + lam[:, None, None] * H)
    dH = torch.linalg.eigvalsh(H).abs().amax(-1)
    psd = d[:, 0] >= -_PSD_TOL * (1 + lam * dH)
    return dual & stat & psd & (g <= 1e-10 * terms)


def box_faces(P: Problem):
    """Certified global optima of the original rule with a box (no extra rows, ``m <=
    MAX_M``) for every agent of ``P``: ``(u (N, m), ok (N,))``."""
    N, m = P.N, P.m
    u = P.project_U(P.u_nom)
    ok = torch.zeros(N, dtype=torch.bool, device=u.device)
    if N == 0 or P.kind != "box" or P.k > 0 or m > MAX_M:
        return u, ok
    best = torch.full((N,), float("inf"), dtype=u.dtype, device=u.device)
    for k in range(m + 1):
        uk, vk, ck = _face_group(P, k)
        vk = torch.where(ck, vk, torch.full_like(vk, float("inf")))
        vmin, j = vk.min(-1)
        better = vmin < best
        u = torch.where(better[:, None], uk[torch.arange(N, device=u.device), j], u)
        best = torch.where(better, vmin, best)
    return u, torch.isfinite(best)


def _ball_phi(t: torch.Tensor, u_nom: torch.Tensor, P: Problem) -> torch.Tensor:
    """``|u(mu)|^2 - r^2`` at ``mu = t`` (N,), ``u(mu)`` the rule's global answer for the target
    ``u_t / (1 + mu)``: nonincreasing in ``mu`` (the derivative of a concave dual function)."""
    from ._gtrs import solve_unbounded

    u, _ = solve_unbounded(dataclasses.replace(P, u_nom=u_nom / (1 + t).unsqueeze(-1)))
    return (u * u).sum(-1) - P.r * P.r


def ball_sphere(P: Problem):
    """Certified global optima of the original rule with a norm bound (no extra rows) where the
    bound is active: ``(u (N, m), ok (N,))``.

    The ball's multiplier ``mu >= 0`` is bisected (binary exponent, then within the octave) for
    the smallest ``mu`` with ``|u(mu)| <= r``, ``u(mu)`` the global answer of the rule alone for
    the target ``u_t / (1 + mu)`` (``min |u - u_t|^2 + mu (|u|^2 - r^2)`` s.t. the rule, a GTRS).
    Weak duality makes ``D(mu) = |u - u_t|^2 + mu (|u|^2 - r^2)`` a lower bound of the optimum
    once that inner answer is verified globally optimal (``_gtrs.verify``); the answer is
    certified where the gap ``mu (r^2 - |u|^2)`` is below 1e-10 of ``|u - u_t|^2`` (``u(mu)``
    may jump across the sphere: then the agent keeps the convexified answer)."""
    from ._general import CERT_TOL
    from ._gtrs import smallest_feasible, solve_unbounded, verify

    N = P.N
    u = P.project_U(P.u_nom)
    ok = torch.zeros(N, dtype=torch.bool, device=u.device)
    if N == 0 or P.kind != "norm" or P.k > 0:
        return u, ok
    mu = smallest_feasible(_ball_phi, (P.u_nom, P), exp_lo=-60, exp_hi=60, bisections=52)
    Pm = dataclasses.replace(P, u_nom=P.u_nom / (1 + mu).unsqueeze(-1))
    um, _ = solve_unbounded(Pm)
    inner = verify(dataclasses.replace(Pm, kind="none", r=None), um, CERT_TOL)
    n2 = (um * um).sum(-1)
    f = ((um - P.u_nom) ** 2).sum(-1)
    gap = mu * (P.r * P.r - n2)
    ok = inner & (n2 <= P.r * P.r * (1 + 1e-12)) & (gap <= 1e-10 * f) & (mu < 2.0 ** 59)
    um = um * torch.clamp(P.r / torch.clamp(n2.sqrt(), min=1e-300), max=1.0).unsqueeze(-1)
    return torch.where(ok[:, None], um, u), ok
