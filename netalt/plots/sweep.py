"""Plots of a sweep's ``results.csv``: a metric as a heat map over two parameters, or as lines."""
from __future__ import annotations

import csv
import json
import math
import os
import re

import numpy as np

from ._base import pyplot, save

__all__ = ["read_results", "sweep_parameters", "sweep_table", "plot_sweep"]

_METRIC = re.compile(r"^(all_arrived|min_separation|infeasible_steps|infeasible_agent_steps|theorem1_violations|"
                     r"theorem1_checked_steps|consistency_violations|consistency_checked_steps|positive_sum_steps|"
                     r"bound_holds_steps|residual_alarm_steps|deficit_steps|budget_infeasible_steps|max_team_bound|"
                     r"max_sum_w_phi2|cut|deadlock|arrival_max|detour_mean|"
                     r"arrival_time_\d+|detour_\d+)$")
_NOT_PARAMS = {"index", "seed", "trajectory"}


def _parse(s: str):
    if s in ("True", "False"):
        return s == "True"
    try:
        return float(s)
    except ValueError:
        pass
    try:
        return json.loads(s)
    except ValueError:
        return s


def read_results(source) -> list[dict]:
    """The rows of ``results.csv`` (a sweep folder or the file), values parsed (numbers,
    booleans, JSON lists)."""
    path = os.fspath(source)
    if os.path.isdir(path):
        path = os.path.join(path, "results.csv")
    if not os.path.exists(path):
        raise FileNotFoundError(f"no sweep results at {path!r} (run `netalt sweep FILE --out DIR` first)")
    with open(path, newline="") as fh:
        return [{k: _parse(v) for k, v in r.items()} for r in csv.DictReader(fh)]


def sweep_parameters(rows: list[dict], source=None) -> list[str]:
    """The grid columns of a results table.

    The keys of ``grid`` in the folder's ``sweep.json`` (written by ``netalt sweep``) when
    ``source`` is a sweep folder that has one; otherwise every column that is not a known
    metric, the scenario ``index``, the ``seed`` or a ``trajectory`` file name, in the table's
    order.
    """
    cols = list(rows[0]) if rows else []
    if source is not None and not isinstance(source, list):
        d = os.fspath(source)
        d = d if os.path.isdir(d) else os.path.dirname(d)
        try:
            with open(os.path.join(d, "sweep.json")) as fh:
                grid = json.load(fh).get("grid") or {}
        except (OSError, ValueError):
            grid = {}
        keys = [k for k in grid if k in cols]
        if keys:
            return keys
    return [c for c in cols if c not in _NOT_PARAMS and not _METRIC.match(c)]


def _key(v):
    return json.dumps(v) if isinstance(v, (list, dict)) else v


def _values(rows, col):
    if col not in rows[0]:
        raise KeyError(f"column {col!r} is not in the sweep table (columns: {sorted(rows[0])})")
    vals = {_key(r[col]): r[col] for r in rows}
    keys = sorted(vals, key=lambda k: (not isinstance(vals[k], (int, float)), vals[k] if isinstance(vals[k], (int, float)) else str(k)))
    return keys


def sweep_table(rows: list[dict], *, x: str, metric: str, y: str | None = None):
    """Mean and standard deviation of ``metric`` per ``(y, x)`` cell over every other column
    (seeds and any other parameter).

    Returns
    -------
    xs, ys : lists of the distinct values (``ys = [None]`` without ``y``)
    mean, std, count : ``(len(ys), len(xs))`` arrays (NaN where a cell is empty or the metric
    is missing, e.g. an agent that never arrived)
    """
    if metric not in rows[0]:
        raise KeyError(f"metric {metric!r} is not in the sweep table (columns: {sorted(rows[0])})")
    xs = _values(rows, x)
    ys = _values(rows, y) if y else [None]
    cells: dict = {}
    for r in rows:
        m = r[metric]
        m = float(m) if isinstance(m, (int, float, bool)) else math.nan
        cells.setdefault((_key(r[y]) if y else None, _key(r[x])), []).append(m)
    mean = np.full((len(ys), len(xs)), np.nan)
    std = np.full_like(mean, np.nan)
    count = np.zeros(mean.shape, dtype=np.int64)
    for (a, b), ms in cells.items():
        i, j = ys.index(a), xs.index(b)
        arr = np.asarray(ms, dtype=np.float64)
        ok = arr[np.isfinite(arr)]
        count[i, j] = len(ok)
        if len(ok):
            mean[i, j], std[i, j] = ok.mean(), ok.std()
    return xs, ys, mean, std, count


def _log_axis(vals) -> bool:
    nums = [v for v in vals if isinstance(v, (int, float)) and not isinstance(v, bool)]
    return len(nums) == len(vals) and len(nums) > 2 and min(nums) > 0 and max(nums) / min(nums) >= 100


def plot_sweep(source, *, x: str, metric: str, y: str | None = None, kind: str = "heatmap", path=None, title: str = ""):
    """A sweep's ``metric`` over parameter ``x`` (and ``y``), mean over seeds and other columns.

    Parameters
    ----------
    source : str or list of dict
        A sweep folder, its ``results.csv``, or rows from :func:`read_results`.
    x, y : str
        Column names (see :func:`sweep_parameters`); ``y`` optional for ``kind="lines"``.
    metric : str
        Any numeric column (``detour_0``, ``arrival_max``, ``infeasible_steps``, ...).
    kind : "heatmap" | "lines"
        ``heatmap``: cells ``(x, y)`` coloured and annotated with the mean; ``lines``: the
        metric against ``x``, one line per ``y`` value, error bars of one standard deviation.

    Returns
    -------
    The Figure.
    """
    if kind not in ("heatmap", "lines"):
        raise ValueError(f"kind must be 'heatmap' or 'lines', got {kind!r}")
    rows = read_results(source) if not isinstance(source, list) else source
    if not rows:
        raise ValueError("the sweep table is empty")
    if kind == "heatmap" and y is None:
        raise ValueError("a heat map needs two parameters: give y (or kind='lines')")
    xs, ys, mean, std, count = sweep_table(rows, x=x, y=y, metric=metric)
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    if kind == "heatmap":
        im = ax.imshow(mean, origin="lower", aspect="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label=metric)
        ax.set_xticks(range(len(xs)), [f"{v:g}" if isinstance(v, float) else str(v) for v in xs])
        ax.set_yticks(range(len(ys)), [f"{v:g}" if isinstance(v, float) else str(v) for v in ys])
        mid = np.nanmean(mean) if np.isfinite(mean).any() else 0.0
        for i in range(len(ys)):
            for j in range(len(xs)):
                txt = "n/a" if not np.isfinite(mean[i, j]) else f"{mean[i, j]:.3g}"
                ax.text(j, i, txt, ha="center", va="center", fontsize=8, gid="cell",
                        color="w" if not np.isfinite(mean[i, j]) or mean[i, j] < mid else "k")
        ax.set_ylabel(y)
    else:
        xv = np.array([v if isinstance(v, (int, float)) else j for j, v in enumerate(xs)], dtype=np.float64)
        for i, yv in enumerate(ys):
            ax.errorbar(xv, mean[i], yerr=std[i], marker="o", ms=4, capsize=3, gid="sweep_line",
                        label=None if yv is None else f"{y} = {yv}")
        if _log_axis(xs):
            ax.set_xscale("log")
        if not all(isinstance(v, (int, float)) for v in xs):
            ax.set_xticks(xv, [str(v) for v in xs])
        ax.set_ylabel(metric)
        if y:
            ax.legend(fontsize=8, frameon=False)
        ax.grid(alpha=0.3)
    ax.set_xlabel(x)
    seeds = int(count.max()) if count.size else 0
    ax.set_title(title or f"{metric}: mean over at most {seeds} run{'s' if seeds != 1 else ''} per cell", fontsize=10)
    save(fig, path)
    return fig
