"""The "did you mean" hint of every error message about a misspelt name."""
from __future__ import annotations

import difflib
from typing import Iterable

__all__ = ["suggest"]


def suggest(value, allowed: Iterable) -> str:
    """``"; did you mean 'x'?"`` for the allowed name closest to ``value``, else ``""``."""
    close = difflib.get_close_matches(str(value), [str(a) for a in allowed], n=1)
    return f"; did you mean {close[0]!r}?" if close else ""
