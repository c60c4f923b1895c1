"""Shared pieces of the figures: the backend, saving, agent styles, time ticks, step spans."""
from __future__ import annotations

import math

import numpy as np

from ..runview import RunView, as_view

#: Above this many agents a figure shows a colour bar of log10 w instead of one legend row per agent.
LEGEND_MAX = 12


def pyplot():
    """``matplotlib.pyplot``, with the Agg backend selected unless a backend was chosen before
    (for panels of your own beside netalt's figures)."""
    import matplotlib

    # Only when the caller has not chosen an interactive backend already (notebooks keep theirs).
    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def save(fig, path, *, dpi: int = 130) -> None:
    """Write ``fig`` to ``path`` (when given) and close it."""
    if path is None:
        return
    fig.savefig(path, dpi=dpi, bbox_inches="tight")
    pyplot().close(fig)


def view_of(run, goals=None, *, t=None, colors=None, weights=None, labels=None) -> RunView:
    """A RunView of ``run``: a view, Trajectory, dict or path, or an array ``x (T+1, n, d)`` with
    ``goals (n, p)`` (the array form of the older plotting API)."""
    if not isinstance(run, np.ndarray):
        v = as_view(run)
        if colors is not None:
            v.spec = dict(v.spec, colors=list(colors))
        return v
    x = np.asarray(run, dtype=np.float64)
    T1, n = x.shape[0], x.shape[1]
    g = None if goals is None else np.asarray(goals, dtype=np.float64)
    p = g.shape[-1] if g is not None else min(2, x.shape[-1])
    fields = {}
    if weights is not None:
        fields["weights"] = np.broadcast_to(np.asarray(weights, dtype=np.float64), (max(T1 - 1, 1), n))
    spec = {"colors": list(colors)} if colors is not None else {}
    if labels is not None:
        spec["labels"] = list(labels)
    tt = np.arange(T1, dtype=np.float64) if t is None else np.asarray(t, dtype=np.float64)
    return RunView(t=tt, x=x, y=x[..., :p], goals=g, fields=fields, spec=spec)


def agent_style(view: RunView, *, legend_max: int = LEGEND_MAX):
    """Colours ``(n, 4)``, legend labels, and the (norm, cmap) of a log10 w colour bar or None.

    Up to ``legend_max`` agents: the spec's colours (else tab10) and a legend row per agent with
    its weight.  More agents: coloured by ``log10 w`` on viridis (unless the spec gives
    colours), with a colour bar instead of a legend.
    """
    labels = view.spec.get("labels") or _weight_labels(view)
    if view.n <= legend_max or view.spec.get("colors"):
        return view.colors(), labels, None
    w = view.weights()
    if w is None or w.shape[0] == 0:
        return view.colors(), None, None
    import matplotlib

    lw = np.log10(np.clip(w[0], 1e-300, None))
    lo, hi = float(lw.min()), float(lw.max())
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5, hi + 0.5
    norm = matplotlib.colors.Normalize(lo, hi)
    cmap = matplotlib.colormaps["viridis"]
    return cmap(norm(lw)), None, (norm, cmap)


def _weight_labels(view: RunView) -> list[str]:
    w = view.weights()
    if w is None or w.shape[0] == 0:
        return [f"agent {i}" for i in range(view.n)]
    out = []
    for i in range(view.n):
        a, b = w[0, i], w[-1, i]
        out.append(f"agent {i} (w={a:.3g})" if a == b else f"agent {i} (w={a:.3g} to {b:.3g})")
    return out


def nice_step(span: float, target: int = 8) -> float:
    """A 1-2-5 step that cuts ``span`` into about ``target`` pieces."""
    if not (span > 0 and math.isfinite(span)):
        return 1.0
    raw = span / target
    mag = 10 ** math.floor(math.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return m * mag
    return 10 * mag  # pragma: no cover - the loop always returns


def tick_indices(t: np.ndarray, *, target: int = 10) -> tuple[np.ndarray, float]:
    """Indices into ``t (T+1,)`` of the times ``k * step`` (k >= 1) inside the run, and the step."""
    step = nice_step(float(t[-1] - t[0]), target)
    marks = t[0] + step * np.arange(1, int((t[-1] - t[0]) / step + 1e-9) + 1)
    idx = np.clip(np.searchsorted(t, marks - 1e-9 * step), 0, len(t) - 1)
    return np.unique(idx), step


def runs_of(mask: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs ``[start, end)`` of True in a 1-D bool array."""
    m = np.concatenate([[False], np.asarray(mask, dtype=bool), [False]])
    d = np.flatnonzero(np.diff(m.astype(np.int8)))
    return list(zip(d[::2].tolist(), d[1::2].tolist()))


def shade_steps(ax, t: np.ndarray, mask: np.ndarray, *, color="tab:red", alpha=0.15, label=None, gid="infeasible"):
    """Shade step spans ``[t_s, t_e]`` where ``mask (T,)`` holds; one patch per maximal run."""
    spans = runs_of(mask)
    for j, (s, e) in enumerate(spans):
        ax.axvspan(t[s], t[min(e, len(t) - 1)], color=color, alpha=alpha, lw=0, gid=gid,
                   label=label if j == 0 else None)
    return len(spans)



def infeasible_label(mask: np.ndarray) -> str:
    """Legend text of the shaded steps, with their count."""
    return f"rule infeasible for some agent ({int(np.sum(mask))} of {len(mask)} steps)"
