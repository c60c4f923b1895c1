"""Barriers in the plane: obstacles, the arena's walls and the pairwise barrier distance."""
from __future__ import annotations

import numpy as np

from ..barriers.shapes import BarrierShapes, shapes_of

__all__ = ["draw_barriers", "closest_step"]


def closest_step(view) -> int:
    """The step of the run's closest approach (``min_separation``), else the last state."""
    sep = view.fields.get("min_separation")
    if sep is None or len(sep) == 0 or not np.isfinite(np.asarray(sep, dtype=np.float64)).any():
        return view.T
    return int(np.nanargmin(np.asarray(sep, dtype=np.float64)))


def draw_barriers(ax, shapes: BarrierShapes | object, *, positions=None, colors=None) -> list:
    """Draw barrier ``shapes`` into ``ax`` and return the artists.

    ``shapes`` is a :class:`~netalt.barriers.shapes.BarrierShapes` or a run (a
    :class:`~netalt.runview.RunView`: its ``meta["barriers"]`` or spec). Obstacles are grey discs
    (gid ``barrier_obstacle``) with the margin's outline dashed (``barrier_obstacle_margin``);
    walls a black box (``barrier_wall``) with the safe inner box dashed (``barrier_wall_margin``);
    a pairwise distance ``D`` a circle of radius ``D/2`` about each of ``positions (n, 2)``
    (``barrier_distance``, in the agents' ``colors``): two circles overlap exactly when the
    pair is closer than ``D``.
    """
    from matplotlib.patches import Circle, Rectangle

    if not isinstance(shapes, BarrierShapes):
        shapes = shapes_of(shapes)
    arts = []
    for c, r, margin in shapes.obstacles:
        arts.append(ax.add_patch(Circle(c, r, facecolor="0.75", edgecolor="0.35", lw=0.8, zorder=1, gid="barrier_obstacle")))
        if margin > 0:
            arts.append(ax.add_patch(Circle(c, r + margin, fill=False, edgecolor="0.35", ls="--", lw=0.8, zorder=1,
                                            gid="barrier_obstacle_margin")))
    for lo, hi, margin in shapes.walls:
        arts.append(ax.add_patch(Rectangle(lo, *(hi - lo), fill=False, edgecolor="k", lw=1.4, zorder=1, gid="barrier_wall")))
        if margin > 0:
            arts.append(ax.add_patch(Rectangle(lo + margin, *(hi - lo - 2 * margin), fill=False, edgecolor="0.4", ls="--",
                                               lw=0.8, zorder=1, gid="barrier_wall_margin")))
    if shapes.distance and positions is not None:
        pos = np.asarray(positions, dtype=np.float64)
        for i, p in enumerate(pos):
            if np.isfinite(p).all():
                col = "0.4" if colors is None else colors[i]
                arts.append(ax.add_patch(Circle(p, shapes.distance / 2, fill=False, edgecolor=col, lw=0.9, alpha=0.8,
                                                zorder=4, gid="barrier_distance")))
    return arts
