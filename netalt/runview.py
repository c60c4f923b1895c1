"""One scenario of a run as plain arrays: what metrics, figures, animations and Rerun read.

A :class:`RunView` is built from an in-memory :class:`~netalt.trajectory.Trajectory` (one
scenario of its batch), from the dict of :func:`~netalt.trajectory.load_trajectory`, or from a
run folder written by ``netalt run``.  It holds no torch tensors and imports neither matplotlib
nor Rerun, so every consumer sees the same arrays, the same interaction graph per step and the
same colours (parsed by matplotlib, see :func:`agent_colors`).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

import numpy as np

from .trajectory import RunRecord

__all__ = ["RunView", "as_view", "agent_colors", "rgba8"]

#: The default per-agent colours: matplotlib's tab10 cycle.
TAB10 = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:gray",
         "tab:olive", "tab:cyan")

_NOT_FIELDS = ("t", "x", "y", "goals", "meta", "cut", "edges_t", "edges_src", "edges_dst")


def agent_colors(n: int, colors=None) -> np.ndarray:
    """One colour per agent as ``(n, 4)`` float RGBA in ``[0, 1]``.

    Parameters
    ----------
    n : int
    colors : sequence, optional
        Any matplotlib colour spec per agent (``"tab:blue"``, ``"C3"``, ``"#ff0000"``, an RGB(A)
        tuple in ``[0, 1]``); fewer than ``n`` are completed from the tab10 cycle.

    Raises
    ------
    ValueError
        Naming the agent and the colour when matplotlib cannot parse it.
    """
    from matplotlib.colors import to_rgba

    colors = list(colors or [])
    out = np.empty((n, 4), dtype=np.float64)
    for i in range(n):
        c = colors[i] if i < len(colors) else TAB10[i % len(TAB10)]
        try:
            out[i] = to_rgba(tuple(c) if isinstance(c, list) else c)
        except ValueError:
            raise ValueError(f"colors[{i}] = {c!r} is not a matplotlib colour (e.g. 'tab:blue', 'C3', "
                             "'#1f77b4', (0.1, 0.5, 0.9))") from None
    return out


def rgba8(colors: np.ndarray) -> np.ndarray:
    """``(n, 4)`` float RGBA in ``[0, 1]`` as ``(n, 4)`` uint8 (what Rerun takes)."""
    return np.round(255 * np.clip(np.asarray(colors, dtype=np.float64), 0, 1)).astype(np.uint8)


@dataclass(kw_only=True)
class RunView(RunRecord):
    """One scenario of a run.

    Attributes
    ----------
    t : (T+1,) times.
    x : (T+1, n, d) states.
    y : (T+1, n, p) outputs (the first ``p`` state entries unless given).
    goals : (n, p) or None.
    fields : dict of per-step arrays, ``(T, n[, m])`` or ``(T,)`` (names as in
        :data:`netalt.recorders.STEP_FIELDS`, plus any extra field a recorder saved).
    edges : list of T ``(src, dst)`` int arrays (empty arrays when none were recorded).
    meta, spec : dict (``spec`` is ``meta['spec']`` unless given).
    cut : bool, the run stopped early; ``cut_reason`` says why.
    """

    # Required here (field() without a default; the base class defaults them to None).
    y: np.ndarray = field()
    goals: np.ndarray | None = field()
    fields: dict = field(default_factory=dict)
    spec: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return int(self.x.shape[1])

    @property
    def p(self) -> int:
        return int(self.y.shape[-1])

    @property
    def name(self) -> str:
        return str(self.spec.get("name") or self.meta.get("scenario") or "netalt")

    def colors(self) -> np.ndarray:
        """``(n, 4)`` float RGBA of each agent, from ``spec['colors']`` else tab10."""
        return agent_colors(self.n, self.spec.get("colors"))

    def weights(self) -> np.ndarray | None:
        """``(T, n)`` importance weights per step, or None when not recorded."""
        w = self.fields.get("weights")
        return None if w is None else np.asarray(w, dtype=np.float64)

    def labels(self, k: int = 0) -> list[str]:
        """``agent i (w=...)`` at step ``k`` (``agent i`` without recorded weights)."""
        w = self.weights()
        if w is None or w.shape[0] == 0:
            return [f"agent {i}" for i in range(self.n)]
        k = min(k, w.shape[0] - 1)
        return [f"agent {i} (w={w[k, i]:.3g})" for i in range(self.n)]

    def plane(self, pts: np.ndarray | None = None) -> np.ndarray:
        """Drawing coordinates ``(..., n, 2)`` of outputs ``(..., n, p)`` (default ``y``): the
        first two entries; for 1-D outputs (a road) the position and one lane per agent
        (agent ``i`` at height ``-i``), so that the order and the graph's edges show."""
        pts = self.y if pts is None else np.asarray(pts, dtype=np.float64)
        q = min(2, pts.shape[-1])
        out = np.zeros(pts.shape[:-1] + (2,), dtype=np.float64)
        out[..., :q] = pts[..., :q]
        if pts.shape[-1] == 1:
            out[..., 1] = -np.arange(pts.shape[-2], dtype=np.float64)
        return out

    def extent(self) -> float:
        """The largest side of the box around every finite drawn point (1.0 if degenerate)."""
        pts = self.plane().reshape(-1, 2)
        if self.goals is not None:
            pts = np.concatenate([pts, self.plane(self.goals)])
        pts = pts[np.isfinite(pts).all(axis=1)]
        ext = float(np.max(pts.max(axis=0) - pts.min(axis=0))) if len(pts) else 0.0
        return ext if ext > 0 else 1.0

    def graph(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The interaction graph of step ``k`` split for drawing.

        Returns ``src, dst`` (one-way edges ``src -> dst``: src's input enters dst's
        certificate, no edge back) and ``mutual (M, 2)`` (pairs ``i < j`` with both edges, drawn
        once).
        """
        src, dst = self.edges[k] if k < len(self.edges) else (np.zeros(0, np.int64),) * 2
        if len(src) == 0:
            return src, dst, np.zeros((0, 2), dtype=np.int64)
        pairs = set(zip(src.tolist(), dst.tolist()))
        back = np.array([(b, a) in pairs for a, b in zip(src.tolist(), dst.tolist())])
        mutual = sorted((a, b) for a, b in pairs if a < b and (b, a) in pairs)
        return src[~back], dst[~back], np.array(mutual, dtype=np.int64).reshape(-1, 2)

    def infeasible_steps(self) -> np.ndarray:
        """``(T,)`` bool: some agent's rule was infeasible on the step (all False if not recorded)."""
        f = self.fields.get("feasible")
        if f is None:
            return np.zeros(self.T, dtype=bool)
        f = np.asarray(f).astype(bool)
        return ~f.all(axis=-1) if f.ndim > 1 else ~f


def _split_edges(et, es, ed, T: int) -> list:
    et, es, ed = (np.asarray(a, dtype=np.int64) for a in (et, es, ed))
    order = np.argsort(et, kind="stable")
    et, es, ed = et[order], es[order], ed[order]
    bounds = np.searchsorted(et, np.arange(T + 1))
    return [(es[bounds[k]:bounds[k + 1]], ed[bounds[k]:bounds[k + 1]]) for k in range(T)]


def _from_trajectory(traj, scenario: int, with_edges: bool):
    arrays = {k: np.asarray(v) for k, v in traj.scenario(scenario).items()}
    edges = []
    for k in range(traj.T if with_edges else 0):
        if k < len(traj.edges):
            b, s, d = (np.asarray(a) for a in traj.edges[k])
            sel = b == scenario
            edges.append((s[sel].astype(np.int64), d[sel].astype(np.int64)))
        else:
            edges.append((np.zeros(0, np.int64), np.zeros(0, np.int64)))
    return arrays, edges, dict(traj.meta), bool(traj.cut)


def _from_dict(d: dict, scenario: int):
    arrays = {k: np.asarray(v) for k, v in d.items() if k not in ("meta", "cut")}
    if arrays["x"].ndim == 4:  # a batched dict: pick the scenario
        T1 = arrays["x"].shape[0]
        arrays["x"] = arrays["x"][:, scenario]
        if "y" in arrays and arrays["y"].ndim == 4:
            arrays["y"] = arrays["y"][:, scenario]
        for k, v in list(arrays.items()):
            if k not in _NOT_FIELDS and v.ndim >= 2 and v.shape[0] == T1 - 1:
                arrays[k] = v[:, scenario]
        if "goals" in arrays and arrays["goals"].ndim == 3:
            arrays["goals"] = arrays["goals"][scenario]
    T = int(arrays["x"].shape[0] - 1)
    if "edges_t" in arrays:
        edges = _split_edges(arrays["edges_t"], arrays["edges_src"], arrays["edges_dst"], T)
    else:
        edges = [(np.zeros(0, np.int64), np.zeros(0, np.int64)) for _ in range(T)]
    return arrays, edges, dict(d.get("meta") or {}), bool(d.get("cut", False))


def as_view(run, *, scenario: int = 0, spec: dict | None = None, outputs: np.ndarray | None = None,
            with_edges: bool = True) -> RunView:
    """A :class:`RunView` of ``run``.

    Parameters
    ----------
    run : RunView, Trajectory, dict or path
        A view (returned as is), a (batched) Trajectory, the dict from
        :func:`~netalt.trajectory.load_trajectory`, a ``trajectory.npz`` file or a run folder
        holding one.
    scenario : int
        Which scenario of a batch.
    spec : dict, optional
        The scenario spec (colours, name); default ``meta['spec']``.
    outputs : (T+1, n, p) array, optional
        Agent outputs; default the recorded ``y``, else the first ``p = goals.shape[-1]`` state entries.
    with_edges : bool
        Split the recorded edges per step (False skips it: ``edges`` is then empty, which is
        what the metrics of a large batch want).
    """
    from .trajectory import Trajectory, load_trajectory

    if isinstance(run, RunView):
        return run
    if isinstance(run, (str, os.PathLike)):
        path = os.fspath(run)
        if os.path.isdir(path):
            path = os.path.join(path, "trajectory.npz")
        if not os.path.exists(path):
            raise FileNotFoundError(f"no trajectory at {path!r} (expected a run folder or a trajectory.npz)")
        run = load_trajectory(path)
    if isinstance(run, Trajectory):
        arrays, edges, meta, cut = _from_trajectory(run, scenario, with_edges)
        meta.setdefault("cut_reason", run.cut_reason)
    elif isinstance(run, dict):
        arrays, edges, meta, cut = _from_dict(run, scenario)
    else:
        raise TypeError(f"as_view needs a Trajectory, the dict from load_trajectory or a path, got {type(run).__name__}")
    x = np.asarray(arrays["x"], dtype=np.float64)
    goals = arrays.get("goals")
    goals = None if goals is None else np.asarray(goals, dtype=np.float64)
    if outputs is None and "y" in arrays:  # recorded outputs (Agent.output: a unicycle's look-ahead point)
        y = np.asarray(arrays["y"], dtype=np.float64)
    elif outputs is None:
        p = goals.shape[-1] if goals is not None else min(2, x.shape[-1])
        y = x[..., :p]
    else:
        y = np.asarray(outputs, dtype=np.float64)
    fields = {k: v for k, v in arrays.items() if k not in _NOT_FIELDS}
    spec = spec if spec is not None else (meta.get("spec") or {})
    return RunView(t=np.asarray(arrays["t"], dtype=np.float64), x=x, y=y, goals=goals, fields=fields, edges=edges,
                   meta=meta, spec=spec, cut=cut, cut_reason=str(meta.get("cut_reason", "")))
