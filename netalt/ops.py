"""Products over a short last axis (an agent's state, input or output), in plain torch.

``(a * b).sum(-1)`` over a last axis of 2 or 3 elements runs torch's reduction kernel with an
inner loop of 2 or 3 elements per row: on ``(530 000, 2)`` float64 it costs about 8x the
matrix-vector product with a vector of ones that :func:`dot` uses (the same sums: each product
is multiplied by 1.0 exactly).  Both are ordinary differentiable torch operations.
"""
from __future__ import annotations

import torch

__all__ = ["dot", "vec_mat", "gather_rows"]


def dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Row-wise dot product ``(a * b).sum(-1)``: ``(..., k), (..., k) -> (...)``."""
    p = a * b
    return p @ torch.ones(p.shape[-1], dtype=p.dtype, device=p.device)


def vec_mat(v: torch.Tensor, M: torch.Tensor | None, M0: torch.Tensor | None = None, *, eye: bool = False) -> torch.Tensor:
    """``v^T M`` over leading axes: ``v: (..., d), M: (..., d, m) -> (..., m)``.

    ``M0: (d, m)``: every ``M[...]`` is this one matrix (a constant input matrix, see
    :meth:`netalt.network.Network.constant_g`); then ``M`` is not read.  ``eye``: ``M0`` is
    the identity, so the result is ``v`` itself.
    """
    if eye:
        return v
    if M0 is not None:
        return v @ M0.to(v.dtype)
    return (v.unsqueeze(-2) @ M).squeeze(-2)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows ``idx`` of ``x``: ``x: (N, k), idx: (E,) int64 -> (E, k)``, i.e. ``x.index_select(0, idx)``.

    A gather with no gradient to ``x`` uses ``torch.nn.functional.embedding`` (the same row
    lookup; its kernel is 2-3x faster than ``index_select`` on ``(5e5, 2)`` float64 rows on
    the benchmark machine); one that ``x``'s gradient flows through uses ``index_select``, whose
    backward (an ``index_add``) is several times faster than the embedding's.  Both copy the
    rows exactly.
    """
    if x.dim() == 2 and not (x.requires_grad and torch.is_grad_enabled()):
        return torch.nn.functional.embedding(idx, x)
    return x.index_select(0, idx)
