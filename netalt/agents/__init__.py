"""Agent types. Subclass :class:`Agent` for your own dynamics."""
from .base import Agent
from .double_integrator import DoubleIntegrator
from .rider import CruiseGoal, Rider
from .single_integrator import SingleIntegrator
from .unicycle import Unicycle

AGENTS = {"single_integrator": SingleIntegrator, "unicycle": Unicycle, "double_integrator": DoubleIntegrator, "rider": Rider}

__all__ = ["Agent", "SingleIntegrator", "Unicycle", "DoubleIntegrator", "Rider", "CruiseGoal", "AGENTS"]
