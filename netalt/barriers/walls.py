"""Arena walls: every agent's output stays inside an axis-aligned box."""
from __future__ import annotations

import torch

from .base import Barrier, BarrierIndex

__all__ = ["ArenaWalls"]


class ArenaWalls(Barrier):
    """``h = y_a[k] - lower[k] - margin >= 0`` and ``upper[k] - margin - y_a[k] >= 0`` per coordinate.

    One constraint per agent and wall (``2 p`` walls; ``tag = 2 k`` the lower, ``2 k + 1`` the
    upper wall of coordinate ``k``).  ``h`` is linear in the output: relative degree one for
    single integrators and unicycle look-ahead points, two for double integrators.

    Parameters
    ----------
    lower, upper : (p,) arrays, the arena's corners, ``lower + 2 margin < upper``
    margin : float, clearance ``>= 0`` from the walls
    alpha1, alpha2, relative_degree : see :class:`~netalt.barriers.Barrier`
    """

    def __init__(self, lower, upper, *, margin: float = 0.0, alpha1: float = 1.0, alpha2: float = 1.0, relative_degree: int | None = None):
        super().__init__(alpha1=alpha1, alpha2=alpha2, relative_degree=relative_degree)
        lo = torch.as_tensor(lower, dtype=torch.float64).reshape(-1)
        hi = torch.as_tensor(upper, dtype=torch.float64).reshape(-1)
        if lo.shape != hi.shape or not bool(torch.isfinite(lo).all() & torch.isfinite(hi).all()):
            raise ValueError(f"ArenaWalls: lower and upper must be finite arrays of one shape, got {lower!r}, {upper!r}")
        if not (isinstance(margin, (int, float)) and margin >= 0):
            raise ValueError(f"ArenaWalls: margin must be a number >= 0, got {margin!r}")
        if bool((lo + 2 * margin >= hi).any()):
            raise ValueError(f"ArenaWalls: need lower + 2 margin < upper, got lower={lo.tolist()}, upper={hi.tolist()}, margin={margin}")
        self.lower, self.upper, self.margin = lo, hi, float(margin)

    def check(self, n: int, p: int) -> None:
        if self.lower.numel() != p:
            raise ValueError(f"ArenaWalls: lower/upper have {self.lower.numel()} coordinates, the outputs {p}")

    def constraints(self, x: torch.Tensor, y: torch.Tensor) -> BarrierIndex:
        B, n, p = y.shape
        W = 2 * p
        b = torch.arange(B, device=y.device).repeat_interleave(n * W)
        a = torch.arange(n, device=y.device).repeat_interleave(W).repeat(B)
        k = torch.arange(W, device=y.device).repeat(B * n)
        return BarrierIndex(b, a, torch.full_like(a, -1), k)

    def h(self, x_a, y_a, x_b, y_b, index):
        coord = index.tag // 2
        upper = (index.tag % 2).to(torch.bool)
        yk = y_a.gather(1, coord.unsqueeze(-1)).squeeze(-1)
        lo = self.lower.to(y_a)[coord] + self.margin
        hi = self.upper.to(y_a)[coord] - self.margin
        return torch.where(upper, hi - yk, yk - lo)

    def params(self) -> dict:
        return dict(lower=self.lower.tolist(), upper=self.upper.tolist(), margin=self.margin, **super().params())
