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


def capability(rows: RuleRows, target: torch.Tensor, *, bounds: InputBounds, tol: float = 1e-9):
    """Every agent's capability ``m_i = min_{u in U_i} l_i(u)`` and a minimiser.

    Closed form where ``H = h I`` (after convexification; the minimiser closest to ``target``);
    elsewhere :func:`_least_value` (eigenvectors of ``H``: the trust-region problem on a ball, the
    faces of a box, the unconstrained minimum), with the convexified ``H``.

    Parameters
    ----------
    rows : RuleRows with ``H: (B, n, m, m)``, ``p: (B, n, m)``, ``s: (B, n)``
    target : (B, n, m) the input the minimiser is chosen closest to
    bounds : InputBounds
    tol : float

    Returns
    -------
    m_i : (B, n); u_min : (B, n, m)
    """
    B, n, m = target.shape
    with torch.no_grad():
        u, f = least_values(rule_problem(rows, target.detach(), bounds, tol))
    return f.reshape(B, n), u.reshape(B, n, m)


def least_values(P: Problem):
    """``(argmin_U l, min_U l)`` of every agent of ``P``: ``u (N, m)``, ``f (N,)`` (see :func:`capability`)."""
    u, f = violation_minimiser(P)
    other = ~P.exact_mask()
    if bool(other.any()):
        idx = other.nonzero().squeeze(-1)
        uq, fq = _least_value(P.subset(idx))
        u, f = u.clone(), f.clone()
        u[idx], f[idx] = uq, fq
    return u, f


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
    if P.kind == "none":
        u = u_of(zero)
        f = P.rule(u, convex=True)
        return u, torch.where(unbounded, torch.full_like(f, -float("inf")), f)
    if P.kind == "norm":
        u0 = u_of(zero)
        inside = ~unbounded & (u0.norm(dim=-1) <= P.r)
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


def _least_value_box(P: Problem):
    """Box ``U``: the least value over every face (each coordinate free, at ``lo`` or at ``hi``)."""
    N, m = P.N, P.m
    best_f = torch.full((N,), float("inf"), dtype=P.p.dtype)
    best_u = P.project_U(P.u_nom)
    A = P.Hc
    for pattern in itertools.product((0, 1, 2), repeat=m):  # 0 free, 1 lower, 2 upper
        pat = torch.tensor(pattern)
        fixed = pat > 0
        u = torch.where(pat == 1, P.lo, torch.where(pat == 2, P.hi, torch.zeros_like(P.lo)))
        if bool((~fixed).any()):
            F = (~fixed).nonzero().squeeze(-1)
            C = fixed.nonzero().squeeze(-1)
            rhs = -(P.p[:, F] + 2 * (A[:, F][:, :, C] @ u[:, C].unsqueeze(-1)).squeeze(-1))
            uF = (torch.linalg.pinv(2 * A[:, F][:, :, F]) @ rhs.unsqueeze(-1)).squeeze(-1)
            u = u.clone()
            u[:, F] = uF
        ok = (u >= P.lo - 1e-12).all(-1) & (u <= P.hi + 1e-12).all(-1)
        f = P.rule(u.clamp(min=P.lo, max=P.hi), convex=True)
        better = ok & (f < best_f)
        best_f = torch.where(better, f, best_f)
        best_u = torch.where(better.unsqueeze(-1), u.clamp(min=P.lo, max=P.hi), best_u)
    return best_u, best_f
