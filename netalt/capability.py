"""An agent's capability: the least value its rule can take in its input set.

``m_i = min_{u in U_i} l_i(u)`` with ``l_i(u) = u^T H_i u + p_i.u + s_i`` (:mod:`netalt.rule`);
``m_i > 0`` means agent ``i``'s own rule is infeasible, and ``max(0, sum_i w_i m_i)`` is the least
value any team input can guarantee for ``sum_i w_i phi2_i`` (:mod:`netalt.team`, :mod:`netalt.monitor`).
"""
from __future__ import annotations

import itertools

import torch

from .qp import InputBounds
from .qp import Problem, validate
from .qp import violation_minimiser
from .rule import RuleRows

__all__ = ["capability", "least_values", "shifted_rows", "rule_problem", "batch_bounds"]


def rule_problem(rows: RuleRows, target: torch.Tensor, bounds: InputBounds, tol: float) -> Problem:
    """The ``B * n`` one-row problems of ``rows`` (``H: (B, n, m, m)``) around ``target: (B, n, m)``."""
    B, n, m = target.shape
    return validate(rows.H.reshape(B * n, m, m), rows.p.reshape(B * n, m), rows.s.reshape(B * n),
                    target.reshape(B * n, m), batch_bounds(bounds, B, n), None, None, tol, 50)


def batch_bounds(bounds: InputBounds, B: int, n: int) -> InputBounds:
    """Per-agent bounds (``lower/upper: (n, m)``, ``radius: (n,)``) repeated for every scenario
    of a batch, as the ``B * n`` agents of one solve (a batch with per-agent bounds failed to
    broadcast them at step 0); other bounds are returned as they are."""
    if B == 1 or n == 1 or bounds.kind == "none":
        return bounds
    if bounds.kind == "norm":
        r = torch.as_tensor(bounds.radius, dtype=torch.float64)
        return InputBounds("norm", radius=r.repeat(B)) if r.ndim == 1 and r.shape[0] == n else bounds
    lo, hi = (torch.as_tensor(t, dtype=torch.float64) for t in (bounds.lower, bounds.upper))
    if not any(t.ndim == 2 and t.shape[0] == n for t in (lo, hi)):
        return bounds
    lo, hi = (t.repeat(B, 1) if t.ndim == 2 and t.shape[0] == n else t for t in (lo, hi))
    return InputBounds("box", lower=lo, upper=hi)


def shifted_rows(rows: RuleRows, c: torch.Tensor) -> RuleRows:
    """The rule rows in the variable ``v = u + c``: ``l(v - c) = v^T H v + (p - 2 H c).v + (s + c^T H c - p.c)``.

    ``c: (B, n, m)``; used where the input set bounds the command ``u + u_N`` (``bounds_on="command"``).
    """
    Hc = (rows.H @ c.unsqueeze(-1)).squeeze(-1)
    return RuleRows(H=rows.H, p=rows.p - 2.0 * Hc, s=rows.s + (c * Hc).sum(-1) - (rows.p * c).sum(-1), r=rows.r)


def capability(rows: RuleRows, target: torch.Tensor, *, bounds: InputBounds, tol: float = 1e-9,
               convex: bool = False):
    """Every agent's capability ``m_i = min_{u in U_i} l_i(u)`` and a minimiser.

    Closed form where ``H = h I`` (the minimiser closest to ``target``); elsewhere
    :func:`_least_value` (eigenvectors of ``H``: the trust-region problem on a ball, the faces
    of a box, the unconstrained minimum). An indefinite ``H`` is taken as it is (default): the
    least value of the rule the filter solves exactly (``-inf`` without bounds, where the rule
    has no minimum and ``u_min`` is ``target``); ``convex=True`` uses its PSD part instead
    (the rule the team rule and the inclusive inputs minimise), whose least value is higher.

    Parameters
    ----------
    rows : RuleRows with ``H: (B, n, m, m)``, ``p: (B, n, m)``, ``s: (B, n)``
    target : (B, n, m) the input the minimiser is chosen closest to
    bounds : InputBounds
    tol : float
    convex : bool, keyword-only
        Minimise the convexified rule (``H`` replaced by its PSD part) instead of the rule.

    Returns
    -------
    m_i : (B, n); u_min : (B, n, m)
    """
    B, n, m = target.shape
    with torch.no_grad():
        u, f = least_values(rule_problem(rows, target.detach(), bounds, tol), convex=convex)
    return f.reshape(B, n), u.reshape(B, n, m)


def least_values(P: Problem, *, convex: bool = True):
    """``(argmin_U l, min_U l)`` of every agent of ``P``: ``u (N, m)``, ``f (N,)`` (see
    :func:`capability`); ``convex=False``: the agents with an indefinite ``H`` on the rule as given."""
    u, f = violation_minimiser(P)
    orig = torch.zeros_like(P.convexified) if convex else P.convexified
    other = ~P.exact_mask() & ~orig
    u, f = u.clone(), f.clone()
    for sel, fn in ((other, _least_value), (orig, _least_original)):
        if bool(sel.any()):
            idx = sel.nonzero().squeeze(-1)
            uq, fq = fn(P.subset(idx))
            u[idx], f[idx] = uq, fq
    return u, f


def _least_original(P: Problem):
    """``min_{u in U} u^T H u + p.u + s`` with ``H`` indefinite (``d_0 < 0``): ``(u (N, m), f (N,))``.

    No bounds: ``-inf`` (``u = u_nom``: no minimiser). A ball: the trust-region problem, whose
    global minimiser is ``u = -(H + nu I)^{-1} p / 2`` on the sphere with ``nu >= -d_0`` (Moré and
    Sorensen): ``t = nu + d_0`` by bisection (``|u|`` decreases in ``t``), completed along the
    eigenvector of ``d_0`` where ``|u| < r`` at ``t = 0`` (the hard case). A box: every face
    (each coordinate free, at ``lo`` or ``hi``), as for a PSD ``H``.
    """
    if P.kind == "box":
        return _least_value_box(P, P.H)
    if P.kind == "none":
        return P.u_nom.clone(), torch.full_like(P.s, -float("inf"))
    d, V = torch.linalg.eigh(P.H)
    q = (V.transpose(-1, -2) @ P.p.unsqueeze(-1)).squeeze(-1)
    r = P.r

    def y_of(t):
        return -q / (2 * (d - d[:, :1] + t.unsqueeze(-1)).clamp(min=1e-300))

    lo = torch.zeros_like(r)
    hi = (q.norm(dim=-1) / (2 * r)).clamp(min=1e-300)  # |y(hi)| <= |q| / (2 hi) = r
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        small = y_of(mid).norm(dim=-1) <= r
        lo, hi = torch.where(small, lo, mid), torch.where(small, mid, hi)
    y = y_of(hi)
    # the hard case (|y| < r as t -> 0): the step tau along e_0 onto the sphere, the better root
    short = (r * r - (y * y).sum(-1)).clamp(min=0)
    root = torch.sqrt(y[:, 0] ** 2 + short)
    best = None
    for tau in (-y[:, 0] + root, -y[:, 0] - root):
        yt = y.clone()
        yt[:, 0] = y[:, 0] + tau
        ft = (d * yt * yt).sum(-1) + (q * yt).sum(-1) + P.s
        best = (yt, ft) if best is None else (torch.where((ft < best[1]).unsqueeze(-1), yt, best[0]),
                                              torch.minimum(ft, best[1]))
    u = (V @ best[0].unsqueeze(-1)).squeeze(-1)
    return u, P.rule(u, convex=False)


def _least_value(P: Problem):
    """``min_{u in U} u^T Hc u + p.u + s`` for general PSD ``Hc`` (small ``m``): ``(u (N, m), f (N,))``."""
    lam, V = torch.linalg.eigh(P.Hc)
    lam = lam.clamp(min=0)
    q = (V.transpose(-1, -2) @ P.p.unsqueeze(-1)).squeeze(-1)  # p in the eigenbasis
    big = 1e-12 * (1 + lam.amax(-1, keepdim=True))
    flat = lam <= big

    def u_of(nu):  # argmin of the quadratic + nu |u|^2, in the original basis
        z = torch.where(flat & (nu.unsqueeze(-1) == 0), torch.zeros_like(q), -q / (2 * (lam + nu.unsqueeze(-1))).clamp(min=1e-300))
        return (V @ z.unsqueeze(-1)).squeeze(-1)

    zero = torch.zeros(P.N, dtype=q.dtype)
    unbounded = (flat & (q.abs() > 1e-12 * (1 + q.abs().amax(-1, keepdim=True)))).any(-1)
    # the minimisers without U: c0 (least norm) plus the flat directions; the one closest to
    # the target adds the target's flat part
    c0 = u_of(zero)
    tf = (V @ (flat.to(q.dtype) * (V.transpose(-1, -2) @ P.u_nom.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)).squeeze(-1)
    if P.kind == "none":
        u = c0 + tf
        f = P.rule(u, convex=True)
        return u, torch.where(unbounded, torch.full_like(f, -float("inf")), f)
    if P.kind == "norm":
        inside = ~unbounded & (c0.norm(dim=-1) <= P.r)
        # inside: the minimisers in the ball are a ball of the flat directions around c0 (c0 is
        # orthogonal to them); the closest to the target is c0 + tf pulled back into it
        room = (P.r ** 2 - (c0 * c0).sum(-1)).clamp(min=0).sqrt()
        u0 = c0 + tf * (room / tf.norm(dim=-1).clamp(min=1e-300)).clamp(max=1.0).unsqueeze(-1)
        lo, hi = zero.clone(), torch.ones_like(zero)
        for _ in range(2100):  # |u(nu)| decreases in nu: find nu with |u(nu)| <= r
            small = u_of(hi).norm(dim=-1) <= P.r
            if bool((small | inside).all()):
                break
            lo, hi = torch.where(small, lo, hi), torch.where(small, hi, 2 * hi)
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            small = u_of(mid).norm(dim=-1) <= P.r
            lo, hi = torch.where(small, lo, mid), torch.where(small, mid, hi)
        u = torch.where(inside.unsqueeze(-1), u0, u_of(hi))
        return u, P.rule(u, convex=True)
    return _least_value_box(P)


def _least_value_box(P: Problem, H: torch.Tensor | None = None):
    """Box ``U``: the least value over every face (each coordinate free, at ``lo`` or at ``hi``)
    of the rule with ``H`` (default the convexified ``Hc``). Also exact for an indefinite ``H``:
    the minimiser is a stationary point in the relative interior of some face (or a vertex),
    and every candidate is a point of the box."""
    cands = []
    A = P.Hc if H is None else H
    t = P.u_nom
    for pattern in itertools.product((0, 1, 2), repeat=P.m):  # 0 free, 1 lower, 2 upper
        pat = torch.tensor(pattern)
        fixed = pat > 0
        u = torch.where(pat == 1, P.lo, torch.where(pat == 2, P.hi, torch.zeros_like(P.lo)))
        if bool((~fixed).any()):
            F = (~fixed).nonzero().squeeze(-1)
            C = fixed.nonzero().squeeze(-1)
            AFF = 2 * A[:, F][:, :, F]
            rhs = -(P.p[:, F] + 2 * (A[:, F][:, :, C] @ u[:, C].unsqueeze(-1)).squeeze(-1))
            # the face's stationary point closest to the target (the least-norm correction from it)
            res = rhs - (AFF @ t[:, F].unsqueeze(-1)).squeeze(-1)
            uF = t[:, F] + (torch.linalg.pinv(AFF) @ res.unsqueeze(-1)).squeeze(-1)
            u = u.clone()
            u[:, F] = uF
        ok = (u >= P.lo - 1e-12).all(-1) & (u <= P.hi + 1e-12).all(-1)
        u = u.clamp(min=P.lo, max=P.hi)
        f = torch.where(ok, P.rule(u, convex=H is None), torch.full_like(u[:, 0], float("inf")))
        cands.append((u, f))
    us = torch.stack([c[0] for c in cands], 1)  # (N, faces, m)
    fs = torch.stack([c[1] for c in cands], 1)
    best = fs.amin(1, keepdim=True)
    # among the faces whose value is the least (to rounding), the point closest to the target
    tie = fs <= best + 1e-12 * (1 + best.abs())
    dist = torch.where(tie, ((us - t.unsqueeze(1)) ** 2).sum(-1), torch.full_like(fs, float("inf")))
    k = dist.argmin(1)
    ar = torch.arange(P.N, device=t.device)
    return us[ar, k], fs[ar, k]
