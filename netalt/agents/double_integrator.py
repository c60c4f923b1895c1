"""Double integrator ``p'' = u`` (a drone-like point mass)."""
from __future__ import annotations

import torch

from .base import Agent

__all__ = ["DoubleIntegrator"]


class DoubleIntegrator(Agent):
    """State ``(p, v)`` in ``R^(2 dim)``, ``p' = v``, ``v' = u``; the output is ``p``.

    A certificate on ``p`` alone has relative degree two (``L_g V = 0``), so pair it with a
    certificate that also sees the velocity, e.g. :class:`~netalt.certificates.LookaheadGoal`.
    """

    def __init__(self, dim: int = 2):
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"DoubleIntegrator: dim must be a positive int, got {dim!r}")
        self.dim = dim
        self.state_dim, self.input_dim, self.output_dim = 2 * dim, dim, dim

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, self.dim:], torch.zeros_like(x[:, self.dim:])], -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return self.constant_g().to(dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)

    def constant_g(self) -> torch.Tensor:
        eye = torch.eye(self.dim, dtype=torch.float64)
        return torch.cat([torch.zeros_like(eye), eye], 0)
