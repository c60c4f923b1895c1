"""One step of a run: filter, evaluate the CCLF functions at the applied input, integrate.

:func:`take_step` is the single step used by :func:`netalt.simulate` (which hands the result to
its recorders) and by :func:`netalt.diff.rollout` (which keeps the autograd graph through it).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import torch

from .cclf import Phi, phi as phi_fn
from .checks import as_float64, is_choice
from .filter import FilterOutput, HamiltonFilter
from .integrators import HOLDS_COMMAND, INTEGRATORS

__all__ = ["Step", "take_step", "check_run", "initial_input"]


@dataclass
class Step:
    """Everything one step computed (batch first; ``B`` scenarios, ``n`` agents).

    Attributes
    ----------
    k : int
        Step index (the step runs from ``t`` to ``t + dt``).
    t : float
    x : (B, n, d)
        State at ``t``.
    u_prev : (B, n, m)
        Input applied over the previous step (the rate estimate's anchor).
    out : FilterOutput
        The filter's answer at ``x``: ``u``, ``u_nom``, ``udot``, ``terms``, ``rows``, ``qp``,
        ``weights``, ``edges``.
    parts : Phi
        ``phi0, phi1, phi2 (B, n)`` at the applied input, always with the quadratic term.
    lhs : (B, n)
        The rule's left-hand side at the applied input (``<= 0``: the rule holds).
    feasible : (B, n) bool
    solver, fallback : (B, n) int8
        QP codes; ``-1`` / ``0`` when there is no QP (the baseline).
    sigma1, sigma2 : (B, n)
        Certificate gains (``sigma2``: the one the rule used, ``out.sigma2``, when adapted).
    x_new : (B, n, d)
        State at ``t + dt`` (zero-order hold on ``u``).
    net : Network
        The network (``y`` below uses its outputs).
    """

    k: int
    t: float
    x: torch.Tensor
    u_prev: torch.Tensor
    out: FilterOutput
    parts: Phi
    lhs: torch.Tensor
    feasible: torch.Tensor
    solver: torch.Tensor
    fallback: torch.Tensor
    sigma1: torch.Tensor
    sigma2: torch.Tensor
    x_new: torch.Tensor
    net: object = field(repr=False)

    @cached_property
    def y(self) -> torch.Tensor:
        """Outputs at ``x``, ``(B, n, p)`` (computed once, on first use)."""
        return self.net.output(self.x)


def _statuses(out: FilterOutput, B: int, n: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    if out.qp is None:
        return (torch.ones(B, n, dtype=torch.bool, device=device),
                torch.full((B, n), -1, dtype=torch.int8, device=device),
                torch.zeros(B, n, dtype=torch.int8, device=device))
    q = out.qp
    return (q.feasible.reshape(B, n), q.solver.reshape(B, n).to(torch.int8),
            q.fallback.reshape(B, n).to(torch.int8))


def take_step(filt: HamiltonFilter, x: torch.Tensor, u_prev: torch.Tensor, k: int, t: float, *,
              integrate, create_graph: bool = False) -> Step:
    """One step from state ``x: (B, n, d)`` with previous inputs ``u_prev: (B, n, m)``.

    ``integrate(net, x, u, dt) -> x_new`` is an entry of :data:`netalt.integrators.INTEGRATORS`.
    With ``create_graph`` the filter keeps the graph of its Lie terms (differentiable runs).
    """
    net = filt.net
    B, n, _ = x.shape
    out = filt(x, u_prev, t, create_graph=create_graph)
    s1, s2 = net.certificate.gains(B, n, dtype=x.dtype, device=x.device)
    if out.sigma2 is not None:  # RuleOptions(sigma2_range=...): phi2 at the sigma2 the rule used
        s2 = out.sigma2
    parts = phi_fn(out.terms, out.u, out.udot, s1, s2, quadratic=True)
    lhs = out.rows.value(out.u)
    feas, solver, fb = _statuses(out, B, n, x.device)
    # Angles back to their principal range (Agent.wrap_state: the same state, e.g. a unicycle's heading).
    # Bounds on the command u + u_N: where the rk4 guard redoes a step (a near-singular field)
    # the command the bounds limit is held over it, not u (netalt.integrators.rk4).
    held = filt.bounds_on == "command" and filt.bounds.kind != "none" and any(
        c.kind == "induced" for c in net.couplings)
    kw = {"command": out.command} if held and getattr(integrate, "__name__", "") in HOLDS_COMMAND else {}
    x_new = net.wrap_state(integrate(net, x, out.u, filt.dt, **kw))
    return Step(k, t, x, u_prev, out, parts, lhs, feas, solver, fb, s1, s2, x_new, net)


def check_run(steps, integrator: str):
    """Check a run's ``steps`` (int >= 1) and ``integrator`` name; return the integrator."""
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    if not is_choice(integrator, INTEGRATORS):
        raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {integrator!r}")
    return INTEGRATORS[integrator]


def initial_input(net, x: torch.Tensor, u_init=None) -> torch.Tensor:
    """The input "before the first step" ``(B, n, m)`` for states ``x: (B, n, d)`` (the backward
    rate estimate's anchor): zeros, or ``u_init`` broadcast to ``(B, n, m)`` (a copy, on the graph
    of ``u_init`` if it has one)."""
    B, n, _ = x.shape
    if u_init is None:
        return x.new_zeros(B, n, net.m)
    u = as_float64(u_init, "u_init").to(dtype=x.dtype, device=x.device)
    try:
        u = u.expand(B, n, net.m).clone()
    except RuntimeError:
        raise ValueError(f"u_init must broadcast to (B, n, m) = {(B, n, net.m)}, got shape {tuple(u.shape)}") from None
    if not bool(torch.isfinite(u).all()):
        raise ValueError("u_init must be finite")
    return u
