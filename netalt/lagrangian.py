"""An agent's Lagrangian minimiser ``u(lam) = argmin_{u in U} |u - t|^2 + lam l(u)``.

``l(u) = u^T H u + p.u + s`` is the agent's rule row with the convexified ``H`` (its PSD part).
For ``lam >= 0`` the rule value ``l(u(lam))`` is nonincreasing in ``lam``, which the team rule's
bisections rely on (:mod:`netalt.team`).  ``H = h I``: closed form
``Proj_U((t - lam p / 2) / (1 + lam h))``.  Otherwise, with ``Hc = V diag(e) V^T``, the problem is
scaled by ``1 / (1 + lam)`` (so that ``lam`` up to 1e300 does not overflow) into
``min u^T A u - 2 b.u``, ``A = beta I + alpha Hc``, ``b = beta t - alpha p / 2``
(``alpha = lam / (1 + lam)``, ``beta = 1 - alpha``): unbounded, the solve in the eigenbasis; a
ball, the trust-region problem (bisection on the multiplier of ``|u| <= r``); a box, every face
(each coordinate free, at its lower or its upper bound), which needs ``m`` small.
"""
from __future__ import annotations

import itertools

import torch

from .qp import Problem

__all__ = ["Lagrangian"]

_TRUST_ITERS = 100


class Lagrangian:
    """``u(lam)`` and ``l(u)`` for every agent of a validated problem ``P`` (``N`` agents).

    The scalar agents (``Hc = h I``) use the closed form on every call (bit for bit the exact
    solver's formula); the others an eigendecomposition computed once here.
    """

    def __init__(self, P: Problem):
        self.P = P
        self.general = (~P.is_scalar).nonzero().squeeze(-1)
        if self.general.numel():
            Q = P.subset(self.general)
            e, V = torch.linalg.eigh(Q.Hc)
            self.Q, self.e, self.V = Q, e.clamp(min=0), V

    def rule(self, u: torch.Tensor) -> torch.Tensor:
        """``l(u)`` with the convexified ``H``: ``(N, m) -> (N,)``."""
        P = self.P
        val = P.h_scalar * (u * u).sum(-1) + (P.p * u).sum(-1) + P.s
        if self.general.numel():
            g = self.general
            val = val.clone()
            val[g] = self.Q.rule(u[g], convex=True)
        return val

    def __call__(self, lam: torch.Tensor) -> torch.Tensor:
        """``u(lam)`` for ``lam: (N,) >= 0`` (``inf`` allowed for scalar agents only): ``(N, m)``."""
        P = self.P
        x = (P.u_nom - 0.5 * lam.unsqueeze(-1) * P.p) / (1 + lam * P.h_scalar).unsqueeze(-1)
        u = P.project_U(x)
        if self.general.numel():
            u = u.clone()
            u[self.general] = self._general(lam[self.general])
        return u

    def _general(self, lam: torch.Tensor) -> torch.Tensor:
        Q, e, V = self.Q, self.e, self.V
        alpha = torch.where(torch.isinf(lam), torch.ones_like(lam), lam / (1 + lam))
        beta = torch.where(torch.isinf(lam), torch.zeros_like(lam), 1 / (1 + lam))
        b = beta.unsqueeze(-1) * Q.u_nom - 0.5 * alpha.unsqueeze(-1) * Q.p
        d = beta.unsqueeze(-1) + alpha.unsqueeze(-1) * e  # eigenvalues of A
        if Q.kind == "box":
            A = beta[:, None, None] * torch.eye(Q.m, dtype=b.dtype) + alpha[:, None, None] * Q.Hc
            return _box_faces(A, b, Q.lo, Q.hi)
        z = (V.transpose(-1, -2) @ b.unsqueeze(-1)).squeeze(-1)
        u0 = (V @ (z / d.clamp(min=1e-300)).unsqueeze(-1)).squeeze(-1)
        if Q.kind == "none":
            return u0
        return _trust_region(V, z, d, Q.r, u0)


def _trust_region(V, z, d, r, u0):
    """``argmin_{|u| <= r} u^T A u - 2 b.u`` with ``A = V diag(d) V^T`` (``d > 0``), ``z = V^T b``.

    ``u(nu) = V z / (d + nu)``; ``psi(nu) = 1 / |u(nu)| - 1 / r`` is increasing and concave, so
    Newton's method from ``nu = 0`` (where ``psi < 0`` for the agents outside the ball) rises
    monotonically to the root (Moré and Sorensen's secular equation)."""
    inside = u0.norm(dim=-1) <= r
    nu = torch.zeros_like(r)
    # an agent whose step fell below 1e-15 nu stops there (stepping on while other agents
    # converge moved its answer in the last bits with its batch mates)
    live = ~inside
    for _ in range(_TRUST_ITERS):
        if not bool(live.any()):
            break
        q = z / (d + nu.unsqueeze(-1))
        norm = q.norm(dim=-1).clamp(min=1e-300)
        psi = 1 / norm - 1 / r
        dpsi = ((q * q) / (d + nu.unsqueeze(-1))).sum(-1) / norm ** 3
        step = torch.where(~live | (psi >= 0), torch.zeros_like(nu), -psi / dpsi.clamp(min=1e-300))
        nu = nu + step
        live = live & (step > 1e-15 * nu)
    u = (V @ (z / (d + nu.unsqueeze(-1))).unsqueeze(-1)).squeeze(-1)
    u = u * (r / u.norm(dim=-1).clamp(min=1e-300)).clamp(max=1.0).unsqueeze(-1)  # round-off of |u| = r
    return torch.where(inside.unsqueeze(-1), u0, u)


def _box_faces(A, b, lo, hi):
    """``argmin_{lo <= u <= hi} u^T A u - 2 b.u`` (``A`` PSD) by the best admissible face."""
    N, m = b.shape
    best_f = torch.full((N,), float("inf"), dtype=b.dtype)
    best_u = torch.minimum(torch.maximum(torch.zeros_like(b), lo), hi)
    for pattern in itertools.product((0, 1, 2), repeat=m):  # 0 free, 1 at lo, 2 at hi
        pat = torch.tensor(pattern)
        u = torch.where(pat == 1, lo, torch.where(pat == 2, hi, torch.zeros_like(lo)))
        F = (pat == 0).nonzero().squeeze(-1)
        if F.numel():
            C = (pat > 0).nonzero().squeeze(-1)
            rhs = b[:, F] - (A[:, F][:, :, C] @ u[:, C].unsqueeze(-1)).squeeze(-1)
            u = u.clone()
            u[:, F] = (torch.linalg.pinv(A[:, F][:, :, F]) @ rhs.unsqueeze(-1)).squeeze(-1)
        ok = (u >= lo - 1e-12 * (1 + lo.abs())).all(-1) & (u <= hi + 1e-12 * (1 + hi.abs())).all(-1)
        u = torch.minimum(torch.maximum(u, lo), hi)
        f = torch.einsum("ni,nij,nj->n", u, A, u) - 2 * (b * u).sum(-1)
        better = ok & (f < best_f)
        best_f = torch.where(better, f, best_f)
        best_u = torch.where(better.unsqueeze(-1), u, best_u)
    return best_u
