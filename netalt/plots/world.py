"""Figures in the plane: paths with starts, goals, direction and time marks; the interaction graph."""
from __future__ import annotations

import numpy as np

from ..runview import RunView
from ._base import agent_style, pyplot, save, tick_indices, view_of

__all__ = ["plot_trajectories", "plot_graph", "plot_comparison", "draw_edges", "graph_instants"]


def _arrow_at(ax, pts: np.ndarray, frac: float, color, scale: float) -> bool:
    """An arrowhead on the path ``pts (K, 2)`` at ``frac`` of its arc length; False if it has none."""
    ok = np.isfinite(pts).all(axis=1)
    pts = pts[ok]
    if len(pts) < 2:
        return False
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    if s[-1] < 1e-3 * scale:
        return False
    at = frac * s[-1]
    k1 = int(np.searchsorted(s, at))
    k0 = int(np.searchsorted(s, max(at - 0.04 * scale, 0.0)))
    k0 = min(k0, k1 - 1) if k1 > 0 else 0
    k1 = max(k1, k0 + 1)
    ax.annotate("", xy=pts[k1], xytext=pts[k0], zorder=4,
                arrowprops=dict(arrowstyle="-|>", color=color, lw=0, mutation_scale=13, shrinkA=0, shrinkB=0))
    return True


def _draw_paths(ax, v: RunView, cols, *, style="-", arrows=(0.35, 0.7), time_ticks=True, lw=1.6):
    pos = v.plane()
    scale = v.extent()
    idx, step = tick_indices(v.t) if time_ticks and v.T > 0 else (np.zeros(0, dtype=int), 0.0)
    for i in range(v.n):
        ax.plot(pos[:, i, 0], pos[:, i, 1], style, color=cols[i], lw=lw, zorder=2)
        for f in arrows:
            _arrow_at(ax, pos[:, i], f, cols[i], scale)
        if len(idx):
            ax.plot(pos[idx, i, 0], pos[idx, i, 1], "o", color=cols[i], ms=2.6, mec="k", mew=0.3, zorder=3,
                    gid="time_tick")
    # Goals under starts: in a swap an agent starts where another one ends.
    if v.goals is not None:
        g = v.plane(v.goals)
        ax.scatter(g[:, 0], g[:, 1], marker="*", s=170, c=cols, edgecolors="k", linewidths=0.5, zorder=5, gid="goal")
    ax.scatter(pos[0, :, 0], pos[0, :, 1], marker="o", s=42, facecolors="white", edgecolors=cols, linewidths=1.8,
               zorder=6, gid="start")
    return step


def _legend(ax, cols, labels, step, *, goals=True):
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=c, lw=2, label=lab) for c, lab in zip(cols, labels or [])]
    handles.append(Line2D([], [], ls="", marker="o", mfc="white", mec="k", ms=6, label="start"))
    if goals:
        handles.append(Line2D([], [], ls="", marker="*", mfc="0.6", mec="k", ms=11, label="goal"))
    if step:
        handles.append(Line2D([], [], ls="", marker="o", mfc="0.6", mec="k", ms=3, label=f"dot every {step:g} s"))
    handles.append(Line2D([], [], ls="", marker=r"$\rightarrow$", color="k", ms=10, label="direction"))
    return ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False,
                     borderaxespad=0.0)


def plot_trajectories(run, goals=None, *, colors=None, title: str = "", ax=None, path=None, labels=None,
                      style="-", t=None, weights=None, legend: bool | None = None, time_ticks: bool = True,
                      arrows=(0.35, 0.7), barriers: bool = True):
    """Paths in the plane: start (hollow circle, drawn over any goal), goal (star in the agent's
    colour), direction arrows, a dot every ``nice`` seconds, and a legend with each agent's
    weight (a colour bar of ``log10 w`` above :data:`~netalt.plots._base.LEGEND_MAX` agents).

    Parameters
    ----------
    run : RunView, Trajectory, dict, path, or array ``x (T+1, n, >=2)``
        With an array, ``goals (n, >=2)`` and optionally ``t (T+1,)`` and ``weights (n,)``.
    ax : matplotlib Axes, optional
        Draw into it (no file is written); else a new figure, saved to ``path`` when given.
    legend : bool, optional
        Draw the legend (or colour bar) to the right of the axes; default only for a figure of
        its own (in a grid of panels it would cover the next one: pass ``legend=True`` for the
        rightmost).
    barriers : bool
        Draw the run's barriers (:func:`~netalt.plots.barriers.draw_barriers`: obstacles, walls,
        and the barrier distance circles at the closest approach), if it has any.

    Returns
    -------
    The Axes.
    """
    v = view_of(run, goals, t=t, colors=colors, weights=weights, labels=labels)
    plt = pyplot()
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(6.4, 5))
    if legend is None:
        legend = own
    cols, labs, cbar = agent_style(v)
    step = _draw_paths(ax, v, cols, style=style, arrows=arrows, time_ticks=time_ticks)
    if barriers:
        from .barriers import closest_step, draw_barriers

        draw_barriers(ax, v, positions=v.plane()[closest_step(v)], colors=cols)
    if legend and labs is not None:
        _legend(ax, cols, labs, step, goals=v.goals is not None)
    if legend and cbar is not None:
        norm, cmap = cbar
        sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
        ax.figure.colorbar(sm, ax=ax, label=r"$\log_{10} w_i$", fraction=0.046, pad=0.04)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    if own:
        save(ax.figure, path)
    return ax


def draw_edges(ax, v: RunView, k: int, pos: np.ndarray, cols) -> list:
    """Draw step ``k``'s interaction graph at positions ``pos (n, 2)``: one-way edges as arrows
    in the source's colour, mutual pairs as one grey line.  Returns the artists."""
    src, dst, mutual = v.graph(k)
    arts = []
    for a, b in mutual:
        arts += ax.plot(pos[[a, b], 0], pos[[a, b], 1], color="0.45", lw=1.0, zorder=3, gid="edge_mutual")
    for a, b in zip(src.tolist(), dst.tolist()):
        arts.append(ax.annotate("", xy=pos[b], xytext=pos[a], zorder=3, gid="edge_oneway",
                                arrowprops=dict(arrowstyle="-|>", color=cols[a], lw=1.1, shrinkA=5, shrinkB=5,
                                                mutation_scale=10)))
    return arts


def graph_instants(v: RunView, count: int = 4) -> list[int]:
    """``count`` steps to draw the graph at: spread over the steps that have edges (evenly over
    the run when none do), always including the step with the most edges."""
    sizes = np.array([len(e[0]) for e in v.edges[:v.T]], dtype=np.int64)
    has = np.flatnonzero(sizes > 0)
    pool = has if len(has) else np.arange(v.T)
    if len(pool) == 0:
        return [0]
    pick = set(pool[np.linspace(0, len(pool) - 1, count).round().astype(int)].tolist())
    if len(has):
        pick.add(int(np.argmax(sizes)))
    while len(pick) > count:
        pick.discard(min(pick - {int(np.argmax(sizes))}, key=lambda k: sizes[k]))
    return sorted(pick)


def plot_graph(run, *, instants=None, path=None, title: str = "", count: int = 4):
    """The interaction graph at chosen steps, one panel each, over the faint full paths.

    Parameters
    ----------
    run : RunView, Trajectory, dict or path
        A run with recorded edges (``netalt run`` records them).
    instants : list of int, optional
        Steps ``k`` to draw; default :func:`graph_instants` (``count`` of them).

    Returns
    -------
    The Figure.
    """
    v = view_of(run)
    plt = pyplot()
    ks = list(instants) if instants is not None else graph_instants(v, count)
    fig, axes = plt.subplots(1, len(ks), figsize=(3.6 * len(ks) + 1.6, 3.9), squeeze=False)
    cols, labs, _ = agent_style(v)
    pos = v.plane()
    for ax, k in zip(axes[0], ks):
        for i in range(v.n):
            ax.plot(pos[:, i, 0], pos[:, i, 1], color=cols[i], lw=0.8, alpha=0.25)
            ax.plot(pos[:k + 1, i, 0], pos[:k + 1, i, 1], color=cols[i], lw=1.2, alpha=0.7)
        draw_edges(ax, v, k, pos[k], cols)
        ax.scatter(pos[k, :, 0], pos[k, :, 1], c=cols, s=36, edgecolors="k", linewidths=0.5, zorder=4)
        ne = len(v.edges[k][0]) if k < len(v.edges) else 0
        ax.set_title(f"t = {v.t[k]:.2f} s (step {k}, {ne} edges)", fontsize=9)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    if labs is not None:
        from matplotlib.lines import Line2D

        hs = [Line2D([], [], color=c, lw=2, label=lab) for c, lab in zip(cols, labs)]
        hs += [Line2D([], [], color="0.45", lw=1, label="mutual (both ways)"),
               Line2D([], [], color="k", marker=r"$\rightarrow$", ls="", ms=10, label="one way: src -> dst")]
        axes[0, -1].legend(handles=hs, loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8, frameon=False)
    fig.suptitle(title or f"{v.name}: interaction graph", fontsize=10)
    save(fig, path)
    return fig


def plot_comparison(runs: dict, goals=None, *, colors=None, path=None):
    """Side-by-side trajectories, one panel per labelled run: ``runs = {label: run}``, each a
    RunView/Trajectory/path or an array ``x (T+1, n, d)`` (then ``goals (n, p)``).  Runs with
    1-D outputs are drawn as output over time."""
    from .road import plot_positions

    plt = pyplot()
    views = {lab: view_of(r, goals, colors=colors) for lab, r in runs.items()}
    fig, axes = plt.subplots(1, len(views), figsize=(4.8 * len(views) + 1.8, 4.6), squeeze=False)
    for j, (ax, (label, v)) in enumerate(zip(axes[0], views.items())):
        if v.p >= 2:
            plot_trajectories(v, ax=ax, title=label, legend=j == len(views) - 1)
        else:
            plot_positions(ax, v, legend=j == len(views) - 1)
            ax.set_title(label)
    save(fig, path)
    return fig
