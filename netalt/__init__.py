"""netalt: Hamilton's rule for altruism in multi-agent systems.

The public surface is small: build a :class:`Network` from agents, couplings and a
certificate, wrap it in a :class:`HamiltonFilter`, and :func:`simulate` it.
"""
from .agents import Agent, CruiseGoal, DoubleIntegrator, Rider, SingleIntegrator, Unicycle
from .certificates import Certificate, LookaheadGoal, QuadraticGoal
from .couplings import Coupling, Drafting, Formation, Repulsion
from .edges import EdgeIndex
from .filter import FilterOutput, HamiltonFilter
from .importance import Importance
from .network import Network
from .nominal import GoToGoal, MinNormCLF, NominalController
from .qp import InputBounds, QPResult
from .rule import RuleOptions
from .simulate import SimulationError, simulate
from .terms import LieTerms, lie_terms
from .trajectory import Trajectory, load_trajectory

__version__ = "0.1.0"

__all__ = [
    "Agent", "SingleIntegrator", "Unicycle", "DoubleIntegrator", "Rider", "CruiseGoal",
    "Certificate", "QuadraticGoal", "LookaheadGoal",
    "Coupling", "Repulsion", "Formation", "Drafting", "EdgeIndex",
    "Network", "LieTerms", "lie_terms",
    "RuleOptions", "Importance", "NominalController", "MinNormCLF", "GoToGoal",
    "InputBounds", "QPResult", "HamiltonFilter", "FilterOutput",
    "simulate", "SimulationError", "Trajectory", "load_trajectory",
]
