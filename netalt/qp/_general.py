"""The exact solver for any agent: interior point, polish, certificate, lexicographic fallback
(internal).

Per agent (scaled, see ``_scale``):

1. main problem ``min |e|^2`` over rule ∩ U ∩ rows: interior point, then Newton on the KKT
   equations of the active set it found, then the KKT certificate;
2. where that is not certified: the violation problem ``f* = min rule`` over U ∩ rows (within
   the trust ball when U is unbounded), then ``min |e|^2`` over ``{rule <= max(f*, 0) + slack}``
   ∩ U ∩ rows: the violation minimiser closest to ``u_t`` (the answer itself if ``f* <= 0``);
3. where still nothing is certified: the safe input, ``Proj_U(u_t)``, labelled infeasible.
"""
from __future__ import annotations

import torch

from ._common import Problem
from ._certify import primal_ok, refine, restore, term_sizes
from ._ipm import jacobian
from ._ipm import Conic, certify, ipm, polish, values
from ._scale import Scaled
from .types import Fallback

__all__ = ["solve_general", "CERT_TOL"]

#: relative KKT tolerance of the certificate (stationarity, complementarity, primal)
CERT_TOL = 1e-10
_SLACK = 1e-12  # relative loosening of the violation level in stage 2
_PRIMAL_GUARD = 1e-8  # relative primal residual above which a point is no candidate at all


def _certified_solve(K: Conic, tol: float):
    """Interior point + polish + certificate; the certified one of the two answers. Agents
    whose start ``e = 0`` meets every constraint and minimises the objective there (the main
    problem with a feasible target) are answered by it without iterating."""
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
    e, z, w, done, it = ipm(Ki, zero[idx])
    ep, zp, okp = polish(Ki, e, z, z > w)
    # the primal test at tol belongs to the caller (untranslated coordinates), but a point
    # that leaves the feasible set by more than rounding is never an answer: a Newton polish
    # on a singular KKT system (a violation problem whose minimisers form a subspace) can
    # jump far outside U while its stationarity and complementarity look perfect
    okc, _, _, pr = certify(Ki, ep, zp, tol=tol, primal=False)
    cp = okc & okp & (pr <= _PRIMAL_GUARD)
    okc, _, _, pr = certify(Ki, e, z, tol=tol, primal=False)
    ci = okc & (pr <= _PRIMAL_GUARD)
    e_out[idx] = torch.where(cp[:, None], ep, e)
    z_out[idx] = torch.where(cp[:, None], zp, z)
    ok[idx] = cp | ci
    iters[idx] = it
    return e_out, z_out, ok, iters


def _refine_centred(K: Conic, tol: float):
    """Newton polish from ``e = 0`` of a problem centred on a candidate (active set and
    least-squares multipliers read there), and its certificate: ``(e, ok)``."""
    N, m = K.phi.shape
    e = torch.zeros(N, m, dtype=K.phi.dtype, device=K.phi.device)
    act = values(K, e) >= -1e-9 * term_sizes(K, e)
    J = jacobian(K, e) * act.unsqueeze(-1).to(e.dtype)
    z = torch.linalg.lstsq(J.transpose(-1, -2), -K.phi.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    z = z * act.to(e.dtype)
    e1, z1, okp = polish(K, e, z, act, iters=3)
    ok1 = certify(K, e1, z1, tol=tol)[0] & okp
    ok0 = certify(K, e, z, tol=tol)[0]
    return torch.where(ok1[:, None], e1, e), ok1 | ok0


def _violation_of(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """The convexified rule at ``u`` (N,), in untranslated scaled units (comparable between
    candidates of one agent)."""
    S = Scaled(P, translate=False)
    return values(S.conic, S.to_e(u))[:, 0]


def _drop_rule(K: Conic) -> Conic:
    """``K`` with its rule (quadratic row 0) replaced by the always-true row ``-1 <= 0``."""
    d = K.d.clone()
    d[:, 0] = -1.0
    return Conic(K.F, K.phi, torch.where(torch.arange(K.Q.shape[1], device=d.device)[None, :, None, None] == 0,
                                         torch.zeros_like(K.Q), K.Q),
                 torch.where(torch.arange(K.a.shape[1], device=d.device)[None, :, None] == 0,
                             torch.zeros_like(K.a), K.a), d, K.G, K.h)


def _violation_problem(K: Conic) -> Conic:
    """min rule over the other constraints of ``K`` (the rule becomes the objective)."""
    return Conic(F=K.Q[:, 0], phi=K.a[:, 0], Q=K.Q[:, 1:], a=K.a[:, 1:], d=K.d[:, 1:], G=K.G, h=K.h,
                 f0=K.d[:, 0])


def _shift_rule(K: Conic, level: torch.Tensor) -> Conic:
    d = K.d.clone()
    d[:, 0] = d[:, 0] - level
    return Conic(K.F, K.phi, K.Q, K.a, d, K.G, K.h)


def _snap(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """Undo rounding outside U (box clamp, ball shrink): U must hold exactly."""
    if P.kind == "box":
        return torch.minimum(torch.maximum(u, P.lo), P.hi)
    if P.kind == "norm":
        n = torch.linalg.vector_norm(u, dim=-1)
        return u * torch.clamp(P.r / torch.clamp(n, min=1e-300), max=1.0).unsqueeze(-1)
    return u


def _violation_minimiser(P: Problem, S: Scaled):
    """The violation problem's interior-point answer ``(u (N, m), certified (N,), iters)``:
    in the coordinates ``S`` (translated to u_t), and for the agents it does not certify in
    untranslated ones (units of sigma ~ the size of U and u_t; the translated ones measure e
    in units of the distance from u_t to the rule, which can be 1e4 times the ball or box)."""
    ev, _, ok, it = _certified_solve(_violation_problem(S.conic), CERT_TOL)
    u = S.to_u(ev)
    n_it = int(it.max()) if it.numel() else 0
    idx = (~ok).nonzero().squeeze(-1)
    if idx.numel():
        Sv = Scaled(P.subset(idx), trust=S.trust, translate=False)
        e2, _, ok2, it2 = _certified_solve(_violation_problem(Sv.conic), CERT_TOL)
        u[idx] = torch.where(ok2[:, None], Sv.to_u(e2), u[idx])
        ok[idx] = ok2
        n_it = max(n_it, int(it2.max()))
    return u, ok, n_it


def _constant_rules(K: Conic, P: Problem, tol: float):
    """``K`` with the rule of agents whose rule is a constant (``H+ = 0``, ``p = 0``: true
    everywhere or nowhere) dropped, and ``(N,)`` the agents whose constant rule fails."""
    rq = K.Q[:, 0].abs().flatten(1).amax(-1) + K.a[:, 0].abs().amax(-1)
    const = rq == 0
    const_bad = const & (K.d[:, 0] > 0) & (P.s > tol)
    if bool(const.any()):
        Kd = _drop_rule(K)
        K = Conic(K.F, K.phi, torch.where(const[:, None, None, None], Kd.Q, K.Q),
                  torch.where(const[:, None, None], Kd.a, K.a), torch.where(const[:, None], Kd.d, K.d), K.G, K.h)
    return K, const_bad


def solve_general(P: Problem, tol: float):
    """Solve every agent of ``P`` (any H, U, rows).

    Returns
    -------
    u : (N, m); feasible : (N,) bool; fallback : (N,) int8 (``Fallback`` codes);
    iters : int, the most interior-point iterations an agent needed
    """
    N, m = P.N, P.m
    dev = P.u_nom.device
    S = Scaled(P)
    K, const_bad = _constant_rules(S.conic, P, tol)
    e, z, ok, it = _certified_solve(K, CERT_TOL)
    n_it = int(it.max()) if it.numel() else 0
    fallback = torch.where(const_bad, int(Fallback.INFEASIBLE), int(Fallback.NONE)).to(torch.int8)
    # polish and certify again centred on the answer: the translation to u_t leaves
    # cancellation in the constraint values when u_t is far from the answer
    u, okc = refine(P, S.to_u(e), CERT_TOL)
    ok = okc
    feasible = ok & ~const_bad
    todo = ~ok
    if bool(todo.any()):
        idx = todo.nonzero().squeeze(-1)
        Pi = P.subset(idx)
        Si = Scaled(Pi, trust=(P.kind == "none"))
        Ki = Si.conic
        uv, okv, itv = _violation_minimiser(Pi, Si)
        n_it = max(n_it, itv)
        Sc = Scaled(Pi, trust=Si.trust, centre=uv)
        ec, okc = _refine_centred(_violation_problem(Sc.conic), CERT_TOL)
        uv = torch.where(okc[:, None], Sc.to_u(ec), uv)
        okv = okv | okc
        ev = Si.to_e(uv)
        Qr, ar, dr = Ki.Q[:, 0], Ki.a[:, 0], Ki.d[:, 0]
        fstar = torch.einsum("nij,ni,nj->n", Qr, ev, ev) + (ar * ev).sum(-1) + dr
        fterms = (torch.einsum("nij,ni,nj->n", Qr.abs(), ev.abs(), ev.abs()) + (ar * ev).abs().sum(-1)
                  + dr.abs())
        # infeasible: the least violation exceeds tol in the rule's units (the caller's
        # absolute tolerance) and the rounding level of its terms
        # (both judged in untranslated coordinates, free of the translation's cancellation)
        f_abs = Pi.rule(uv, convex=True)
        infeas = okv & ~primal_ok(Pi, uv, CERT_TOL) & ~(f_abs <= tol)
        # the least violation where it is positive: infeasible agents, and those whose least
        # violation is within tol (a rule ball of radius ~1e-6, or empty by 1e-11: the rule is
        # met to tol only at its violation minimiser; level 0 left stage 2 empty, and the
        # answer was the safe input, violating the rule by up to 4)
        level = fstar.clamp(min=0) + _SLACK * fterms
        e2, z2, ok2, it2 = _certified_solve(_shift_rule(Ki, level), CERT_TOL)
        n_it = max(n_it, int(it2.max()))
        ok2 = ok2 & okv
        u2 = Si.to_u(e2)
        # feasible (to tol): certify the stage-2 answer as the main problem's, centred on it
        u2r, ok2r = refine(Pi, u2, CERT_TOL)
        held = ok2 & (Pi.rule(u2, convex=True) <= tol) & primal_ok(Pi, u2, CERT_TOL, skip_rule=True)
        feas_ok = okv & ~infeas & (ok2r | held)
        u_feas = torch.where(ok2r[:, None], u2r, u2)
        # infeasible: the stage-2 answer (U and rows exact), or where stage 2 is degenerate (a
        # unique violation minimiser leaves it a tiny ball) the certified minimiser of stage 1
        u2s = restore(Pi, u2, skip_rule=True)
        s2 = ok2 & primal_ok(Pi, u2s, CERT_TOL, skip_rule=True)
        # stage 2 must not violate the rule more than the certified minimiser does
        v2, vv = _violation_of(Pi, u2s), _violation_of(Pi, uv)
        sz = Scaled(Pi, translate=False)
        t2 = term_sizes(sz.conic, sz.to_e(uv))[:, 0]
        s2 = s2 & (v2 <= vv + 1e-13 * t2)
        uvs = restore(Pi, uv, skip_rule=True)
        inf_ok = okv & infeas & (s2 | primal_ok(Pi, uvs, CERT_TOL, skip_rule=True))
        u_inf = torch.where(s2[:, None], u2s, uvs)
        cb = const_bad[idx]
        ui = torch.where(feas_ok[:, None], u_feas, torch.where(inf_ok[:, None], u_inf, Pi.project_U(Pi.u_nom)))
        u[idx] = ui
        feasible[idx] = feas_ok & ~cb
        fallback[idx] = torch.where(feas_ok & ~cb, int(Fallback.NONE),
                                    torch.where(inf_ok | (feas_ok & cb), int(Fallback.INFEASIBLE),
                                                int(Fallback.SAFE))).to(torch.int8)
    u = _snap(P, u)
    return u, feasible, fallback, n_it
