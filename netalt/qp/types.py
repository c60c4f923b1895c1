"""Data types of the per-agent QP filter: input bounds, result, status codes."""
from __future__ import annotations

import difflib
from dataclasses import dataclass, field
from typing import Any, Optional

import torch

__all__ = [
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

#: ``QPResult.solver`` codes.
SOLVER_EXACT = 0
SOLVER_QPTH = 1
SOLVER_NAMES = {SOLVER_EXACT: "exact", SOLVER_QPTH: "qpth"}

#: ``QPResult.fallback`` codes.
FALLBACK_NONE = 0  #: the solver's own answer was returned
FALLBACK_INFEASIBLE = 1  #: rule ∩ U ∩ rows empty: the violation-minimising input in U was returned
FALLBACK_EXACT = 2  #: the qpth answer failed its check and was replaced by the exact answer
FALLBACK_SAFE = 3  #: the qpth answer failed its check and no exact solver applies: safe input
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
        if self.kind not in _KINDS:
            close = difflib.get_close_matches(str(self.kind), _KINDS, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(
                f"Invalid value for bounds.kind: got {self.kind!r}, expected one of {_KINDS}{hint}"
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
        Whether rule ∩ U ∩ {A u <= b} is non-empty (with the convexified rule, to ``tol``).
    rule_value : torch.Tensor, shape (N,)
        ``u^T H u + p.u + s`` at ``u`` with the ORIGINAL ``H``.
    solver : torch.Tensor of int8, shape (N,)
        Primary solver used (``SOLVER_EXACT`` = 0, ``SOLVER_QPTH`` = 1).
    fallback : torch.Tensor of int8, shape (N,)
        ``FALLBACK_*`` code (0 none, 1 infeasible, 2 qpth failed → exact, 3 qpth failed → safe).
    convexified : torch.Tensor of bool, shape (N,)
        ``H`` had a negative eigenvalue and was replaced by its PSD part.
    primal_residual : torch.Tensor, shape (N,)
        Per-agent max of the positive parts of the rule (original H), bounds and extra rows.
    max_primal_residual : float
        ``primal_residual.max()`` (0 for ``N = 0``).
    cutting_plane_iterations : int
        Number of batched qpth calls in the cutting-plane loop (0 if qpth was not used).
    qpth_calls : int
        Total number of batched qpth calls (incl. fallback solves).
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
