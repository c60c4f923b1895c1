"""Circular (spherical) obstacles every agent keeps out of."""
from __future__ import annotations

import math

import torch

from .base import Barrier, BarrierIndex

__all__ = ["CircularObstacles"]


class CircularObstacles(Barrier):
    """``h_ak = |y_a - c_k|^2 - (r_k + margin)^2 >= 0`` for every agent ``a`` and obstacle ``k``.

    Parameters
    ----------
    centers : (M, p) array, obstacle centres in output space
    radii : (M,) array or float, obstacle radii ``> 0``
    margin : float, extra clearance ``>= 0`` (e.g. the agent's own radius)
    alpha1, alpha2, relative_degree : see :class:`~netalt.barriers.Barrier`
    """

    def __init__(self, centers, radii, *, margin: float = 0.0, alpha1: float = 1.0, alpha2: float = 1.0, relative_degree: int | None = None):
        super().__init__(alpha1=alpha1, alpha2=alpha2, relative_degree=relative_degree)
        c = torch.as_tensor(centers, dtype=torch.float64)
        if c.ndim != 2 or c.shape[0] < 1 or not bool(torch.isfinite(c).all()):
            raise ValueError(f"CircularObstacles: centers must be a finite (M, p) array, got {centers!r}")
        r = torch.as_tensor(radii, dtype=torch.float64).expand(c.shape[0]).clone()
        if not bool(torch.isfinite(r).all()) or bool((r <= 0).any()):
            raise ValueError(f"CircularObstacles: radii must be finite numbers > 0, got {radii!r}")
        if not (isinstance(margin, (int, float)) and math.isfinite(margin) and margin >= 0):
            raise ValueError(f"CircularObstacles: margin must be a finite number >= 0, got {margin!r}")
        self.centers, self.radii, self.margin = c, r, float(margin)

    def check(self, n: int, p: int) -> None:
        if self.centers.shape[1] != p:
            raise ValueError(f"CircularObstacles: centers have {self.centers.shape[1]} coordinates, the outputs {p}")

    def constraints(self, x: torch.Tensor, y: torch.Tensor) -> BarrierIndex:
        B, n, _ = y.shape
        M = self.centers.shape[0]
        b = torch.arange(B, device=y.device).repeat_interleave(n * M)
        a = torch.arange(n, device=y.device).repeat_interleave(M).repeat(B)
        k = torch.arange(M, device=y.device).repeat(B * n)
        return BarrierIndex(b, a, torch.full_like(a, -1), k)

    def h(self, x_a, y_a, x_b, y_b, index):
        c = self.centers.to(y_a)[index.tag]
        r = self.radii.to(y_a)[index.tag] + self.margin
        e = y_a - c
        return (e * e).sum(-1) - r * r

    def params(self) -> dict:
        return dict(centers=self.centers.tolist(), radii=self.radii.tolist(), margin=self.margin, **super().params())
