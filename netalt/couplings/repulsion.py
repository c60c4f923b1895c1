"""The paper's repelling field, ``eq:repelling_feild``."""
from __future__ import annotations

import math
from typing import Literal

import torch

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
        (NOTES.md point 4), so Lie derivatives hold only inside the disk.  ``"smooth"``
        multiplies it by ``(1 - (r/Delta)^2)^3``, which is twice differentiable everywhere and
        vanishes with its first two derivatives at ``Delta``.
    eps : float
        Softening of the inverse square, ``|y_i - y_j|^2 + eps^2``, default 0 (as printed).
        Coincident agents with ``eps = 0`` get a zero field rather than a NaN.
    """

    kind = "induced"

    def __init__(self, gamma: float = 0.1, delta: float = 0.5, *, cutoff: Literal["hard", "smooth"] = "hard", eps: float = 0.0):
        for name, val in (("gamma", gamma), ("delta", delta)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"Repulsion: {name} must be a finite number > 0, got {val!r}")
        if cutoff not in ("hard", "smooth"):
            raise ValueError(f"Repulsion: cutoff must be 'hard' or 'smooth', got {cutoff!r}")
        if not (eps >= 0 and math.isfinite(eps)):
            raise ValueError(f"Repulsion: eps must be a finite number >= 0, got {eps!r}")
        self.gamma, self.delta, self.cutoff, self.eps = float(gamma), float(delta), cutoff, float(eps)

    def is_symmetric(self) -> bool:
        return True

    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        from ..neighbors import radius_edges

        # The smooth field is zero at Delta itself, so pairs at exactly Delta carry nothing.
        return radius_edges(y.detach(), self.delta, strict=self.cutoff == "smooth")

    def pair(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex) -> torch.Tensor:
        diff = y_dst - y_src
        r2 = (diff * diff).sum(-1, keepdim=True)
        denom = r2 + self.eps**2
        # Coincident agents: the printed field is singular; the mask gives 0 there (instead of
        # NaN) and the clamp keeps the division and its gradient finite.
        inv = (denom > 0).to(diff.dtype) / denom.clamp(min=1e-300)
        field = self.gamma * diff * inv
        if self.cutoff == "smooth":
            w = torch.clamp(1.0 - r2 / self.delta**2, min=0.0)
            field = field * (w * w * w)
        return field

    def __repr__(self) -> str:
        return f"Repulsion(gamma={self.gamma}, delta={self.delta}, cutoff={self.cutoff!r}, eps={self.eps})"
