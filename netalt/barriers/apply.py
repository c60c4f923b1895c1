"""The barrier pass of one filter step: barrier terms -> sampled-data margin -> rows -> the
re-solve of the agents whose inputs break them (:func:`apply_barriers`)."""
from __future__ import annotations

import dataclasses

import torch

from .enforce import BarrierOutput, enforce
from .rows import barrier_rows, support_fn
from .sampled import degree_one_agents, held_deviation, with_held_margin
from .terms import barrier_terms

__all__ = ["apply_barriers"]


def apply_barriers(net, barriers: list, x: torch.Tensor, edges, terms, w: torch.Tensor, v: torch.Tensor,
                   target: torch.Tensor, rule: tuple, mask: torch.Tensor, c: torch.Tensor | None, *,
                   bounds, solver: str, dt: float) -> tuple[torch.Tensor, BarrierOutput]:
    """The barrier rows at ``x: (B, n, d)`` applied to the inputs ``v: (B, n, m)`` chosen without
    them; ``v``, ``target: (B, n, m)`` and ``rule`` (``(H, p, s)``) in the command ``u + c`` when
    ``c: (B, n, m)`` is given (``A u <= b`` is ``A v <= b + A c``). ``terms`` is the step's
    :class:`~netalt.terms.Terms` (``fbar``, ``g``, ``induced``), ``w: (B, n)`` the weights,
    ``mask: (B, n)`` the agents with an input. Returns the new ``v`` and the
    :class:`BarrierOutput` with the held deviation and the turn the margin did not cover."""
    bt = [barrier_terms(net, b, x, edges=edges, fbar=terms.fbar, g=terms.g) for b in barriers]
    # The shares split around the inputs chosen without the barriers (in u, not the command);
    # the capacity of U is known for the input itself only (no induced command shift).
    u_ref = v if c is None else v - c
    B, n, _ = v.shape
    u_n = None if terms.induced is None else terms.induced * mask
    # The sampled-data margin (netalt.barriers.sampled) is taken at the command the robot would
    # receive without the barriers (not iterated: see there); what the answer's turn exceeds it by is reported.
    watch = degree_one_agents(bt, B, n)
    dev = (held_deviation(net, x, _command(v, c, u_n), dt) if bool(watch.any())
           else v.new_zeros(B, n))  # only degree-two rows (double integrators, riders): no margin
    btm = with_held_margin(bt, dev, dt)
    brows = barrier_rows(btm, barriers, w, net.input_mask(), u_ref,
                         support=support_fn(bounds, net.n) if c is None else None)
    if c is not None:
        brows = dataclasses.replace(brows, b=brows.b + torch.einsum("bnkm,bnm->bnk", brows.A, c))
    v_new, bout = enforce(btm, brows, v, target, rule, bounds=bounds, solver=solver, mask=mask.bool())
    # Only re-solved agents have a new command (the others keep the one the margin was taken at).
    dev_new = (held_deviation(net, x, _command(v_new, c, u_n), dt) if bool((bout.resolved & watch).any())
               else dev)
    uncovered = torch.where(watch, (dev_new - dev).clamp(min=0), torch.zeros_like(dev))
    return v_new, dataclasses.replace(bout, held_dev=dev, uncovered=uncovered)


def _command(v: torch.Tensor, c: torch.Tensor | None, u_n: torch.Tensor | None) -> torch.Tensor:
    """The command ``u + u_N`` the robots receive, from the QP's variable ``v`` (the command
    itself where the bounds limit it, ``c`` given; else ``u``)."""
    return v if c is not None or u_n is None else v + u_n
