"""Batched per-agent QP filter for Hamilton's-rule altruism constraints.

For each of ``N`` independent agents (input dimension ``m``)::

    minimize   |u - u_nom|^2
    subject to u^T H u + p.u + s <= 0      (the rule; an indefinite H: exact where provable, else its PSD part)
               u in U                       (InputBounds: none, box, norm ball)
               A u <= b                     (optional extra rows)

Solvers (``SOLVERS``, classes in :mod:`netalt.qp.solvers`): ``'exact'`` (closed form for
``H = h I`` without rows, a batched interior point with an active-set polish otherwise; every
answer KKT-certified), ``'qpth'`` (batched qpth SQP, every answer certified, failures replaced
by the exact answer) and ``'auto'`` (= exact, which applies to every agent). See
``docs/solvers.md``.
"""
from __future__ import annotations

from ..suggest import suggest
from . import types as _types
from ._common import Problem, as_float64, check_finite, validate
from ._exact import attach_gradients, violation_minimiser  # noqa: F401  (attach_gradients kept importable)
from .solvers import NONCONVEX, SOLVERS, AutoSolver, ExactSolver, QPSolver, QpthSolver
from .types import *  # noqa: F401,F403  (the data types and status codes, listed in types.__all__)
from .types import InputBounds, QPResult

__all__ = [
    "solve",
    "solve_exact",
    "solve_qpth",
    "solve_auto",
    "SOLVERS",
    "NONCONVEX",
    "QPSolver",
    "ExactSolver",
    "QpthSolver",
    "AutoSolver",
    "Problem",
    "validate",
    "violation_minimiser",
    "as_float64",
    "check_finite",
] + list(_types.__all__)

DEFAULT_MAX_ITER = 50


def solve(H, p, s, u_nom, *, bounds=InputBounds("none"), A=None, b=None, solver="auto", tol=1e-9,
          max_iter=DEFAULT_MAX_ITER, nonconvex="exact") -> QPResult:
    """Solve the N per-agent rule-filter QPs in one batch.

    Parameters
    ----------
    H : array_like, shape (N, m, m)
        Symmetric quadratic term of each agent's rule (may be 0 or indefinite; an indefinite
        H is replaced by its PSD part, see ``QPResult.convexified``).
    p : array_like, shape (N, m)
        Linear term of the rule.
    s : array_like, shape (N,)
        Constant term of the rule.
    u_nom : array_like, shape (N, m)
        Target inputs ``u_t`` (the nominal inputs).
    bounds : InputBounds, keyword-only
        Input set U (default: no bounds).
    A : array_like, shape (N, k, m), optional, keyword-only
        Extra linear rows ``A u <= b`` (rows are normalised internally).
    b : array_like, shape (N, k), optional, keyword-only
    solver : {'auto', 'exact', 'qpth'}, keyword-only
        A key of :data:`SOLVERS`.
    tol : float, keyword-only
        Relative feasibility tolerance of the rule and of the infeasibility verdict.
    max_iter : int, keyword-only
        Most batched qpth calls of the qpth layer's iteration.
    nonconvex : {'exact', 'convexify'}, keyword-only
        For an indefinite ``H``: ``'exact'`` (default) answers the original rule, globally
        (S-lemma certificate), wherever that answer can be proven optimal (it lies in ``U`` and
        meets the rows) and the convexified rule elsewhere (``QPResult.convexified`` marks
        those agents); ``'convexify'`` always answers the convexified rule.

    Returns
    -------
    QPResult
    """
    if not isinstance(solver, str) or solver not in SOLVERS:
        raise ValueError(f"Invalid value for solver: got {solver!r}, expected one of "
                         f"{sorted(SOLVERS)}{suggest(solver, SOLVERS)}")
    if not isinstance(nonconvex, str) or nonconvex not in NONCONVEX:
        raise ValueError(f"Invalid value for nonconvex: got {nonconvex!r}, expected one of "
                         f"{list(NONCONVEX)}{suggest(nonconvex, NONCONVEX)}")
    P = validate(H, p, s, u_nom, bounds, A, b, tol, max_iter)
    return SOLVERS[solver].solve(P, tol=tol, max_iter=max_iter, nonconvex=nonconvex)


def solve_exact(H, p, s, u_nom, **kw) -> QPResult:
    """``solve(..., solver='exact')`` (same keyword arguments)."""
    return solve(H, p, s, u_nom, solver="exact", **kw)


def solve_qpth(H, p, s, u_nom, **kw) -> QPResult:
    """``solve(..., solver='qpth')`` (same keyword arguments)."""
    return solve(H, p, s, u_nom, solver="qpth", **kw)


def solve_auto(H, p, s, u_nom, **kw) -> QPResult:
    """``solve(..., solver='auto')`` (same keyword arguments)."""
    return solve(H, p, s, u_nom, solver="auto", **kw)
