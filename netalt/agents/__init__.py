"""Agent types. Subclass :class:`Agent` for your own dynamics."""
from .base import Agent
from .double_integrator import DoubleIntegrator
from .single_integrator import SingleIntegrator
from .unicycle import Unicycle

AGENTS = {"single_integrator": SingleIntegrator, "unicycle": Unicycle, "double_integrator": DoubleIntegrator}

__all__ = ["Agent", "SingleIntegrator", "Unicycle", "DoubleIntegrator", "AGENTS"]
