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

__all__ = ["Scaled", "scale_problem", "TRUST_FACTOR", "binary_exponent", "times_pow2"]

#: the violation minimiser of an infeasible rule without bounds is sought within
#: ``|u - u_t| <= TRUST_FACTOR * max(|u_t|, d)``, ``d`` the first-order distance from ``u_t`` to
#: the violated constraints (``g(u_t) / |grad g(u_t)|`` for the rule)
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


#: public names of the two power-of-two helpers (used by ``_gtrs``)
binary_exponent = _exp
times_pow2 = _ld


class Scaled:
    """The scaled data of agents ``P`` and the maps between ``u`` and ``e``.

    ``u = sigma (c + tau e)`` with the centre ``c`` (scaled units): the target ``y = u_t /
    sigma`` by default (``tau`` the first-order distance to the violated constraints), 0 with
    ``translate=False`` (``tau = 1``: constraint values without the translation's
    cancellation), or a given point ``centre`` (u units; ``tau ~ |centre - u_t|``), to polish
    and certify an answer in coordinates centred on it.

    Attributes: ``es`` (N,) exponent of sigma, ``et`` (N,) exponent of tau, ``y`` (N, m) the
    target, ``c`` (N, m) the centre, ``conic`` the main problem (objective
    ``|e + (c - y)/tau|^2``), ``trust`` whether a trust ball was appended (radius
    ``trust_factor * max(|u_t|, first-order distance)``, see :meth:`trust_radius`).
    """

    def __init__(self, P: Problem, *, trust: bool = False, translate: bool = True, centre=None,
                 trust_factor: float = TRUST_FACTOR):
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
        lo1 = hi1 = r1 = b1 = None
        if P.kind == "box":
            lo1, hi1 = _ld(P.lo, -es), _ld(P.hi, -es)
        elif P.kind == "norm":
            r1 = _ld(P.r, -es)
        if P.k > 0:
            b1 = _ld(P.b, -es)
        d_y = self._distance(P, H1, p1, s1, y, lo1, hi1, r1, b1)
        if centre is not None:
            c = _ld(centre, -es)
            dist = torch.linalg.vector_norm(c - y, dim=-1)
        elif translate:
            c = y
            dist = d_y
        else:
            c = torch.zeros_like(y)
            dist = torch.zeros_like(y[:, 0])
        et = torch.where(dist > 0, _exp(dist), torch.zeros_like(dist, dtype=torch.long)).clamp(min=_TINY_EXP)
        self.es, self.et, self.y, self.c, self.d_y = es, et, y, c, d_y
        tau = _ld(torch.ones_like(dist), et)
        Hc_ = torch.einsum("nij,nj->ni", H1, c)
        g = (c * Hc_).sum(-1) + (p1 * c).sum(-1) + s1
        eye = torch.eye(m, dtype=dt, device=dev).expand(N, m, m)
        # rounding scale of every row's value at the centre, in the row's own units
        g_size = (c * torch.einsum("nij,nj->ni", H1.abs(), c.abs()).abs()).abs().sum(-1) \
            + (p1 * c).abs().sum(-1) + s1.abs()
        Q, a, d, sz = self._norm(_ld(H1, 2 * et), _ld(2 * Hc_ + p1, et), g, g_size)
        Qs, As, Ds, sizes = [Q], [a], [d], [sz]
        if P.kind == "norm":
            cn = torch.linalg.vector_norm(c, dim=-1)
            qb, ab, db, szb = self._norm(_ld(eye, 2 * et), _ld(2 * c, et), (cn - r1) * (cn + r1),
                                         cn * cn + r1 * r1)
            Qs.append(qb)
            As.append(ab)
            Ds.append(db)
            sizes.append(szb)
        off = _ld(c - y, -et)  # objective |e + off|^2
        if trust:  # |u - u_t| <= R: in e, |e + off|^2 <= (R / tau)^2
            R = trust_factor * torch.maximum(torch.linalg.vector_norm(y, dim=-1), d_y) / tau
            R = torch.where(R > 0, R, torch.ones_like(R))
            R2 = (R * R)[:, None]
            Qs.append(eye / R2[..., None])
            As.append(2 * off / R2)
            Ds.append((off * off).sum(-1) / R2[:, 0] - 1)
            sizes.append(torch.ones_like(R))
        G, h, lin_sizes = self._linear_rows(P, c, et, lo1, hi1, b1)
        sizes = [x if x.dim() == 2 else x.unsqueeze(-1) for x in sizes + lin_sizes]
        self.conic = Conic(F=eye.clone(), phi=2 * off, Q=torch.stack(Qs, 1), a=torch.stack(As, 1),
                           d=torch.stack(Ds, 1), G=G, h=h, f0=(off * off).sum(-1),
                           size=torch.cat(sizes, 1))
        self.trust, self.trust_factor = trust, trust_factor

    @staticmethod
    def _linear_rows(P, c, et, lo1, hi1, b1):
        """Box rows (``+e_i`` then ``-e_i``) and extra rows at centre ``c`` in units of tau:
        ``G (N, L, m)``, ``h (N, L)`` and the rounding sizes of their values at ``c``."""
        N, m = c.shape
        eye = torch.eye(m, dtype=c.dtype, device=c.device).expand(N, m, m)
        rows_G, rows_h, sizes = [], [], []
        if P.kind == "box":
            rows_G += [eye, -eye]
            rows_h += [_ld(hi1 - c, -et), _ld(c - lo1, -et)]
            sizes += [_ld(hi1.abs() + c.abs(), -et), _ld(lo1.abs() + c.abs(), -et)]
        if P.k > 0:
            rows_G.append(P.A)
            rows_h.append(_ld(b1 - torch.einsum("nkm,nm->nk", P.A, c), -et))
            sizes.append(_ld(b1.abs() + torch.einsum("nkm,nm->nk", P.A.abs(), c.abs()), -et))
        G = torch.cat(rows_G, 1) if rows_G else torch.zeros(N, 0, m, dtype=c.dtype, device=c.device)
        h = torch.cat(rows_h, 1) if rows_h else torch.zeros(N, 0, dtype=c.dtype, device=c.device)
        return G, h, sizes

    @staticmethod
    def _distance(P, H1, p1, s1, y, lo1, hi1, r1, b1):
        """Largest first-order distance from ``y`` to a violated constraint (0: none)."""
        m = y.shape[-1]
        Hy = torch.einsum("nij,nj->ni", H1, y)
        g = (y * Hy).sum(-1) + (p1 * y).sum(-1) + s1
        gn = torch.linalg.vector_norm(2 * Hy + p1, dim=-1)
        lam = H1.abs().flatten(1).amax(-1) * m
        d_rule = torch.where(gn > 0, g / torch.clamp(gn, min=1e-300),
                             torch.sqrt(torch.clamp(g, min=0) / torch.clamp(lam, min=1e-300)))
        dist = torch.where(g > 0, torch.nan_to_num(d_rule, posinf=1.0).clamp(max=2.0 ** 60), torch.zeros_like(g))
        if P.kind == "box":
            dist = torch.maximum(dist, torch.maximum(lo1 - y, y - hi1).amax(-1).clamp(min=0))
        elif P.kind == "norm":
            dist = torch.maximum(dist, (torch.linalg.vector_norm(y, dim=-1) - r1).clamp(min=0))
        if P.k > 0:
            dist = torch.maximum(dist, (torch.einsum("nkm,nm->nk", P.A, y) - b1).amax(-1).clamp(min=0))
        return dist

    @staticmethod
    def _norm(Q, a, d, size=None):
        """Row divided by a power of two ~ its largest coefficient; ``size`` (the rounding
        scale of its value at the centre) divided alike and returned last."""
        k = torch.maximum(torch.maximum(_exp(Q.abs().flatten(1).amax(-1)), _exp(a.abs().amax(-1))),
                          _exp(d.abs()))
        k = torch.where(k < -50000, torch.zeros_like(k), k)
        out = (_ld(Q, -k), _ld(a, -k), _ld(d, -k))
        return out if size is None else out + (_ld(size, -k),)

    def trust_radius(self) -> torch.Tensor:
        """``(N,)``: the radius of the trust ball around u_t in u units,
        ``TRUST_FACTOR * max(|u_t|, first-order distance to the violated constraints)``."""
        r = self.trust_factor * torch.maximum(torch.linalg.vector_norm(self.y, dim=-1), self.d_y)
        return _ld(r, self.es)

    def to_u(self, e: torch.Tensor) -> torch.Tensor:
        """``u = sigma (c + tau e)``, shape (N, m)."""
        return _ld(self.c + _ld(e, self.et), self.es)

    def to_e(self, u: torch.Tensor) -> torch.Tensor:
        """``e = (u / sigma - c) / tau``, shape (N, m)."""
        return _ld(_ld(u, -self.es) - self.c, -self.et)


def scale_problem(P: Problem, *, trust: bool = False) -> Scaled:
    """The :class:`Scaled` form of every agent of ``P``."""
    return Scaled(P, trust=trust)
