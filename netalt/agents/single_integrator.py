"""Single integrator ``x' = u`` (the paper's agents)."""
from __future__ import annotations

import torch

from .base import Agent

__all__ = ["SingleIntegrator"]


class SingleIntegrator(Agent):
    """``x' = u`` in ``R^dim``: ``f = 0``, ``g = I``. The output is the whole state."""

    def __init__(self, dim: int = 2):
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"SingleIntegrator: dim must be a positive int, got {dim!r}")
        self.state_dim = self.input_dim = self.output_dim = dim

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return self.constant_g().to(dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)

    def constant_g(self) -> torch.Tensor:
        return torch.eye(self.state_dim, dtype=torch.float64)
