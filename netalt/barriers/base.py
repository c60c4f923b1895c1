"""The :class:`Barrier` abstraction: a set of safety constraints ``h_c(x) >= 0``.

A barrier lists its constraints (:class:`BarrierIndex`: which agent or pair of agents each
involves) and evaluates ``h`` on them; netalt differentiates ``h`` by autograd along the
network's flow (:mod:`netalt.barriers.terms`) and turns each constraint into linear rows
``A u <= b`` of the agents' QPs (:mod:`netalt.barriers.rows`).
"""
from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch

__all__ = ["Barrier", "BarrierIndex"]


@dataclass
class BarrierIndex:
    """The ``K`` constraints of one barrier over a batch of scenarios.

    Attributes
    ----------
    batch : (K,) int64, the scenario of each constraint
    a : (K,) int64, the first agent
    b : (K,) int64, the second agent, or ``-1`` for a one-agent constraint (obstacle, wall)
    tag : (K,) int64, which obstacle / wall / pair kind (the barrier's own label)
    """

    batch: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor
    tag: torch.Tensor

    @property
    def num(self) -> int:
        return int(self.a.numel())

    @property
    def pairwise(self) -> torch.Tensor:
        """(K,) bool: the constraint involves two agents."""
        return self.b >= 0

    @staticmethod
    def empty(device="cpu") -> "BarrierIndex":
        z = torch.zeros(0, dtype=torch.int64, device=device)
        return BarrierIndex(z, z, z.clone(), z.clone())


class Barrier(ABC):
    """A set of control barrier functions ``h_c(x) >= 0`` (the safe set), pairwise or per agent.

    Subclass it and write :meth:`constraints` (which agents each constraint involves, as a
    :class:`BarrierIndex`) and :meth:`h` (its value, differentiable in both states).  Like
    :class:`~netalt.couplings.Coupling`, everything else is derived by autograd.

    Each constraint is enforced as an exponential (high-order) CBF: with ``h' = L_f h + L_g h u``,

    - relative degree one (``L_g h != 0``): ``L_f h + L_g h u + alpha1 h >= 0``;
    - relative degree two (``L_g h = 0``):
      ``L_f^2 h + L_g L_f h u + (alpha1 + alpha2) L_f h + alpha1 alpha2 h >= 0``, i.e.
      ``psi2 = psi1' + alpha2 psi1 >= 0`` with ``psi1 = h' + alpha1 h`` (poles ``-alpha1, -alpha2``).

    The relative degree is found per constraint (``L_g h`` zero to round-off or not) unless
    :attr:`relative_degree` fixes it.  A pairwise constraint ``c_a u_a + c_b u_b + d >= 0``
    is shared between its two agents (:mod:`netalt.barriers.rows`).

    Parameters
    ----------
    alpha1, alpha2 : float
        The class-K gains (CBF poles) [1/s], ``> 0``.
    relative_degree : {None, 1, 2}
        None (default): per constraint, from ``L_g h``.
    split : {"importance", "equal"}
        How a pairwise constraint is shared: ``"equal"`` halves (the decentralized barrier
        certificates of Wang, Ames and Egerstedt); ``"importance"`` by the agents' weights (the
        more important agent takes the smaller part of a burden and the larger part of a slack).
    """

    def __init__(self, *, alpha1: float = 1.0, alpha2: float = 1.0, relative_degree: int | None = None,
                 split: str = "importance"):
        for name, val in (("alpha1", alpha1), ("alpha2", alpha2)):
            if not (isinstance(val, (int, float)) and not isinstance(val, bool) and math.isfinite(val) and val > 0):
                raise ValueError(f"{type(self).__name__}: {name} must be a finite number > 0, got {val!r}")
        if relative_degree not in (None, 1, 2):
            raise ValueError(f"{type(self).__name__}: relative_degree must be None, 1 or 2, got {relative_degree!r}")
        if split not in ("importance", "equal"):
            raise ValueError(f"{type(self).__name__}: split must be 'importance' or 'equal', got {split!r}")
        self.alpha1, self.alpha2 = float(alpha1), float(alpha2)
        self.relative_degree = relative_degree
        self.split = split

    @abstractmethod
    def constraints(self, x: torch.Tensor, y: torch.Tensor) -> BarrierIndex:
        """Which constraints exist now. ``x: (B, n, d)``, ``y: (B, n, p)`` (no gradient needed)."""

    @abstractmethod
    def h(self, x_a: torch.Tensor, y_a: torch.Tensor, x_b: torch.Tensor, y_b: torch.Tensor,
          index: BarrierIndex) -> torch.Tensor:
        """Barrier values ``(K,)``; ``>= 0`` is safe.

        ``x_a, x_b: (K, d)``, ``y_a, y_b: (K, p)``; for a one-agent constraint (``index.b = -1``)
        ``x_b, y_b`` are zeros and must not be used.
        """

    def check(self, n: int, p: int) -> None:
        """Check that the barrier fits a team of ``n`` agents with output size ``p`` (raise
        ``ValueError`` naming the field). The default accepts every team."""

    def params(self) -> dict:
        """The gains and split (for ``repr`` and trajectory metadata)."""
        return dict(alpha1=self.alpha1, alpha2=self.alpha2, relative_degree=self.relative_degree, split=self.split)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in self.params().items())})"
