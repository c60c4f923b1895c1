"""KKT certificate of a candidate answer in the original coordinates, and the implicit
derivative of a certified answer (internal).

Both work for any agent: the candidate is mapped to the scaled coordinates of ``_scale``,
the multipliers of the constraints active there are fitted by least squares, and
``_ipm.certify`` checks primal feasibility, ``z >= 0``, stationarity and complementarity,
all relative to the size of the terms involved.
"""
from __future__ import annotations

import torch

from ._common import Problem, mv
from ._ipm import certify, jacobian, polish, values
from ._scale import Scaled

__all__ = ["certificate", "refine", "attach", "restore", "primal_ok", "one_row_certificate", "ACTIVE_TOL",
           "ONE_ROW_MARGIN"]

#: a constraint whose relative value is above ``-ACTIVE_TOL`` counts as active
ACTIVE_TOL = 1e-9


def term_sizes(K, e):
    """``(N, rows)``: the size of each constraint's terms at ``e`` (the sum of their absolute
    values, plus ``K.size`` when given): the scale against which a residual is small."""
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
    rel = values(Sv.conic, v) / term_sizes(Sv.conic, v)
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
        t = term_sizes(K, v)
        act = ((c >= -1e-12 * t) & use).to(v.dtype)
        Js = J * act[..., None]
        M = Js @ Js.transpose(-1, -2) + torch.diag_embed(1 - act)
        lam, info = torch.linalg.solve_ex(M, (c * act).unsqueeze(-1))
        step = (Js.transpose(-1, -2) @ lam).squeeze(-1)
        good = (info == 0) & torch.isfinite(step).all(-1)
        vn = v - torch.where(good[:, None], step, torch.zeros_like(step))
        worse = ((values(K, vn) / term_sizes(K, vn)) * use).amax(-1) > ((c / t) * use).amax(-1)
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
    active = c >= -act_tol * term_sizes(K, e)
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


# ---- closed-form certificate of the scalar agents (H = h I, no extra rows) ---------------

def _rsum(x: torch.Tensor) -> torch.Tensor:
    """Row sums ``(N, m) -> (N,)`` (a product with ones: torch's reduction over a last axis
    of 2 or 3 elements is several times slower, see ``netalt.ops``)."""
    return x @ torch.ones(x.shape[-1], dtype=x.dtype, device=x.device)


def _safe_div(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``a / b`` where ``b > 0``, else 0."""
    pos = b > 0
    return torch.where(pos, a / torch.where(pos, b, torch.ones_like(b)), torch.zeros_like(a))


def _box_multipliers(P: Problem, u, r, J0, z0):
    """Multipliers of the box rows (``(zu, zl)``, each ``(N, m)``): every pinned coordinate's
    stationarity residual set to zero, and the rows' values and sizes."""
    au = (u - P.hi) >= -ACTIVE_TOL * (u.abs() + P.hi.abs())
    al = (P.lo - u) >= -ACTIVE_TOL * (u.abs() + P.lo.abs())
    net = -(r + z0.unsqueeze(-1) * J0)
    zero = torch.zeros_like(net)
    zu = torch.where(au & (~al | (net > 0)), net, zero)
    zl = torch.where(al & (~au | (net <= 0)), -net, zero)
    return zu, zl, au | al


def scalar_certificate(P: Problem, u: torch.Tensor, tol: float) -> torch.Tensor:
    """``(N,)`` bool: the KKT certificate of ``u: (N, m)`` for agents of ``P`` with
    ``H = h I`` and no extra rows, in closed form (no scaling, no least-squares solver).

    The same tests as :func:`certificate` (the constraints' values against the size of their
    terms, multipliers ``>= 0``, stationarity against the size of the terms summed,
    ``sum z_j |c_j|`` against the objective), with the multipliers of the at most two curved
    rows (rule, ball) from their 2 x 2 normal equations and those of the box rows read off
    the pinned coordinates. It accepts only what it can decide reliably: a non-finite term,
    nearly parallel active gradients or a rule gradient that vanishes on the free coordinates
    give ``False``, and the caller runs the general :func:`certificate` on those agents.
    """
    h, p, s, u0 = P.h_scalar, P.p, P.s, P.u_nom
    uu = _rsum(u * u)
    c0 = h * uu + _rsum(p * u) + s
    t0 = h * uu + _rsum((p * u).abs()) + s.abs()
    J0 = 2 * h.unsqueeze(-1) * u + p
    r = 2 * (u - u0)
    n0 = torch.linalg.vector_norm(J0, dim=-1)
    a0 = c0 >= -ACTIVE_TOL * t0
    rmax = r.abs().amax(-1)
    free = torch.ones_like(u, dtype=torch.bool)
    if P.kind == "norm":
        nu = torch.sqrt(uu)
        c1, t1 = (nu - P.r) * (nu + P.r), uu + P.r * P.r
        a1 = c1 >= -ACTIVE_TOL * t1
        J1 = 2 * u
        n1 = 2 * nu
    else:
        a1 = torch.zeros_like(a0)
        c1 = t1 = torch.zeros_like(c0)
        J1 = torch.zeros_like(u)
        n1 = torch.ones_like(c0)
    if P.kind == "box":
        _, _, pinned = _box_multipliers(P, u, r, J0, torch.zeros_like(c0))
        free = ~pinned
    # normalised active columns (free coordinates only) and their 2 x 2 normal equations
    w0 = _safe_div(a0.to(u.dtype), n0)
    w1 = _safe_div(a1.to(u.dtype), n1)
    fm = free.to(u.dtype)
    g0, g1 = J0 * (w0.unsqueeze(-1) * fm), J1 * w1.unsqueeze(-1)
    G00, G11, G01 = _rsum(g0 * g0), _rsum(g1 * g1), _rsum(g0 * g1)
    b0, b1 = -_rsum(g0 * r), -_rsum(g1 * r)
    det = G00 * G11 - G01 * G01
    # both columns: Cramer's rule where they are far from parallel (else 0: rejected below
    # by stationarity, and left to the general certificate)
    both = (G00 > 0) & (G11 > 0)
    well = both & (det > 1e-6 * G00 * G11)
    y0 = torch.where(both, _safe_div(G11 * b0 - G01 * b1, det * well), _safe_div(b0, G00))
    y1 = torch.where(both, _safe_div(G00 * b1 - G01 * b0, det * well), _safe_div(b1, G11))
    z0, z1 = y0 * w0, y1 * w1
    R = r + z0.unsqueeze(-1) * J0 + z1.unsqueeze(-1) * J1
    sd = rmax + (z0.abs() * J0.abs().amax(-1)) + (z1.abs() * J1.abs().amax(-1))
    comp = z0.clamp(min=0) * c0.abs() + z1.clamp(min=0) * c1.abs()
    prim = torch.maximum(c0 / (c0.abs() + t0 + 1e-300), c1 / (c1.abs() + t1 + 1e-300))
    zn = [y0, y1]
    if P.kind == "box":
        zu, zl, _ = _box_multipliers(P, u, r, J0, z0)
        R = R + zu - zl
        sd = sd + torch.maximum(zu.abs(), zl.abs()).amax(-1)
        cu, cl = u - P.hi, P.lo - u
        comp = comp + _rsum(zu.clamp(min=0) * cu.abs() + zl.clamp(min=0) * cl.abs())
        prim = torch.maximum(prim, (cu / (cu.abs() + u.abs() + P.hi.abs() + 1e-300)).amax(-1))
        prim = torch.maximum(prim, (cl / (cl.abs() + u.abs() + P.lo.abs() + 1e-300)).amax(-1))
        zn += [zu.amin(-1), zl.amin(-1)]
    zmin = zn[0]
    for x in zn[1:]:
        zmin = torch.minimum(zmin, x)
    zpos = torch.maximum(y0, y1).clamp(min=0)
    stat = R.abs().amax(-1) / (sd + 1e-300)
    f = 0.25 * _rsum(r * r)
    comp = comp / (f + 1e-300)
    # one test for every term: a sum is finite only if each part is (an overflow of the sum
    # itself only sends the agent to the general certificate)
    fin = torch.isfinite(t0 + t1 + sd + comp + _rsum(R))
    return fin & (zmin >= -tol * (zpos + rmax)) & (stat <= tol) & (comp <= tol) & (prim <= tol)


# ---- closed-form certificate of the rule alone (no bounds, no extra rows) ----------------

#: the closed-form certificate accepts only residuals below this share of the tolerance (and
#: multipliers >= 0): where it accepts, the general certificate, whose numbers differ from its
#: own by rounding only, accepts too; the rest goes to the general one
ONE_ROW_MARGIN = 0.25


def one_row_certificate(P: Problem, u: torch.Tensor, tol: float) -> torch.Tensor:
    """``(N,)`` bool: ``u: (N, m)`` passes the KKT certificate of :func:`certificate` with room
    to spare, for agents of ``P`` without bounds and rows (the rule ``Hc`` its only
    constraint), in closed form (no scaling, no least-squares solver).

    The same tests in ``u`` units (each is invariant under the certificate's power-of-two
    scalings): the rule's value against the size of its terms, ``g / (|g| + |u|^T |Hc| |u| +
    |p.u| + |s|)``; the multiplier ``z = -(G.r) / (G.G)`` of the active rule (``r = 2 (u -
    u_t)``, ``G`` its gradient; 0 if inactive) at least 0; stationarity ``|r + z G| /
    (|r| + z |G|)`` (max norms) and ``z |g| / |u - u_t|^2``. Each must be at most
    ``ONE_ROW_MARGIN * tol``; an agent it does not accept is not rejected: the caller runs
    :func:`certificate` on it."""
    Hu = mv(P.Hc, u)
    r = 2 * (u - P.u_nom)
    G = 2 * Hu + P.p
    g = (u * Hu).sum(-1) + (P.p * u).sum(-1) + P.s
    size = (u.abs() * mv(P.Hc.abs(), u.abs())).sum(-1) + (P.p * u).abs().sum(-1) + P.s.abs()
    cterm = g.abs() + size + 1e-300
    gg = (G * G).sum(-1)
    use = (g >= -ACTIVE_TOL * cterm) & (gg > 0)
    z = torch.where(use, -(G * r).sum(-1) / torch.where(use, gg, torch.ones_like(gg)), torch.zeros_like(gg))
    stat = (r + z.unsqueeze(-1) * G).abs().amax(-1) / (r.abs().amax(-1) + z.abs() * G.abs().amax(-1) + 1e-300)
    comp = z.abs() * g.abs() / (0.25 * (r * r).sum(-1) + 1e-300)
    lim = ONE_ROW_MARGIN * tol
    ok = (z >= 0) & (stat <= lim) & (comp <= lim) & (g / cterm <= lim)
    return ok & torch.isfinite(u).all(-1) & torch.isfinite(stat + comp + cterm)
