"""Hand-derived Lie terms for single integrators, used as an independent reference.

Single integrators ``x_i' = u_i + u_{N_i}`` with ``V_i = 0.5 |x_i* - x_i|^2`` and
``e_i = x_i - x_i*`` (so ``dV_i/dx_i = e_i``, ``L_g V_i = e_i^T``, ``L_g^2 V_i = I``).

Repulsion ``phi(z) = z / |z|^2`` (``z_ij = x_i - x_j``), Jacobian
``J(z) = (I - 2 z z^T / |z|^2) / |z|^2``::

    fbar_i          = gamma sum_j phi(z_ij)
    dF_i/dx_i       = fbar_i + gamma sum_j J(z_ij) e_i
    dF_i/dx_j       = -gamma J(z_ij) e_i
    L_f^2 V_i       = dF_i/dx_i . fbar_i,     L_g L_f V_i = dF_i/dx_i,   L_f L_g V_i = fbar_i
    cross_f (j->i)  = -gamma e_i^T J(z_ij) fbar_j,   cross_g (j->i) = -gamma e_i^T J(z_ij)

Formation ``fbar_i = k sum_j ((x_j - x_i) - (o_j - o_i))``::

    dF_i/dx_i = fbar_i - k deg_i e_i,   dF_i/dx_j = k e_i
"""
from __future__ import annotations

import torch

from .edges import EdgeIndex, scatter_nodes
from .terms import LieTerms

__all__ = ["repulsion_terms", "formation_terms"]


def _finish(x, goals, fbar, dF_dxi, dF_dxj, e: EdgeIndex) -> LieTerms:
    B, n, d = x.shape
    err = x - goals
    eye = torch.eye(d, dtype=x.dtype, device=x.device)
    return LieTerms(
        V=0.5 * (err * err).sum(-1),
        LfV=(err * fbar).sum(-1),
        LgV=err,
        Lf2V=(dF_dxi * fbar).sum(-1),
        LgLfV=dF_dxi,
        LfLgV=fbar,
        Lg2V=eye.expand(B, n, d, d),
        cross_f=(dF_dxj * fbar[e.batch, e.src]).sum(-1),
        cross_g=dF_dxj,
        edges=e,
        fbar=fbar,
        g=eye.expand(B, n, d, d),
    )


def repulsion_terms(x: torch.Tensor, goals: torch.Tensor, edges: EdgeIndex, gamma: float) -> LieTerms:
    """Analytic terms for single integrators with the hard-cutoff repulsion on ``edges``.

    ``x: (B, n, d)``, ``goals: (n, d)`` or ``(B, n, d)``.
    """
    B, n, d = x.shape
    goals = goals.expand(B, n, d)
    e = edges
    z = x[e.batch, e.dst] - x[e.batch, e.src]
    r2 = (z * z).sum(-1, keepdim=True)
    fbar = gamma * scatter_nodes(z / r2, e.dst_flat, B, n)
    err_dst = (x - goals)[e.batch, e.dst]
    # J(z) e = (e - 2 z (z.e)/|z|^2) / |z|^2, without forming the d x d matrices.
    Je = (err_dst - 2 * z * (z * err_dst).sum(-1, keepdim=True) / r2) / r2
    dF_dxi = fbar + gamma * scatter_nodes(Je, e.dst_flat, B, n)
    return _finish(x, goals, fbar, dF_dxi, -gamma * Je, e)


def formation_terms(x: torch.Tensor, goals: torch.Tensor, edges: EdgeIndex, offsets: torch.Tensor, gain: float) -> LieTerms:
    """Analytic terms for single integrators with the formation springs on ``edges``."""
    B, n, d = x.shape
    goals = goals.expand(B, n, d)
    e = edges
    target = offsets[e.src] - offsets[e.dst]
    spring = gain * ((x[e.batch, e.src] - x[e.batch, e.dst]) - target)
    fbar = scatter_nodes(spring, e.dst_flat, B, n)
    deg = scatter_nodes(torch.ones_like(spring[:, 0]), e.dst_flat, B, n)
    err = x - goals
    dF_dxi = fbar - gain * deg.unsqueeze(-1) * err
    return _finish(x, goals, fbar, dF_dxi, gain * err[e.batch, e.dst], e)
