"""Double integrator ``p'' = u`` (a drone-like point mass)."""
from __future__ import annotations

import math

import torch

from .base import Agent

__all__ = ["DoubleIntegrator"]


class DoubleIntegrator(Agent):
    """State ``(p, v)`` in ``R^(2 dim)``, ``p' = v``, ``v' = u``; the output is ``p``.

    A certificate on ``p`` alone has relative degree two (``L_g V = 0``), so pair it with a
    certificate that also sees the velocity, e.g. :class:`~netalt.certificates.LookaheadGoal`.

    A velocity command ``v*`` (from a nominal controller such as
    :class:`~netalt.nominal.GoToGoal`, or from an induced coupling) is tracked with the
    acceleration ``u = (v* - v) / tau`` (:meth:`velocity_to_input`).  With the default
    ``tau = 0.25`` s, ``GoToGoal()`` (gain 1) is critically damped: it settles at the goal
    instead of oscillating around it.

    Parameters
    ----------
    dim : int
        Dimension of the position (default 2).
    tau : float
        Time constant [s] of the velocity tracking, ``> 0``.
    """

    def __init__(self, dim: int = 2, *, tau: float = 0.25):
        if not isinstance(dim, int) or dim < 1:
            raise ValueError(f"DoubleIntegrator: dim must be a positive int, got {dim!r}")
        if not (isinstance(tau, (int, float)) and math.isfinite(tau) and tau > 0):
            raise ValueError(f"DoubleIntegrator: tau must be a finite number > 0, got {tau!r}")
        self.dim, self.tau = dim, float(tau)
        self.state_dim, self.input_dim, self.output_dim = 2 * dim, dim, dim

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.cat([x[:, self.dim:], torch.zeros_like(x[:, self.dim:])], -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        return self.constant_g().to(dtype=x.dtype, device=x.device).expand(x.shape[0], -1, -1)

    def constant_g(self) -> torch.Tensor:
        eye = torch.eye(self.dim, dtype=torch.float64)
        return torch.cat([torch.zeros_like(eye), eye], 0)

    def velocity_to_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """The acceleration ``(v - x_vel) / tau`` that tracks the output velocity ``v``."""
        return (v - x[:, self.dim:]) / self.tau

    def __repr__(self) -> str:
        return f"DoubleIntegrator(dim={self.dim}, tau={self.tau})"
