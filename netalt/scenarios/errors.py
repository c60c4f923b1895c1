"""The one error type of the scenario layer."""
from __future__ import annotations

import difflib

__all__ = ["ScenarioError", "suggest"]


class ScenarioError(ValueError):
    """A scenario field is missing, misspelt, of the wrong type or out of range; the message
    names the field, the value it got and what is allowed."""


def suggest(key, allowed) -> str:
    """``"; did you mean 'x'?"`` for the closest allowed name, else ``""``."""
    close = difflib.get_close_matches(str(key), [str(a) for a in allowed], n=1)
    return f"; did you mean {close[0]!r}?" if close else ""
