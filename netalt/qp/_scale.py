"""Exact power-of-two scaling of a Problem into the interior point's coordinates (internal).

Two stages, both by powers of two (so that scaling and unscaling round nothing):

1. ``u = sigma v`` with ``sigma ~ max(|u_t|, |bounds|)`` and the rule divided by
   ``kappa ~ max(sigma^2 |H|, sigma |p|, |s|)``: every number is at most 1, nothing is ever
   squared before it is scaled (the old path overflowed for |p| > 1e154).
2. ``v = y + tau e`` with ``y = u_t / sigma`` and ``tau`` the largest first-order distance from
   ``y`` to a violated constraint (a lower bound of the distance to the feasible set), so the
   answer has ``|e| >= 1`` and the objective is ``|e|^2``; every row is then normalised.
"""
from __future__ import annotations

import torch

from ._common import Problem
from ._ipm import Conic

__all__ = ["Scaled", "scale_problem", "TRUST_FACTOR"]

#: the violation minimiser of an infeasible rule without bounds is sought within
#: ``|u - u_t| <= TRUST_FACTOR * max(|u_t|, g(u_t) / |grad g(u_t)|)``
TRUST_FACTOR = 10.0
_TINY_EXP = -900


def _exp(x: torch.Tensor) -> torch.Tensor:
    """Integer ``k`` with ``2^(k-1) <= x < 2^k`` (``x = 0`` gives a very negative ``k``)."""
    _, k = torch.frexp(x)
    return torch.where(x > 0, k.to(torch.long), torch.full_like(k, -100000, dtype=torch.long))


def _ld(x: torch.Tensor, k: torch.Tensor) -> torch.Tensor:
    """``x * 2^k`` (exact unless it underflows), ``k`` broadcast from the left."""
    while k.dim() < x.dim():
        k = k.unsqueeze(-1)
    return torch.ldexp(x, k.to(x.dtype))


class Scaled:
    """The scaled data of agents ``P`` and the maps between ``u`` and ``e``.

    Attributes: ``es`` (N,) exponent of sigma, ``et`` (N,) exponent of tau, ``y`` (N, m),
    ``rule`` (Q (N,m,m), a (N,m), d (N,)) the normalised rule in ``e``, ``conic`` the full
    main problem (objective ``|e|^2``), ``trust`` whether a trust ball was appended.
    """

    def __init__(self, P: Problem, *, trust: bool = False):
        N, m = P.N, P.m
        dt, dev = P.u_nom.dtype, P.u_nom.device
        mag = P.u_nom.abs().amax(-1)
        if P.kind == "box":
            mag = torch.maximum(mag, torch.maximum(P.lo.abs(), P.hi.abs()).amax(-1))
        elif P.kind == "norm":
            mag = torch.maximum(mag, P.r)
        es = torch.where(mag > 0, _exp(mag), torch.zeros_like(mag, dtype=torch.long))
        # rule / kappa: exponents of sigma^2 |H|, sigma |p|, |s|
        eh = _exp(P.Hc.abs().flatten(1).amax(-1)) + 2 * es
        ep = _exp(P.p.abs().amax(-1)) + es
        ec = torch.maximum(torch.maximum(eh, ep), _exp(P.s.abs()))
        ec = torch.where(ec < -50000, torch.zeros_like(ec), ec)
        H1 = _ld(P.Hc, 2 * es - ec)
        p1 = _ld(P.p, es - ec)
        s1 = _ld(P.s, -ec)
        y = _ld(P.u_nom, -es)
        Hy = torch.einsum("nij,nj->ni", H1, y)
        g = (y * Hy).sum(-1) + (p1 * y).sum(-1) + s1
        grad = 2 * Hy + p1
        gn = torch.linalg.vector_norm(grad, dim=-1)
        lam = H1.abs().flatten(1).amax(-1) * m if N else gn
        d_rule = torch.where(gn > 0, g / torch.clamp(gn, min=1e-300),
                             torch.sqrt(torch.clamp(g, min=0) / torch.clamp(lam, min=1e-300)))
        d_rule = torch.where(g > 0, torch.nan_to_num(d_rule, posinf=1.0).clamp(max=2.0 ** 60),
                             torch.zeros_like(g))
        dist = d_rule
        rows_G, rows_h = [], []
        eye = torch.eye(m, dtype=dt, device=dev).expand(N, m, m)
        if P.kind == "box":
            lo1, hi1 = _ld(P.lo, -es), _ld(P.hi, -es)
            dist = torch.maximum(dist, torch.maximum(lo1 - y, y - hi1).amax(-1).clamp(min=0))
        elif P.kind == "norm":
            r1 = _ld(P.r, -es)
            yn = torch.linalg.vector_norm(y, dim=-1)
            dist = torch.maximum(dist, (yn - r1).clamp(min=0))
        if P.k > 0:
            b1 = _ld(P.b, -es)
            dist = torch.maximum(dist, (torch.einsum("nkm,nm->nk", P.A, y) - b1).amax(-1).clamp(min=0))
        et = torch.where(dist > 0, _exp(dist), torch.zeros_like(dist, dtype=torch.long)).clamp(min=_TINY_EXP)
        self.es, self.et, self.y = es, et, y
        tau = _ld(torch.ones_like(dist), et)
        # rule in e: tau^2 H1, tau grad, g; normalised by a power of two
        Q, a, d = self._norm(_ld(H1, 2 * et), _ld(grad, et), g)
        self.rule = (Q, a, d)
        Qs, As, Ds = [Q], [a], [d]
        if P.kind == "norm":
            qb, ab, db = self._norm(_ld(eye, 2 * et), _ld(2 * y, et), (yn - r1) * (yn + r1))
            Qs.append(qb)
            As.append(ab)
            Ds.append(db)
        if trust:
            lb = torch.maximum(torch.linalg.vector_norm(y, dim=-1) / tau, torch.ones_like(tau))
            R = TRUST_FACTOR * lb
            Qs.append(eye / (R * R)[:, None, None])
            As.append(torch.zeros(N, m, dtype=dt, device=dev))
            Ds.append(-torch.ones(N, dtype=dt, device=dev))
        if P.kind == "box":
            rows_G += [eye, -eye]
            rows_h += [_ld(hi1 - y, -et), _ld(y - lo1, -et)]
        if P.k > 0:
            rows_G.append(P.A)
            rows_h.append(_ld(b1 - torch.einsum("nkm,nm->nk", P.A, y), -et))
        G = torch.cat(rows_G, 1) if rows_G else torch.zeros(N, 0, m, dtype=dt, device=dev)
        h = torch.cat(rows_h, 1) if rows_h else torch.zeros(N, 0, dtype=dt, device=dev)
        self.conic = Conic(F=eye.clone(), phi=torch.zeros(N, m, dtype=dt, device=dev),
                           Q=torch.stack(Qs, 1), a=torch.stack(As, 1), d=torch.stack(Ds, 1), G=G, h=h)
        self.trust = trust

    @staticmethod
    def _norm(Q, a, d):
        k = torch.maximum(torch.maximum(_exp(Q.abs().flatten(1).amax(-1)), _exp(a.abs().amax(-1))),
                          _exp(d.abs()))
        k = torch.where(k < -50000, torch.zeros_like(k), k)
        return _ld(Q, -k), _ld(a, -k), _ld(d, -k)

    def to_u(self, e: torch.Tensor) -> torch.Tensor:
        """``u = sigma (y + tau e)``, shape (N, m)."""
        return _ld(self.y + _ld(e, self.et), self.es)

    def to_e(self, u: torch.Tensor) -> torch.Tensor:
        """``e = (u / sigma - y) / tau``, shape (N, m)."""
        return _ld(_ld(u, -self.es) - self.y, -self.et)


def scale_problem(P: Problem, *, trust: bool = False) -> Scaled:
    """The :class:`Scaled` form of every agent of ``P``."""
    return Scaled(P, trust=trust)
