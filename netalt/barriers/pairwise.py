"""Pairwise collision avoidance: every two agents keep a minimum distance."""
from __future__ import annotations

import math

import torch

from .base import Barrier, BarrierIndex

__all__ = ["PairwiseDistance"]


class PairwiseDistance(Barrier):
    """``h_ab = |y_a - y_b|^2 - D^2 >= 0`` for every pair of agents closer than ``sensing``.

    One constraint per unordered pair ``a < b`` (shared between the two, see
    :mod:`netalt.barriers.rows`).  Relative degree one for single integrators and unicycle
    look-ahead points, two for double integrators (found per constraint).

    Parameters
    ----------
    distance : float
        ``D > 0``, the minimum distance between outputs.
    sensing : float
        Pairs farther apart than this carry no constraint (default ``inf``: all pairs).
    alpha1, alpha2, relative_degree, split : see :class:`~netalt.barriers.Barrier`
    """

    def __init__(self, distance: float, *, sensing: float = math.inf, alpha1: float = 1.0, alpha2: float = 1.0, relative_degree: int | None = None,
                 split: str = "importance"):
        super().__init__(alpha1=alpha1, alpha2=alpha2, relative_degree=relative_degree, split=split)
        # distance^2 enters h = |y_i - y_j|^2 - D^2: it must be finite too (1e308 overflowed at step 0)
        if not (isinstance(distance, (int, float)) and math.isfinite(float(distance) ** 2 if abs(distance) < 1e154 else math.inf)
                and distance > 0):
            raise ValueError(f"PairwiseDistance: distance must be a finite number > 0, got {distance!r}")
        if not (isinstance(sensing, (int, float)) and sensing > distance):
            raise ValueError(f"PairwiseDistance: sensing must be a number > distance = {distance}, got {sensing!r}")
        self.distance, self.sensing = float(distance), float(sensing)

    def constraints(self, x: torch.Tensor, y: torch.Tensor) -> BarrierIndex:
        B, n, _ = y.shape
        iu = torch.triu_indices(n, n, 1, device=y.device)
        if math.isinf(self.sensing):
            b = torch.arange(B, device=y.device).repeat_interleave(iu.shape[1])
            a, c = iu[0].repeat(B), iu[1].repeat(B)
        else:
            dist = torch.cdist(y, y)[:, iu[0], iu[1]]  # (B, P)
            bb, k = torch.nonzero(dist < self.sensing, as_tuple=True)
            b, a, c = bb, iu[0][k], iu[1][k]
        return BarrierIndex(b, a, c, torch.zeros_like(a))

    def h(self, x_a, y_a, x_b, y_b, index):
        e = y_a - y_b
        return (e * e).sum(-1) - self.distance**2

    def params(self) -> dict:
        return dict(distance=self.distance, sensing=self.sensing, **super().params())
