"""The sampled-data margin of the relative-degree-one rows: what a held input does within a step.

A row of relative degree one enforces ``h' + alpha1 h >= 0`` at the sample, with ``h'`` from
the outputs' velocities there: it sees every output move on the straight line along its sampled
velocity.  The simulation holds each input over ``dt``; an output whose velocity turns under a
held input ends off that line.  For a unicycle's look-ahead point under ``(v, omega)`` held, the
point moves at the constant speed ``s = |(v, l omega)|`` while its velocity turns at ``omega``
(``y'' = omega J y'``), so it ends at most ``delta = s |omega| dt^2 / 2`` from the line (the
chord bound ``2 s dt``, smaller once ``|omega| dt > 4``, is not used: the margin is conservative there).

Along the straight lines ``h`` is convex for the built-in barriers (``h = |e|^2 - D^2``:
``h'' = 2 |e'|^2 >= 0``; walls are linear), so ``h_line(dt) >= h + dt h'``.  The true
``h(dt) >= h_line(dt) - |dh/dy_a| delta_a - |dh/dy_b| delta_b`` to first order in the
deviations.  Tightening the row by

    margin = (|dh/dy_a| delta_a + |dh/dy_b| delta_b) / dt

gives ``h(dt) >= (1 - alpha1 dt) h`` at the next sample: ``h`` stays ``>= 0`` at every sample
for ``alpha1 dt <= 1`` (neglected: the change of ``dh/dy`` over the step times the deviation,
``O(dt^3)``, and the couplings' drift changing within the step).

``delta = |y''| dt^2 / 2`` from the agent's own dynamics ``x' = f(x) + g(x) u`` with ``u`` held
(the command the robot receives, ``u + u_N``), ``y''`` by autograd.  It bounds the deviation
where ``|y''|`` is constant over the held step (the unicycle: ``|y''| = |omega| s``; also its
Euler step, ``l omega^2 dt^2 / 2 <= s |omega| dt^2 / 2``); for other agent types it is the
second-order estimate.  It is 0 for single integrators (``y'' = 0``), and the rows of relative
degree two (double integrators, riders' gaps) get no margin at all: their rows are the same as
without it.

The margin depends on the input the row is to constrain.  The filter takes it at the command
chosen without the barriers (exact for every agent that keeps it), and reports per agent the
deviation it allowed for (``BarrierOutput.held_dev``, ``barrier_held_dev`` in the trajectory) and
how much the applied command's deviation exceeds it (``uncovered``, ``barrier_uncovered``).  It is
not iterated: a larger margin asks for a larger turn (the row credits a turn with moving the
look-ahead point at ``l omega``, the held step does not), and re-solving with the answer's
deviation made the turns diverge (``omega dt`` of 7e3 rad in a stress scenario at
``dt = 0.00625``; taking last step's deviation too gave 179 rad at ``dt = 0.025`` in another).
"""
from __future__ import annotations

import dataclasses

import torch

from ..network import Network
from .terms import BarrierTerms

__all__ = ["held_deviation", "with_held_margin", "degree_one_agents", "MARGIN_MAX"]

#: the largest margin taken off a row, relative to ``1 + |d|`` (a deviation that overflows, from a
#: turn of 1e160 rad/s, still gives a finite row of the constraint's own scale)
MARGIN_MAX = 1e6


def _along(out: torch.Tensor, z: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``(d out / dz) v`` with the graph kept (double-backward trick); zeros if ``out`` is constant."""
    if not out.requires_grad:
        return torch.zeros_like(out)
    w = torch.zeros_like(out, requires_grad=True)
    (gz,) = torch.autograd.grad(out, z, w, create_graph=True, allow_unused=True)
    if gz is None:
        return torch.zeros_like(out)
    (jv,) = torch.autograd.grad(gz, w, v, create_graph=True, allow_unused=True)
    return torch.zeros_like(out) if jv is None else jv


def held_deviation(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """How far each agent's output ends, after ``dt`` under ``u`` held, from the straight line
    along its velocity at ``x``: ``(B, n)``. ``x: (B, n, d)``, ``u: (B, n, m)`` (the command).

    ``|y''| dt^2 / 2`` with ``y'' = d/dt (dy/dx (f + g u))`` along ``f + g u`` (the agent's own
    dynamics, no couplings).
    """
    X, U = x.detach(), u.detach()
    with torch.enable_grad():
        z = X.clone().requires_grad_(True)
        F = net.f(z) + net.g_times(z, U)
        ydot = _along(net.output(z), z, F)
        yddot = _along(ydot, z, F.detach())
    dev = torch.linalg.vector_norm(yddot.detach(), dim=-1) * (dt * dt / 2)
    # from finite states and inputs a NaN is an overflow (inf - inf in y''): the deviation is
    # unbounded, as where it overflows to inf (a NaN margin dropped the constraint's rows)
    return torch.where(torch.isnan(dev), torch.full_like(dev, float("inf")), dev)


def degree_one_agents(terms: list[BarrierTerms], B: int, n: int) -> torch.Tensor:
    """``(B, n)`` bool: the agents in at least one constraint of relative degree one."""
    hit = torch.zeros(B * n, dtype=torch.bool)
    for t in terms:
        i = t.index
        if i.num == 0:
            continue
        one = t.degree == 1
        hit[(i.batch * n + i.a)[one]] = True
        both = one & i.pairwise
        hit[(i.batch * n + i.b)[both]] = True
    return hit.reshape(B, n)


def with_held_margin(terms: list[BarrierTerms], dev: torch.Tensor, dt: float) -> list[BarrierTerms]:
    """The terms with ``d`` lowered by the sampled-data margin of their relative-degree-one
    constraints, ``(|dh/dy_a| delta_a + |dh/dy_b| delta_b) / dt``; ``dev: (B, n)`` the deviations
    ``delta`` (:func:`held_deviation`). Constraints of relative degree two are returned unchanged."""
    B, n = dev.shape
    flat = dev.reshape(-1)
    out = []
    for t in terms:
        i = t.index
        if i.num == 0 or t.hy_a is None:
            out.append(t)
            continue
        da = flat[i.batch * n + i.a]
        db = flat[i.batch * n + i.b.clamp(min=0)] * i.pairwise.to(dev.dtype)
        na, nb = torch.linalg.vector_norm(t.hy_a, dim=-1), torch.linalg.vector_norm(t.hy_b, dim=-1)
        # an output h does not read adds nothing, whatever its deviation (no 0 * inf)
        mu = (torch.where(na > 0, na * da, 0.0) + torch.where(nb > 0, nb * db, 0.0)) / dt
        # at most MARGIN_MAX (1 + |d|): a deviation that overflows asks for a row no input meets
        # (reported violated), with numbers the solvers can take
        mu = torch.where(t.degree == 1, torch.minimum(mu, MARGIN_MAX * (1.0 + t.d.abs())), torch.zeros_like(mu))
        out.append(dataclasses.replace(t, d=t.d - mu, margin=mu))
    return out
