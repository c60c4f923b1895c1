"""Holding a wheel: a rider never lets the gap to the rider directly ahead grow past a limit."""
from __future__ import annotations

import math

import torch

from .base import Barrier, BarrierIndex

__all__ = ["WheelGap"]


class WheelGap(Barrier):
    """``h = max_gap - (s_b - s_a - bike_length) >= 0`` for rider ``a`` and the rider ``b`` directly ahead.

    For riders (state ``(s, v)``, :class:`~netalt.agents.Rider`): the wheel gap of rider ``a``
    (each of ``agents``) to the nearest rider ahead of it stays at most ``max_gap`` [m].  Relative
    degree two (``h'' = a_a - a_b``).  Shared by importance: behind a rider ahead that is
    pulling away, an important rider (the team leader) yields little, so the rider ahead holds
    back, i.e. waits for its leader.  No constraint where no rider is ahead.

    Parameters
    ----------
    agents : int or sequence of int, the riders that must not be dropped (default ``0``)
    max_gap : float, the largest wheel gap [m], ``> 0``
    bike_length : float, centre-to-centre distance at zero wheel gap [m] (as in :class:`~netalt.couplings.Drafting`)
    alpha1, alpha2, relative_degree, split : see :class:`~netalt.barriers.Barrier`
    """

    def __init__(self, agents=0, max_gap: float = 1.0, *, bike_length: float = 1.8, alpha1: float = 1.0,
                 alpha2: float = 1.0, relative_degree: int | None = None, split: str = "importance"):
        super().__init__(alpha1=alpha1, alpha2=alpha2, relative_degree=relative_degree, split=split)
        ag = [agents] if isinstance(agents, int) else list(agents)
        if not ag or not all(isinstance(a, int) and not isinstance(a, bool) and a >= 0 for a in ag):
            raise ValueError(f"WheelGap: agents must be an agent index or a list of them, got {agents!r}")
        for name, val in (("max_gap", max_gap), ("bike_length", bike_length)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"WheelGap: {name} must be a finite number > 0, got {val!r}")
        self.agents, self.max_gap, self.bike_length = ag, float(max_gap), float(bike_length)

    def check(self, n: int, p: int) -> None:
        if max(self.agents) >= n:
            raise ValueError(f"WheelGap: agents {self.agents} out of range for a team of n = {n}")

    def constraints(self, x: torch.Tensor, y: torch.Tensor) -> BarrierIndex:
        s = x[..., 0]
        B, n = s.shape
        a = torch.tensor(self.agents, dtype=torch.int64, device=x.device)
        delta = s.unsqueeze(1) - s[:, a].unsqueeze(-1)  # (B, A, n): s_j - s_a
        ahead = torch.where(delta > 0, delta, torch.full_like(delta, math.inf))
        j = ahead.argmin(-1)
        has = torch.isfinite(ahead.amin(-1))
        bb, k = torch.nonzero(has, as_tuple=True)
        return BarrierIndex(bb, a[k], j[bb, k], torch.zeros_like(bb))

    def h(self, x_a, y_a, x_b, y_b, index):
        return self.max_gap - (x_b[:, 0] - x_a[:, 0] - self.bike_length)

    def params(self) -> dict:
        return dict(agents=self.agents, max_gap=self.max_gap, bike_length=self.bike_length, **super().params())
