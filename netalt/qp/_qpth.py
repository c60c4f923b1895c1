"""Batched qpth solver with Kelley cutting planes and per-agent verification (internal).

qpth is imported lazily (inside :func:`_qp_function`), so importing :mod:`netalt.qp`
does not require it.
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import torch

from ._common import Problem

__all__ = ["cutting_plane", "kkt_ok", "QpthStats", "violation_minimiser_qpth"]

_PDIPM_EPS = 1e-14
_PDIPM_ITERS = 60
_CUT_TOL_FACTOR = 1e-3  # cuts are added until the violation is <= tol * this factor
PROX_DELTA = 1e-7
_FAR = 1e3
_STALL_ITERS = 4  # proximal weight selecting the violation minimiser closest to u_nom


@dataclass
class QpthStats:
    calls: int = 0
    cut_iterations: int = 0
    errors: list = field(default_factory=list)


def _qp_function():
    try:
        from qpth.qp import QPFunction  # noqa: WPS433 (lazy import on purpose)
    except ImportError as exc:  # pragma: no cover - depends on environment
        raise ImportError(
            "solver='qpth' needs the optional dependency qpth (pip install 'netalt[qpth]' or "
            "pip install qpth==0.0.18); solver='exact' works without it for H = h I and no extra rows"
        ) from exc
    return QPFunction


def qp_call(Q, q, G, h, stats: QpthStats) -> torch.Tensor:
    """ONE batched qpth call: min 1/2 x^T Q x + q.x s.t. G x <= h. NaN rows on failure."""
    QPFunction = _qp_function()
    e = torch.empty(0, dtype=Q.dtype, device=Q.device)
    stats.calls += 1
    try:
        with torch.no_grad():
            x = QPFunction(verbose=-1, eps=_PDIPM_EPS, maxIter=_PDIPM_ITERS, check_Q_spd=False)(
                Q, q, G, h, e, e)
    except Exception as exc:  # qpth raises on singular KKT systems etc.
        stats.errors.append(repr(exc))
        return torch.full_like(q, float("nan"))
    if x is None or tuple(x.shape) != tuple(q.shape):
        return torch.full_like(q, float("nan"))
    return x


def linear_rows(P: Problem):
    """Linear inequality rows of U (box) and of the extra rows: (N, L, m), (N, L)."""
    Gs, hs = [], []
    N, m = P.N, P.m
    eye = torch.eye(m, dtype=P.p.dtype, device=P.p.device).expand(N, m, m)
    if P.kind == "box":
        Gs += [eye, -eye]
        hs += [P.hi, -P.lo]
    if P.k > 0:
        Gs.append(P.A)
        hs.append(P.b)
    if not Gs:
        return (torch.zeros(N, 0, m, dtype=P.p.dtype, device=P.p.device),
                torch.zeros(N, 0, dtype=P.p.dtype, device=P.p.device))
    return torch.cat(Gs, 1), torch.cat(hs, 1)


def _quad_value_grad(Hq, pq, sq, x):
    Hx = torch.einsum("nij,nj->ni", Hq, x)
    g = (x * Hx).sum(-1) + (pq * x).sum(-1) + sq
    grad = 2 * Hx + pq
    return g, grad


def cutting_plane(Q, q, Glin, hlin, quads, x0, tol, max_iter, stats: QpthStats, ball_r=None):
    """Kelley cutting planes for min 1/2 x^T Q x + q.x s.t. Glin x <= hlin, quads <= 0, ball.

    One batched qpth call per iteration for all still-unconverged agents. ``quads`` is a
    list of convex quadratics ``(Hq, pq, sq)``; ``ball_r`` (N,) adds ``|x| <= r`` with
    tangent cuts at the radial projection of the iterate.

    Returns
    -------
    x : (N, m); converged : (N,) bool; iterations : int
    """
    N, m = q.shape
    dt, dev = q.dtype, q.device
    ncut = len(quads) + (1 if ball_r is not None else 0)
    cutsG = torch.zeros(N, 0, m, dtype=dt, device=dev)
    cutsh = torch.zeros(N, 0, dtype=dt, device=dev)
    # Unused/dummy rows: qpth silently returns wrong points when a row is all zeros
    # (measured), so padding rows are far-away inactive half-spaces e_1.u <= far instead.
    # A solution that would touch one fails the KKT check (they are not constraints).
    far = _FAR * (1 + torch.linalg.vector_norm(x0, dim=-1) + torch.linalg.vector_norm(q, dim=-1))
    e1 = torch.zeros(m, dtype=dt, device=dev)
    e1[0] = 1.0
    dummyG = e1.expand(N, 1, m)
    dummyh = far.unsqueeze(-1)
    x = x0.clone()
    active = torch.ones(N, dtype=torch.bool, device=dev)
    converged = torch.zeros(N, dtype=torch.bool, device=dev)
    ctol = tol * _CUT_TOL_FACTOR

    best_v = torch.full((N,), float("inf"), dtype=dt, device=dev)
    stall = torch.zeros(N, dtype=torch.long, device=dev)

    def add_cuts(x, mask):
        nonlocal cutsG, cutsh, best_v, stall
        newG, newh = [], []
        viol = torch.zeros(N, dtype=torch.bool, device=dev)
        vmax = torch.zeros(N, dtype=dt, device=dev)
        for Hq, pq, sq in quads:
            g, grad = _quad_value_grad(Hq, pq, sq, x)
            gn = torch.linalg.vector_norm(grad, dim=-1)
            use = mask & (g > ctol) & (gn > 0) & torch.isfinite(g)
            viol |= mask & ~(g <= ctol)
            vmax = torch.maximum(vmax, torch.nan_to_num(g / torch.clamp(gn, min=1e-300), nan=float("inf")))
            scale = torch.where(use, 1 / torch.clamp(gn, min=1e-300), torch.zeros_like(gn))
            Gr = grad * scale.unsqueeze(-1)
            hr = torch.where(use, ((grad * x).sum(-1) - g) * scale, far)
            newG.append(torch.where(use.unsqueeze(-1), Gr, e1.expand(N, m)).unsqueeze(1))
            newh.append(hr.unsqueeze(1))
        if ball_r is not None:
            xn = torch.linalg.vector_norm(x, dim=-1)
            use = mask & (xn - ball_r > ctol) & torch.isfinite(xn)
            viol |= mask & ~(xn - ball_r <= ctol)
            vmax = torch.maximum(vmax, torch.nan_to_num(xn - ball_r, nan=float("inf")))
            d = x / torch.clamp(xn, min=1e-300).unsqueeze(-1)
            newG.append(torch.where(use.unsqueeze(-1), d, e1.expand(N, m)).unsqueeze(1))
            newh.append(torch.where(use, ball_r, far).unsqueeze(1))
        # stall detection: Kelley iterates of an infeasible agent (empty cut polyhedron:
        # qpth returns arbitrary points) do not reduce the violation; stop them early.
        improved = vmax < 0.5 * best_v
        stall = torch.where(improved, torch.zeros_like(stall), stall + 1)
        best_v = torch.minimum(best_v, vmax)
        viol = viol & (stall < _STALL_ITERS)
        stalled_out.__ior__(mask & (stall >= _STALL_ITERS) & ~(vmax <= ctol))
        if newG:
            cutsG = torch.cat([cutsG] + newG, 1)
            cutsh = torch.cat([cutsh] + newh, 1)
        return viol

    stalled_out = torch.zeros(N, dtype=torch.bool, device=dev)
    viol = add_cuts(x, active)
    # agents whose starting point already satisfies all quads still need the linear rows
    it = 0
    while it < max_iter and bool(active.any()):
        idx = active.nonzero().squeeze(-1)
        G = torch.cat([Glin[idx], cutsG[idx], dummyG[idx]], 1)
        h = torch.cat([hlin[idx], cutsh[idx], dummyh[idx]], 1)
        xi = qp_call(Q[idx], q[idx], G, h, stats)
        it += 1
        x = x.clone()
        x[idx] = xi
        fin = torch.isfinite(x).all(-1)
        # stop agents whose solve returned garbage (NaN): verification handles them
        bad = active & ~fin
        active = active & fin
        viol = add_cuts(torch.where(fin.unsqueeze(-1), x, torch.zeros_like(x)), active)
        newly = active & ~viol & ~stalled_out
        converged |= newly
        active = active & viol
        del bad
    stats.cut_iterations = max(stats.cut_iterations, it)
    return x, converged, it


def _subsets(C: int, m: int):
    out = []
    for t in range(1, min(C, m) + 1):
        out.append(torch.tensor(list(itertools.combinations(range(C), t)), dtype=torch.long))
    return out


def _kkt(P: Problem, u: torch.Tensor, act_tol: float):
    """Best KKT residual and multipliers (w.r.t. unit normals) at u.

    Constraint order: rule, then box coordinates (nearer side) or ball, then extra rows.
    Returns (best_residual (N,), mu (N, C), |u_nom - u| (N,), rule gradient norm (N,)).
    """
    N, m = u.shape
    dt, dev = u.dtype, u.device
    normals, vals = [], []
    g, grad = _quad_value_grad(P.Hc, P.p, P.s, u)
    gn = torch.linalg.vector_norm(grad, dim=-1)
    normals.append(grad / torch.clamp(gn, min=1e-300).unsqueeze(-1))
    vals.append(torch.where(gn > 1e-300, g / torch.clamp(gn, min=1e-300), g))
    if P.kind == "box":
        up = (u - P.hi) >= (P.lo - u)  # for each coordinate, the nearer side
        sign = torch.where(up, torch.ones_like(u), -torch.ones_like(u))
        eye = torch.eye(m, dtype=dt, device=dev)
        for i in range(m):
            normals.append(sign[:, i:i + 1] * eye[i].expand(N, m))
            vals.append(torch.where(up[:, i], u[:, i] - P.hi[:, i], P.lo[:, i] - u[:, i]))
    elif P.kind == "norm":
        un = torch.linalg.vector_norm(u, dim=-1)
        normals.append(u / torch.clamp(un, min=1e-300).unsqueeze(-1))
        vals.append(un - P.r)
    if P.k > 0:
        for j in range(P.k):
            normals.append(P.A[:, j])
            vals.append((P.A[:, j] * u).sum(-1) - P.b[:, j])
    Nr = torch.stack(normals, 1)  # (N, C, m)
    V = torch.stack(vals, 1)  # (N, C)
    act = V >= -act_tol
    r = P.u_nom - u
    rn = torch.linalg.vector_norm(r, dim=-1)
    best = rn.clone()
    C = Nr.shape[1]
    mu_best = torch.zeros(N, C, dtype=dt, device=dev)
    for comb in _subsets(C, m):
        S, t = comb.shape
        M = Nr[:, comb].transpose(-1, -2)  # (N, S, m, t)
        rhs = r[:, None, :, None].expand(N, S, m, 1)
        sol = torch.linalg.lstsq(M.reshape(-1, m, t), rhs.reshape(-1, m, 1), driver="gelsd").solution
        mu = sol.reshape(N, S, t)
        res = torch.linalg.vector_norm(torch.einsum("nsmt,nst->nsm", M, mu) - r[:, None, :], dim=-1)
        valid = act[:, comb].all(-1) & (mu >= -1e-9 * (1 + rn[:, None, None])).all(-1)
        res = torch.where(valid, res, torch.full_like(res, float("inf")))
        rmin, smin = res.min(-1)
        better = rmin < best
        if bool(better.any()):
            full = torch.zeros(N, C, dtype=dt, device=dev)
            full.scatter_(1, comb[smin], mu[torch.arange(N), smin].clamp(min=0))
            mu_best = torch.where(better.unsqueeze(-1), full, mu_best)
            best = torch.where(better, rmin, best)
    return best, mu_best, rn, gn


def kkt_ok(P: Problem, u: torch.Tensor, *, act_tol: float = 1e-7, kkt_tol: float = 1e-8):
    """KKT check of ``u`` for min |u - u_nom|^2 over rule(Hc) ∩ U ∩ rows.

    ``u_nom - u`` must be a nonnegative combination of the (unit) outward normals of the
    constraints active at ``u`` (value >= -act_tol), up to ``kkt_tol (1 + |u_nom - u|)``.
    Checked exactly by enumerating the subsets of at most m active normals (Caratheodory)
    with a batched least-squares solve. Returns a (N,) bool mask.
    """
    best, _, rn, _ = _kkt(P, u, act_tol)
    ok = best <= kkt_tol * (1 + rn)
    return ok & torch.isfinite(u).all(-1)


def sqp_polish(P: Problem, x: torch.Tensor, mask: torch.Tensor, tol: float, iters: int,
               stats: QpthStats):
    """Newton/SQP refinement of Kelley iterates (Kelley stalls at ~1e-7 along curved faces).

    Each iteration is ONE batched qpth call on the agents in ``mask``: the QP uses the
    Hessian of the Lagrangian (multipliers from the KKT least squares) and the
    linearisations of the rule and of the ball at the current point. A step is kept only
    if it stays feasible (rule <= tol * 1e-3, bounds <= 1e-12).
    """
    if not bool(mask.any()):
        return x
    idx = mask.nonzero().squeeze(-1)
    Pq = P.subset(idx)
    n, m = Pq.N, Pq.m
    dt, dev = x.dtype, x.device
    eye = torch.eye(m, dtype=dt, device=dev)
    Glin, hlin = linear_rows(Pq)
    y = x[idx].clone()
    far = _FAR * (1 + torch.linalg.vector_norm(y, dim=-1) + torch.linalg.vector_norm(Pq.u_nom, dim=-1))
    e1 = torch.zeros(m, dtype=dt, device=dev)
    e1[0] = 1.0
    ctol = tol * _CUT_TOL_FACTOR
    for _ in range(iters):
        _, mu, _, gn = _kkt(Pq, y, 1e-6)
        lam = 2 * mu[:, 0] / torch.clamp(gn, min=1e-300)
        Hs = 2 * eye + 2 * lam[:, None, None] * Pq.Hc
        qv = -2 * Pq.u_nom - 2 * lam[:, None] * torch.einsum("nij,nj->ni", Pq.Hc, y)
        g, grad = _quad_value_grad(Pq.Hc, Pq.p, Pq.s, y)
        gnn = torch.clamp(gn, min=1e-300)
        rows_G = [torch.where((gn > 0)[:, None], grad / gnn[:, None], e1.expand(n, m)).unsqueeze(1)]
        rows_h = [torch.where(gn > 0, ((grad * y).sum(-1) - g) / gnn, far).unsqueeze(1)]
        if Pq.kind == "norm":
            yn = torch.linalg.vector_norm(y, dim=-1)
            lam_b = mu[:, 1] / torch.clamp(yn, min=1e-300)
            Hs = Hs + 2 * lam_b[:, None, None] * eye
            qv = qv - 2 * lam_b[:, None] * y
            d = y / torch.clamp(yn, min=1e-300)[:, None]
            # linearisation of |u|^2 <= r^2 at y: 2y.u <= |y|^2 + r^2
            rows_G.append(d.unsqueeze(1))
            rows_h.append(((yn * yn + Pq.r * Pq.r) / (2 * torch.clamp(yn, min=1e-300))).unsqueeze(1))
        G = torch.cat([Glin] + rows_G + [e1.expand(n, 1, m)], 1)
        h = torch.cat([hlin] + rows_h + [far.unsqueeze(-1)], 1)
        z = qp_call(Hs, qv, G, h, stats)
        if Pq.kind == "box":
            z = torch.minimum(torch.maximum(z, Pq.lo), Pq.hi)
        zs = torch.where(torch.isfinite(z), z, y)
        good = torch.isfinite(z).all(-1) & (Pq.rule(zs) <= ctol) & (Pq.bounds_residual(zs) <= 1e-12)
        y = torch.where(good[:, None], zs, y)
    out = x.clone()
    out[idx] = y
    return out


def violation_minimiser_qpth(P: Problem, tol: float, max_iter: int, stats: QpthStats):
    """min over U ∩ rows of the convexified rule + PROX_DELTA |u - u_nom|^2 (qpth + cuts).

    The small proximal term selects (approximately) the minimiser closest to u_nom.
    Returns (u, f_star) with f_star the convexified rule value at u (NaN if the solve failed).
    """
    N, m = P.N, P.m
    eye = torch.eye(m, dtype=P.p.dtype, device=P.p.device)
    Q = 2 * (P.Hc + PROX_DELTA * eye)
    q = P.p - 2 * PROX_DELTA * P.u_nom
    Glin, hlin = linear_rows(P)
    x0 = P.project_U(P.u_nom)
    x, conv, _ = cutting_plane(Q, q, Glin, hlin, [], x0, tol, max_iter, stats,
                               ball_r=P.r if P.kind == "norm" else None)
    if P.kind == "box":
        x = torch.minimum(torch.maximum(x, P.lo), P.hi)
    f = P.rule(x, convex=True)
    bad = ~torch.isfinite(x).all(-1) | ~conv | (P.bounds_residual(x) > 1e-7)
    f = torch.where(bad, torch.full_like(f, float("nan")), f)
    return x, f


def _attempt(P: Problem, tol: float, max_iter: int, stats: QpthStats):
    """Cutting planes + SQP polish on all agents of ``P``: (x, certified, iterations)."""
    from ._certify import certificate
    from ._general import CERT_TOL

    n, m = P.N, P.m
    eye = torch.eye(m, dtype=torch.float64, device=P.u_nom.device)
    Qm = (2 * eye).expand(n, m, m).contiguous()
    Glin, hlin = linear_rows(P)
    x, conv, it = cutting_plane(Qm, -2 * P.u_nom, Glin, hlin, [(P.Hc, P.p, P.s)], P.project_U(P.u_nom),
                                tol, max_iter, stats, ball_r=P.r if P.kind == "norm" else None)
    if P.kind == "box":  # qpth is accurate to ~1e-12: snap into the box
        x = torch.where(torch.isfinite(x), torch.minimum(torch.maximum(x, P.lo), P.hi), x)
    x = sqp_polish(P, x, conv & torch.isfinite(x).all(-1), tol, 3, stats)
    fin = torch.isfinite(x).all(-1)
    xs = torch.where(fin[:, None], x, P.project_U(P.u_nom))
    ok = certificate(P, xs, CERT_TOL)[0] & fin & conv
    return xs, ok, it


def run(P: Problem, acc, tol: float, max_iter: int) -> None:
    """The qpth path for all agents of ``P`` into the accumulator ``acc``: qpth answers that
    pass the KKT certificate are kept; the others get the exact answer (fallback 2, or 1
    where the exact solver finds the rule infeasible)."""
    from .solvers import exact_answers
    from .types import Fallback

    if P.N == 0:
        return
    stats = QpthStats()
    x, ok, it = _attempt(P, tol, max_iter, stats)
    # qpth's batched interior point stops on batch-wide criteria, so an agent's answer
    # depends on the others in the batch: retry the failed agents once, on their own batch.
    if bool((~ok).any()) and bool(ok.any()):
        ridx = (~ok).nonzero().squeeze(-1)
        xr, okr, itr = _attempt(P.subset(ridx), tol, max_iter, stats)
        x, ok = x.clone(), ok.clone()
        x[ridx], ok[ridx] = xr, okr
        it += itr
    acc.cut_iters = it
    u = x.clone()
    feasible = ok.clone()
    fallback = torch.zeros(P.N, dtype=torch.int8, device=x.device)
    if bool((~ok).any()):
        fidx = (~ok).nonzero().squeeze(-1)
        ue, fe, fbe, its = exact_answers(P.subset(fidx), tol)
        acc.iterations = its
        u[fidx] = ue
        feasible[fidx] = fe
        fallback[fidx] = torch.where(fbe == int(Fallback.NONE), int(Fallback.EXACT), fbe).to(torch.int8)
    acc.u, acc.feasible, acc.fallback = u, feasible, fallback
    acc.qpth_calls = stats.calls
    acc.info["qpth_errors"] = list(stats.errors)
    acc.info["qpth_check_failed"] = int((~ok).sum())
