"""The record of a run and its file format, ``trajectory.npz``."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Trajectory", "RunRecord", "load_trajectory"]

#: Keys of ``trajectory.npz`` that are not per-step fields (those are whatever the run's
#: recorders declared, see :mod:`netalt.recorders`).
_FILE_KEYS = frozenset(("t", "x", "y", "goals", "edges_t", "edges_src", "edges_dst", "cut", "meta"))


@dataclass(kw_only=True)
class RunRecord:
    """What every record of a run holds: times ``t (T+1,)``, states ``x`` and outputs ``y`` (time
    first), ``goals``, the interaction graph of each step ``edges``, ``meta``, and ``cut``
    (the run stopped early) with ``cut_reason``. :class:`Trajectory` is a batch of scenarios,
    :class:`netalt.runview.RunView` one of them; each gives the shapes."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray | None = None
    goals: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    edges: list = field(default_factory=list)
    cut: bool = False
    cut_reason: str = ""

    @property
    def T(self) -> int:
        """Number of recorded steps."""
        return int(self.x.shape[0] - 1)


@dataclass(kw_only=True)
class Trajectory(RunRecord):
    """Everything recorded in a (batched) run.

    Arrays are numpy, time first, then scenario: ``t (T+1,)``, ``x (T+1, B, n, d)``, the agents'
    outputs ``y (T+1, B, n, p)`` (``Agent.output``: what goals and metrics refer to), per-step
    fields ``steps`` ``(T, B, n[, m])`` (the recorders' fields, see :mod:`netalt.recorders`),
    ``goals (B, n, p)``, ``edges`` (per step, ``(batch, src, dst)`` int arrays).  ``meta`` holds
    every parameter needed to recompute ``phi2``.  ``cut`` is True when the run stopped early
    (interrupt, error, or non-finite state) and ``cut_reason`` says why.
    """

    steps: dict = field(default_factory=dict)

    def __getattr__(self, name):
        steps = self.__dict__.get("steps", {})
        if name in steps:
            return steps[name]
        raise AttributeError(name)

    def scenario(self, b: int) -> dict:
        """Arrays of scenario ``b`` in the file layout (time first, no scenario axis)."""
        out = {"t": self.t, "x": self.x[:, b]}
        if self.y is not None:
            out["y"] = self.y[:, b]
        for k, v in self.steps.items():
            out[k] = v[:, b]
        if self.goals is not None:
            out["goals"] = self.goals[b]
        return out

    def save(self, path: str | os.PathLike, *, scenario: int = 0) -> str:
        """Write ``trajectory.npz`` for one scenario (atomically: a temp file then a rename).

        Layout: ``t (T+1,)``, ``x (T+1, n, d)``, ``y (T+1, n, p)``, ``goals (n, p)``, every per-step
        field ``(T, n[, m])`` or ``(T,)`` under the name its recorder declared (the table of
        docs/recorders.md), ``edges_t, edges_src, edges_dst (E_total,)`` (the interaction graph
        of every step), ``cut ()``, and ``meta`` (JSON text).
        """
        path = os.fspath(path)
        arrays = self.scenario(scenario)
        e_t, e_s, e_d = [], [], []
        for k, per_step in enumerate(self.edges):
            b, s, d = per_step
            sel = b == scenario
            e_t.append(np.full(int(sel.sum()), k, dtype=np.int64))
            e_s.append(s[sel])
            e_d.append(d[sel])
        cat = lambda xs: np.concatenate(xs) if xs else np.zeros(0, dtype=np.int64)
        meta = dict(self.meta, cut=self.cut, cut_reason=self.cut_reason, scenario_index=scenario)
        tmp = path + ".tmp.npz"
        try:
            np.savez_compressed(
                tmp, **arrays, edges_t=cat(e_t), edges_src=cat(e_s), edges_dst=cat(e_d),
                cut=np.array(self.cut), meta=np.array(json.dumps(meta, default=_json_default)),
            )
            os.replace(tmp, path)
        except BaseException:  # a full disk or a read-only folder: no half-written temp file left
            if os.path.exists(tmp):
                os.remove(tmp)
            raise
        return path


    @staticmethod
    def load(path: str | os.PathLike) -> "Trajectory":
        """Read a ``trajectory.npz`` back as a one-scenario Trajectory (e.g. to resume it)."""
        z = load_trajectory(path)
        T = z["x"].shape[0] - 1
        steps = {k: v[:, None] for k, v in z.items() if k not in _FILE_KEYS}
        edges = []
        for k in range(T):
            sel = z["edges_t"] == k
            m = int(sel.sum())
            edges.append((np.zeros(m, dtype=np.int64), z["edges_src"][sel], z["edges_dst"][sel]))
        meta = dict(z["meta"])
        y = z["y"][:, None] if "y" in z else None
        goals = z["goals"][None] if "goals" in z else None  # a goal-free certificate saves none
        return Trajectory(t=z["t"], x=z["x"][:, None], y=y, steps=steps, goals=goals, meta=meta,
                          edges=edges, cut=z["cut"], cut_reason=meta.get("cut_reason", ""))


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    try:
        import torch

        if isinstance(o, torch.Tensor):
            return o.tolist()
    except ImportError:  # pragma: no cover
        pass
    return repr(o)


def load_trajectory(path: str | os.PathLike) -> dict:
    """Read a ``trajectory.npz`` into a dict of arrays, with ``meta`` parsed from JSON."""
    with np.load(path, allow_pickle=False) as z:
        out = {k: z[k] for k in z.files}
    out["meta"] = json.loads(str(out["meta"]))
    out["cut"] = bool(out["cut"])
    return out
