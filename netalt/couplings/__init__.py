"""Couplings: how agents affect each other. Subclass :class:`Coupling` for your own."""
from .base import Coupling
from .formation import Formation
from .repulsion import Repulsion

COUPLINGS = {"repulsion": Repulsion, "formation": Formation}

__all__ = ["Coupling", "Repulsion", "Formation", "COUPLINGS"]
