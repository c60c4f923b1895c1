"""What the barriers look like in the plane: obstacles, arena walls, barrier distance circles.

A run keeps its barriers as plain tables (``Trajectory.meta["barriers"]``, written by
:class:`~netalt.barriers.record.BarrierFields`, or the scenario spec's ``[[barriers]]``), so a
figure or a Rerun recording can draw them from a saved file without the barrier objects.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["BarrierShapes", "describe_barriers", "barrier_shapes", "shapes_of", "circle_outline"]


def describe_barriers(barriers) -> list[dict]:
    """``[{"type": kind, **params}]`` of each barrier (the registry key of its class, else the
    class name): the same keys as a scenario's ``[[barriers]]`` table."""
    from . import BARRIERS

    kind_of = {cls: name for name, cls in BARRIERS.items()}
    return [{"type": kind_of.get(type(b), type(b).__name__), **{k: _plain(v) for k, v in b.params().items()}}
            for b in barriers]


def _plain(value):
    """A JSON-safe copy of a parameter (a user's ``params()`` may hold tensors or arrays), so that
    saving the trajectory's meta never fails on it; anything else unknown becomes its ``repr``."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if hasattr(value, "tolist"):  # torch tensors and numpy arrays
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    return repr(value)


@dataclass
class BarrierShapes:
    """The drawable part of a run's barriers, in the first two output coordinates.

    Attributes
    ----------
    obstacles : list of (center (2,), radius, margin): keep-out discs (``radius + margin`` is
        where the barrier's ``h = 0``)
    walls : list of (lower (2,), upper (2,), margin): the arena box and its safe inner box
    distance : float or None, the pairwise barrier distance ``D`` (drawn as a circle of radius
        ``D/2`` around every agent: two circles touch exactly when the pair is at ``D``)
    """

    obstacles: list = field(default_factory=list)
    walls: list = field(default_factory=list)
    distance: float | None = None

    def __bool__(self) -> bool:
        return bool(self.obstacles or self.walls or self.distance)


def barrier_shapes(tables, p: int) -> BarrierShapes:
    """The :class:`BarrierShapes` of barrier ``tables`` (``describe_barriers`` output or spec
    tables) for outputs of size ``p``; nothing for 1-D outputs (a rider's ``WheelGap`` has no
    place in the plane) or for kinds without a shape."""
    out = BarrierShapes()
    if p < 2:
        return out
    for t in tables or ():
        kind = t.get("type")
        if kind == "obstacles":
            c = np.asarray(t["centers"], dtype=np.float64).reshape(-1, p)[:, :2]
            r = np.broadcast_to(np.asarray(t["radii"], dtype=np.float64), (c.shape[0],))
            out.obstacles += [(c[k], float(r[k]), float(t.get("margin", 0.0))) for k in range(c.shape[0])]
        elif kind == "walls":
            lo = np.asarray(t["lower"], dtype=np.float64)[:2]
            hi = np.asarray(t["upper"], dtype=np.float64)[:2]
            out.walls.append((lo, hi, float(t.get("margin", 0.0))))
        elif kind == "pairwise":
            d = float(t["distance"])
            out.distance = d if out.distance is None else max(out.distance, d)
    return out


def circle_outline(center, radius: float, k: int = 48) -> np.ndarray:
    """A closed polygon ``(k + 1, 2)`` on the circle of ``radius`` about ``center (2,)``."""
    a = np.linspace(0.0, 2.0 * np.pi, k + 1)
    return np.stack([center[0] + radius * np.cos(a), center[1] + radius * np.sin(a)], axis=-1)


def shapes_of(view) -> BarrierShapes:
    """The barrier shapes of a :class:`~netalt.runview.RunView`: from ``meta["barriers"]`` (any
    run of a filter with barriers), else the scenario spec's ``barriers``."""
    tables = view.meta.get("barriers") or view.spec.get("barriers") or []
    return barrier_shapes(tables, view.p)
