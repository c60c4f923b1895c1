"""Figures of a run (paths, interaction graph, phi2, platoon panels), its animation, and sweep plots.

See docs/figures.md for a picture of each.

Every function takes a run as a :class:`~netalt.runview.RunView`, a
:class:`~netalt.trajectory.Trajectory`, the dict of :func:`~netalt.trajectory.load_trajectory`
or a run folder; :func:`plot_trajectories` and :func:`plot_phi2` also take plain arrays.
matplotlib is imported only when a figure is drawn, and the Agg backend is selected only if no
backend was chosen before.
"""
from __future__ import annotations

import os

from ..runview import agent_colors
from ._base import pyplot
from .animate import animate_run
from .barriers import draw_barriers
from .road import plot_road
from .series import plot_phi2
from .sweep import plot_sweep, read_results, sweep_parameters
from .world import plot_comparison, plot_graph, plot_trajectories

__all__ = ["agent_colors", "plot_trajectories", "plot_graph", "plot_phi2", "plot_road", "plot_comparison",
           "write_figures", "animate_run", "plot_sweep", "read_results", "sweep_parameters", "draw_barriers", "pyplot"]


def write_figures(run, out_dir: str, *, title: str = "") -> list[str]:
    """Write a run's figures to ``out_dir`` and return their paths.

    2-D outputs: ``trajectories.png`` (paths, starts, goals, direction, time dots, weights),
    ``graph.png`` (the interaction graph at four instants), ``phi2.png``.  1-D outputs (a
    platoon): ``trajectories.png`` is :func:`plot_road` (position, speed, power, gap) and
    ``phi2.png``.
    """
    from ..runview import as_view

    v = as_view(run)
    os.makedirs(out_dir, exist_ok=True)
    out = []

    def path(name):
        out.append(os.path.join(out_dir, name))
        return out[-1]

    if v.T == 0:
        return out
    if v.p >= 2:
        plot_trajectories(v, title=title, path=path("trajectories.png"))
        if any(len(e[0]) for e in v.edges):
            plot_graph(v, title=f"{title}: interaction graph" if title else "", path=path("graph.png"))
    else:
        plot_road(v, title=title, path=path("trajectories.png"))
    if "phi2" in v.fields and "sum_w_phi2" in v.fields:
        plot_phi2(v, title=title, path=path("phi2.png"))
    return out
