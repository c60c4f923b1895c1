"""Safety first: the barrier rows are added to the agents' QPs; where they and the rule
cannot both hold, the barrier holds and the rule is relaxed.

The rule-only answer is computed first (the fast path).  An agent whose answer already
satisfies its barrier rows keeps it: adding constraints that hold at the optimum of a convex
problem leaves the optimum unchanged.  The others are solved again with the rows ``A u <= b``
(:func:`netalt.qp.solve`).  When rule, bounds and rows have no common point the solver returns
the input that violates the (convexified) rule least over ``U ∩ {A u <= b}`` (fallback
``infeasible``): the rows are hard, the rule is what gives.  Every step reports which agents
were re-solved, whose rule was relaxed, and any agent whose rows still fail (``U`` itself
excludes them; the input then is the solver's and the failure is counted, never hidden).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from ..qp import QPResult, solve
from .project import project_rows
from .rows import BarrierRows
from .terms import BarrierTerms

__all__ = ["BarrierOutput", "enforce", "ROW_TOL"]

#: a row counts as violated above ``ROW_TOL`` (rows normalised to unit length)
ROW_TOL = 1e-7


@dataclass
class BarrierOutput:
    """What the barriers did at one step.

    Attributes
    ----------
    terms : list of BarrierTerms, one per barrier
    rows : BarrierRows, the shared rows of every agent
    h_min : (B,) the smallest barrier value of each scenario (``inf`` without constraints)
    resolved : (B, n) bool, the agent's rule-only input broke a row and was solved again with the rows
    rule_relaxed : (B, n) bool, rule, bounds and rows had no common point: the barrier held, the rule gave
    violated : (B, n) bool, a row still fails at the applied input (the bounds exclude it)
    qp : QPResult of the re-solved agents (``None`` if none)
    held_dev : (B, n) the deviation of each output within the held step off its straight line that
        the rows' sampled-data margin allowed for (``None`` where not computed)
    uncovered : (B, n) how much farther the agent's output ends, within the step under its applied
        command, from the straight line its rows assumed than the sampled-data margin allowed for
        (:mod:`netalt.barriers.sampled`; 0 where covered; ``None`` where not computed)
    """

    terms: list[BarrierTerms]
    rows: BarrierRows
    h_min: torch.Tensor
    resolved: torch.Tensor
    rule_relaxed: torch.Tensor
    violated: torch.Tensor
    qp: QPResult | None = None
    held_dev: torch.Tensor | None = None
    uncovered: torch.Tensor | None = None


def _normalised_residual(rows: BarrierRows, u: torch.Tensor) -> torch.Tensor:
    if rows.k == 0:
        return u.new_zeros(u.shape[:2])
    nrm = torch.linalg.vector_norm(rows.A, dim=-1).clamp(min=1e-300)
    r = (torch.einsum("bnkm,bnm->bnk", rows.A, u) - rows.b) / nrm
    return torch.where(rows.real, r, torch.full_like(r, -torch.inf)).amax(-1).clamp(min=0)


def enforce(terms: list[BarrierTerms], rows: BarrierRows, u: torch.Tensor, target: torch.Tensor,
            rule: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None, *, bounds, solver: str,
            mask: torch.Tensor) -> tuple[torch.Tensor, BarrierOutput]:
    """Apply the barrier rows to the inputs ``u: (B, n, m)`` chosen without them.

    ``target: (B, n, m)`` is the QP's objective point, ``rule = (H, p, s)`` the rule rows
    ``(B, n, m, m), (B, n, m), (B, n)`` (``None`` without the rule), ``mask: (n, m)`` the
    real inputs. Returns the inputs and the :class:`BarrierOutput`.
    """
    B, n, m = u.shape
    h_min = u.new_full((B,), torch.inf)
    for t in terms:
        if t.index.num:
            h_min = h_min.scatter_reduce(0, t.index.batch, t.h, reduce="amin")
    bad = _normalised_residual(rows, u) > ROW_TOL
    none = torch.zeros(B, n, dtype=torch.bool, device=u.device)
    if not bool(bad.any()):
        return u, BarrierOutput(terms, rows, h_min, bad, none, none.clone())
    idx = bad.reshape(-1).nonzero().squeeze(-1)
    if rule is None:  # the baseline: a rule row that always holds
        H = u.new_zeros(idx.numel(), m, m)
        p = u.new_zeros(idx.numel(), m)
        s = u.new_full((idx.numel(),), -1.0)
    else:
        H = rule[0].reshape(B * n, m, m)[idx]
        p = rule[1].reshape(B * n, m)[idx]
        s = rule[2].reshape(B * n)[idx]
    A = rows.A.reshape(B * n, rows.k, m)[idx]
    b = rows.b.reshape(B * n, rows.k)[idx]
    sub = _subset_bounds(bounds, idx, n)
    tgt = target.reshape(B * n, m)[idx]
    if m == 1:
        # One input: the rows are bounds on u. Folded into the box, the exact solver applies.
        sub = _fold_rows_1d(A, b, rows.real.reshape(B * n, rows.k)[idx], sub, tgt)
        res = solve(H, p, s, tgt, bounds=sub, solver=solver)
    else:
        res = solve(H, p, s, tgt, bounds=sub, A=A, b=b, solver="auto" if solver == "exact" else solver)
    u_new = u.reshape(B * n, m).clone()
    u_new[idx] = res.u.to(u.dtype) * mask.repeat(B, 1)[idx].to(u.dtype)
    u_new = u_new.reshape(B, n, m)
    relaxed = none.clone().reshape(-1)
    relaxed[idx] = ~res.feasible
    violated = _normalised_residual(rows, u_new) > ROW_TOL
    if bool(violated.any()) and m > 1:  # (one input: the fold is exact, rows and U do not meet)
        u_new, relaxed, violated = _rescue(rows, u_new, target, relaxed, violated, bounds, mask)
    return u_new, BarrierOutput(terms, rows, h_min, bad, relaxed.reshape(B, n), violated, res)


def _fold_rows_1d(A, b, real, bounds, target):
    """``U ∩ {A u <= b}`` for one input (``A: (N, k, 1)``) as a box ``(N, 1)``.

    Where the rows and ``U`` do not meet, the box of ``U`` is kept (the rows then fail at the
    answer and are reported as violated, or rescued).
    """
    from ..qp import InputBounds

    N = A.shape[0]
    a, c = A[..., 0], b
    big = 1e6 * (1.0 + target.abs().reshape(N) + torch.where(real, (c / a.abs().clamp(min=1e-300)).abs(), 0 * c).amax(-1))
    kind, lo, hi, r = _bounds_arrays(bounds, torch.arange(N), N, 1, target)
    if kind == "norm":
        lo, hi = -r.reshape(N, 1), r.reshape(N, 1)
    elif kind == "none":
        lo, hi = (target - big.unsqueeze(-1)), (target + big.unsqueeze(-1))
    up = torch.where(real & (a > 0), c / torch.where(a > 0, a, torch.ones_like(a)), torch.full_like(c, torch.inf)).amin(-1)
    dn = torch.where(real & (a < 0), c / torch.where(a < 0, a, -torch.ones_like(a)), torch.full_like(c, -torch.inf)).amax(-1)
    lo2, hi2 = torch.maximum(lo[:, 0], dn), torch.minimum(hi[:, 0], up)
    meet = lo2 <= hi2
    lo2, hi2 = torch.where(meet, lo2, lo[:, 0]), torch.where(meet, hi2, hi[:, 0])
    return InputBounds("box", lower=lo2.unsqueeze(-1), upper=hi2.unsqueeze(-1))


def _rescue(rows: BarrierRows, u, target, relaxed, violated, bounds, mask):
    """Agents whose QP answer still breaks a row (the solver failed and its fallback ignored
    the rows): the projection of the target onto ``U ∩ rows``, rule dropped, where it checks."""
    B, n, m = u.shape
    idx = violated.reshape(-1).nonzero().squeeze(-1)
    kind, lo, hi, r = _bounds_arrays(bounds, idx, n, m, u)
    A = rows.A.reshape(B * n, rows.k, m)[idx]
    b = rows.b.reshape(B * n, rows.k)[idx]
    up, ok = project_rows(target.reshape(B * n, m)[idx], A, b, kind=kind, lo=lo, hi=hi, r=r, tol=ROW_TOL * 0.1)
    flat = u.reshape(B * n, m).clone()
    good = idx[ok]
    flat[good] = up[ok] * mask.repeat(B, 1)[good].to(u.dtype)
    rel = relaxed.clone()
    rel[good] = True
    u_new = flat.reshape(B, n, m)
    return u_new, rel, _normalised_residual(rows, u_new) > ROW_TOL


def _bounds_arrays(bounds, idx, n, m, like):
    """``(kind, lo, hi, r)`` of the input bounds for the agents ``idx`` (into ``B * n``)."""
    N = idx.numel()
    if bounds.kind == "box":
        lo = torch.as_tensor(bounds.lower, dtype=like.dtype)
        hi = torch.as_tensor(bounds.upper, dtype=like.dtype)
        lo, hi = (_rows_of(t, idx, n) if t.ndim == 2 else t for t in (lo, hi))
        return "box", torch.broadcast_to(lo, (N, m)), torch.broadcast_to(hi, (N, m)), None
    if bounds.kind == "norm":
        r = torch.as_tensor(bounds.radius, dtype=like.dtype).reshape(-1)
        return "norm", None, None, (r.expand(N) if r.numel() == 1 else _rows_of(r, idx, n))
    return "none", None, None, None


def _subset_bounds(bounds, idx: torch.Tensor, n: int):
    """The input bounds restricted to the agents ``idx`` of the flattened ``B * n`` batch."""
    from ..qp import InputBounds

    if bounds.kind == "none":
        return bounds
    if bounds.kind == "norm":
        r = torch.as_tensor(bounds.radius, dtype=torch.float64).reshape(-1)
        return bounds if r.numel() == 1 else InputBounds("norm", radius=_rows_of(r, idx, n))
    lo = torch.as_tensor(bounds.lower, dtype=torch.float64)
    hi = torch.as_tensor(bounds.upper, dtype=torch.float64)
    lo, hi = (_rows_of(t, idx, n) if t.ndim == 2 else t for t in (lo, hi))
    return InputBounds("box", lower=lo, upper=hi)


def _rows_of(t: torch.Tensor, idx: torch.Tensor, n: int) -> torch.Tensor:
    """Rows ``idx`` (into ``B * n``) of a per-agent bound.

    Per agent means one row per agent, ``(n, ...)``, or per agent of the batch, ``(B * n, ...)``:
    box bounds of shape ``(n, m)`` / ``(B n, m)``, radii of shape ``(n,)`` / ``(B n,)``.  A scalar,
    an ``(m,)`` box row or a single row is shared and returned as is.
    """
    if t.ndim == 0 or t.shape[0] == 1:
        return t
    return t[idx % n] if t.shape[0] == n else t[idx]
