"""phi2 over time (the paper's Fig. 3) on a readable signed-log axis, infeasible steps shaded."""
from __future__ import annotations

import math

import numpy as np

from ..runview import RunView
from ._base import agent_style, infeasible_label, pyplot, save, shade_steps, view_of

__all__ = ["plot_phi2", "signed_log_axis"]

#: The per-step field drawn as the team's bound on ``sum_i w_i phi2_i`` when a run records it.
TEAM_BOUND_FIELD = "team_bound"


def _decade_label(k: int, sign: int) -> str:
    return "$0$" if sign == 0 else f"${'-' if sign < 0 else ''}10^{{{k}}}$"


def signed_log_axis(ax, data: np.ndarray, *, linthresh: float | None = None, max_ticks: int = 7) -> list[float]:
    """A symmetric-log y axis with at most ``max_ticks`` labelled ticks (0 and sparse decades).

    ``linthresh`` defaults to a decade about six below the largest ``|data|`` (at least 1e-6), so
    the linear band around 0 stays thin.  Returns the tick values.
    """
    d = np.asarray(data, dtype=np.float64)
    d = d[np.isfinite(d)]
    amax = float(np.abs(d).max()) if d.size else 1.0
    top = math.ceil(math.log10(amax)) if amax > 0 else 0
    if linthresh is None:
        linthresh = 10.0 ** max(top - 6, -6)
    lo = round(math.log10(linthresh))
    ax.set_yscale("symlog", linthresh=linthresh, linscale=0.6)
    has_pos = d.size and d.max() > linthresh
    has_neg = d.size and d.min() < -linthresh
    sides = int(bool(has_pos)) + int(bool(has_neg))
    per_side = max(1, (max_ticks - 1) // max(sides, 1))
    top = max(top, lo)
    stride = max(1, math.ceil((top - lo + 1) / per_side))
    # Not the decade of linthresh itself: its label would sit on top of the 0 label.
    decades = [k for k in range(top, lo - 1, -stride) if k > lo or k == top][::-1]
    ticks, labels = [0.0], [_decade_label(0, 0)]
    if has_pos:
        ticks += [10.0 ** k for k in decades]
        labels += [_decade_label(k, 1) for k in decades]
    if has_neg:
        ticks = [-(10.0 ** k) for k in reversed(decades)] + ticks
        labels = [_decade_label(k, -1) for k in reversed(decades)] + labels
    from matplotlib.ticker import FixedLocator, NullLocator

    ax.yaxis.set_major_locator(FixedLocator(ticks))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.set_yticklabels(labels)
    hi = 10.0 ** top if has_pos else linthresh
    low = -(10.0 ** top) if has_neg else -linthresh
    ax.set_ylim(low * 1.3, hi * 1.3)
    return ticks


def plot_phi2(run, phi2=None, sum_w_phi2=None, *, colors=None, path=None, title: str = "", feasible=None,
              team_bound=None, weights=None):
    """``phi2_i`` of every agent (top) and ``sum_i w_i phi2_i`` (bottom) over time, as Fig. 3.

    Both panels use a signed-log axis with a few labelled decades.  Steps on which some agent's
    rule was infeasible are shaded (the guarantee of Theorem 1 does not cover them); the team
    bound is drawn when the run records a ``team_bound (T,)`` field (or it is passed), with a
    cross on steps where ``bound_holds`` is False and a diamond where ``residual_alarm`` fired.

    Parameters
    ----------
    run : RunView, Trajectory, dict, path, or array ``t (T,)``
        With an array, ``phi2 (T, n)`` and ``sum_w_phi2 (T,)``; optionally ``feasible (T, n)``,
        ``team_bound (T,)``, ``weights (n,)``.

    Returns
    -------
    The Figure.
    """
    v = _phi2_view(run, phi2, sum_w_phi2, colors=colors, feasible=feasible, team_bound=team_bound, weights=weights)
    plt = pyplot()
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(7.6, 5.6), sharex=True)
    T = v.T
    t = v.t
    ph = np.asarray(v.fields["phi2"], dtype=np.float64)[:T]
    sw = np.asarray(v.fields["sum_w_phi2"], dtype=np.float64)[:T]
    cols, labs, _ = agent_style(v)
    bad = v.infeasible_steps()[:T]
    for ax in (a0, a1):
        shade_steps(ax, t, bad, label=infeasible_label(bad))
    for i in range(v.n):
        a0.plot(t[:T], ph[:, i], color=cols[i], lw=1.0, label=None if labs is None else labs[i])
    a0.axhline(0, color="k", lw=0.6)
    signed_log_axis(a0, ph)
    a0.set_ylabel(r"$\phi^2_i$")
    a1.plot(t[:T], sw, color="k", lw=1.1, label=r"$\sum_i w_i \phi^2_i$")
    a1.axhline(0, color="0.3", lw=0.8, ls="--", label="0 (Theorem 1 on feasible steps)")
    bound = v.fields.get(TEAM_BOUND_FIELD)
    extra = [sw]
    if bound is not None:
        bound = np.asarray(bound, dtype=np.float64)[:T]
        a1.plot(t[:T], bound, color="tab:blue", lw=1.0, ls="-.", label=r"team bound $\max(0, \sum_i w_i m_i)$", gid="team_bound")
        extra.append(bound)
    for name, bad_when, text, marker in (("bound_holds", False, "above the team bound", "x"),
                                         ("residual_alarm", True, "rule residual alarm", "D")):
        f = v.fields.get(name)
        if f is None:
            continue
        k = np.flatnonzero(np.asarray(f).astype(bool)[:T] == bad_when)
        if len(k):
            a1.plot(t[k], sw[k], marker, color="tab:red", ms=5, ls="", label=f"{text} ({len(k)} steps)", gid=name)
    signed_log_axis(a1, np.concatenate(extra))
    a1.set_ylabel(r"$\sum_i w_i \phi^2_i$")
    a1.set_xlabel("t [s]")
    for ax in (a0, a1):
        ax.grid(alpha=0.3)
        ax.set_xlim(t[0], t[T] if T < len(t) else t[-1])
    if labs is not None:
        a0.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7.5, frameon=False)
    a1.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7.5, frameon=False)
    a0.set_title(title or v.name, fontsize=10)
    save(fig, path)
    return fig


def _phi2_view(run, phi2, sum_w_phi2, *, colors, feasible, team_bound, weights) -> RunView:
    if not isinstance(run, np.ndarray):
        v = view_of(run, colors=colors)
    else:
        t = np.asarray(run, dtype=np.float64)
        ph = np.asarray(phi2, dtype=np.float64)
        T, n = ph.shape
        # The step times t_0..t_{T-1} plus one more, so step k spans [t_k, t_{k+1}].
        dt = float(t[1] - t[0]) if len(t) > 1 else 1.0
        tt = np.concatenate([t[:T], [t[T - 1] + dt if T else 0.0]]) if len(t) == T else t
        v = view_of(np.zeros((T + 1, n, 2)), None, t=tt, colors=colors, weights=weights)
        v.fields.update(phi2=ph, sum_w_phi2=np.asarray(sum_w_phi2, dtype=np.float64))
        if feasible is not None:
            v.fields["feasible"] = np.asarray(feasible)
    if team_bound is not None:
        v.fields[TEAM_BOUND_FIELD] = np.asarray(team_bound, dtype=np.float64)
    return v
