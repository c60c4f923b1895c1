"""Safety barriers beside Hamilton's rule: control barrier functions as rows ``A u <= b``.

One module per kind; :class:`Barrier` is the base class a user subclasses (like
:class:`~netalt.couplings.Coupling`).  See docs/barriers.md.
"""
from .base import Barrier, BarrierIndex
from .enforce import BarrierOutput, enforce
from .gap import WheelGap
from .obstacles import CircularObstacles
from .pairwise import PairwiseDistance
from .rows import BarrierRows, barrier_rows, shares
from .terms import BarrierTerms, barrier_terms
from .walls import ArenaWalls

#: Registry of barrier kinds (``[[barriers]] type = "..."`` in a scenario).
BARRIERS = {"pairwise": PairwiseDistance, "obstacles": CircularObstacles, "walls": ArenaWalls, "wheel_gap": WheelGap}

__all__ = ["Barrier", "BarrierIndex", "BarrierTerms", "BarrierRows", "BarrierOutput", "PairwiseDistance",
           "CircularObstacles", "ArenaWalls", "WheelGap", "BARRIERS", "barrier_terms", "barrier_rows", "shares", "enforce"]
