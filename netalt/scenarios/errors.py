"""The one error type of the scenario layer."""
from __future__ import annotations

from ..suggest import suggest

__all__ = ["ScenarioError", "suggest"]


class ScenarioError(ValueError):
    """A scenario field is missing, misspelt, of the wrong type or out of range; the message
    names the field, the value it got and what is allowed."""
