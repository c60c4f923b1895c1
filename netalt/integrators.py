"""Fixed-step integrators (zero-order hold on the input), in a registry."""
from __future__ import annotations

import torch

from .network import Network

__all__ = ["euler", "rk4", "INTEGRATORS"]


def euler(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One explicit Euler step. ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``."""
    return x + dt * net.xdot(x, u)


def rk4(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One classical Runge-Kutta step; the interaction graph is re-evaluated at every stage."""
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


INTEGRATORS = {"euler": euler, "rk4": rk4}
