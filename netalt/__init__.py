"""netalt: Hamilton's rule for altruism in multi-agent systems.

The public surface is small: build a :class:`Network` from agents, couplings and a
certificate, wrap it in a :class:`HamiltonFilter`, and :func:`simulate` it.
"""
from __future__ import annotations

import importlib
import sys
import types

#: Where each public name lives.  Resolved on first use, so that ``import netalt`` (and
#: ``netalt list``) does not pay for torch until something needs it.
_WHERE = {
    "Agent": "agents", "CruiseGoal": "agents", "DoubleIntegrator": "agents", "Rider": "agents",
    "SingleIntegrator": "agents", "Unicycle": "agents", "Certificate": "certificates",
    "LookaheadGoal": "certificates", "QuadraticGoal": "certificates", "Coupling": "couplings",
    "Drafting": "couplings", "Formation": "couplings", "Repulsion": "couplings", "EdgeIndex": "edges",
    "FilterOutput": "filter", "HamiltonFilter": "filter", "Importance": "importance", "Network": "network",
    "GoToGoal": "nominal", "MinNormCLF": "nominal", "NominalController": "nominal", "OwnGoalCLF": "nominal", "InputBounds": "qp",
    "QPResult": "qp", "RuleOptions": "rule", "SimulationError": "simulate", "simulate": "simulate",
    "LieTerms": "terms", "lie_terms": "terms", "Trajectory": "trajectory", "load_trajectory": "trajectory",
}


class _Package(types.ModuleType):
    """The ``netalt`` package with lazily resolved public names."""

    def __getattr__(self, name):
        mod = _WHERE.get(name)
        if mod is None:
            raise AttributeError(f"module 'netalt' has no attribute {name!r}")
        value = getattr(importlib.import_module(f".{mod}", __name__), name)
        super().__setattr__(name, value)
        return value

    def __setattr__(self, name, value):
        # Importing the submodule netalt.simulate binds it on the package, which would hide the
        # function netalt.simulate: keep the public name (as the eager imports used to).
        if name in _WHERE and isinstance(value, types.ModuleType):
            return
        super().__setattr__(name, value)

    def __dir__(self):
        return sorted(set(super().__dir__()) | set(_WHERE))


__version__ = "0.1.0"

__all__ = [
    "Agent", "SingleIntegrator", "Unicycle", "DoubleIntegrator", "Rider", "CruiseGoal",
    "Certificate", "QuadraticGoal", "LookaheadGoal",
    "Coupling", "Repulsion", "Formation", "Drafting", "EdgeIndex",
    "Network", "LieTerms", "lie_terms",
    "RuleOptions", "Importance", "NominalController", "MinNormCLF", "OwnGoalCLF", "GoToGoal",
    "InputBounds", "QPResult", "HamiltonFilter", "FilterOutput",
    "simulate", "SimulationError", "Trajectory", "load_trajectory",
]

sys.modules[__name__].__class__ = _Package
