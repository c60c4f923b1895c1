"""The :class:`Coupling` abstraction: how agents affect each other, and who interacts."""
from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Literal

import torch

from ..edges import EdgeIndex

__all__ = ["Coupling"]


class Coupling(ABC):
    """A pairwise-additive interaction between agents.

    Agent ``i``'s drift is ``fbar_i = f_i(x_i) + sum_{j in N_i^+} c(x_i, x_j)`` for a *natural*
    coupling, or ``fbar_i = f_i(x_i) + g_i(x_i) k_i(x_i, sum_{j in N_i^+} v(x_i, x_j))`` for an
    *induced* one (``eq:induced_net_dyn``: a velocity command ``u_{N_i}`` added through ``g_i``;
    ``k_i`` is the agent's :meth:`~netalt.agents.Agent.velocity_to_input`).

    Subclass it and write :meth:`edges` (who interacts, as an :class:`~netalt.edges.EdgeIndex`
    with edge ``(src, dst)`` meaning *src affects dst*) and :meth:`pair` (the effect of one
    edge).  ``pair`` must be differentiable in both states: netalt takes the second-order
    CCLF terms of every edge by autograd.

    Attributes
    ----------
    kind : {"induced", "natural"}
        ``"induced"``: :meth:`pair` returns an output-space velocity ``(E, p)``.
        ``"natural"``: :meth:`pair` returns a state-space drift ``(E, d)``.
    """

    kind: Literal["induced", "natural"] = "induced"

    @abstractmethod
    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        """Who interacts now. ``x: (B, n, d)``, ``y: (B, n, p)`` (no gradient needed)."""

    @abstractmethod
    def pair(
        self,
        x_dst: torch.Tensor,
        x_src: torch.Tensor,
        y_dst: torch.Tensor,
        y_src: torch.Tensor,
        edges: EdgeIndex,
    ) -> torch.Tensor:
        """Effect of ``src`` on ``dst`` for every edge.

        ``x_dst, x_src: (E, d)``, ``y_dst, y_src: (E, p)`` ``-> (E, p)`` (induced) or
        ``(E, d)`` (natural).
        """

    def check(self, n: int, p: int) -> None:
        """Check that the coupling fits a team of ``n`` agents with output size ``p``.

        :class:`~netalt.network.Network` calls it at construction; raise ``ValueError``
        naming the mismatched field. The default accepts every team.
        """

    def is_symmetric(self) -> bool:
        """True when every edge ``(j, i)`` comes with ``(i, j)`` (an undirected graph)."""
        return False

    def __repr__(self) -> str:
        return f"{type(self).__name__}(kind={self.kind!r})"
