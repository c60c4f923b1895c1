"""Argument checks of the public constructors whose errors name the parameter and the value."""
from __future__ import annotations

import math
from typing import Iterable

import torch

__all__ = ["as_float64", "real", "is_choice"]


def _short(value, width: int = 80) -> str:
    r = repr(value)
    return r if len(r) <= width else r[: width - 3] + "..."


def as_float64(value, name: str) -> torch.Tensor:
    """``value`` (a number, nested lists of numbers, an array or a tensor) as a float64 tensor,
    on the graph of ``value`` if it has one; ``TypeError`` naming ``name`` for anything else
    (strings, None, tables, ragged lists)."""
    try:
        if isinstance(value, torch.Tensor) and value.is_complex():
            raise TypeError
        return torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError, OverflowError):
        raise TypeError(f"{name} must be a number or an array of numbers, got {_short(value)}") from None


def real(value, name: str, *, allow_inf: bool = False) -> float:
    """``value`` as a Python float: a real number (not a bool), never NaN, finite unless
    ``allow_inf``; ``TypeError`` / ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        if not (isinstance(value, torch.Tensor) and value.ndim == 0 and value.is_floating_point()):
            raise TypeError(f"{name} must be a number, got {_short(value)}")
    try:
        v = float(value)
    except OverflowError:  # an int beyond float range
        v = math.inf
    if math.isnan(v) or (math.isinf(v) and not allow_inf):
        raise ValueError(f"{name} must be a finite number, got {_short(value)}")
    return v


def is_choice(value, allowed: Iterable[str]) -> bool:
    """``value`` is one of the ``allowed`` names (False, not an error, for arrays and tables)."""
    return isinstance(value, str) and value in tuple(allowed)
