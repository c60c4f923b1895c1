"""Run health: a finite but absurd run (states of 1e21, inputs of 1e5) is a failure, not a result.

:class:`RunHealth` is a recorder (see :mod:`netalt.recorders`) that compares every step with
the scenario's own scales and ends a scenario that leaves them, with a reason.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from .recorders import Recorder

__all__ = ["RunHealth", "HEALTH_FLAGS"]

#: Codes of the per-step ``health`` field.
HEALTH_FLAGS = {0: "ok", 1: "state_growth", 2: "input_growth", 3: "jump"}


class RunHealth(Recorder):
    """Flag and end a scenario whose states or inputs leave the scenario's own scales.

    Scales, per scenario ``b``, fixed at the start of the run (and kept in ``meta["health"]``
    so that a resumed run uses the same ones):

    - ``L_x = 1 + max(|x0|, |goals|)`` (largest entry of the initial state and goal outputs);
    - ``L_u = max(1, size of the input bounds, |u_nom|)`` with ``u_nom`` the nominal input
      at the initial state (the largest entry).

    A step from ``x`` to ``x_new`` with input ``u``, ending ``tau`` after the start, is flagged

    - ``state_growth`` if ``max |x_new| > growth * (L_x + (L_x + L_u) tau (1 + tau))``
      (room for motion at any reasonable speed or acceleration, none for a blow-up);
    - ``input_growth`` if ``max |u| > growth * L_u``;
    - ``jump`` if an agent's output (:meth:`~netalt.agents.Agent.output`: its position or
      look-ahead point) moved further in one step than ``jump * L_x``, the extent of the whole
      scenario. Outputs, not states: a wrapped angle (a unicycle's heading going from pi to -pi)
      is the same state, not a jump.

    A flagged scenario ends at that step (``Run.cut(reason, scenario=b)``: a single run is
    cut, ``netalt run`` exits 1; in a batch the others go on); the step that broke the check is
    kept as evidence. Field: ``health (B,)`` int8, the code of :data:`HEALTH_FLAGS`, which
    stays set on every later step of an ended scenario.

    Parameters
    ----------
    growth : float
        Allowed growth factor over the scales, default 1e3.
    jump : float
        Allowed one-step move, in units of ``L_x``, default 1.
    """

    fields = ("health",)

    def __init__(self, *, growth: float = 1e3, jump: float = 1.0):
        for name, v in (("growth", growth), ("jump", jump)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"RunHealth: {name} must be a finite number > 0, got {v!r}")
        self.growth, self.jump = float(growth), float(jump)

    def start(self, run):
        self.run = run
        self.code = torch.zeros(run.B, dtype=torch.int8)
        saved = (run.resume.meta.get("health") if run.resume is not None else None) or {}
        x0 = torch.as_tensor(run.resume.x[0]) if run.resume is not None else run.x
        lx = x0.detach().abs().flatten(1).amax(-1)
        if run.goals is not None:
            lx = torch.maximum(lx, torch.as_tensor(np.abs(run.goals)).flatten(1).amax(-1))
        self.lx = torch.as_tensor(saved["x_scale"], dtype=x0.dtype) if "x_scale" in saved else 1.0 + lx
        self.lu = torch.as_tensor(saved["u_scale"], dtype=x0.dtype) if "u_scale" in saved else None
        if self.run.resume is not None:
            prev = run.resume.steps.get("health")
            if prev is not None and len(prev):
                self.code = torch.as_tensor(prev[-1]).to(torch.int8).clone()
        self._meta()

    def _meta(self):
        self.run.meta["health"] = dict(
            growth=self.growth, jump=self.jump, x_scale=self.lx.tolist(),
            u_scale=None if self.lu is None else self.lu.tolist(),
        )

    def _input_scale(self, s) -> torch.Tensor:
        size = max(_bound_size(self.run.filt.bounds), 1.0)
        u_nom = s.out.u_nom.detach().abs().flatten(1).amax(-1)
        return torch.clamp(torch.nan_to_num(u_nom, nan=1.0, posinf=1.0), min=size)

    def step(self, k, s):
        if self.lu is None:
            self.lu = self._input_scale(s)
            self._meta()
        tau = s.t + self.run.dt - self.run.t0
        x_new, u = s.x_new.detach(), s.out.u.detach()
        lx, lu = self.lx, self.lu
        checks = (
            (1, x_new.abs().flatten(2).amax(-1), self.growth * (lx + (lx + lu) * tau * (1 + tau)), "|x|"),
            (2, u.abs().flatten(2).amax(-1), self.growth * lu, "|u|"),
            (3, (self.run.net.output(x_new) - s.y.detach()).abs().flatten(2).amax(-1), self.jump * lx,
             "one-step |dy|"),
        )
        for code, per_agent, limit, what in checks:
            worst, agent = per_agent.max(-1)
            for b in torch.nonzero((worst > limit) & (self.code == 0)).flatten().tolist():
                self.code[b] = code
                self.run.cut(
                    f"run health: {HEALTH_FLAGS[code]} at step {k} (t={s.t:.6g}), scenario {b}, agent "
                    f"{int(agent[b])}: {what} = {float(worst[b]):.3g} > {float(limit[b]):.3g} (scales L_x = "
                    f"{float(lx[b]):.3g}, L_u = {float(lu[b]):.3g}, growth {self.growth:g})", scenario=b)
        return {"health": self.code.clone()}


def _bound_size(bounds) -> float:
    """The largest input magnitude the bounds allow (0 for none)."""
    if bounds.kind == "norm":
        return float(np.max(np.abs(np.asarray(bounds.radius, dtype=float))))
    if bounds.kind == "box":
        lo = np.abs(np.asarray(bounds.lower, dtype=float))
        hi = np.abs(np.asarray(bounds.upper, dtype=float))
        return float(max(lo.max(), hi.max()))
    return 0.0
