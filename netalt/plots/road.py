"""Figures for agents with 1-D outputs (a platoon on a road): position, speed, input and gap over time."""
from __future__ import annotations

import numpy as np

from ..runview import RunView
from ._base import agent_style, infeasible_label, pyplot, save, shade_steps, view_of

__all__ = ["plot_road", "plot_positions", "gaps_ahead"]


def gaps_ahead(y: np.ndarray, *, length: float = 0.0) -> np.ndarray:
    """Distance from each agent to the nearest one ahead, minus ``length`` (a bike's length
    gives the wheel gap): ``y (T+1, n)`` positions -> ``(T+1, n)``, NaN for the front agent."""
    d = y[:, None, :] - y[:, :, None]  # d[k, i, j] = y_j - y_i
    ahead = np.where(d > 0, d, np.inf)
    g = ahead.min(axis=-1)
    return np.where(np.isfinite(g), g - length, np.nan)


def _is_rider(v: RunView) -> bool:
    agents = v.spec.get("agents") or {}
    return agents.get("type") == "rider"


def _bike_length(v: RunView) -> float:
    for c in v.spec.get("couplings") or []:
        if c.get("type") == "drafting":
            return float(c.get("bike_length", 0.0))
    return 0.0


def plot_positions(ax, v: RunView, *, legend: bool = True, edges_every: int | None = None):
    """Output ``y_i(t)`` of every agent relative to the team's mean (so the order and the gaps
    show at any distance), a cross where each agent first reaches its goal, and, at about 12
    instants, the interaction edges as vertical arrows ``src -> dst`` in the source's colour."""
    cols, labs, _ = agent_style(v)
    y = v.y[..., 0]
    rel = y - np.nanmean(y, axis=1, keepdims=True)
    tol = float(v.spec.get("arrive_tol", 0.05))
    for i in range(v.n):
        ax.plot(v.t, rel[:, i], color=cols[i], lw=1.4, label=None if labs is None else labs[i])
        if v.goals is not None:
            hit = np.flatnonzero(np.abs(y[:, i] - v.goals[i, 0]) <= tol)
            if len(hit):
                ax.plot(v.t[hit[0]], rel[hit[0], i], "x", color=cols[i], ms=7, mew=1.6, gid="arrival")
    every = edges_every or max(1, v.T // 12)
    for k in range(0, v.T, every):
        src, dst, mutual = v.graph(k)
        for a, b in list(zip(src.tolist(), dst.tolist())) + [tuple(m) for m in mutual.tolist()]:
            ax.annotate("", xy=(v.t[k], rel[k, b]), xytext=(v.t[k], rel[k, a]), gid="edge",
                        arrowprops=dict(arrowstyle="-|>", color=cols[a], lw=0.8, alpha=0.7, mutation_scale=7,
                                        shrinkA=0, shrinkB=0))
    what = "position s" if _is_rider(v) else "output y"
    ax.set_ylabel(f"{what} - team mean" + (" [m]" if _is_rider(v) else ""))
    ax.grid(alpha=0.3)
    if legend and labs is not None:
        from matplotlib.lines import Line2D

        hs, ls = ax.get_legend_handles_labels()
        hs += [Line2D([], [], ls="", marker="x", color="k", label="reaches its goal"),
               Line2D([], [], ls="", marker=r"$\downarrow$", color="k", label="edge src -> dst")]
        ax.legend(handles=hs, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    return ax


def plot_road(run, *, path=None, title: str = ""):
    """Four panels over time for agents with 1-D outputs: position relative to the team (with
    arrivals and interaction edges), the first non-output state entry (speed, for riders), the input (power per mass,
    for riders), and the gap to the agent ahead (the wheel gap, for drafting riders).  Steps on
    which some agent's rule was infeasible are shaded.

    Parameters
    ----------
    run : RunView, Trajectory, dict or path
        A run whose outputs are 1-D (``goals (n, 1)``).

    Returns
    -------
    The Figure.
    """
    v = view_of(run)
    if v.p != 1:
        raise ValueError(f"plot_road draws 1-D outputs; this run's outputs have p = {v.p} (use plot_trajectories)")
    plt = pyplot()
    rider = _is_rider(v)
    fig, axes = plt.subplots(4, 1, figsize=(8, 8.4), sharex=True)
    cols, _, _ = agent_style(v)
    plot_positions(axes[0], v)
    T = v.T
    if v.x.shape[-1] > 1:
        for i in range(v.n):
            axes[1].plot(v.t, v.x[:, i, 1], color=cols[i], lw=1.2)
        speeds = (v.spec.get("certificate") or {}).get("speeds")
        if speeds is not None:
            for i, s in enumerate(np.broadcast_to(np.asarray(speeds, dtype=np.float64), (v.n,))):
                axes[1].axhline(s, color=cols[i], lw=0.8, ls=":")
    axes[1].set_ylabel("speed v [m/s]" if rider else "state x[1]")
    u = v.fields.get("u")
    if u is not None:
        u = np.asarray(u, dtype=np.float64)[:T]
        for i in range(v.n):
            axes[2].step(v.t[:T], u[:, i, 0] if u.ndim == 3 else u[:, i], where="post", color=cols[i], lw=1.0)
    axes[2].set_ylabel("power u [W/kg]" if rider else "input u")
    L = _bike_length(v)
    gap = gaps_ahead(v.y[..., 0], length=L)
    for i in range(v.n):
        axes[3].plot(v.t, gap[:, i], color=cols[i], lw=1.2)
    axes[3].set_ylabel("wheel gap ahead [m]" if L > 0 else "gap to the agent ahead")
    axes[3].set_xlabel("t [s]")
    bad = v.infeasible_steps()
    for j, ax in enumerate(axes):
        shade_steps(ax, v.t, bad, label=infeasible_label(bad) if j == 3 else None)
        ax.grid(alpha=0.3)
    if bad.any():
        axes[3].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, frameon=False)
    axes[0].set_title(title or v.name, fontsize=10)
    save(fig, path)
    return fig
