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

from ._common import Problem
from ._scale import binary_exponent as _exp
from ._scale import times_pow2 as _ld

__all__ = ["solve_unbounded", "smallest_feasible", "smallest_feasible_newton", "verify", "exact_indefinite", "original_problem", "relaxed", "scaled_eig",
           "fixed_sum"]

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


def _sum(x: torch.Tensor) -> torch.Tensor:
    """Sum over the last axis in a fixed order (an agent's answer must not depend on its batch:
    torch's reductions may group the terms differently for another batch size)."""
    acc = x[..., 0]
    for i in range(1, x.shape[-1]):
        acc = acc + x[..., i]
    return acc


fixed_sum = _sum


def original_problem(P: Problem) -> Problem:
    """``P`` with its rule as given (``Hc = H``): the problem the certificates check."""
    return dataclasses.replace(P, Hc=P.H)


def relaxed(P: Problem) -> Problem:
    """The original rule alone: ``P`` without ``U`` and the extra rows."""
    return dataclasses.replace(P, Hc=P.H, kind="none", lo=None, hi=None, r=None, A=None, b=None)


def scaled_eig(P: Problem, eig=None):
    """Eigen-data of every agent's rule in units where every coefficient is at most 1 (powers
    of two: exact): lengths by ``2^es ~ max(|u_t|, |p|/|H|, sqrt(|s|/|H|))``, the rule by
    ``2^ec`` ~ its largest coefficient. ``eig``: ``(d, V)`` to use instead of ``eigh(P.H)``.
    Returns ``(d, V, a, q, s, es, ec)``."""
    d, V = torch.linalg.eigh(P.H) if eig is None else eig
    # products summed in a fixed order, not einsum (see _sum)
    Vt = V.transpose(-1, -2)
    a = _sum(Vt * P.u_nom.unsqueeze(-2))
    q = _sum(Vt * P.p.unsqueeze(-2))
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


def _y_den(rho, d, a, q):
    """``(y(lam), 1 + lam d)`` (scaled units, ``(N, m)`` each) at ``lam |d_0| = rho / (1 +
    rho)``: then ``1 + lam d_0 = 1 / (1 + rho)`` and every ``1 + lam d_i`` come without
    cancellation, however close the multiplier is to the end of its interval."""
    mu, nu = rho / (1 + rho), 1 / (1 + rho)
    dn = -d[:, 0]  # |d_0|
    lam = mu / dn
    den = nu.unsqueeze(-1) + mu.unsqueeze(-1) * (d - d[:, :1]) / dn.unsqueeze(-1)  # 1 + lam d_i > 0
    return (a - 0.5 * lam.unsqueeze(-1) * q) / den, den


def _y_of(rho, d, a, q):
    """``y(lam)`` of :func:`_y_den`."""
    return _y_den(rho, d, a, q)[0]


def _g(y, d, q, s):
    return _sum(d * y * y) + _sum(q * y) + s


def _g_at(rho, d, a, q, s):
    """The rule's value at ``y(rho)``, ``(N,)``."""
    return _g(_y_of(rho, d, a, q), d, q, s)


def smallest_feasible(g_at, args, *, exp_lo: int, exp_hi: int, bisections: int) -> torch.Tensor:
    """Per agent, the smallest ``t`` in ``[2^exp_lo, 2^exp_hi]`` with ``g_at(t, *args) <= 0``
    (``g_at`` decreasing in ``t``; ``2^exp_hi`` where none): the binary exponent by bisection
    (powers of two, exact), then ``t`` within its octave by ``bisections`` halvings. ``args[0]``
    fixes the batch ``(N, ...)``, dtype and device. Only ``+, *, /`` (correctly rounded in
    every code path), so an agent's answer does not depend on its batch. Returns ``(N,)``."""
    ref = args[0]
    one = torch.ones(ref.shape[0], dtype=ref.dtype, device=ref.device)
    klo = torch.full_like(one, float(exp_lo))
    khi = torch.full_like(one, float(exp_hi))
    while bool((khi - klo > 1).any()):
        kmid = torch.floor(0.5 * (klo + khi))
        ok = g_at(torch.ldexp(one, kmid), *args) <= 0
        khi, klo = torch.where(ok, kmid, khi), torch.where(ok, klo, kmid)
    lo, hi = torch.ldexp(one, klo), torch.ldexp(one, khi)
    for _ in range(bisections):
        mid = 0.5 * (lo + hi)
        ok = g_at(mid, *args) <= 0
        hi, lo = torch.where(ok, mid, hi), torch.where(ok, lo, mid)
    return hi


def _g_and_slope(rho, d, a, q, s):
    """The rule's value at ``y(rho)`` (the same numbers as :func:`_g_at`) and its derivative
    in ``rho``: ``dphi/dlam = -sum_i grad_i^2 / (2 (1 + lam d_i))`` times ``dlam/drho = 1 /
    (|d_0| (1 + rho)^2)``, a sum of non-negative terms (no cancellation). Each ``(N,)``."""
    y, den = _y_den(rho, d, a, q)
    dn = -d[:, 0]
    grad = 2 * d * y + q
    slope = -_sum(grad * grad / den) / (2 * dn * (1 + rho) * (1 + rho))
    dyy, qy = d * y * y, q * y  # the terms of g (|d| y y = |d y y|: a sign is exact)
    return _sum(dyy) + _sum(qy) + s, slope, _sum(dyy.abs()) + _sum(qy.abs()) + s.abs()


_SPACINGS = (128, 16, 1)  # exponent spacings of the bracket's grids (each divides the one before)
_GRID_ROWS = 2**16  # rows of one grid evaluation (agents times exponents): chunks bound the memory


def _values_at(g_at, args, k: torch.Tensor) -> torch.Tensor:
    """``g_at(2^k[i, j], *args[i])``: ``k: (N, K)`` exponents -> ``(N, K)``; each agent's rows
    repeated ``K`` times (``g_at`` works row by row: the same numbers as one call per
    exponent), in chunks of at most :data:`_GRID_ROWS` rows."""
    N, K = k.shape
    per = max(1, _GRID_ROWS // K)
    out = []
    for i in range(0, N, per):
        sl = slice(i, min(N, i + per))
        kk = k[sl]
        rep = [a[sl].repeat_interleave(K, 0) for a in args]
        out.append(g_at(torch.ldexp(torch.ones_like(kk), kk).reshape(-1), *rep).reshape(kk.shape))
    return torch.cat(out, 0) if len(out) > 1 else out[0]


def _exponent_bracket(g_at, args, one, exp_lo: int, exp_hi: int):
    """Per agent, ``2^k`` infeasible and ``2^(k+1)`` feasible, ``k`` in ``[exp_lo, exp_hi)``
    (``k + 1`` the smallest exponent found feasible), with the rule's values at both ends; where
    ``2^exp_lo`` is feasible, ``lo = 2^exp_lo`` with its value (``<= 0``), where none is,
    ``hi = 2^exp_hi`` with its value (``> 0``). Found on grids of exponents: every
    ``_SPACINGS[0]``-th one, then every ``_SPACINGS[1]``-th in the interval where the first
    feasible lies, and so on to every one: three batched evaluations (34 points per agent) in
    place of the ~11 in sequence of a bisection of the exponent (the same bracket where
    ``g(2^k)`` decreases with ``k``, which it does up to the rounding of ``g`` at its root).
    Exponents are exact powers of two and only an agent's own values decide: no dependence on
    the batch. Returns ``(lo, hi, f_lo, f_hi)``, each ``(N,)``."""
    N = one.shape[0]
    rows = torch.arange(N, device=one.device)
    coarse = torch.tensor(list(range(exp_lo, exp_hi, _SPACINGS[0])) + [exp_hi], dtype=one.dtype, device=one.device)
    pts, v = coarse.expand(N, -1), _values_at(g_at, args, coarse.expand(N, -1))
    base = bval = None  # the last point before the first feasible one (infeasible) and its value
    low = None
    for level, step in enumerate(_SPACINGS):
        if level:
            width = _SPACINGS[level - 1] // step
            pts = torch.minimum(base.unsqueeze(1) + step * torch.arange(1, width + 1, dtype=one.dtype,
                                                                        device=one.device), top.unsqueeze(1))
            v = _values_at(g_at, args, pts)
        ff = v <= 0
        i = torch.where(ff.any(1), ff.to(torch.int8).argmax(1), torch.full_like(rows, pts.shape[1] - 1))
        prev = (i - 1).clamp(min=0)
        if level == 0:
            low = i == 0  # 2^exp_lo itself feasible
            base, bval = pts[rows, prev], v[rows, prev]
        else:
            base, bval = torch.where(i > 0, pts[rows, prev], base), torch.where(i > 0, v[rows, prev], bval)
        top, tval = pts[rows, i], v[rows, i]
    klo = torch.where(low, coarse[0].expand(N), base)
    flo = torch.where(low, tval, bval)
    khi = torch.where(low, klo + 1, top)
    return torch.ldexp(one, klo), torch.ldexp(one, khi), flo, torch.where(low, flo, tval)


def _adjacent(lo: torch.Tensor, hi: torch.Tensor) -> torch.Tensor:
    """``lo`` and ``hi`` are adjacent doubles (or equal): their midpoint rounds to one of them."""
    mid = 0.5 * (lo + hi)
    return (mid == lo) | (mid == hi)


def smallest_feasible_newton(g_at, g_slope, args, *, exp_lo: int, exp_hi: int, max_steps: int,
                             stop: float = 2.0**-48) -> torch.Tensor:
    """:func:`smallest_feasible` (the same answer: the smallest double ``t`` with ``g_at(t,
    *args) <= 0``, up to the rounding of ``g`` near its root), with Newton steps
    within the octave instead of bisections: the exponent is bracketed (two batched
    evaluations on a grid, :func:`_exponent_bracket`), then Newton on the bracket ``[lo, hi]`` (``g(lo) > 0 >= g(hi)``), each step at least an
    ulp and a quarter of ``stop`` times g's size over its slope towards the root (so that the other end
    closes in once Newton has converged, where g is rounding noise), a
    bisection where it leaves the bracket, where the step did not halve in two steps (rounding
    noise in ``g`` near its root, a kink), in the last 8 ulps and after ``max_steps``, until
    ``lo`` and ``hi`` are adjacent doubles or a feasible point's ``g`` is within its rounding
    (``stop`` times the size of its terms) of 0. ``g_slope(t, *args)``: ``(g, dg/dt, size of
    g's terms)``, with ``g`` the same numbers as ``g_at`` (:func:`_g_and_slope`). (Measured
    against the bisection on the indefinite rules: answers within 1e-14 relative, 4-6 Newton
    steps on the unicycles' rules; the eigenbasis solve of a convexified rule keeps the
    bisection: its far feasible sets, ``|y| ~ 1e15``, are certified only at the bisection's
    last-bit root.)
    Only ``+, *, /`` and an agent's own values decide its steps (an agent whose bracket is
    closed is frozen), so its answer does not depend on its batch. Returns ``(N,)``."""
    one = torch.ones(args[0].shape[0], dtype=args[0].dtype, device=args[0].device)
    lo, hi, flo, fhi = _exponent_bracket(g_at, args, one, exp_lo, exp_hi)
    low_ok = flo <= 0  # 2^exp_lo feasible: 2^exp_lo, as the bisection gives
    hi = torch.where(low_ok, lo, hi)
    done = low_ok | ~(fhi <= 0) | _adjacent(lo, hi)  # ~(fhi <= 0): none feasible, 2^exp_hi
    t = (lo * fhi - hi * flo) / (fhi - flo)  # the first point: false position
    # (every later point lies strictly inside its agent's bracket: Newton's where it does, else
    # the midpoint of a bracket that is not closed)
    t = torch.where(torch.isfinite(t) & (t > lo) & (t < hi), t, 0.5 * (lo + hi))
    steps = [hi - lo] * 2  # the last two step lengths
    for it in range(4 * max_steps):
        if bool(done.all()):
            break
        f, fp, size = g_slope(t, *args)
        feas, live = f <= 0, ~done
        ok, no = feas & live, live & ~feas
        hi, lo = torch.where(ok, t, hi), torch.where(no, t, lo)
        mid = 0.5 * (lo + hi)
        # closed (adjacent doubles: the midpoint rounds to an end), or a feasible point whose
        # value is within the rounding of g of 0 (the root is then within that rounding over
        # the slope of it: bisecting on would be choosing between doubles whose g differ by
        # rounding only)
        done = done | (mid == lo) | (mid == hi) | ok & (f >= -stop * size)
        tiny = hi * 2.0**-52
        # Newton, at least an ulp, and a quarter of the stopping band (g's rounding) over its
        # slope, towards the root: past it once Newton has converged, into the band where g
        # rounds to about 0 (with a push wider than the band, 2^-50 for a band of 2^-52, the
        # steps jumped over it: 9 steps on the benchmark's 512 unicycles instead of 7)
        push = torch.maximum(tiny, (0.25 * stop) * size / fp.abs())
        push = torch.where(torch.isfinite(push), push, tiny)
        nt = t - f / fp
        nt = torch.where(ok, torch.minimum(nt, t - push), torch.maximum(nt, t + push))
        step = (nt - t).abs()
        if it >= max_steps:
            bisect = torch.ones_like(done)
        else:
            bisect = ~torch.isfinite(nt) | (nt <= lo) | (nt >= hi) | (hi - lo <= 8 * tiny)
            if it >= 2:  # slow: the step did not halve in two steps
                bisect = bisect | (step > 0.5 * steps[0])
        t = torch.where(bisect, mid, nt)
        steps = [steps[1], torch.where(bisect, 0.5 * (hi - lo), step)]
    return hi


def solve_unbounded(P: Problem):
    """The global minimiser of ``|u - u_t|^2`` s.t. the original rule, over all of ``R^m``,
    for agents of ``P`` whose ``H`` has a negative eigenvalue.

    Returns
    -------
    u : torch.Tensor, shape (N, m)
    hard : torch.Tensor of bool, shape (N,)
        The hard case (completed along the eigenvector of the most negative eigenvalue).
    """
    d, V, a, q, s, es, _ = scaled_eig(P)
    inactive = _g(a, d, q, s) <= 0
    # rho = lam |d_0| / (1 - lam |d_0|) in (0, inf): its binary exponent by bisection (powers
    # of two, exact), then rho itself within its octave by Newton; only +, *, / (correctly
    # rounded in every code path: transcendental functions may round differently in torch's
    # vectorised and scalar loops, i.e. for another batch size)
    hi = smallest_feasible_newton(_g_at, _g_and_slope, (d, a, q, s), exp_lo=_EXP_LO, exp_hi=_EXP_HI,
                                  max_steps=_BISECTIONS, stop=_STOP)
    y = _y_of(hi, d, a, q)
    gy = _g(y, d, q, s)
    hard = (gy > 0) & ~inactive
    if bool(hard.any()):
        # g(y + tau e_0) = gy + b tau + d_0 tau^2 = 0 with d_0 < 0 < gy: two real roots
        d0 = d[:, 0]
        b = 2 * d0 * y[:, 0] + q[:, 0]
        root = torch.sqrt(b * b - 4 * d0 * gy.clamp(min=0))
        qq = -0.5 * (b + torch.where(b >= 0, root, -root))
        t1 = qq / d0
        t2 = gy / torch.where(qq != 0, qq, torch.ones_like(qq))
        cost = lambda t: t * (t + 2 * (y[:, 0] - a[:, 0]))  # noqa: E731  (objective change)
        tau = torch.where(cost(t1) <= cost(t2), t1, t2)
        y = y.clone()
        y[:, 0] = torch.where(hard, y[:, 0] + tau, y[:, 0])
    y = torch.where(inactive.unsqueeze(-1), a, y)
    u = _ld(_sum(V * y.unsqueeze(-2)), es)
    u = torch.where(inactive.unsqueeze(-1), P.u_nom, u)
    return u, hard


def verify(P: Problem, u: torch.Tensor, tol: float) -> torch.Tensor:
    """``(N,)`` bool: ``u`` is the certified global minimiser of the original rule over
    ``R^m``: the KKT certificate of the rule as given (relative ``tol``: the rule's value,
    ``lam >= 0``, stationarity, complementarity) and the second-order condition
    ``I + lam H >= 0`` (its least eigenvalue ``1 + lam d_0 >= -1e-9 (1 + lam |d|_max)``), with
    ``lam`` fitted from stationarity ``2 (u - u_t) + lam grad g(u) = 0`` by least squares."""
    from ._certify import certificate

    R = relaxed(P)
    ok, _ = certificate(R, u, tol)
    grad = 2 * torch.einsum("nij,nj->ni", P.H, u) + P.p
    r = 2 * (u - P.u_nom)
    gg = (grad * grad).sum(-1)
    lam = torch.where(gg > 0, -(r * grad).sum(-1) / torch.where(gg > 0, gg, torch.ones_like(gg)),
                      torch.zeros_like(gg)).clamp(min=0)
    d = torch.linalg.eigvalsh(P.H)
    second = 1 + lam * d[:, 0] >= -_SECOND_ORDER_TOL * (1 + lam * d.abs().amax(-1))
    return ok & second & torch.isfinite(u).all(-1)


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
