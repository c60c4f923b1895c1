"""The rounding-level null space of a PSD rule's eigenbasis, and the violation minimiser closest
to ``u_t`` (internal).

A rule ``u^T H+ u + p.u + s`` stored in float64 whose ``H+`` is exactly singular comes out of
``eigh`` with eigenvalues of order ``eps |H+|`` on its null space, and ``q = V^T p`` with
rounding-size components there even where ``p`` lies in the range of ``H+`` exactly (``H = h w
w^T``, ``p = c w``). Taken at face value, the convexified rule is then linear along those
directions with a slope of ``eps |p|``: it "meets" the rule at ``|u| ~ g / (eps |p|)`` (1e14 ..
1e17 away, where the float64 rule value is rounding noise), and its least value, where it
is not met, is attained at ``-q_i / (2 d_i)``, a ratio of two rounding errors, instead of on
the whole null space. Both are artefacts of the rounding: an eigenvalue ``|d_i| <= m eps
max|d|`` (``_rotate``'s rounding level) counts as zero, and a component ``q_i`` on it counts as
zero where it is within the rounding of ``V^T p``: ``8 m eps (max|q| + max|d| m max_k |q_k| /
d_k)`` (the sum's own rounding, and that of the eigenvectors, whose error towards eigenvalue
``d_k`` is ``eps |H+| / d_k``; the sum over ``k`` is over the other eigenvalues). Below that
bound a feasible point would lie where the rule's rounding exceeds its value.

The violation minimisers of a convex quadratic over a convex set share ``H+ u`` and ``p.u``
(the rule is constant on the segment between two of them, so ``(u - v)^T H+ (u - v) = 0``):
they are ``uv + N`` within the set, ``N`` the null space of ``H+`` orthogonal to ``p``, and the
one closest to ``u_t`` is the projection of ``u_t`` onto ``uv + N`` wherever that lies in the
set (:func:`closest_minimiser`).
"""
from __future__ import annotations

import torch

from ._common import fixed_sum

__all__ = ["rounding_null", "closest_minimiser", "free_minimiser", "closest_answers", "NULL_ROUNDING"]

#: the factor of the rounding bound of ``q``'s null-space components (module docstring)
NULL_ROUNDING = 8.0


def rounding_null(d: torch.Tensor, q: torch.Tensor, rows):
    """``(q0, null)``: ``d (N, m)`` eigenvalues of a PSD rule, ``q (N, m)`` its ``V^T p`` (any
    common units); ``null (N, m)`` bool the rounding-level eigenvalues of the rows ``rows``
    ((N,) bool, or a bool for all), ``q0`` ``q`` with its components on them set to zero where
    they are within the rounding of ``V^T p`` (module docstring). Only maxima and products:
    each row's numbers are its own (no dependence on the batch)."""
    m = d.shape[-1]
    eps = torch.finfo(d.dtype).eps
    top = d.abs().amax(-1, keepdim=True)
    null = d.abs() <= m * eps * top
    if isinstance(rows, torch.Tensor):
        null = null & rows.unsqueeze(-1)
    elif not rows:
        null = torch.zeros_like(null)
    pos = ~null & (d > 0)
    ratio = torch.where(pos, q.abs() / torch.where(pos, d, torch.ones_like(d)), torch.zeros_like(d)).amax(-1, keepdim=True)
    bound = NULL_ROUNDING * m * eps * (q.abs().amax(-1, keepdim=True) + top * m * ratio)
    q0 = torch.where(null & (q.abs() <= bound), torch.zeros_like(q), q)
    return q0, null



def _candidates(P, uv: torch.Tensor):
    """``(u_free (N, m), free (N,), u_proj (N, m))`` of the convexified rule of agents ``P``
    (eigenbasis of ``P.Hc`` in ``_gtrs.scaled_eig``'s units, rounding-level parts zero):
    ``u_free`` the minimiser of the rule over ``R^m`` closest to ``u_t`` (``y_i = -q_i / (2
    d_i)`` on the range, ``a_i`` on the null space), where its least value is attained
    (``free``: ``q`` is zero on the null space); ``u_proj`` the projection of ``u_t`` onto
    ``uv + N`` (module docstring)."""
    from ._gtrs import scaled_eig
    from ._scale import binary_exponent, times_pow2

    d, V, a, q, _, es, _ = scaled_eig(P, torch.linalg.eigh(P.Hc))
    q, null = rounding_null(d, q, True)
    pos = ~null & (d > 0)
    free = (null | pos).all(-1) & (~null | (q == 0)).all(-1)
    y_free = torch.where(pos, -q / torch.where(pos, 2 * d, torch.ones_like(d)), a)
    # uv in the same units (a power of two: exact), then V^T uv
    Vt = V.transpose(-1, -2)
    w = fixed_sum(Vt * times_pow2(uv, -es).unsqueeze(-2))
    z = torch.where(null, a - w, torch.zeros_like(w))
    qn = torch.where(null, q, torch.zeros_like(q))  # p's part on the null space: N is orthogonal to it
    qq = fixed_sum(qn * qn)
    c = fixed_sum(qn * z) / torch.where(qq > 0, qq, torch.ones_like(qq))
    z = z - c.unsqueeze(-1) * qn
    y_proj = w + z
    return _to_u(V, y_free, es), free, _to_u(V, y_proj, es)


def _to_u(V: torch.Tensor, y: torch.Tensor, es: torch.Tensor) -> torch.Tensor:
    """``u = 2^es V y`` ``(N, m)``, summed in a fixed order."""
    from ._scale import times_pow2

    return times_pow2(fixed_sum(V * y.unsqueeze(-2)), es)


def _flat(P, u: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: the convexified rule's gradient vanishes at ``u`` (1e-10 of its terms, as
    ``_spectral``'s infeasible verdict): ``u`` minimises the rule over ``R^m``."""
    grad = 2 * torch.einsum("nij,nj->ni", P.Hc, u) + P.p
    gsz = 2 * torch.einsum("nij,nj->ni", P.Hc.abs(), u.abs()) + P.p.abs()
    return (grad.abs() <= 1e-10 * gsz.amax(-1, keepdim=True)).all(-1) & torch.isfinite(u).all(-1)


def _near(P, u: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: ``u`` is finite and, without bounds, within the trust ball of
    docs/solvers.md around ``u_t`` (``_scale.Scaled.trust_radius``): the violation minimiser
    without bounds is the closest one within it."""
    from ._scale import Scaled

    ok = torch.isfinite(u).all(-1)
    if P.kind == "none":
        ok = ok & (torch.linalg.vector_norm(u - P.u_nom, dim=-1) <= Scaled(P).trust_radius())
    return ok


def closest_minimiser(P, uv: torch.Tensor, mask: torch.Tensor):
    """``(u (N, m), ok (N,))``: the violation minimiser closest to ``u_t`` over ``U`` and the
    rows, for the agents ``mask`` of ``P`` whose certified minimiser of the convexified rule is
    ``uv (N, m)``: the rule's closest minimiser over ``R^m`` (its gradient vanishing there)
    where it lies in ``U`` and meets the rows (it then minimises the rule over the smaller set,
    and no point of it is closer), else the projection of ``u_t`` onto ``uv + N`` where that
    does (module docstring). Either counts only where its violation is at most ``uv``'s plus
    1e-13 of the rule's terms there (rounding), ``U`` and the rows hold to the certificate's
    tolerance; ``u = uv`` elsewhere."""
    from ._certify import primal_ok, term_sizes
    from ._scale import Scaled
    from ._violation import CERT_TOL, violation_of

    u = uv.clone()
    ok = torch.zeros_like(mask)
    idx = mask.nonzero().squeeze(-1)
    if idx.numel() == 0:
        return u, ok
    Pi = P.subset(idx)
    ui = uv[idx]
    u_free, free, u_proj = _candidates(Pi, ui)
    sz = Scaled(Pi, translate=False)
    vv, tv = violation_of(Pi, ui), term_sizes(sz.conic, sz.to_e(ui))[:, 0]
    done = torch.zeros_like(free)
    for cand, allowed in ((u_free, free & _flat(Pi, u_free)), (u_proj, torch.ones_like(free))):
        # the rounding of either value: 1e-13 of the larger of their terms
        tc = torch.maximum(tv, term_sizes(sz.conic, sz.to_e(cand))[:, 0])
        good = ~done & allowed & _near(Pi, cand) & primal_ok(Pi, cand, CERT_TOL, skip_rule=True) \
            & (violation_of(Pi, cand) <= vv + 1e-13 * tc)
        ui = torch.where(good.unsqueeze(-1), cand, ui)
        done = done | good
    u[idx], ok[idx] = ui, done
    return u, ok


def free_minimiser(P, mask: torch.Tensor, tol: float):
    """``(u (N, m), ok (N,))``: for the agents ``mask`` of ``P`` that no stage certified, the
    rule's closest minimiser over ``R^m`` (:func:`_candidates`) where its gradient vanishes
    there, it lies in ``U`` (without bounds: in the trust ball) and meets the rows, and the rule's value there exceeds ``tol`` and
    its rounding: the least value over ``R^m`` bounds the one over the smaller set, so the
    agent is infeasible and this is its closest violation minimiser (a rank-one rule in a large
    ball left the interior point's violation problem, whose minimisers form a plane,
    uncertified: the safe input). ``u = u_t`` elsewhere."""
    from ._certify import primal_ok
    from ._violation import CERT_TOL

    u = P.u_nom.clone()
    ok = torch.zeros_like(mask)
    idx = mask.nonzero().squeeze(-1)
    if idx.numel() == 0:
        return u, ok
    Pi = P.subset(idx)
    uf, free, _ = _candidates(Pi, Pi.u_nom)
    good = free & _flat(Pi, uf) & _near(Pi, uf) & primal_ok(Pi, uf, CERT_TOL, skip_rule=True) \
        & ~(Pi.rule(uf, convex=True) <= tol) & ~primal_ok(Pi, uf, CERT_TOL)
    u[idx], ok[idx] = torch.where(good.unsqueeze(-1), uf, Pi.u_nom), good
    return u, ok


def closest_answers(P, uv: torch.Tensor, u_inf: torch.Tensor, inf_ok: torch.Tensor, left: torch.Tensor, tol: float):
    """``(u_inf, inf_ok)`` of the general solver's violation stage for agents ``P``: the
    infeasible answers ``u_inf (N, m)`` of the agents ``inf_ok`` (certified stage-1 minimiser
    ``uv (N, m)``) replaced by :func:`closest_minimiser`'s where it finds one, and the agents
    ``left`` ((N,) bool: neither verdict certified) that :func:`free_minimiser` shows
    infeasible added with its answer."""
    uc, okc = closest_minimiser(P, uv, inf_ok)
    u_inf = torch.where(okc.unsqueeze(-1), uc, u_inf)
    if bool(left.any()):
        uf, okf = free_minimiser(P, left, tol)
        u_inf, inf_ok = torch.where(okf.unsqueeze(-1), uf, u_inf), inf_ok | okf
    return u_inf, inf_ok
