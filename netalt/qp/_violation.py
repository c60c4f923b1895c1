"""The general solver's building blocks (internal): the certified interior-point solve, the
violation problem ``min rule`` over U and rows and its minimiser closest to ``u_t``, and the
first stage of :func:`netalt.qp._general.solve_general` for the agents the main problem did not
certify.
"""
from __future__ import annotations

import torch

from ._common import Problem
from ._certify import term_sizes
from ._ipm import jacobian
from ._ipm import Conic, certify, ipm, polish, values
from ._one_row import DIVERGED
from ._scale import Scaled

__all__ = ["CERT_TOL", "PRIMAL_GUARD", "certified_solve", "refine_centred", "violation_of", "drop_rule",
           "violation_problem", "shift_rule", "snap", "violation_minimiser", "constant_rules", "stage1"]

#: relative KKT tolerance of the certificate (stationarity, complementarity, primal)
CERT_TOL = 1e-10
PRIMAL_GUARD = 1e-8  # relative primal residual above which a point is no candidate at all


def certified_solve(K: Conic, tol: float, *, diverged: float = DIVERGED):
    """Interior point + polish + certificate; the certified one of the two answers. Agents
    whose start ``e = 0`` meets every constraint and minimises the objective there (the main
    problem with a feasible target) are answered by it without iterating. ``diverged``: the
    interior point's multiplier cap (see :func:`netalt.qp._ipm.ipm`)."""
    N, m = K.phi.shape
    zero = torch.zeros(N, m, dtype=K.phi.dtype, device=K.phi.device)
    trivial = (values(K, zero) <= 0).all(-1) & (K.phi == 0).all(-1)
    if bool(trivial.all()):
        return zero, torch.zeros(N, K.C, dtype=zero.dtype, device=zero.device), trivial, \
            torch.zeros(N, dtype=torch.long, device=zero.device)
    e_out = zero.clone()
    z_out = torch.zeros(N, K.C, dtype=zero.dtype, device=zero.device)
    iters = torch.zeros(N, dtype=torch.long, device=zero.device)
    ok = trivial.clone()
    idx = (~trivial).nonzero().squeeze(-1)
    Ki = K.subset(idx)
    e, z, w, done, it = ipm(Ki, zero[idx], diverged=diverged)
    ep, zp, okp = polish(Ki, e, z, z > w)
    # the primal test at tol belongs to the caller (untranslated coordinates), but a point
    # that leaves the feasible set by more than rounding is never an answer: a Newton polish
    # on a singular KKT system (a violation problem whose minimisers form a subspace) can
    # jump far outside U while its stationarity and complementarity look perfect
    okc, _, _, pr = certify(Ki, ep, zp, tol=tol, primal=False)
    cp = okc & okp & (pr <= PRIMAL_GUARD)
    okc, _, _, pr = certify(Ki, e, z, tol=tol, primal=False)
    ci = okc & (pr <= PRIMAL_GUARD)
    e_out[idx] = torch.where(cp[:, None], ep, e)
    z_out[idx] = torch.where(cp[:, None], zp, z)
    ok[idx] = cp | ci
    iters[idx] = it
    return e_out, z_out, ok, iters


def refine_centred(K: Conic, tol: float):
    """Newton polish from ``e = 0`` of a problem centred on a candidate (active set and
    least-squares multipliers read there, rows within 1e-9 of their terms active, then 1e-6
    and 1e-4 for the agents not certified: an interior point stopped early leaves active rows
    slightly negative), and its certificate: ``(e, ok)``."""
    N, m = K.phi.shape
    e = torch.zeros(N, m, dtype=K.phi.dtype, device=K.phi.device)
    e_out = e.clone()
    ok = torch.zeros(N, dtype=torch.bool, device=e.device)
    vals, sizes, jac = values(K, e), term_sizes(K, e), jacobian(K, e)
    for act_tol in (1e-9, 1e-6, 1e-4):
        idx = (~ok).nonzero().squeeze(-1)
        if idx.numel() == 0:
            break
        Ki = K.subset(idx)
        ei = e[idx]
        act = vals[idx] >= -act_tol * sizes[idx]
        J = jac[idx] * act.unsqueeze(-1).to(e.dtype)
        z = torch.linalg.lstsq(J.transpose(-1, -2), -Ki.phi.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
        z = z * act.to(e.dtype)
        e1, z1, okp = polish(Ki, ei, z, act, iters=3)
        ok1 = certify(Ki, e1, z1, tol=tol)[0] & okp
        ok0 = certify(Ki, ei, z, tol=tol)[0] if act_tol == 1e-9 else torch.zeros_like(ok1)
        e_out[idx] = torch.where(ok1[:, None], e1, ei)
        ok[idx] = ok1 | ok0
    return e_out, ok


def violation_of(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """The convexified rule at ``u`` (N,), in untranslated scaled units (comparable between
    candidates of one agent)."""
    S = Scaled(P, translate=False)
    return values(S.conic, S.to_e(u))[:, 0]


def drop_rule(K: Conic) -> Conic:
    """``K`` with its rule (quadratic row 0) replaced by the always-true row ``-1 <= 0``."""
    d = K.d.clone()
    d[:, 0] = -1.0
    return Conic(K.F, K.phi, torch.where(torch.arange(K.Q.shape[1], device=d.device)[None, :, None, None] == 0,
                                         torch.zeros_like(K.Q), K.Q),
                 torch.where(torch.arange(K.a.shape[1], device=d.device)[None, :, None] == 0,
                             torch.zeros_like(K.a), K.a), d, K.G, K.h)


def violation_problem(K: Conic) -> Conic:
    """min rule over the other constraints of ``K`` (the rule becomes the objective)."""
    # the rows' rounding sizes at the centre go along: without them a row active at a
    # centred candidate (value ~ rounding) is judged against its own rounding and looks far
    # inactive or violated (the trust ball and an extra row of campaign seed 12 agent 183)
    return Conic(F=K.Q[:, 0], phi=K.a[:, 0], Q=K.Q[:, 1:], a=K.a[:, 1:], d=K.d[:, 1:], G=K.G, h=K.h,
                 f0=K.d[:, 0], size=None if K.size is None else K.size[:, 1:])


def shift_rule(K: Conic, level: torch.Tensor) -> Conic:
    d = K.d.clone()
    d[:, 0] = d[:, 0] - level
    return Conic(K.F, K.phi, K.Q, K.a, d, K.G, K.h)


def snap(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """Undo rounding outside U (box clamp, ball shrink): U must hold exactly."""
    if P.kind == "box":
        return torch.minimum(torch.maximum(u, P.lo), P.hi)
    if P.kind == "norm":
        n = torch.linalg.vector_norm(u, dim=-1)
        return u * torch.clamp(P.r / torch.clamp(n, min=1e-300), max=1.0).unsqueeze(-1)
    return u


def violation_minimiser(P: Problem, S: Scaled):
    """The violation problem's interior-point answer ``(u (N, m), certified (N,), iters)``:
    in the coordinates ``S`` (translated to u_t), and for the agents it does not certify in
    untranslated ones (units of sigma ~ the size of U and u_t; the translated ones measure e
    in units of the distance from u_t to the rule, which can be 1e4 times the ball or box)."""
    ev, _, ok, it = certified_solve(violation_problem(S.conic), CERT_TOL)
    u = S.to_u(ev)
    n_it = int(it.max()) if it.numel() else 0
    # the translated coordinates measure the objective against its terms at u_t: with u_t far
    # from U (a rank-one rule of 1e3, |p| 1e-6) a face 3e-3 above the least violation passed;
    # the certificate that counts is the one centred on the answer
    idx = ok.nonzero().squeeze(-1)
    if idx.numel():
        Sc = Scaled(P.subset(idx), trust=S.trust, centre=u[idx], trust_factor=S.trust_factor)
        ok[idx] = refine_centred(violation_problem(Sc.conic), CERT_TOL)[1]
    idx = (~ok).nonzero().squeeze(-1)
    if idx.numel():
        Sv = Scaled(P.subset(idx), trust=S.trust, translate=False, trust_factor=S.trust_factor)
        e2, _, ok2, it2 = certified_solve(violation_problem(Sv.conic), CERT_TOL)
        u2 = Sv.to_u(e2)
        # the untranslated coordinates measure the objective against terms of |u / sigma|^2:
        # with u 5e7 along H+'s null space and sigma ~ |u_t| = 0.2 (|e| = 2e8) they were 1e16
        # times the rule's variation, and a point 2e3 above the least violation (s = 2.2e7,
        # |p| = 5e-6) passed (campaign seed 1 agent 23). Beyond the data's own scale (|e| > 1)
        # the certificate that counts is the one centred on the answer; within it the terms
        # are those of the data (the centred one rejected right answers there: seed 1 agents
        # 69 and 104, |e| = 4e-4 and 0.05)
        j2 = (ok2 & (torch.linalg.vector_norm(e2, dim=-1) > 1)).nonzero().squeeze(-1)
        if j2.numel():
            Sc = Scaled(P.subset(idx[j2]), trust=S.trust, centre=u2[j2], trust_factor=S.trust_factor)
            ec, okc = refine_centred(violation_problem(Sc.conic), CERT_TOL)
            u2[j2] = torch.where(okc[:, None], Sc.to_u(ec), u2[j2])
            ok2[j2] = okc
        u[idx] = torch.where(ok2[:, None], u2, u[idx])
        ok[idx] = ok2
        n_it = max(n_it, int(it2.max()))
    return u, ok, n_it


def constant_rules(K: Conic, P: Problem, tol: float):
    """``K`` with the rule of agents whose rule is a constant (``H+ = 0``, ``p = 0``: true
    everywhere or nowhere) dropped, and ``(N,)`` the agents whose constant rule fails."""
    rq = K.Q[:, 0].abs().flatten(1).amax(-1) + K.a[:, 0].abs().amax(-1)
    const = rq == 0
    const_bad = const & (K.d[:, 0] > 0) & (P.s > tol)
    if bool(const.any()):
        Kd = drop_rule(K)
        K = Conic(K.F, K.phi, torch.where(const[:, None, None, None], Kd.Q, K.Q),
                  torch.where(const[:, None, None], Kd.a, K.a), torch.where(const[:, None], Kd.d, K.d), K.G, K.h)
    return K, const_bad


def stage1(Pi: Problem, Si: Scaled):
    """The certified violation minimiser of every agent of ``Pi`` (coordinates ``Si``):
    ``(uv, okv, fstar, fterms, n_it)``, ``fstar`` the least violation in ``Si``'s units and
    ``fterms`` the size of its terms."""
    Ki = Si.conic
    uv, okv, n_it = violation_minimiser(Pi, Si)
    Sc = Scaled(Pi, trust=Si.trust, centre=uv, trust_factor=Si.trust_factor)
    ec, okc = refine_centred(violation_problem(Sc.conic), CERT_TOL)
    uv = torch.where(okc[:, None], Sc.to_u(ec), uv)
    okv = okv | okc
    ev = Si.to_e(uv)
    Qr, ar, dr = Ki.Q[:, 0], Ki.a[:, 0], Ki.d[:, 0]
    fstar = torch.einsum("nij,ni,nj->n", Qr, ev, ev) + (ar * ev).sum(-1) + dr
    fterms = (torch.einsum("nij,ni,nj->n", Qr.abs(), ev.abs(), ev.abs()) + (ar * ev).abs().sum(-1)
              + dr.abs())
    return uv, okv, fstar, fterms, n_it
