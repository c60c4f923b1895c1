"""Unicycle steered through a look-ahead point."""
from __future__ import annotations

import math

import torch

from .base import Agent

__all__ = ["Unicycle"]


class Unicycle(Agent):
    """Unicycle ``(px, py, theta)' = (v cos theta, v sin theta, omega)``, input ``u = (v, omega)``.

    The output is the look-ahead point ``y = (px + l cos theta, py + l sin theta)``, whose
    velocity ``y' = T(theta) u`` with ``T = [[cos, -l sin], [sin, l cos]]`` is invertible for
    ``l > 0``: a certificate on ``y`` has relative degree one.  ``g`` depends on the state,
    so ``L_g^2 V`` has a ``dg/dx`` part.

    The heading is kept in ``[-pi, pi]`` (:meth:`wrap_state`, applied by ``simulate`` after
    every step): the trajectory's ``x[..., 2]`` never drifts to many turns.  ``f``, ``g`` and
    the output are 2 pi-periodic in ``theta``, so this is the same state; a certificate of your
    own on ``theta`` must be periodic too (``1 - cos(theta - theta*)``, not ``(theta - theta*)^2``).
    """

    state_dim = 3
    input_dim = 2
    output_dim = 2

    def __init__(self, lookahead: float = 0.1):
        if not (isinstance(lookahead, (int, float)) and lookahead > 0):
            raise ValueError(f"Unicycle: lookahead must be a number > 0, got {lookahead!r}")
        self.lookahead = float(lookahead)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        return torch.zeros_like(x)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        th = x[:, 2]
        z = torch.zeros_like(th)
        # The rows (c, 0), (s, 0), (0, 1) as one stack: fewer autograd nodes to go through
        # in each of the term computation's backward passes.
        return torch.stack([torch.cos(th), z, torch.sin(th), z, z, torch.ones_like(th)], -1).view(-1, 3, 2)

    def output(self, x: torch.Tensor) -> torch.Tensor:
        l = self.lookahead
        return torch.stack([x[:, 0] + l * torch.cos(x[:, 2]), x[:, 1] + l * torch.sin(x[:, 2])], -1)

    def wrap_state(self, x: torch.Tensor) -> torch.Tensor:
        """The heading moved into ``[-pi, pi]`` by whole turns (left bit for bit where it is already there)."""
        th = x[:, 2]
        out = th.abs() > math.pi
        if not bool(out.any()):
            return x
        turns = torch.round(th / (2 * math.pi))
        return torch.cat([x[:, :2], torch.where(out, th - 2 * math.pi * turns, th).unsqueeze(-1), x[:, 3:]], -1)

    def velocity_to_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """``T(theta)^{-1} v = (c v_0 + s v_1, (c v_1 - s v_0) / l)``, linear in ``v``."""
        c, s, l = torch.cos(x[:, 2]), torch.sin(x[:, 2]), self.lookahead
        return torch.stack([c * v[:, 0] + s * v[:, 1], (c * v[:, 1] - s * v[:, 0]) / l], -1)

    def coupling_input(self, x: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
        """:meth:`velocity_to_input` itself: it is linear in ``v`` (no evaluation at ``v = 0``)."""
        return self.velocity_to_input(x, v)
