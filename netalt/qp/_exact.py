"""Exact, fully vectorised solver for scalar rules ``H = h I`` (internal).

For ``H = h I`` (``h >= 0``) and ``U`` in {R^m, box, ball}, the Lagrangian minimiser
``u(lam) = argmin_{u in U} |u - u_nom|^2 + lam (h |u|^2 + p.u + s)``
is ``Proj_U((u_nom - lam p / 2) / (1 + lam h))`` in closed form, the rule value at
``u(lam)`` is nonincreasing in ``lam``, and the optimum is ``u(lam*)`` with ``lam*`` the
smallest multiplier for which the rule holds. ``lam*`` is found by bisection for all
agents at once; the unbounded cases (half-space, ball) are solved in closed form.
"""
from __future__ import annotations

import torch

from ..ops import dot
from ._common import Problem

__all__ = ["solve_exact_problem", "violation_minimiser", "attach_gradients", "wants_grad", "detached",
           "BISECTION_ITERS"]

BISECTION_ITERS = 200
_MAX_DOUBLINGS = 2100  # lam up to 2**2100 would overflow: stop at ~1e300 anyway


def violation_minimiser(P: Problem):
    """Closed-form minimiser over U of the rule ``h|u|^2 + p.u + s`` (closest to u_nom), for
    agents of a :class:`~netalt.qp.Problem` whose convexified rule is scalar (``Hc = h I``,
    ``P.is_scalar``) and without extra rows; ``h`` is read from ``P.h_scalar``.

    Returns
    -------
    u : torch.Tensor, shape (N, m)
    f_star : torch.Tensor, shape (N,)
        Minimum rule value (``-inf`` when unbounded below: half-space without bounds).
    """
    h, p, u0 = P.h_scalar, P.p, P.u_nom
    pos = h > 0
    c = -p / torch.where(pos, 2 * h, torch.ones_like(h)).unsqueeze(-1)  # centre for h > 0
    pn = torch.linalg.vector_norm(p, dim=-1)
    if P.kind == "none":
        u_lin = u0.clone()  # p = 0: constant rule, nothing changes it -> u_nom
    elif P.kind == "box":
        u_lin = torch.where(p > 0, P.lo, torch.where(p < 0, P.hi, P.project_U(u0)))
    else:
        u_lin = torch.where((pn > 0).unsqueeze(-1),
                            -P.r.unsqueeze(-1) * p / torch.clamp(pn, min=1e-300).unsqueeze(-1),
                            P.project_U(u0))
    u = torch.where(pos.unsqueeze(-1), P.project_U(c), u_lin)
    f = h * dot(u, u) + dot(p, u) + P.s
    if P.kind == "none":
        f = torch.where(~pos & (pn > 0), torch.full_like(f, -float("inf")), f)
    return u, f


def _proj_rule(P: Problem, u0: torch.Tensor) -> torch.Tensor:
    """Projection of ``u0`` onto ``{h|u|^2 + p.u + s <= 0}`` (ball or half-space), computed
    without cancellation: the projection moves along ``-grad g(u0)`` (true for balls and
    half-spaces) by the smaller root of a scalar quadratic, in its stable form. With large
    ``p`` (weights of 1e6 enter it) the textbook ``c + rho (u0 - c)/|u0 - c|`` loses ~10 digits.
    """
    h, p, s = P.h_scalar, P.p, P.s
    g0 = h * dot(u0, u0) + dot(p, u0) + s
    grad = p + 2 * h.unsqueeze(-1) * u0
    gn = torch.linalg.vector_norm(grad, dim=-1)
    dirn = -grad / torch.clamp(gn, min=1e-300).unsqueeze(-1)
    B = dot(grad, dirn)  # = -|grad| < 0
    disc = torch.sqrt(torch.clamp(B * B - 4 * h * torch.clamp(g0, min=0), min=0))
    tau = 2 * torch.clamp(g0, min=0) / torch.clamp(disc - B, min=1e-300)
    return u0 + tau.unsqueeze(-1) * dirn


def _u_of_lam(P: Problem, lam: torch.Tensor) -> torch.Tensor:
    x = (P.u_nom - 0.5 * lam.unsqueeze(-1) * P.p) / (1 + lam * P.h_scalar).unsqueeze(-1)
    return P.project_U(x)


def _g(P: Problem, u: torch.Tensor) -> torch.Tensor:
    return P.h_scalar * dot(u, u) + dot(P.p, u) + P.s


def solve_exact_problem(P: Problem, tol: float):
    """Solve all agents of ``P`` (which must satisfy ``P.exact_mask()``).

    Returns
    -------
    u : (N, m) tensor; feasible : (N,) bool; infeasible_fallback : (N,) bool;
    n_bisect : int (bisection iterations run); projected : (N,) bool (the answer is
    ``Proj_U(u_nom)``, at which the rule holds exactly: optimal without further check)
    """
    N, m = P.N, P.m
    h, p, s, u0 = P.h_scalar, P.p, P.s, P.u_nom
    u = P.project_U(u0)
    g0 = _g(P, u)
    u_v, f_star = violation_minimiser(P)
    feasible = f_star <= tol
    todo = (g0 > 0) & feasible
    infeas = ~feasible
    # Proj_U(u_t) meets the rule exactly: it minimises |u - u_t|^2 over U, so over the smaller
    # set too (no other check needed: U holds by construction, the rule by g0 <= 0)
    projected = (g0 <= 0) & feasible
    # infeasible -> violation minimiser (fallback 1)
    u = torch.where(infeas.unsqueeze(-1), u_v, u)
    n_bisect = 0
    if P.kind == "none" and bool(todo.any()):
        # closed form: the projection onto the ball (h > 0) or half-space (h = 0)
        u = torch.where(todo.unsqueeze(-1), _proj_rule(P, u0), u)
        # guard rounding: if the closed form misses the rule by more than tol, bisect those
        miss = todo & (_g(P, u) > tol)
        todo = miss
        if not bool(todo.any()):
            return u, feasible, infeas, 0, projected
    if P.kind == "norm" and bool(todo.any()):
        u_cf, ok_cf = _norm_closed_form(P, u0, todo, tol)
        u = torch.where((todo & ok_cf).unsqueeze(-1), u_cf, u)
        todo = todo & ~ok_cf
    if bool(todo.any()):
        idx = todo.nonzero().squeeze(-1)
        Q = P.subset(idx)
        lo = torch.zeros(idx.numel(), dtype=u.dtype, device=u.device)
        hi = torch.ones_like(lo)
        ok = _g(Q, _u_of_lam(Q, hi)) <= 0
        it = 0
        while not bool(ok.all()) and it < _MAX_DOUBLINGS:
            lo = torch.where(ok, lo, hi)
            hi = torch.where(ok, hi, hi * 2)
            ok = ok | (_g(Q, _u_of_lam(Q, hi)) <= 0) | (hi > 1e300)
            it += 1
        for _ in range(BISECTION_ITERS):
            mid = 0.5 * (lo + hi)
            okm = _g(Q, _u_of_lam(Q, mid)) <= 0
            hi = torch.where(okm, mid, hi)
            lo = torch.where(okm, lo, mid)
            n_bisect += 1
            if bool(((hi - lo) <= 1e-15 * hi).all()):
                break
        ub = _u_of_lam(Q, hi)
        # touching case (min of rule over U is in (0, tol]): u(lam) only reaches it in the
        # limit; use the violation minimiser if it is better.
        gb = _g(Q, ub)
        use_v = gb > 0
        ub = torch.where(use_v.unsqueeze(-1), u_v[idx], ub)
        u = u.clone()
        u[idx] = ub
    return u, feasible, infeas, n_bisect, projected


def _norm_closed_form(P: Problem, u0: torch.Tensor, todo: torch.Tensor, tol: float):
    """Rule (ball or half-space) with a norm bound ``|u| <= r``, in closed form.

    KKT gives ``(1 + mu + 2 h lam) u = u0 + 2 h lam c`` (ball, centre ``c``) or
    ``u0 - lam p`` (half-space): the answer lies in the plane of ``u0`` and the rule's axis
    ``e1``. It is the projection onto the rule set if that is within the bound, else the
    point of that plane on both boundaries, on ``u0``'s side of the axis.
    Returns ``(u, ok)``; agents with ``ok = False`` (degenerate geometry, or a check that
    fails by rounding) are left to the bisection.
    """
    h, p, s, r = P.h_scalar, P.p, P.s, P.r
    pn = torch.linalg.vector_norm(p, dim=-1)
    u_rule = _proj_rule(P, u0)
    inside = torch.linalg.vector_norm(u_rule, dim=-1) <= r
    # Both boundaries: |u| = r and h|u|^2 + p.u + s = 0 give u.e1 = a with e1 = -p/|p| and
    # a = (h r^2 + s)/|p| (no cancellation between the huge centre and radius of the ball).
    axis_len = pn
    e1 = -p / torch.clamp(pn, min=1e-300).unsqueeze(-1)
    a = (h * r * r + s) / torch.clamp(pn, min=1e-300)
    w = u0 - dot(u0, e1).unsqueeze(-1) * e1
    wn = torch.linalg.vector_norm(w, dim=-1)
    e2 = w / torch.clamp(wn, min=1e-300).unsqueeze(-1)
    if P.m >= 2:
        # u0 on the axis: every direction is optimal by symmetry; take a fixed one (computed
        # for those agents only: row by row the same numbers as over all agents).
        on_axis = wn <= 1e-14 * (1 + torch.linalg.vector_norm(u0, dim=-1))
        if bool(on_axis.any()):
            ia = on_axis.nonzero().squeeze(-1)
            e1a = e1.index_select(0, ia)
            ref = torch.zeros_like(e1a)
            ref[:, 0] = 1.0
            ref = torch.where((e1a[:, :1].abs() > 0.9), torch.roll(ref, 1, dims=-1), ref)
            alt = ref - dot(ref, e1a).unsqueeze(-1) * e1a
            alt = alt / torch.clamp(torch.linalg.vector_norm(alt, dim=-1, keepdim=True), min=1e-300)
            e2 = e2.index_put((ia,), alt)
    b = torch.sqrt(torch.clamp(r * r - a * a, min=0))
    u_both = a.unsqueeze(-1) * e1 + b.unsqueeze(-1) * e2
    u = torch.where(inside.unsqueeze(-1), u_rule, u_both)
    valid = axis_len > 1e-300
    if P.m < 2:  # on a line the "plane" is the line itself: only the single-active case
        valid = valid & inside
    nrm = torch.linalg.vector_norm(u, dim=-1)
    scale = 1 + h * dot(u, u) + pn * nrm + s.abs()
    ok = todo & valid & (_g(P, u) <= tol * scale) & (nrm <= r * (1 + 1e-12))
    # The bound must hold exactly: scale back the rounding excess.
    u = u * torch.clamp(r / torch.clamp(nrm, min=1e-300), max=1.0).unsqueeze(-1)
    return u, ok


# ---- differentiable answers (implicit function theorem) ---------------------------------

def wants_grad(P: Problem) -> bool:
    """True when autograd is on and some problem data carries a graph."""
    if not torch.is_grad_enabled():
        return False
    return any(t is not None and t.requires_grad for t in (P.H, P.Hc, P.p, P.s, P.u_nom, P.h_scalar))


def detached(P: Problem) -> Problem:
    """``P`` with every tensor detached (same values, no graph)."""
    def d(t):
        return None if t is None else t.detach()

    return Problem(H=d(P.H), Hc=d(P.Hc), p=d(P.p), s=d(P.s), u_nom=d(P.u_nom), kind=P.kind,
                   lo=d(P.lo), hi=d(P.hi), r=d(P.r), A=d(P.A), b=d(P.b),
                   convexified=P.convexified, h_scalar=d(P.h_scalar), is_scalar=P.is_scalar)


def _multiplier(P: Problem, u: torch.Tensor):
    """The rule's KKT multiplier ``lam >= 0`` at an optimum ``u`` on the rule's boundary, read
    off ``u = Proj_U((u_nom - lam p/2)/(1 + lam h))`` (P detached).

    Free coordinates/directions satisfy ``(u_nom - u) = lam (h u + p/2)``; on the sphere of a
    norm bound only the part orthogonal to ``u`` of ``u_nom - lam p/2`` must vanish. Returns
    ``(lam, vertex)``; ``vertex`` marks agents where ``u`` is pinned by the bounds alone (all box
    coordinates clamped, or the norm sphere in 1-D / on the rule's axis): ``u`` is then locally
    constant in the data.
    """
    h, p, u0 = P.h_scalar, P.p, P.u_nom
    v = h.unsqueeze(-1) * u + 0.5 * p
    d = u0 - u
    N = u.shape[0]
    vertex = torch.zeros(N, dtype=torch.bool, device=u.device)
    if P.kind == "box":
        free = ((u > P.lo) & (u < P.hi)).to(u.dtype)
        num, den = (free * d * v).sum(-1), (free * v * v).sum(-1)
        vertex = free.sum(-1) == 0
    else:
        num, den = (d * v).sum(-1), (v * v).sum(-1)
    if P.kind == "norm":
        un = torch.linalg.vector_norm(u, dim=-1)
        sphere = un >= P.r * (1 - 1e-9)
        e = u / torch.clamp(un, min=1e-300).unsqueeze(-1)
        pp = p - (p * e).sum(-1, keepdim=True) * e
        up = u0 - (u0 * e).sum(-1, keepdim=True) * e
        num_s, den_s = 2 * (up * pp).sum(-1), (pp * pp).sum(-1)
        degenerate = den_s <= 1e-24 * (1 + (p * p).sum(-1))
        num = torch.where(sphere, num_s, num)
        den = torch.where(sphere, den_s, den)
        vertex = sphere & (degenerate | (P.m < 2))
    lam = torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)), torch.zeros_like(den))
    return lam.clamp(min=0), vertex | (den <= 0)


def attach_gradients(P: Problem, u_star: torch.Tensor, feasible: torch.Tensor,
                     infeas: torch.Tensor) -> torch.Tensor:
    """``u_star`` (the no-grad answer, returned bit for bit) carrying the implicit derivative
    of the optimum with respect to the data of ``P`` (H, p, s, u_nom; bounds are constants).

    Per agent, in the active set found at ``u_star``:

    * rule inactive: ``u = Proj_U(u_nom)``;
    * infeasible (fallback 1): the closed-form violation minimiser;
    * rule active: ``u = u(lam) = Proj_U((u_nom - lam p/2)/(1 + lam h))`` at the multiplier
      ``lam`` made differentiable by one Newton step on ``g(u(lam)) = 0`` with a detached
      slope: ``lam_c = lam* - g(u(lam*)) / g'(lam*)``, so that ``d lam_c = -dg / g'`` is the
      implicit function theorem's derivative (``g(u(lam*)) = 0`` at the optimum). The bound
      pieces active at ``u_star`` (clamped box coordinates, the norm sphere) are differentiated
      through ``Proj_U``.

    Valid at generic points; at an active-set switch the one-sided derivative of the set
    found is returned.
    """
    ud = u_star.detach()
    with torch.no_grad():
        Pd = detached(P)
        g_in = _g(Pd, Pd.project_U(Pd.u_nom))
        active = (g_in > 0) & feasible & ~infeas
        lam0, vertex = _multiplier(Pd, ud)
    with torch.enable_grad():
        lam_leaf = lam0.clone().requires_grad_(True)
        (slope,) = torch.autograd.grad(_g(Pd, _u_of_lam(Pd, lam_leaf)).sum(), lam_leaf, allow_unused=True)
    slope = torch.zeros_like(lam0) if slope is None else slope.detach()
    scale = 1 + torch.linalg.vector_norm(Pd.p, dim=-1) ** 2 + Pd.h_scalar
    ok = slope.abs() > 1e-14 * scale  # g'(lam) < 0 where u(lam) moves
    resid = _g(P, _u_of_lam(P, lam0))
    lam_c = lam0 - torch.where(ok, resid / torch.where(ok, slope, torch.ones_like(slope)), torch.zeros_like(resid))
    u_act = _u_of_lam(P, lam_c)
    u_act = torch.where(vertex.unsqueeze(-1), ud, u_act)
    u_in = P.project_U(P.u_nom)
    u_v, _ = violation_minimiser(P)
    u_rec = torch.where(infeas.unsqueeze(-1), u_v, torch.where(active.unsqueeze(-1), u_act, u_in))
    return ud + (u_rec - u_rec.detach())
