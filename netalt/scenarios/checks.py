"""Field checks of the scenario layer: each raises :class:`ScenarioError` naming the field and value."""
from __future__ import annotations

import inspect
import math

import numpy as np

from .errors import ScenarioError

__all__ = ["REQUIRED", "WEIGHT_RANGE", "COORD_MAX", "GAIN_MAX", "is_int", "is_number", "number", "array", "per_agent", "weights",
           "colors", "edges", "param_types"]

REQUIRED = inspect.Parameter.empty
#: Accepted magnitudes of an importance weight: ``sum_i w_i phi2_i`` must stay finite.
WEIGHT_RANGE = (1e-150, 1e150)
#: Largest accepted |coordinate| of states, goals and offsets: ``V = 0.5 |y - y*|^2`` and its
#: derivatives must stay finite (goals of 1e308 overflowed the rule's rows at step 0).
COORD_MAX = 1e100
#: Largest accepted class-K gain: ``sigma1 sigma2 V`` must stay finite for every accepted state.
GAIN_MAX = 1e50


def is_int(v) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def is_number(v) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def number(v, field: str, *, gt=None, ge=None, what: str = "a finite number"):
    """``v`` is a finite real number (not a bool) with ``v > gt`` / ``v >= ge``."""
    ok = is_number(v) and math.isfinite(v) and (gt is None or v > gt) and (ge is None or v >= ge)
    if not ok:
        raise ScenarioError(f"{field} must be {what}, got {v!r}")
    return float(v)


def array(value, field: str, ndim, *, max_abs: float | None = None) -> np.ndarray:
    """A finite float64 array of ``ndim`` dimensions (an int or a tuple of allowed ones),
    entries of magnitude ``<= max_abs`` if given."""
    allowed = (ndim,) if isinstance(ndim, int) else tuple(ndim)
    if isinstance(value, (str, bytes, dict)) or isinstance(value, bool):
        raise ScenarioError(f"{field} must be a numeric array, got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise ScenarioError(f"{field} must be a numeric array (nested lists of numbers of equal length), got {value!r}") from None
    if _has_bool(value):
        raise ScenarioError(f"{field} must be a numeric array, got booleans in {value!r}")
    if _has_str(value):  # NumPy would read "1.0" as 1.0; later stages would not
        raise ScenarioError(f"{field} must be a numeric array, got strings in {value!r}")
    if arr.ndim not in allowed:
        want = " or ".join(f"{d}-D" for d in allowed)
        raise ScenarioError(f"{field} must be {want}, got shape {arr.shape} from {value!r}")
    if not np.isfinite(arr).all():
        raise ScenarioError(f"{field} must be finite, got {arr.tolist()}")
    if max_abs is not None and arr.size and np.abs(arr).max() > max_abs:
        raise ScenarioError(f"{field} must have entries of magnitude <= {max_abs:g} (V = 0.5 |y - y*|^2 and its "
                            f"derivatives must stay finite), got {np.abs(arr).max():g}")
    return arr


def _has_str(value) -> bool:
    if isinstance(value, (str, bytes)):
        return True
    if isinstance(value, (list, tuple)):
        return any(_has_str(v) for v in value)
    return False


def _has_bool(value) -> bool:
    if isinstance(value, bool):
        return True
    if isinstance(value, (list, tuple)):
        return any(_has_bool(v) for v in value)
    return False


def per_agent(value, field: str, n: int, *, gt=None, ge=None, scalar: bool = True) -> np.ndarray:
    """A number (if ``scalar``) or a list of ``n`` numbers, finite, with the given bound."""
    arr = array(value, field, (0, 1) if scalar else 1)
    if arr.ndim == 1 and arr.shape[0] != n:
        raise ScenarioError(f"{field} must have one entry per agent (n = {n}){' or be one number' if scalar else ''}, "
                            f"got {arr.shape[0]} entries: {value!r}")
    bad = (arr <= gt) if gt is not None else (arr < ge) if ge is not None else np.zeros(arr.shape, bool)
    if bad.any():
        op = f"> {gt}" if gt is not None else f">= {ge}"
        raise ScenarioError(f"{field} must be {op}, got {value!r}")
    return arr


def weights(value, field: str, n: int) -> None:
    """``None``, a number, ``n`` numbers, or a schedule ``[[t0, [...]], [t1, [...]], ...]``."""
    if value is None:
        return
    if isinstance(value, list) and value and isinstance(value[0], (list, tuple)):
        last = -math.inf
        for k, entry in enumerate(value):
            if not (isinstance(entry, (list, tuple)) and len(entry) == 2):
                raise ScenarioError(f"{field}[{k}] must be a pair [t, [w_1, ..., w_n]] of a schedule, got {entry!r}")
            t = number(entry[0], f"{field}[{k}][0] (a schedule time)")
            if t <= last:
                raise ScenarioError(f"{field} schedule times must be increasing, got {t!r} after {last!r}")
            last = t
            weights(entry[1], f"{field}[{k}][1]", n)
        return
    arr = per_agent(value, field, n)
    if (arr <= 0).any():
        raise ScenarioError(f"{field} must be > 0 (r_ij = w_j / w_i), got {value!r}")
    lo, hi = WEIGHT_RANGE
    bad = ~((arr >= lo) & (arr <= hi))
    if bad.any():
        raise ScenarioError(f"{field} must be in [{lo:g}, {hi:g}] (only the ratios r_ij = w_j / w_i matter, and "
                            f"sum_i w_i phi2_i must stay finite), got {value!r}")


def colors(value, field: str, n: int) -> None:
    """One valid matplotlib colour per agent."""
    if not isinstance(value, list) or len(value) != n:
        raise ScenarioError(f"{field} must be a list of {n} matplotlib colours (one per agent), got {value!r}")
    from matplotlib.colors import is_color_like

    for i, c in enumerate(value):
        if isinstance(c, bool) or not is_color_like(c):
            raise ScenarioError(f"{field}[{i}] is not a matplotlib colour: {c!r} (e.g. 'tab:blue', '#1f77b4', [0.1, 0.2, 0.5])")


def edges(value, field: str, n: int) -> None:
    """A list of ``[src, dst]`` pairs of agent indices ``0 .. n-1``."""
    if not isinstance(value, list):
        raise ScenarioError(f"{field} must be a list of [src, dst] pairs, got {value!r}")
    for k, e in enumerate(value):
        if not (isinstance(e, (list, tuple)) and len(e) == 2 and all(is_int(v) for v in e)):
            raise ScenarioError(f"{field}[{k}] must be a pair [src, dst] of agent indices, got {e!r}")
        for v in e:
            if not 0 <= v < n:
                raise ScenarioError(f"{field}[{k}] = {list(e)!r}: agent index {v} is not in 0..{n - 1}")


def param_types(table: dict, defaults: dict, where: str) -> None:
    """A value must be of the type of the constructor's default: a bool for a bool, a number
    for a number, a string for a string (other defaults are not checked here)."""
    for k, v in table.items():
        d = defaults.get(k, REQUIRED)
        if isinstance(d, bool):
            if not isinstance(v, bool):
                raise ScenarioError(f"{where}.{k} must be true or false, got {v!r}")
        elif is_number(d):  # a number, or a list (per-agent values; the constructor checks its shape)
            if not (is_number(v) or (isinstance(v, list) and v and all(is_number(e) for e in v))):
                raise ScenarioError(f"{where}.{k} must be a number, got {v!r}")
        elif isinstance(d, str) and not isinstance(v, str):
            raise ScenarioError(f"{where}.{k} must be a string, got {v!r}")
