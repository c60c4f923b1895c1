"""Exact solve of the ORIGINAL one-row rule with an indefinite ``H`` (internal).

``min |u - u_t|^2  s.t.  g(u) = u^T H u + p.u + s <= 0`` with ``H`` indefinite is a
generalised trust-region subproblem. By the S-lemma (the objective is strictly convex and
``g`` takes negative values, since ``H`` has a negative eigenvalue) a point is its global
minimiser iff it satisfies KKT with ``lam >= 0`` and ``I + lam H`` positive semidefinite:
``f(v) >= f(v) + lam g(v) = L(v) >= L(u) = f(u)`` for every feasible ``v``, because the
Lagrangian ``L`` is then a convex quadratic whose gradient vanishes at ``u``.

Per agent, in the eigenbasis ``H = V diag(d) V^T`` (``d`` ascending, ``d_0 < 0``):
``y(lam) = (a - lam q / 2) / (1 + lam d)`` with ``a = V^T u_t``, ``q = V^T p``, on
``0 <= lam < 1/|d_0|`` (where ``I + lam H`` is PD). ``phi(lam) = g(y(lam))`` decreases
(``phi' = -grad^T (I + lam H)^{-1} grad / 2``), so its root is found for all agents at once
by a bracketed search (:func:`smallest_feasible_newton`). The multiplier is parametrised by ``rho``: ``lam |d_0| = rho / (1 + rho)``,
so that ``1 + lam d_0 = 1 / (1 + rho)`` is computed without cancellation however close the
root is to the end of the interval (``rho`` up to 2^60); ``rho``'s binary exponent is bisected
first, then ``rho`` is found within its octave by safeguarded Newton steps (``phi`` in ``rho`` is
a sum of ratios of polynomials of degree two and one, its slope a sum of terms of one sign). When ``phi`` stays positive up to the end (the hard case:
``a - lam q/2`` has no component on ``d_0``'s eigenvector there) the answer is ``y`` at the end
plus the step along that eigenvector that makes ``g = 0`` (either root is optimal; the one
with the smaller objective is taken, which also settles the near-hard case).

This solves the rule without ``U`` and the extra rows; where the answer lies in ``U`` and
meets the rows, it is the optimum of the whole problem (it is optimal for a relaxation and
feasible). :func:`verify` checks every answer independently of how it was found: the KKT
certificate of the original rule (``_certify.certificate`` on the problem with ``H`` as given),
and the second-order condition ``1 + lam d_0 >= 0`` with ``lam`` fitted from stationarity.
"""
from __future__ import annotations

import dataclasses

import torch

from ._common import Problem, fixed_sum, mv
from ._minimisers import rounding_null
from ._scale import binary_exponent as _exp
from ._search import HALF, ONE, TWO, smallest_feasible, smallest_feasible_newton
from ._scale import times_pow2 as _ld

__all__ = ["solve_unbounded", "smallest_feasible", "smallest_feasible_newton", "verify", "exact_indefinite", "original_problem", "relaxed", "scaled_eig",
           "fixed_sum", "eigenbasis_answer", "second_order"]

_EXP_LO = -1000  # lam |d_0| = 1e-301: below this the answer is u_t to the last bit
_EXP_HI = 60  # 1 + lam d_0 = 9e-19: beyond float64's resolution of the interval's end
_BISECTIONS = 56  # within an octave: rho to 2^-56 relative
_SECOND_ORDER_TOL = 1e-9
#: Newton stops at a feasible point whose rule value is within ``_STOP`` of the size of its
#: terms (an ulp): with ``2^-48`` the value left (-6e-12 against terms of 4e3) failed the
#: certificate's complementarity against a tiny objective (``|u - u_t| ~ 1e-4``) for 2 of the
#: 467 indefinite rules of one step of the benchmark's 512 unicycles, which then fell back to
#: the convexified rule (and its bisection)
_STOP = 2.0**-52
_PSD_EXP_HI = 500  # a PSD rule's multiplier (scaled units) up to 2^500
_PSD_STOP = 2.0**-48  # and Newton's stopping band there
_PD = 2.0**-20  # a PSD rule whose scaled eigenvalues are all at least this takes Newton


_sum = fixed_sum


def original_problem(P: Problem) -> Problem:
    """``P`` with its rule as given (``Hc = H``): the problem the certificates check."""
    return dataclasses.replace(P, Hc=P.H)


def relaxed(P: Problem) -> Problem:
    """The original rule alone: ``P`` without ``U`` and the extra rows."""
    return dataclasses.replace(P, Hc=P.H, kind="none", lo=None, hi=None, r=None, A=None, b=None)


def scaled_eig(P: Problem, eig=None, flat=None):
    """Eigen-data of every agent's rule in units where every coefficient is at most 1 (powers
    of two: exact): lengths by ``2^es ~ max(|u_t|, |p|/|H|, sqrt(|s|/|H|))``, the rule by
    ``2^ec`` ~ its largest coefficient. ``eig``: ``(d, V)`` to use instead of ``eigh(P.H)``.
    ``flat`` ((N,) bool): rows whose ``q = V^T p`` is zeroed on rounding-level eigenvalues where
    it is at the rounding level of the rotation (``_minimisers.rounding_null``). Returns ``(d, V, a, q,
    s, es, ec)``."""
    d, V = torch.linalg.eigh(P.H) if eig is None else eig
    # products summed in a fixed order, not einsum (see _sum)
    Vt = V.transpose(-1, -2)
    a = _sum(Vt * P.u_nom.unsqueeze(-2))
    q = _sum(Vt * P.p.unsqueeze(-2))
    if flat is not None:
        # an exactly rank-one rule with p in its range had q ~ eps |p| on its null space and a
        # certified "feasible" point 1e14 away along it (tests/test_qp_violation_closest.py); the
        # bound includes the eigenvectors' rounding towards the other eigenvalues (eps |H| / d_k:
        # with m eps max|q| alone, rounded rank-one/two rules at scales 1e-6 .. 1e6 had certified
        # "feasible" answers 3e10 .. 8e14 times the closest minimiser's distance away), see
        # _minimisers.rounding_null
        q = rounding_null(d, q, flat)[0]
    hmax = d.abs().amax(-1)
    pos = hmax > 0
    hm = torch.where(pos, hmax, torch.ones_like(hmax))
    ell = torch.maximum(a.abs().amax(-1), torch.where(pos, q.abs().amax(-1) / hm, torch.zeros_like(hm)))
    ell = torch.maximum(ell, torch.where(pos, torch.sqrt(P.s.abs() / hm), torch.zeros_like(hm)))
    es = torch.where(ell > 0, _exp(ell), torch.zeros_like(ell, dtype=torch.long))
    d1, q1, a1 = _ld(d, 2 * es), _ld(q, es), _ld(a, -es)
    ec = torch.maximum(torch.maximum(_exp(d1.abs().amax(-1)), _exp(q1.abs().amax(-1))), _exp(P.s.abs()))
    ec = torch.where(ec < -50000, torch.zeros_like(ec), ec)
    return _ld(d1, -ec), V, a1, _ld(q1, -ec), _ld(P.s, -ec), es, ec


def _y_den(rho, d, a, q, ind=True, dn=None, dc=None):
    """``(y, 1 + lam d, f)`` (scaled units; ``y`` and ``1 + lam d`` ``(..., m)``, ``f``
    ``(...)``: ``dg/dt = -sum_i grad_i^2 / (1 + lam d_i) / f``) at the search variable ``t =
    rho`` (``(N,)``, or ``(N, K)`` with the rows' data ``(N, 1, ...)``: the same numbers).
    Rows ``ind`` (``True``: all): the original indefinite rule, ``lam |d_0| = rho / (1 + rho)``:
    then ``1 + lam d_0 = 1 / (1 + rho)`` and every ``1 + lam d_i`` come without cancellation,
    however close the multiplier is to the end of its interval. Other rows (``False``: all): a
    PSD rule (the convexified one of ``_spectral``), ``lam = t``. ``ind`` may be ``(N,)`` bool,
    with ``dn, dc`` of :func:`_mixed_constants`: each row its own parametrisation, with the
    numbers of a batch of its kind alone (``1 + (t (d - 0)) / 1`` is ``1 + t d`` to the last
    bit)."""
    if ind is False:
        den = rho.unsqueeze(-1) * d + ONE
        return (a - (rho * HALF).unsqueeze(-1) * q) / den, den, torch.full_like(rho, 2.0)
    t1 = rho + ONE  # (0-dim constants: see _search.HALF)
    if ind is True:
        mu, nu = rho / t1, ONE / t1
        dn, dc = -d[..., 0], d - d[..., :1]  # |d_0|, d - d_0
    else:
        mu, nu, t1 = torch.where(ind, rho / t1, rho), torch.where(ind, ONE / t1, ONE), torch.where(ind, t1, ONE)
    lam = mu / dn
    den = nu.unsqueeze(-1) + mu.unsqueeze(-1) * dc / dn.unsqueeze(-1)  # 1 + lam d_i > 0
    return (a - (lam * HALF).unsqueeze(-1) * q) / den, den, dn * TWO * t1 * t1


def _mixed_constants(d, ind):
    """``(dn, dc)`` of :func:`_y_den` for rows of both kinds: ``|d_0|`` and ``d - d_0`` on the
    indefinite rows ``ind``, 1 and ``d - 0`` on the others."""
    dn = torch.where(ind, -d[:, 0], 1.0)
    return dn, d - torch.where(ind.unsqueeze(-1), d[:, :1], 0.0)


def _y_of(rho, d, a, q, ind=True, dn=None, dc=None):
    """``y`` of :func:`_y_den`."""
    return _y_den(rho, d, a, q, ind, dn, dc)[0]


def _g(y, d, q, s):
    return _sum(d * y * y) + _sum(q * y) + s


def _g_at(rho, d, a, q, s, ind=True, dn=None, dc=None):
    """The rule's value at ``y(rho)`` (:func:`_y_den`), ``(N,)``."""
    return _g(_y_of(rho, d, a, q, ind, dn, dc), d, q, s)


def _g_and_slope(rho, d, a, q, s, ind=True, dn=None, dc=None):
    """The rule's value at ``y(rho)`` (the same numbers as :func:`_g_at`) and its derivative
    in ``rho``: ``dphi/dlam = -sum_i grad_i^2 / (2 (1 + lam d_i))`` times ``dlam/drho`` (``1 /
    (|d_0| (1 + rho)^2)`` for the indefinite rule), a sum of non-negative terms (no
    cancellation), and the size of g's terms. Each ``(N,)``."""
    y, den, f = _y_den(rho, d, a, q, ind, dn, dc)
    grad = d * TWO * y + q
    slope = -_sum(grad * grad / den) / f
    dyy, qy = d * y * y, q * y  # the terms of g (|d| y y = |d y y|: a sign is exact)
    return _sum(dyy) + _sum(qy) + s, slope, _sum(dyy.abs()) + _sum(qy.abs()) + s.abs()


def _g_at_psd(lam, d, a, q, s):
    """:func:`_g_at` of a PSD rule (``lam = t``: ``_spectral``'s convexified rule)."""
    return _g_at(lam, d, a, q, s, False)


def _g_and_slope_psd(lam, d, a, q, s):
    """:func:`_g_and_slope` of a PSD rule."""
    return _g_and_slope(lam, d, a, q, s, False)


def _multiplier(d, a, q, s, ind, live, newton, bisect):
    """Per agent ``live``, the smallest ``t`` with ``g(y(t)) <= 0`` (:func:`_y_den`'s
    parametrisation of row kind ``ind``): by ``newton`` (``smallest_feasible_newton``) on the
    indefinite rules (``t`` up to ``2^_EXP_HI``, stopping within ``_STOP``) and on the PSD ones
    whose scaled eigenvalues are all at least ``_PD`` (``2^_PSD_EXP_HI``, the default stop), by
    ``bisect`` (``smallest_feasible``) on the other PSD ones (a rank-deficient or nearly so
    ``H+`` whose feasible set lies 1e15 away is certified only at the bisection's last-bit
    root). 1 for the other agents. Each agent's own rule decides: no dependence on the batch."""
    t = torch.ones_like(s)
    kinds = torch.ones_like(live) if ind is True else torch.zeros_like(live) if ind is False else ind
    pd = d[:, 0] >= _PD
    for mask, by_newton in ((live & (kinds | pd), True), (live & ~kinds & ~pd, False)):
        idx = mask.nonzero().squeeze(-1)
        if not idx.numel():
            continue
        full = idx.numel() == s.numel()
        args = (d, a, q, s) if full else (d[idx], a[idx], q[idx], s[idx])
        k = kinds if full else kinds[idx]
        if not by_newton:
            val = bisect(_g_at_psd, args, exp_lo=_EXP_LO, exp_hi=_PSD_EXP_HI, bisections=_BISECTIONS)
        elif bool(k.all()):
            val = newton(_g_at, _g_and_slope, args, exp_lo=_EXP_LO, exp_hi=_EXP_HI, max_steps=_BISECTIONS, stop=_STOP)
        elif not bool(k.any()):
            val = newton(_g_at_psd, _g_and_slope_psd, args, exp_lo=_EXP_LO, exp_hi=_PSD_EXP_HI, max_steps=_BISECTIONS)
        else:  # both kinds in one search: each row its own end and stopping band
            ends = torch.where(k, _EXP_HI, _PSD_EXP_HI)
            stop = torch.full_like(args[3], _PSD_STOP).masked_fill(k, _STOP)
            val = newton(_g_at, _g_and_slope, args + (k,) + _mixed_constants(args[0], k), exp_lo=_EXP_LO,
                         exp_hi=ends, max_steps=_BISECTIONS, stop=stop)
        t = val if full else t.index_put((idx,), val)
    return t


def _hard_case(y, gy, d, a, q, hard):
    """``y`` completed along the eigenvector of ``d_0`` where ``hard`` (``g(y) = gy > 0`` at the
    end of the multiplier's interval): ``g(y + tau e_0) = gy + b tau + d_0 tau^2 = 0`` with
    ``d_0 < 0 < gy`` has two real roots (either is optimal; the one with the smaller
    objective is taken, which also settles the near-hard case)."""
    d0 = d[:, 0]
    b = 2 * d0 * y[:, 0] + q[:, 0]
    root = torch.sqrt(b * b - 4 * d0 * gy.clamp(min=0))
    qq = -0.5 * (b + torch.where(b >= 0, root, -root))
    t1 = qq / d0
    t2 = gy / torch.where(qq != 0, qq, torch.ones_like(qq))
    c0 = y[:, 0] - a[:, 0]
    tau = torch.where(t1 * (t1 + 2 * c0) <= t2 * (t2 + 2 * c0), t1, t2)  # the objective's change
    y = y.clone()
    y[:, 0] = torch.where(hard, y[:, 0] + tau, y[:, 0])
    return y


def eigenbasis_answer(P: Problem, ind, *, newton, bisect, eig=None, skip=None, flat=None):
    """Every agent's answer over ``R^m`` (no ``U``, no rows) in its rule's eigenbasis: rows
    ``ind`` (``True``: all; ``(N,)`` bool) the global minimiser of the original rule with an
    indefinite ``H`` (:func:`solve_unbounded`), the others the minimiser for a PSD rule
    (``eig``: its eigen-data, ``eigh(P.H)`` with the eigenvalues clipped at 0 for
    ``_spectral``'s convexified rule) or, where its value stays positive, the closest minimiser
    of the rule's value. ``newton``, ``bisect``: the searches (:func:`_multiplier`); agents
    ``skip`` ((N,) bool) are not searched (their answer is the caller's); ``flat``: see
    :func:`scaled_eig`.

    Returns ``(u (N, m), hard (N,), found (N,), inactive (N,))``: the hard case (completed
    along the eigenvector of the most negative eigenvalue), a root found (or ``u_t`` feasible
    in the eigenbasis: ``inactive``)."""
    d, V, a, q, s, es, _ = scaled_eig(P, eig, flat)
    inactive = _g(a, d, q, s) <= 0
    # rho = lam |d_0| / (1 - lam |d_0|) in (0, inf) (or lam itself for a PSD rule): its binary
    # exponent bracketed (powers of two, exact), then rho itself within its octave by Newton;
    # only +, *, / (correctly rounded in every code path: transcendental functions may round
    # differently in torch's vectorised and scalar loops, i.e. for another batch size)
    live = ~inactive if skip is None else ~inactive & ~skip
    t = _multiplier(d, a, q, s, ind, live, newton, bisect)
    kinds = ind if isinstance(ind, torch.Tensor) else bool(ind)
    y = _y_of(t, d, a, q, kinds, *(_mixed_constants(d, kinds) if isinstance(kinds, torch.Tensor) else ()))
    gy = _g(y, d, q, s)
    found = inactive | (gy <= 0)
    hard = (gy > 0) & live & (kinds if isinstance(kinds, torch.Tensor) else kinds)
    if bool(hard.any()):
        y = _hard_case(y, gy, d, a, q, hard)
    y = torch.where(inactive.unsqueeze(-1), a, y)
    if kinds is not True:  # a PSD rule without a root: y_i = -q_i / (2 d_i) on d_i > 0, a_i on its null space
        pos = d > 0
        yv = torch.where(pos, -q / torch.where(pos, 2 * d, torch.ones_like(d)), a)
        y = torch.where((found | kinds).unsqueeze(-1) if kinds is not False else found.unsqueeze(-1), y, yv)
    u = _ld(_sum(V * y.unsqueeze(-2)), es)
    u = torch.where(inactive.unsqueeze(-1), P.u_nom, u)
    return u, hard, found, inactive


def solve_unbounded(P: Problem):
    """The global minimiser of ``|u - u_t|^2`` s.t. the original rule, over all of ``R^m``,
    for agents of ``P`` whose ``H`` has a negative eigenvalue.

    Returns
    -------
    u : torch.Tensor, shape (N, m)
    hard : torch.Tensor of bool, shape (N,)
        The hard case (completed along the eigenvector of the most negative eigenvalue).
    """
    u, hard, _, _ = eigenbasis_answer(P, True, newton=smallest_feasible_newton, bisect=smallest_feasible)
    return u, hard


def verify(P: Problem, u: torch.Tensor, tol: float) -> torch.Tensor:
    """``(N,)`` bool: ``u`` is the certified global minimiser of the original rule over
    ``R^m``: the KKT certificate of the rule as given (relative ``tol``: the rule's value,
    ``lam >= 0``, stationarity, complementarity) and :func:`second_order`."""
    from ._certify import certificate

    ok, _ = certificate(relaxed(P), u, tol)
    return ok & second_order(P, u) & torch.isfinite(u).all(-1)


def second_order(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: the second-order condition of the original rule at ``u``, ``I + lam H >=
    0`` (its least eigenvalue ``1 + lam d_0 >= -1e-9 (1 + lam |d|_max)``), with ``lam`` fitted
    from stationarity ``2 (u - u_t) + lam grad g(u) = 0`` by least squares."""
    grad = 2 * mv(P.H, u) + P.p
    r = 2 * (u - P.u_nom)
    gg = (grad * grad).sum(-1)
    lam = torch.where(gg > 0, -(r * grad).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg)),
                      torch.zeros_like(gg)).clamp(min=0)
    d = torch.linalg.eigvalsh(P.H)
    return 1 + lam * d[:, 0] >= -_SECOND_ORDER_TOL * (1 + lam * d.abs().amax(-1))


def _in_set(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """``(N,)`` bool: ``u`` lies in ``U`` and meets the extra rows up to rounding (1e-12 of
    the size of their terms)."""
    ok = torch.isfinite(u).all(-1)
    if P.kind == "box":
        sc = 1e-12 * (u.abs() + P.lo.abs() + P.hi.abs())
        ok &= ((u >= P.lo - sc) & (u <= P.hi + sc)).all(-1)
    elif P.kind == "norm":
        ok &= torch.linalg.vector_norm(u, dim=-1) <= P.r * (1 + 1e-12)
    if P.k > 0:
        Au = torch.einsum("nkm,nm->nk", P.A, u)
        sz = torch.einsum("nkm,nm->nk", P.A.abs(), u.abs()) + P.b.abs()
        ok &= (Au - P.b <= 1e-12 * sz).all(-1)
    return ok


def exact_indefinite(P: Problem):
    """Answers of the original problem for agents of ``P`` with an indefinite ``H``, where
    they can be proven globally optimal: ``Proj_U(u_t)`` where it meets the original rule and
    the rows (it minimises the distance over U, hence over the smaller feasible set), else the
    verified unbounded GTRS answer where it lies in ``U`` and meets the rows.

    Returns ``(u (N, m), ok (N,))``; agents with ``ok = False`` are left to the convexified
    problem (``QPResult.convexified``).
    """
    from ._general import CERT_TOL

    u0 = P.project_U(P.u_nom)
    ok0 = (P.rule(u0, convex=False) <= 0) & _in_set(P, u0)
    u = u0.clone()
    ok = ok0.clone()
    idx = (~ok0).nonzero().squeeze(-1)
    if idx.numel():
        Pi = P.subset(idx)
        ug, _ = solve_unbounded(Pi)
        good = verify(Pi, ug, CERT_TOL) & _in_set(Pi, ug)
        u[idx] = torch.where(good.unsqueeze(-1), Pi.project_U(ug), u[idx])
        ok[idx] = good
    return u, ok
