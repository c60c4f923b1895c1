"""The paper's repelling field, ``eq:repelling_feild``."""
from __future__ import annotations

import math
from typing import Literal

import torch

from .._fast import _dot_impl, _scale_impl, dot, scale_rows
from ..edges import EdgeIndex
from .base import Coupling

__all__ = ["Repulsion"]


class Repulsion(Coupling):
    """Induced repulsion ``u_{N_i} = gamma sum_{|y_i - y_j| <= Delta} (y_i - y_j) / |y_i - y_j|^2``.

    Parameters
    ----------
    gamma : float
        Strength, ``> 0``.
    delta : float
        Interaction radius ``Delta > 0``.
    cutoff : {"hard", "smooth"}
        ``"hard"`` is the field as printed: it jumps from ``gamma/Delta`` to 0 at ``Delta``
        (docs/theory.md erratum 4), so Lie derivatives hold only inside the disk.  ``"smooth"``
        multiplies it by ``(1 - (r/Delta)^2)^3``, which is twice differentiable everywhere and
        vanishes with its first two derivatives at ``Delta``.
    eps : float
        Softening of the inverse square, ``|y_i - y_j|^2 + eps^2``, default 0 (as printed).
        Coincident agents with ``eps = 0`` get a zero field rather than a NaN.
    """

    kind = "induced"

    def __init__(self, gamma: float = 0.1, delta: float = 0.5, *, cutoff: Literal["hard", "smooth"] = "hard", eps: float = 0.0):
        # gamma may be a 0-d tensor (e.g. with requires_grad, for netalt.diff): kept as is.
        g_val = gamma.item() if isinstance(gamma, torch.Tensor) and gamma.ndim == 0 and gamma.is_floating_point() else gamma
        for name, val in (("gamma", g_val), ("delta", delta)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"Repulsion: {name} must be a finite number > 0, got {val!r}")
        if cutoff not in ("hard", "smooth"):
            raise ValueError(f"Repulsion: cutoff must be 'hard' or 'smooth', got {cutoff!r}")
        if not (eps >= 0 and math.isfinite(eps)):
            raise ValueError(f"Repulsion: eps must be a finite number >= 0, got {eps!r}")
        self.gamma = gamma if isinstance(gamma, torch.Tensor) else float(gamma)
        self.delta, self.cutoff, self.eps = float(delta), cutoff, float(eps)
        # A Verlet list: the neighbour search is rebuilt only when an agent moved more than
        # half the skin (0.25 delta) since the last build; answers are bit-identical to a fresh
        # radius_edges. Set ``self.neighbors = None`` to search afresh at every call.
        from ..neighbors import NeighborCache

        self.neighbors = NeighborCache(skin=0.25)

    def is_symmetric(self) -> bool:
        return True

    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        from ..neighbors import radius_edges

        # The smooth field is zero at Delta itself, so pairs at exactly Delta carry nothing.
        strict = self.cutoff == "smooth"
        if self.neighbors is None:
            return radius_edges(y.detach(), self.delta, strict=strict)
        return self.neighbors(y.detach(), self.delta, strict=strict)

    def pair(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex) -> torch.Tensor:
        diff = y_dst - y_src
        if self.cutoff == "hard" and not isinstance(self.gamma, torch.Tensor) and diff.numel():
            out = _hard_field(diff, float(self.gamma), self.eps**2)
            if out is not None:
                return out
        return _field(diff, self.gamma, self.eps**2, self.delta if self.cutoff == "smooth" else None)

    def __repr__(self) -> str:
        return f"Repulsion(gamma={float(self.gamma)}, delta={self.delta}, cutoff={self.cutoff!r}, eps={self.eps})"


def _field(diff: torch.Tensor, gamma, eps2: float, smooth_delta: float | None) -> torch.Tensor:
    """The field as composite torch ops (any cutoff, tensor ``gamma``; autograd derives it).
    ``smooth_delta``: the radius of the smooth cutoff, ``None`` for the hard one."""
    r2 = dot(diff, diff)
    denom = r2 + eps2 if eps2 else r2
    # Coincident agents: the printed field is singular; the mask gives 0 there (instead of
    # NaN) and the clamp keeps the division and its gradient finite.
    inv = (denom > 0).to(diff.dtype) / denom.clamp(min=1e-300)
    scale = gamma * inv
    if smooth_delta is not None:
        w = torch.clamp(1.0 - r2 / smooth_delta**2, min=0.0)
        scale = scale * (w * w * w)
    return scale_rows(diff, scale)


def _hard_field(diff: torch.Tensor, gamma: float, eps2: float) -> torch.Tensor | None:
    """:func:`_field` for the hard cutoff and a float ``gamma``, as one autograd node;
    ``None`` when some ``|diff|^2 + eps^2 < 1e-300`` (coincident agents: the composite's mask and
    clamp decide).  Otherwise no mask or clamp is active, and the forward and first-order
    backward below are the composite's operations in the composite's order: bit-identical
    values, in fewer calls and kernels."""
    with torch.no_grad():
        r2 = _dot_impl(diff, diff)
        denom = r2 + eps2 if eps2 else r2
        if not float(denom.min()) >= 1e-300:
            return None
    if torch.is_grad_enabled() and diff.requires_grad:
        return _HardField.apply(diff, denom, gamma, eps2)
    return _scale_impl(diff, torch.reciprocal(denom) * gamma)


class _HardField(torch.autograd.Function):
    @staticmethod
    def forward(ctx, diff, denom, gamma, eps2):
        inv = torch.reciprocal(denom)  # = mask / clamp(denom) of the composite, bit for bit
        scale = inv * gamma
        ctx.save_for_backward(diff, denom, inv, scale)
        ctx.gamma, ctx.eps2 = gamma, eps2
        return _scale_impl(diff, scale)

    @staticmethod
    def backward(ctx, grad):
        diff, denom, inv, scale = ctx.saved_tensors
        if torch.is_grad_enabled():
            # create_graph (netalt.diff): differentiate the composite, so that the backward is
            # itself differentiable; the same numbers as without the fused node.
            with torch.enable_grad():
                out = _field(diff, ctx.gamma, ctx.eps2, None)
                (g,) = torch.autograd.grad(out, diff, grad, create_graph=True)
            return g, None, None, None
        # The composite's backward: _Scale (gv, gs), gamma * inv (Mul), mask / clamp (Div: the
        # gradient of the denominator is -grad * ((mask / c) / c)), clamp (inactive), _SqNorm.
        # (In place on fresh temporaries: the same operations, fewer edge-sized allocations.)
        t = _dot_impl(grad, diff).mul_(ctx.gamma).neg_().mul_(inv / denom).mul_(2.0)
        return _scale_impl(grad, scale).add_(_scale_impl(diff, t)), None, None, None
