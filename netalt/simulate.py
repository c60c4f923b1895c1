"""The simulator: filter, integrate, record; one fixed step at a time, batch first.

Each step is :func:`netalt.step.take_step`; what it computed goes to the recorders
(:mod:`netalt.recorders`), which decide what the trajectory holds.
"""
from __future__ import annotations

import sys
from typing import Callable, Sequence

import numpy as np
import torch

from .checks import real
from .filter import HamiltonFilter
from .recorders import Checkpoint, Progress, Run, default_recorders, theorem1_scale
from .step import Step, check_run, initial_input, take_step
from .trajectory import Trajectory

__all__ = ["simulate", "SimulationError", "theorem1_scale"]


class SimulationError(RuntimeError):
    """A run failed mid-way; ``.trajectory`` holds every completed step (``cut=True``)."""

    def __init__(self, msg: str, trajectory: Trajectory):
        super().__init__(msg)
        self.trajectory = trajectory


def simulate(
    filt: HamiltonFilter, x0, *, steps: int, integrator: str = "rk4", u_init=None, t0: float = 0.0,
    resume: Trajectory | None = None, theorem_tol: float = 1e-9, record_edges: bool = True,
    progress: bool | None = None, meta: dict | None = None, checkpoint: Callable[[Trajectory], None] | None = None,
    checkpoint_every: int = 0, stop: Callable[[int, torch.Tensor], bool] | None = None, recorders: Sequence = (),
    health=True,
) -> Trajectory:
    """Run the filtered team for ``steps`` fixed steps of ``filt.dt``.

    Parameters
    ----------
    filt : HamiltonFilter
    x0 : (B, n, d) or (n, d) initial states
    steps : int >= 1
    integrator : {"rk4", "euler"}
        Zero-order hold on the input over each step.
    u_init : (B, n, m), optional
        The input "before the first step" used by the backward rate estimate. Default zeros.
    t0 : float
        Time of the first step (for time-varying weights).
    resume : Trajectory, optional
        A cut run of the same scenario (e.g. ``Trajectory.load(path)``): continue it up to ``steps``
        in all; the result equals an uninterrupted run.
    theorem_tol : float
        A Theorem 1 violation is ``sum_i w_i phi2_i > sum_i w_i max(lhs_i, 0) + theorem_tol * scale``
        (``lhs_i`` the rule's residual at the applied input, ``scale`` from :func:`theorem1_scale`), checked
        on steps where the graph is undirected and every rule was feasible and solved without fallback.
    record_edges : bool
        Keep every step's interaction graph (memory grows with the number of edges).
    progress : bool, optional
        Show a progress bar; default on for runs over 500 steps on a terminal.
    meta : dict, optional
        Merged into the trajectory's ``meta``.
    checkpoint : callable, optional
        Called with the partial trajectory every ``checkpoint_every`` steps and when the run is cut.
    stop : callable ``(step, x) -> bool``, optional
        End the run early (not a cut) when it returns True, e.g. once every agent arrived.
    recorders : sequence of recorders, optional
        Your own (:mod:`netalt.recorders`, ``docs/recorders.md``), called after the built-in ones
        with every step; the fields they declare are saved in the trajectory.
    health : bool or RunHealth
        Run-health checks (:class:`netalt.health.RunHealth`, on by default): a scenario that leaves
        its own scales (states, inputs, one-step jumps) is ended with a reason.

    Returns
    -------
    Trajectory
        ``cut=True`` if interrupted (Ctrl-C), if a state became non-finite or if a recorder cut
        the run; errors raise :class:`SimulationError` carrying the partial trajectory.
    """
    integrate = check_run(steps, integrator)
    t0 = real(t0, "t0")
    if isinstance(checkpoint_every, bool) or not isinstance(checkpoint_every, int) or checkpoint_every < 0:
        raise ValueError(f"checkpoint_every must be an int >= 0 (0: only when the run is cut), got {checkpoint_every!r}")
    if resume is not None and resume.T >= steps:
        return resume
    run = _new_run(filt, x0, steps=steps, integrator=integrator, u_init=u_init, t0=t0, resume=resume, meta=meta)
    run.start(default_recorders(theorem_tol=theorem_tol, record_edges=record_edges, health=health)
              + _barrier_recorders(filt) + list(recorders) + _service_recorders(steps, progress, checkpoint, checkpoint_every))
    try:
        for k in range(run.first, steps):
            s = take_step(filt, run.x, run.u_prev, k, run.t0 + k * run.dt, integrate=integrate)
            if reason := _nonfinite(s):  # the non-finite step is not recorded: every kept step is finite
                run.cut(reason)
                break
            run.record(s)
            if run.is_cut or (stop is not None and stop(k, run.x)):
                break
    except KeyboardInterrupt:
        run.cut(f"interrupted at step {run.steps_done}")
    except Exception as exc:
        run.cut(f"error at step {run.steps_done}: {type(exc).__name__}: {exc}")
        run.finish()
        raise SimulationError(run.cut_reason, run.trajectory()) from exc
    run.finish()
    return run.trajectory()


def _barrier_recorders(filt) -> list:
    """The barriers' fields (docs/barriers.md), recorded when the filter has barriers."""
    if not getattr(filt, "barriers", None):
        return []
    from .barriers.record import BarrierFields

    return [BarrierFields()]


def _service_recorders(steps, progress, checkpoint, every) -> list:
    """Checkpoint and progress bar, last: they see every other recorder's fields of the step."""
    recs = [] if checkpoint is None else [Checkpoint(checkpoint, every)]
    show = progress if progress is not None else (steps > 500 and sys.stderr.isatty())
    return recs + [Progress()] if show else recs


def _new_run(filt, x0, *, steps, integrator, u_init, t0, resume, meta) -> Run:
    """Initial state and input (from ``resume`` when continuing), the run's meta, the goals."""
    net = filt.net
    if resume is not None:
        t0 = float(resume.meta.get("t0", resume.t[0]))
        x0 = torch.as_tensor(resume.x[-1])
        if resume.T > 0:
            u_init = torch.as_tensor(resume.steps["u"][-1])
        elif "u_init" in resume.meta:
            u_init = torch.as_tensor(resume.meta["u_init"])
    x = net.check_state(x0, "x0")
    B, n, _ = x.shape
    u_prev = initial_input(net, x, u_init)
    full_meta = _run_meta(filt, x, u_prev, steps=steps, integrator=integrator, t0=t0)
    full_meta.update(meta or {})
    if resume is not None:
        full_meta["u_init"] = resume.meta.get("u_init", full_meta["u_init"])
    goals = net.certificate.goal_output()
    if goals is not None:
        try:
            goals = goals.expand(B, n, net.p).numpy().copy()
        except RuntimeError:
            raise ValueError(f"certificate goals of shape {tuple(goals.shape)} do not fit x0's batch (B, n, p) = "
                             f"({B}, {n}, {net.p})") from None
    return Run(filt, x, u_prev, steps=steps, t0=t0, integrator=integrator, meta=full_meta, goals=goals, resume=resume)


def _run_meta(filt, x, u_prev, *, steps, integrator, t0) -> dict:
    """Every parameter needed to recompute the run's ``phi2`` from the file alone."""
    net = filt.net
    B, n, d = x.shape
    s1, s2 = net.certificate.gains(B, n, dtype=x.dtype)
    b = filt.bounds
    return dict(
        dt=filt.dt, steps=steps, integrator=integrator, t0=t0, B=B, n=n, d=d, m=net.m,
        rule=filt.rule.to_dict(), solver=filt.solver, objective=filt.objective,
        bounds=dict(kind=b.kind, on=filt.bounds_on, lower=_tolist(b.lower), upper=_tolist(b.upper), radius=_tolist(b.radius)),
        sigma1=s1[0].tolist(), sigma2=s2[0].tolist(),
        nominal=filt.nominal.to_dict() if hasattr(filt.nominal, "to_dict") else repr(filt.nominal),
        couplings=[repr(c) for c in net.couplings], agents=[repr(a) for a in net.agent_types],
        weights=filt.weights.describe(), u_init=u_prev[0].tolist(),
    )


def _nonfinite(s: Step) -> str:
    """Why step ``s`` cannot be kept (a non-finite input or new state), or ``""``."""
    bad_u = not bool(torch.isfinite(s.out.u).all())
    if not bad_u and bool(torch.isfinite(s.x_new).all()):
        return ""
    what, arr = ("input", s.out.u) if bad_u else ("state", s.x_new)
    b, i = torch.nonzero(~torch.isfinite(arr).all(-1))[0].tolist()
    return f"non-finite {what} at step {s.k} (t={s.t:.6g}), scenario {b}, agent {i}"


def _tolist(v):
    if v is None:
        return None
    return np.asarray(v).tolist() if not isinstance(v, torch.Tensor) else v.tolist()
