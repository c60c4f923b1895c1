"""An animation of a run: agents moving with their trails and interaction graph, written as a GIF.

GIF through matplotlib's ``PillowWriter``: Pillow is a dependency of matplotlib itself, so this
works on any machine where netalt's figures work, with no system package.  (MP4 needs the
``ffmpeg`` executable, which pip does not install; ``path`` ending in ``.mp4`` uses it when
matplotlib finds it.)
"""
from __future__ import annotations

import numpy as np

from ..barriers.shapes import BarrierShapes, shapes_of
from ..runview import RunView
from ._base import agent_style, pyplot, view_of
from .barriers import draw_barriers
from .world import draw_edges

__all__ = ["animate_run", "frame_steps"]


def frame_steps(T: int, max_frames: int) -> np.ndarray:
    """The steps shown: at most ``max_frames`` evenly spaced over ``0..T``, the last one included."""
    if T <= 0:
        return np.zeros(1, dtype=np.int64)
    k = min(max_frames, T + 1)
    return np.unique(np.linspace(0, T, k).round().astype(np.int64))


def _limits(xy: np.ndarray, pad: float = 0.08):
    pts = xy.reshape(-1, 2)
    pts = pts[np.isfinite(pts).all(axis=1)]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    return lo - pad * span - 0.05, hi + pad * span + 0.05


def animate_run(run, path: str, *, fps: int = 15, max_frames: int = 120, dpi: int = 80, trail: bool = True) -> str:
    """Write an animation of a run to ``path`` and return the path.

    Parameters
    ----------
    run : RunView, Trajectory, dict or path
        A run (a folder written by ``netalt run`` works).
    path : str
        ``.gif`` (PillowWriter, always available) or ``.mp4`` (needs ``ffmpeg`` on ``PATH``).
    fps : int
        Frames per second of the file.
    max_frames : int
        At most this many frames, evenly spaced over the run (:func:`frame_steps`).
    dpi : int
        Resolution; 80 keeps an 8-agent, 120-frame GIF near 1 MB.
    trail : bool
        Draw each agent's path so far.
    """
    from matplotlib import animation

    v = view_of(run)
    plt = pyplot()
    xy = v.plane()  # 1-D outputs: one lane per agent
    frames = frame_steps(v.T, max_frames)
    cols, labs, _ = agent_style(v)
    fig, ax = plt.subplots(figsize=(7.4, 5) if v.p >= 2 else (8, 3))
    one_d = v.p < 2
    if v.goals is not None and not one_d:
        g = v.plane(v.goals)
        ax.scatter(g[:, 0], g[:, 1], marker="*", s=150, c=cols, edgecolors="k", linewidths=0.5, zorder=2)
    shapes = shapes_of(v)  # obstacles and walls once, the distance circles every frame
    draw_barriers(ax, BarrierShapes(obstacles=shapes.obstacles, walls=shapes.walls))
    trails = [ax.plot([], [], color=cols[i], lw=1.4, zorder=2)[0] for i in range(v.n)] if trail else []
    dots = ax.scatter(xy[0, :, 0], xy[0, :, 1], c=cols, s=50, edgecolors="k", linewidths=0.6, zorder=5)
    lo, hi = _limits(np.concatenate([xy.reshape(-1, 2)] + [np.stack([w[0], w[1]]) for w in shapes.walls]))
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    if one_d:
        ax.set_yticks(-np.arange(v.n), labs if labs is not None else [f"agent {i}" for i in range(v.n)], fontsize=8)
        ax.set_xlabel("position")
    else:
        ax.set_aspect("equal", adjustable="box")
    if not one_d and labs is not None:
        from matplotlib.lines import Line2D

        ax.legend(handles=[Line2D([], [], color=c, lw=2, label=lab) for c, lab in zip(cols, labs)],
                  loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=7.5, frameon=False)
    ax.grid(alpha=0.3)
    clock = ax.set_title(v.name, fontsize=10)
    fig.tight_layout()
    edges: list = []

    def draw(k):
        for a in edges:
            a.remove()
        edges.clear()
        for i, ln in enumerate(trails):
            ln.set_data(xy[:k + 1, i, 0], xy[:k + 1, i, 1])
        dots.set_offsets(xy[k])
        if k < v.T:
            edges.extend(draw_edges(ax, v, int(k), xy[k], cols))
        if shapes.distance:
            edges.extend(draw_barriers(ax, BarrierShapes(distance=shapes.distance), positions=xy[k], colors=cols))
        if one_d:  # follow the riders along the road
            span = max(np.ptp(xy[k, :, 0]), 1.0)
            ax.set_xlim(xy[k, :, 0].min() - 0.3 * span, xy[k, :, 0].max() + 0.3 * span)
        clock.set_text(f"{v.name}   t = {v.t[k]:.2f} s   step {k}/{v.T}")
        return [dots, clock, *trails, *edges]

    anim = animation.FuncAnimation(fig, draw, frames=frames, blit=False, repeat=False)
    writer = animation.FFMpegWriter(fps=fps) if str(path).endswith(".mp4") else animation.PillowWriter(fps=fps)
    anim.save(path, writer=writer, dpi=dpi)
    plt.close(fig)
    return path
