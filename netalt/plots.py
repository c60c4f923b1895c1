"""Figures in the paper's style: trajectories with goal stars, and phi2 over time."""
from __future__ import annotations

import numpy as np

__all__ = ["agent_colors", "plot_trajectories", "plot_phi2", "plot_comparison"]

_PALETTE = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray", "tab:olive", "tab:cyan"]


def agent_colors(n: int, colors=None) -> list:
    """One colour per agent: the given list, else the tab10 cycle."""
    if colors:
        return [colors[i % len(colors)] for i in range(n)]
    return [_PALETTE[i % len(_PALETTE)] for i in range(n)]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_trajectories(x: np.ndarray, goals: np.ndarray, *, colors=None, title: str = "", ax=None, path=None, labels=None, style="-"):
    """Paths of every agent, its start (circle) and its goal (star in its colour).

    ``x: (T+1, n, >=2)``, ``goals: (n, >=2)``.  Saves to ``path`` when given.
    """
    plt = _plt()
    own = ax is None
    if own:
        fig, ax = plt.subplots(figsize=(5, 5))
    n = x.shape[1]
    cols = agent_colors(n, colors)
    for i in range(n):
        lab = labels[i] if labels else f"agent {i}"
        ax.plot(x[:, i, 0], x[:, i, 1], style, color=cols[i], lw=1.6, label=lab)
        ax.plot(x[0, i, 0], x[0, i, 1], "o", color=cols[i], ms=6, mfc="white")
        ax.plot(goals[i, 0], goals[i, 1], "*", color=cols[i], ms=14, mec="k", mew=0.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    if own and path is not None:
        fig.tight_layout()
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return ax


def plot_phi2(t: np.ndarray, phi2: np.ndarray, sum_w_phi2: np.ndarray, *, colors=None, path=None, title=""):
    """``phi2_i`` of every agent (top) and ``sum_i w_i phi2_i`` (bottom) over time, as Fig. 3.

    ``t: (T,)``, ``phi2: (T, n)``, ``sum_w_phi2: (T,)``.
    """
    plt = _plt()
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(6, 5), sharex=True)
    cols = agent_colors(phi2.shape[1], colors)
    for i in range(phi2.shape[1]):
        a0.plot(t, phi2[:, i], color=cols[i], lw=1.2)
    a0.set_ylabel(r"$\phi^2_i$")
    a0.set_yscale("symlog", linthresh=1e-2)
    a0.grid(alpha=0.3)
    a1.plot(t, sum_w_phi2, color="k", lw=1.2)
    a1.axhline(0, color="r", lw=0.8, ls="--")
    a1.set_yscale("symlog", linthresh=1e-2)
    a1.set_ylabel(r"$\sum_i w_i \phi^2_i$")
    a1.set_xlabel("t [s]")
    a1.grid(alpha=0.3)
    if title:
        a0.set_title(title)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return fig


def plot_comparison(runs: dict, goals: np.ndarray, *, colors=None, path=None):
    """Side-by-side trajectories, one panel per labelled run: ``runs = {label: x (T+1, n, d)}``."""
    plt = _plt()
    fig, axes = plt.subplots(1, len(runs), figsize=(4.5 * len(runs), 4.5), squeeze=False)
    for ax, (label, x) in zip(axes[0], runs.items()):
        plot_trajectories(x, goals, colors=colors, title=label, ax=ax)
    fig.tight_layout()
    if path is not None:
        fig.savefig(path, dpi=130)
        plt.close(fig)
    return fig
