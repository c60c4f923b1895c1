"""Data types of the per-agent QP filter: input bounds, result, status codes."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any, Optional

import torch

from ..suggest import suggest

__all__ = [
    "Solver",
    "Fallback",
    "InputBounds",
    "QPResult",
    "SOLVER_EXACT",
    "SOLVER_QPTH",
    "FALLBACK_NONE",
    "FALLBACK_INFEASIBLE",
    "FALLBACK_EXACT",
    "FALLBACK_SAFE",
    "SOLVER_NAMES",
    "FALLBACK_NAMES",
]

class Solver(IntEnum):
    """``QPResult.solver`` codes: the solver that produced an agent's answer."""

    EXACT = 0  #: the exact solver (closed forms, interior point + polish, certified)
    QPTH = 1  #: the qpth SQP layer (certified)


class Fallback(IntEnum):
    """``QPResult.fallback`` codes: what an agent's answer is."""

    NONE = 0  #: the certified optimum
    INFEASIBLE = 1  #: rule ∩ U ∩ rows empty: the certified violation minimiser closest to u_t
    EXACT = 2  #: the qpth answer failed its certificate and was replaced by the exact answer
    SAFE = 3  #: nothing could be certified: Proj_U(u_t) (or a known point meeting rule and rows), labelled infeasible


SOLVER_EXACT = int(Solver.EXACT)
SOLVER_QPTH = int(Solver.QPTH)
SOLVER_NAMES = {SOLVER_EXACT: "exact", SOLVER_QPTH: "qpth"}

FALLBACK_NONE = int(Fallback.NONE)
FALLBACK_INFEASIBLE = int(Fallback.INFEASIBLE)
FALLBACK_EXACT = int(Fallback.EXACT)
FALLBACK_SAFE = int(Fallback.SAFE)
FALLBACK_NAMES = {
    FALLBACK_NONE: "none",
    FALLBACK_INFEASIBLE: "infeasible",
    FALLBACK_EXACT: "qpth_failed_exact",
    FALLBACK_SAFE: "qpth_failed_safe",
}

_KINDS = ("none", "box", "norm")


@dataclass(frozen=True)
class InputBounds:
    """The input set ``U`` of every agent.

    Parameters
    ----------
    kind : {'none', 'box', 'norm'}
        ``'none'``: ``U = R^m``; ``'box'``: ``lower <= u <= upper`` (element-wise);
        ``'norm'``: ``|u|_2 <= radius``.
    lower, upper : array_like, optional
        Box bounds (only for ``kind='box'``), finite, broadcastable to ``(N, m)``,
        with ``lower <= upper``.
    radius : array_like, optional
        Ball radius (only for ``kind='norm'``), finite and ``> 0``, broadcastable to ``(N,)``.
    """

    kind: str = "none"
    lower: Optional[Any] = None
    upper: Optional[Any] = None
    radius: Optional[Any] = None

    def __post_init__(self) -> None:
        if not (isinstance(self.kind, str) and self.kind in _KINDS):  # an array is not a kind (ambiguous truth)
            raise ValueError(
                f"Invalid value for bounds.kind: got {self.kind!r}, expected one of {_KINDS}{suggest(self.kind, _KINDS)}"
            )
        if self.kind == "box":
            if self.lower is None or self.upper is None:
                raise ValueError("bounds.kind='box' requires both bounds.lower and bounds.upper")
            if self.radius is not None:
                raise ValueError("bounds.radius is only used with kind='norm', got kind='box'")
        elif self.kind == "norm":
            if self.radius is None:
                raise ValueError("bounds.kind='norm' requires bounds.radius")
            if self.lower is not None or self.upper is not None:
                raise ValueError("bounds.lower/upper are only used with kind='box', got kind='norm'")
        else:
            if self.lower is not None or self.upper is not None or self.radius is not None:
                raise ValueError("bounds.kind='none' takes no lower/upper/radius")


@dataclass(frozen=True)
class QPResult:
    """Result of a batched solve; all tensors are batch-first with batch size ``N``.

    Attributes
    ----------
    u : torch.Tensor, shape (N, m)
        The filtered inputs.
    feasible : torch.Tensor of bool, shape (N,)
        Whether rule ∩ U ∩ {A u <= b} is non-empty (to ``tol``; with the convexified rule
        where ``convexified``).
    rule_value : torch.Tensor, shape (N,)
        ``u^T H u + p.u + s`` at ``u`` with the ORIGINAL ``H``.
    solver : torch.Tensor of int8, shape (N,)
        :class:`Solver` code of the primary solver (0 exact, 1 qpth).
    fallback : torch.Tensor of int8, shape (N,)
        :class:`Fallback` code (0 certified optimum, 1 infeasible: violation minimiser,
        2 qpth failed → exact answer, 3 nothing certified → safe input ``Proj_U(u_t)``).
    convexified : torch.Tensor of bool, shape (N,)
        The answer is that of the convexified rule (``H`` had a negative eigenvalue and was
        replaced by its PSD part): with ``nonconvex='convexify'``, or where the original
        rule's optimum could not be proven (it leaves ``U`` or the rows). ``False`` for an
        indefinite ``H`` answered on the original rule (certified globally optimal);
        ``info['indefinite']`` / ``info['indefinite_exact']`` count both kinds.
    primal_residual : torch.Tensor, shape (N,)
        Per-agent max of the positive parts of the rule (original H), bounds and extra rows.
    max_primal_residual : float
        ``primal_residual.max()`` (0 for ``N = 0``).
    cutting_plane_iterations : int
        Most SQP iterations any agent of the qpth layer ran (0 if qpth was not used; the name is
        kept from the former cutting-plane layer).
    qpth_calls : int
        Total number of batched qpth calls of this solve (one solve per filter step, so this
        is the qpth calls per step).
    iterations : int
        Most interior-point iterations any agent of the exact solver needed (0: closed forms).
    """

    u: torch.Tensor
    feasible: torch.Tensor
    rule_value: torch.Tensor
    solver: torch.Tensor
    fallback: torch.Tensor
    convexified: torch.Tensor
    primal_residual: torch.Tensor
    max_primal_residual: float = 0.0
    cutting_plane_iterations: int = 0
    qpth_calls: int = 0
    iterations: int = 0
    info: dict = field(default_factory=dict, compare=False, repr=False)

    def counts(self) -> dict:
        """Number of agents per solver, per fallback code, and convexified/infeasible.

        Returns
        -------
        dict
            Keys ``'solver:exact'``, ``'solver:qpth'``, ``'fallback:none'``,
            ``'fallback:infeasible'``, ``'fallback:qpth_failed_exact'``,
            ``'fallback:qpth_failed_safe'``, ``'convexified'``, ``'infeasible'``.
        """
        out = {}
        for code, name in SOLVER_NAMES.items():
            out[f"solver:{name}"] = int((self.solver == code).sum())
        for code, name in FALLBACK_NAMES.items():
            out[f"fallback:{name}"] = int((self.fallback == code).sum())
        out["convexified"] = int(self.convexified.sum())
        out["infeasible"] = int((~self.feasible).sum())
        return out
