"""Adaptive ``sigma2_i``: per agent and step, the certificate gain closest to its design value
that makes the agent's own rule feasible (``RuleOptions(sigma2_range=(lo, hi))``).

``phi2_i = phi1_i' + sigma2_i phi1_i`` with ``phi1_i = V_i' + sigma1_i V_i``, so at a fixed input
``phi2_i`` (and agent ``i``'s rule row ``l_i``) is affine in ``sigma2_i`` with slope ``phi1_i``:
``p_i`` moves by ``L_g V_i`` and ``s_i`` by ``L_f V_i + sigma1_i V_i`` per unit of ``sigma2_i``
(:func:`netalt.cclf.q_c`).  The capability ``m_i(sigma2) = min_{u in U_i} l_i(u; sigma2)`` is a
minimum of affine functions, hence concave in ``sigma2``: where the design value ``sigma2_i^0``
is infeasible (``m_i > 0``), the feasible ``sigma2`` in ``[lo, hi]`` form ``[lo, a] U [b, hi]``
(either part may be empty).  An agent behind its schedule (``phi1_i > 0``) is helped by a smaller
``sigma2``, one arriving fast (``phi1_i < 0``) by a larger one.

Choice per agent: ``sigma2_i^0`` (clamped into ``[lo, hi]``) where its rule is feasible;
otherwise the feasible value nearest to it, found by bisection on each side, with a margin
(``m_i <= 0.01 m_i(endpoint)``) so that the rule's feasible set is not a single point; where no
value in ``[lo, hi]`` is feasible, the endpoint with the smaller ``m_i`` (the least deficit).
Each agent keeps its own CCLF guarantee with rate ``lo``: ``phi1' <= -sigma2(t) phi1`` with
``sigma2(t) >= lo > 0`` still drives ``phi1`` below 0 (comparison lemma).
"""
from __future__ import annotations

import torch

from .capability import capability, shifted_rows
from .qp import InputBounds
from .rule import RuleRows
from .terms import LieTerms

__all__ = ["adapt_sigma2", "SIGMA2_MARGIN"]

#: The chosen ``sigma2`` has ``m_i <= SIGMA2_MARGIN * m_i(endpoint)`` (endpoint: the feasible end of
#: the range on that side), so that the rule's feasible set keeps some room for the solver.
SIGMA2_MARGIN = 0.01

_ITERS = 50


def _rows_at(rows: RuleRows, dp: torch.Tensor, ds: torch.Tensor, delta: torch.Tensor) -> RuleRows:
    """``rows`` with ``sigma2`` moved by ``delta: (B, n)`` (exact: the rows are affine in it)."""
    return RuleRows(H=rows.H, p=rows.p + delta.unsqueeze(-1) * dp, s=rows.s + delta * ds, r=rows.r)


def _cap(rows, dp, ds, delta, target, bounds, c, tol):
    r = _rows_at(rows, dp, ds, delta)
    if c is not None:
        r = shifted_rows(r, c)
    m, _ = capability(r, target, bounds=bounds, tol=tol, convex=True)  # the convexified rule, as before
    return m


def _nearest_feasible(rows, dp, ds, s0, end, m_end, target, bounds, c, tol):
    """Bisection between the infeasible ``s0`` and the feasible ``end`` (both ``(B, n)``) for the
    value nearest ``s0`` with ``m <= SIGMA2_MARGIN * m_end``; returns it (on the feasible side)."""
    good, bad = end.clone(), s0.clone()
    goal = SIGMA2_MARGIN * m_end
    for _ in range(_ITERS):
        mid = 0.5 * (good + bad)
        ok = _cap(rows, dp, ds, mid - s0, target, bounds, c, tol) <= goal
        good, bad = torch.where(ok, mid, good), torch.where(ok, bad, mid)
    return good


def adapt_sigma2(rows: RuleRows, terms: LieTerms, sigma1: torch.Tensor, sigma2: torch.Tensor, *,
                 lo: float, hi: float, target: torch.Tensor, bounds: InputBounds,
                 shift: torch.Tensor | None = None, tol: float = 1e-9) -> torch.Tensor:
    """Every agent's ``sigma2`` for this step (see the module docstring).

    Parameters
    ----------
    rows : RuleRows at the design gains (``sigma2``), in ``u``; ``H: (B, n, m, m)``
    terms : LieTerms at the state (``LgV: (B, n, m)``, ``LfV, V: (B, n)``)
    sigma1, sigma2 : (B, n) the certificate's gains
    lo, hi : float, ``0 < lo <= hi``, keyword-only
    target : (B, n, m) the input the QP tracks (ties of the capability's minimiser only)
    bounds : InputBounds
    shift : (B, n, m), optional: ``U`` bounds ``u + shift`` (``bounds_on="command"``)
    tol : float

    Returns
    -------
    sigma2 : (B, n), in ``[lo, hi]``
    """
    with torch.no_grad():
        s_in = sigma2.detach()
        s0 = s_in.clamp(min=lo, max=hi)
        B, n, m = terms.LgV.shape
        dp = terms.LgV.detach()
        ds = (terms.LfV + sigma1 * terms.V).detach()
        rows = RuleRows(H=rows.H.detach(), p=rows.p.detach(), s=rows.s.detach(), r=rows.r)
        m0 = _cap(rows, dp, ds, s0 - s_in, target.detach(), bounds, shift, tol)
        bad = (m0 > 0).reshape(-1)
        if not bool(bad.any()):
            return s0.to(sigma2.dtype)
        # Only the infeasible agents, as one scenario of k agents (bounds are per agent or shared).
        idx = bad.nonzero().squeeze(-1)
        sub = _flat(idx, rows.H, rows.p, rows.s, dp, ds, s_in, s0, target, shift)
        out = s0.reshape(-1).clone()
        out[idx] = _choose(*sub, lo=lo, hi=hi, bounds=_sub_bounds(bounds, idx, B * n, m), tol=tol).reshape(-1)
    return out.reshape(B, n).to(sigma2.dtype)


def _flat(idx, H, p, s, dp, ds, s_in, s0, target, shift):
    """The agents ``idx`` (flat ids) of every ``(B, n, ...)`` tensor, as ``(1, k, ...)``."""
    def sel(t):
        return None if t is None else t.detach().reshape(-1, *t.shape[2:])[idx].unsqueeze(0)

    rows = RuleRows(H=sel(H), p=sel(p), s=sel(s), r=torch.zeros(0, dtype=p.dtype))
    return rows, sel(dp), sel(ds), sel(s_in), sel(s0), sel(target), sel(shift)


def _sub_bounds(bounds: InputBounds, idx: torch.Tensor, N: int, m: int) -> InputBounds:
    """``bounds`` (broadcast to the ``N`` flat agents, as the QP layer does) for the agents ``idx``."""
    if bounds.kind == "norm":
        r = torch.as_tensor(bounds.radius, dtype=torch.float64).reshape(-1)
        return InputBounds("norm", radius=r.expand(N)[idx] if r.numel() > 1 else bounds.radius)
    if bounds.kind == "box":
        lo = torch.as_tensor(bounds.lower, dtype=torch.float64)
        hi = torch.as_tensor(bounds.upper, dtype=torch.float64)
        if lo.numel() > m or hi.numel() > m:
            return InputBounds("box", lower=lo.expand(N, m)[idx], upper=hi.expand(N, m)[idx])
    return bounds


def _choose(rows, dp, ds, s_in, s0, target, shift, *, lo, hi, bounds, tol):
    """The choice of the module docstring for agents whose rule is infeasible at ``s0`` (all ``(1, k)``)."""
    args = (target, bounds, shift, tol)
    base = _rows_at(rows, dp, ds, s0 - s_in)
    m_lo = _cap(base, dp, ds, lo - s0, *args)
    m_hi = _cap(base, dp, ds, hi - s0, *args)
    lo_t, hi_t = torch.full_like(s0, lo), torch.full_like(s0, hi)
    a = torch.where(m_lo <= 0, _nearest_feasible(base, dp, ds, s0, lo_t, m_lo, *args), lo_t)
    b = torch.where(m_hi <= 0, _nearest_feasible(base, dp, ds, s0, hi_t, m_hi, *args), hi_t)
    take_a = (m_lo <= 0) & ((m_hi > 0) | ((s0 - a) <= (b - s0)))
    take_b = (m_hi <= 0) & ~take_a
    # No feasible value in [lo, hi]: m is concave, so its least value is at an endpoint.
    least = torch.where(m_lo <= m_hi, lo_t, hi_t)
    return torch.where(take_a, a, torch.where(take_b, b, least))
