"""Recorders: each takes what a step computed and keeps what it needs.

A recorder is any object with

- ``fields``: tuple of the per-step arrays it saves in the trajectory (may be empty);
- ``start(run)``: called once before the first step with the :class:`Run`;
- ``step(k, s)``: called after every completed step ``k`` with the :class:`netalt.step.Step`;
  returns ``None`` or a dict ``{field: value}`` with one value per declared field, each with
  the scenario axis first (``(B, ...)``); may call ``run.cut(reason)`` to end the run;
- ``finish()``: called once at the end (also after an interrupt or an error).

The trajectory's per-step fields are the union of the recorders' ``fields`` (the field
``"edges"`` is the interaction-graph log, :attr:`Trajectory.edges`). Subclassing
:class:`Recorder` is optional; it supplies do-nothing methods.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .edges import EdgeIndex
from .monitor import Theorem1Monitor, theorem1_scale
from .trajectory import Trajectory

__all__ = [
    "Recorder", "Run", "StepFields", "Theorem1Monitor", "EventCounts", "EdgeLog", "Checkpoint", "Progress",
    "theorem1_scale", "default_recorders", "STEP_FIELDS",
]


class Recorder:
    """Base class of recorders (optional): no fields, methods that do nothing."""

    fields: tuple[str, ...] = ()

    def start(self, run: "Run") -> None:
        """Called once before the first step."""

    def step(self, k: int, s) -> dict | None:
        """Called after step ``k`` with the :class:`netalt.step.Step` ``s``."""
        return None

    def finish(self) -> None:
        """Called once when the run ends (finished, stopped, cut or failed)."""


class Run:
    """A run in progress, as its recorders see it.

    Attributes
    ----------
    filt : HamiltonFilter
    net : Network
    B, n, d, m : int
        Scenarios, agents, state and input dimensions.
    dt, t0 : float
    steps : int
        Steps asked for in all; ``first`` is the first step this call runs (> 0 on resume).
    integrator : str
    meta : dict
        Written to ``Trajectory.meta``; a recorder may add its own keys in ``start``.
    resume : Trajectory or None
    """

    def __init__(self, filt, x, u_prev, *, steps: int, t0: float, integrator: str, meta: dict, goals, resume=None):
        self.filt, self.net = filt, filt.net
        self.B, self.n, self.d = x.shape
        self.m = filt.net.m
        self.dt, self.t0, self.steps, self.integrator = filt.dt, t0, steps, integrator
        self.meta, self.goals, self.resume = meta, goals, resume
        self.first = 0 if resume is None else resume.T
        self.x, self.u_prev = x, u_prev
        self.cut_reason = ""
        self.halted = torch.zeros(self.B, dtype=torch.bool)
        self._hold = x.detach().clone()
        self._current = None
        self._xs = [x.clone()] if resume is None else [torch.as_tensor(v) for v in resume.x]
        self._store: dict[str, list] = {}
        self._recorders: list = []

    def cut(self, reason: str, *, scenario: int | None = None) -> None:
        """End the run after the current step, ``cut=True`` with ``reason`` (the first reason wins).

        With ``scenario=b`` only scenario ``b`` of a batch ends: from the next step on it is held
        at the state the current step started from, with zero previous input (so that it cannot
        spoil the rest of the batch), and the run ends when every scenario has ended. Its reason
        is kept in ``meta["scenario_cuts"]``.
        """
        if scenario is None:
            if not self.cut_reason:
                self.cut_reason = reason
            return
        b = int(scenario)
        if bool(self.halted[b]):
            return
        self.halted[b] = True
        self._hold[b] = self._current.x[b].detach()
        self.meta.setdefault("scenario_cuts", {})[str(b)] = reason
        if bool(self.halted.all()):
            self.cut(reason if self.B == 1 else f"every scenario ended early; first: {reason}")

    @property
    def is_cut(self) -> bool:
        return bool(self.cut_reason)

    def start(self, recorders) -> None:
        """Declare every recorder's fields (seeded from ``resume``), then start each recorder."""
        for rec in recorders:
            for name in rec.fields:
                if name in self._store:
                    raise ValueError(f"field {name!r} is declared by two recorders")
                self._store[name] = self._seed(name, rec)
        self._recorders = list(recorders)
        for rec in self._recorders:
            rec.start(self)

    def _seed(self, name: str, rec) -> list:
        if self.resume is None or self.resume.T == 0:
            return []
        if name == "edges":
            return list(self.resume.edges)
        if name not in self.resume.steps:
            raise ValueError(f"cannot resume: the saved trajectory has no field {name!r} (recorded by {rec!r})")
        return list(self.resume.steps[name])

    def record(self, s) -> None:
        """Keep step ``s``: its new state, then each recorder's values, in order; all or nothing
        (a recorder that raises leaves the run as it was before the step)."""
        T = len(self._xs) - 1
        self._current = s
        x_new = s.x_new.detach().clone()
        if bool(self.halted.any()):
            x_new[self.halted] = self._hold[self.halted]
        self._xs.append(x_new)
        try:
            for rec in self._recorders:
                self._keep(rec, rec.step(s.k, s))
        except BaseException:
            del self._xs[T + 1:]
            for v in self._store.values():
                del v[T:]
            raise
        self.x, self.u_prev = x_new, s.out.u.detach()
        if bool(self.halted.any()):
            held = self.halted.view(-1, 1, 1)
            self.x = torch.where(held, self._hold, x_new)
            self.u_prev = torch.where(held, torch.zeros_like(self.u_prev), self.u_prev)

    def _keep(self, rec, vals) -> None:
        for name, v in (vals or {}).items():
            if name not in self._store:
                raise ValueError(f"recorder {rec!r} returned field {name!r}, which it does not declare in .fields")
            self._store[name].append(v if name == "edges" else _numpy(v))

    def finish(self) -> None:
        for rec in self._recorders:
            rec.finish()

    def trajectory(self) -> Trajectory:
        """The trajectory so far (every completed step; every field cut to the same length)."""
        T = min([len(self._xs) - 1] + [len(v) for v in self._store.values()])
        t = self.t0 + self.dt * np.arange(T + 1)
        steps = {k: np.stack(v[:T]) if T else np.zeros((0, self.B)) for k, v in self._store.items() if k != "edges"}
        X = torch.stack(self._xs[: T + 1])
        with torch.no_grad():  # the outputs (look-ahead points, positions) that metrics and figures use
            Y = self.net.output(X.reshape((T + 1) * self.B, self.n, self.d)).reshape(T + 1, self.B, self.n, self.net.p)
        return Trajectory(t=t, x=X.numpy(), y=Y.numpy(), steps=steps, goals=self.goals,
                          meta=dict(self.meta, steps_done=T), edges=list(self._store.get("edges", [])[:T]),
                          cut=self.is_cut, cut_reason=self.cut_reason)

    @property
    def steps_done(self) -> int:
        return len(self._xs) - 1


def _numpy(v) -> np.ndarray:
    if isinstance(v, torch.Tensor):
        return v.detach().cpu().numpy().copy()
    return np.array(v, copy=True)


class StepFields(Recorder):
    """The inputs, CCLF values, rule residuals, weights, solver statuses, graph size and the
    closest pair: ``u, command, u_nom, udot (B, n, m)`` (``command = u + u_N``, what the robot
    receives, :attr:`netalt.filter.FilterOutput.command`); ``phi0, phi1, phi2, rule_lhs, weights, feasible,
    active, solver, fallback (B, n)``; ``num_edges, min_separation (B,)``."""

    fields = ("u", "command", "u_nom", "udot", "phi0", "phi1", "phi2", "rule_lhs", "weights", "feasible", "active",
              "solver", "fallback", "num_edges", "min_separation")

    def step(self, k, s):
        out, p = s.out, s.parts
        active = (out.u - out.u_nom).norm(dim=-1) > 1e-9 * (1 + out.u_nom.norm(dim=-1))
        return dict(u=out.u, command=out.command, u_nom=out.u_nom, udot=out.udot, phi0=p.phi0, phi1=p.phi1, phi2=p.phi2,
                    rule_lhs=s.lhs, weights=out.weights, feasible=s.feasible, active=active, solver=s.solver,
                    fallback=s.fallback, num_edges=torch.bincount(out.terms.edges.batch, minlength=s.x.shape[0]),
                    min_separation=_min_separation(s.y, out.terms.edges))


class EventCounts(Recorder):
    """Per-step counts of degenerate situations, each ``(B,)``: ``coincident_pairs`` (interacting
    pairs closer than 1e-12), ``vanishing_normal`` (rules with ``p = 0`` and ``H = 0``),
    ``at_goal`` (agents exactly on their goals)."""

    fields = ("coincident_pairs", "vanishing_normal", "at_goal")

    def step(self, k, s):
        e = s.out.terms.edges
        y = s.y
        B = y.shape[0]
        gap = (y[e.batch, e.src] - y[e.batch, e.dst]).norm(dim=-1)
        coincident = torch.zeros(B, dtype=torch.int64).index_add(0, e.batch, (gap <= 1e-12).to(torch.int64))
        rows = s.out.rows
        flat = (rows.p.norm(dim=-1) <= 1e-12 * (1 + rows.s.abs())) & (rows.H.flatten(2).abs().amax(-1) <= 1e-12)
        return dict(coincident_pairs=coincident, vanishing_normal=flat.sum(-1), at_goal=(s.out.terms.V <= 1e-24).sum(-1))


class EdgeLog(Recorder):
    """Every step's interaction graph ``(batch, src, dst)`` (memory grows with the edges)."""

    fields = ("edges",)

    def step(self, k, s):
        e = s.out.terms.edges
        return {"edges": (e.batch.numpy().copy(), e.src.numpy().copy(), e.dst.numpy().copy())}


class Checkpoint(Recorder):
    """Call ``fn(trajectory)`` with the partial trajectory every ``every`` steps (0: never) and
    once more if the run is cut, so that an interrupted run loses nothing. Put it after the
    recorders whose fields it should save."""

    def __init__(self, fn, every: int = 0):
        self.fn, self.every, self.run = fn, every, None

    def start(self, run):
        self.run = run

    def step(self, k, s):
        if self.every and (k + 1) % self.every == 0:
            self.fn(self.run.trajectory())

    def finish(self):
        if self.run is not None and self.run.is_cut:
            self.fn(self.run.trajectory())


class Progress(Recorder):
    """A tqdm progress bar over the run's steps."""

    def __init__(self):
        self.bar = None

    def start(self, run):
        from tqdm.auto import tqdm

        self.bar = tqdm(total=run.steps, initial=run.first, desc="netalt", unit="step")

    def step(self, k, s):
        self.bar.update(1)

    def finish(self):
        if self.bar is not None:
            self.bar.close()


def default_recorders(*, theorem_tol: float = 1e-9, record_edges: bool = True, health=True) -> list:
    """The recorders :func:`netalt.simulate` uses (in order), before the user's own.

    ``health``: True for :class:`netalt.health.RunHealth` with its defaults, a ``RunHealth``
    of your own, or False to switch the run-health checks off.
    """
    from .health import RunHealth  # health.py builds on this module

    recs = [StepFields(), Theorem1Monitor(theorem_tol), EventCounts()]
    if health is True:
        recs.append(RunHealth())
    elif health:
        if not isinstance(health, RunHealth):
            raise TypeError(f"health must be True, False or a RunHealth, got {type(health).__name__}")
        recs.append(health)
    return recs + [EdgeLog()] if record_edges else recs


#: Per-step arrays of a default run, each with leading axis T (steps) then B (scenarios).
STEP_FIELDS = tuple(f for r in default_recorders(record_edges=False) for f in r.fields)


def _min_separation(y: torch.Tensor, edges: EdgeIndex) -> torch.Tensor:
    """Closest pair per scenario, ``(B,)`` (inf for one agent)."""
    B, n, p = y.shape
    if n < 2:
        return torch.full((B,), math.inf, dtype=y.dtype)
    if n <= 1024:
        dist = torch.cdist(y, y)
        dist = dist + torch.diag(torch.full((n,), math.inf, dtype=y.dtype))
        return dist.amin(dim=(-1, -2))
    # Large teams: the closest pair is within the interaction radius whenever it matters.
    if edges.num_edges == 0:
        return torch.full((B,), math.inf, dtype=y.dtype)
    d = (y[edges.batch, edges.src] - y[edges.batch, edges.dst]).norm(dim=-1)
    out = torch.full((B,), math.inf, dtype=y.dtype)
    return out.scatter_reduce(0, edges.batch, d, reduce="amin")
