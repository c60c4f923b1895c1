"""Task importance ``w_i(t) > 0``: constant, scheduled, or any callable of time."""
from __future__ import annotations

from typing import Callable

import torch

from .checks import as_float64

__all__ = ["Importance"]


class Importance:
    """The importance of every agent's task, possibly varying in time.

    Parameters
    ----------
    value : (n,) or (B, n) array, or callable ``t -> (n,) or (B, n)``, or schedule
        A schedule is a sequence of ``(t_start, weights)`` pairs, piecewise constant, sorted
        by time, the first starting at ``t <= 0``.

    Weights must be finite and ``> 0`` (``r_ij = w_j / w_i`` divides by them).
    """

    def __init__(self, value):
        self._fn: Callable | None = None
        self._schedule: list[tuple[float, torch.Tensor]] | None = None
        self._const: torch.Tensor | None = None
        if callable(value):
            self._fn = value
        elif isinstance(value, (list, tuple)) and value and isinstance(value[0], (list, tuple)) and len(value[0]) == 2 and not _is_number(value[0][1]):
            times = [float(t) for t, _ in value]
            if times != sorted(times):
                raise ValueError(f"weights schedule times must be increasing, got {times}")
            self._schedule = [(float(t), _check(w, f"weights schedule entry at t={t}")) for t, w in value]
        else:
            self._const = _check(value, "weights")

    def __call__(self, t: float, B: int, n: int, *, dtype=torch.float64, device="cpu") -> torch.Tensor:
        """Weights at time ``t`` as ``(B, n)``."""
        if self._const is not None:
            w = self._const
        elif self._schedule is not None:
            w = self._schedule[0][1]
            for t0, wk in self._schedule:
                if t >= t0 - 1e-12:
                    w = wk
        else:
            w = _check(self._fn(t), f"weights({t})")
        w = w.to(dtype=dtype, device=device)
        try:
            return w.expand(B, n)
        except RuntimeError:
            raise ValueError(f"weights of shape {tuple(w.shape)} do not fit (B, n) = ({B}, {n})") from None

    def check_agents(self, n: int) -> None:
        """Raise ``ValueError`` if a constant or scheduled weight cannot fit ``n`` agents (its last
        axis must be ``n`` or 1, at most 2 axes). Callables are checked at each call."""
        entries = [("weights", self._const)] if self._const is not None else []
        if self._schedule is not None:
            entries = [(f"weights schedule entry at t={t}", w) for t, w in self._schedule]
        for name, w in entries:
            if w.ndim > 2 or w.shape[-1] not in (1, n):
                raise ValueError(f"Invalid shape for {name}: got {tuple(w.shape)}, expected (n,), (B, n) or (1,) "
                                 f"with n = {n} agents")

    def describe(self):
        if self._const is not None:
            return self._const.tolist()
        if self._schedule is not None:
            return [[t, w.tolist()] for t, w in self._schedule]
        return repr(self._fn)


def _is_number(v) -> bool:
    return isinstance(v, (int, float))


def _check(w, name) -> torch.Tensor:
    t = as_float64(w, name)
    if t.ndim == 0:
        t = t.reshape(1)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {t.tolist()}")
    if (t <= 0).any():
        bad = t[t <= 0][0].item()
        raise ValueError(f"{name} must be > 0 (r_ij = w_j / w_i), got {bad} in {t.tolist()}")
    return t
