"""Benefit terms that look ahead: the effect of a neighbour's input on an agent's goal over a
short open-loop rollout, as an option beside the paper's one-step terms.

The paper's edge effect ``a_ji(u_j) = L_fj L_fi V_i + L_gj L_fi V_i u_j`` is what ``u_j`` does to
``V_i''`` *now*.  Where the help pays later (a rider speeding up now so that the one behind can
follow faster in a few seconds), it can have the wrong sign for the whole manoeuvre.  With a
horizon ``T`` the input coefficient is replaced by

    L_gj L_fi V_i  ->  (2 / T^2) dV_i(t + T) / du_j

with ``V_i(t + T)`` from a rollout of the coupled dynamics holding every input at ``u_hold``
(the previous inputs) and the interaction graph fixed, differentiated by autograd.  For small
``T`` this tends to the one-step term (``V(t+T) = V + T V' + T^2 V''/2 + ...``); the test
checks that limit.
"""
from __future__ import annotations

import torch

from .network import Network
from .terms import LieTerms

__all__ = ["horizon_cross_g", "with_horizon"]


def horizon_cross_g(net: Network, x: torch.Tensor, u_hold: torch.Tensor, edges, terms: LieTerms, *,
                    horizon: float, substeps: int = 4) -> torch.Tensor:
    """``(2 / T^2) dV_dst(t + T) / du_src`` for every edge of ``terms.edges``: ``(E, m)``.

    ``x: (B, n, d)``, ``u_hold: (B, n, m)``; RK4 with ``substeps`` steps over ``horizon`` seconds.
    """
    e = terms.edges
    E, m = terms.cross_g.shape
    if E == 0:
        return terms.cross_g
    h = horizon / substeps
    with torch.enable_grad():
        U = u_hold.detach().clone().requires_grad_(True)
        z = x.detach()
        for _ in range(substeps):
            k1 = net.xdot(z, U, edges)
            k2 = net.xdot(z + 0.5 * h * k1, U, edges)
            k3 = net.xdot(z + 0.5 * h * k2, U, edges)
            k4 = net.xdot(z + h * k3, U, edges)
            z = z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        VT = net.V(z)  # (B, n)
        dsts = torch.unique(e.dst)
        # One batched backward pass for all destinations (grad_outputs selects V_i, i in dsts).
        sel_out = torch.zeros(dsts.numel(), *VT.shape, dtype=VT.dtype, device=VT.device)
        sel_out[torch.arange(dsts.numel()), :, dsts] = 1.0
        (gU,) = torch.autograd.grad(VT, U, sel_out, is_grads_batched=True, allow_unused=True)
    out = terms.cross_g.new_zeros(E, m)
    if gU is None:
        return out
    pos = torch.searchsorted(dsts, e.dst)
    out = gU[pos, e.batch, e.src]
    return out * (2.0 / horizon**2)


def with_horizon(terms: LieTerms, cross_g: torch.Tensor) -> LieTerms:
    """A copy of ``terms`` with the edges' input coefficients replaced (see :func:`horizon_cross_g`)."""
    vals = dict(terms.__dict__)
    vals["cross_g"] = cross_g
    return LieTerms(**vals)
