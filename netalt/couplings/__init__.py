"""Couplings: how agents affect each other. Subclass :class:`Coupling` for your own."""
from .base import Coupling, check_pair_vjp
from .drafting import Drafting
from .formation import Formation
from .repulsion import Repulsion

COUPLINGS = {"repulsion": Repulsion, "formation": Formation, "drafting": Drafting}

__all__ = ["Coupling", "check_pair_vjp", "Repulsion", "Formation", "Drafting", "COUPLINGS"]
