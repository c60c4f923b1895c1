"""A hand-derived, hand-vectorized reference for the benchmarks (not part of the library).

``netalt.analytic.repulsion_terms`` is the independent reference the tests check the autograd
terms against; it is written for clarity (two-tensor advanced indexing ``x[e.batch, e.dst]``,
``.sum(-1)`` over the 2 coordinates), and both of those are slow in torch on the CPU: a
gather by ``a[b, i]`` costs several times an ``index_select`` on a flat index, and a reduction
over a last axis of size 2 about 10x an elementwise product.  Timing autograd against it would
flatter autograd.  :func:`repulsion_terms` is the same math (same formulas as
``netalt.analytic``) written for speed with the primitives a careful hand implementation
would use: flat ``index_select`` gathers, one ``index_add`` per node sum, 2-term dot
products written out, and no ``d x d`` matrices.
"""
from __future__ import annotations

import torch

from netalt.edges import EdgeIndex
from netalt.terms import LieTerms


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    out = a[..., 0] * b[..., 0]
    for j in range(1, a.shape[-1]):
        out = out + a[..., j] * b[..., j]
    return out


def repulsion_terms(x: torch.Tensor, goals: torch.Tensor, edges: EdgeIndex, gamma: float) -> LieTerms:
    """Single integrators ``x' = u + gamma sum_j z_ij / |z_ij|^2`` (``z_ij = x_i - x_j``) with
    ``V_i = 0.5 |x_i - x_i*|^2``; ``x: (B, n, d)``, ``goals: (n, d)`` or ``(B, n, d)``.

    ``J(z) e = (e - 2 z (z.e) / |z|^2) / |z|^2``; ``dF_i/dx_i = fbar_i + gamma sum_j J(z_ij) e_i``;
    ``cross_g (j -> i) = -gamma J(z_ij) e_i``; ``cross_f = cross_g . fbar_j``.
    """
    B, n, d = x.shape
    N = B * n
    e = edges
    dst, src = e.dst_flat, e.src_flat
    xf = x.reshape(N, d)
    err = (x - goals.expand(B, n, d)).reshape(N, d)
    z = xf.index_select(0, dst) - xf.index_select(0, src)
    inv = 1.0 / _dot(z, z)
    fbar = gamma * x.new_zeros(N, d).index_add_(0, dst, z * inv.unsqueeze(-1))
    err_dst = err.index_select(0, dst)
    ze = _dot(z, err_dst) * inv
    Je = (err_dst - (2.0 * ze).unsqueeze(-1) * z) * inv.unsqueeze(-1)
    dF_dxi = fbar + gamma * x.new_zeros(N, d).index_add_(0, dst, Je)
    cross_g = -gamma * Je
    cross_f = _dot(cross_g, fbar.index_select(0, src))
    eye = torch.eye(d, dtype=x.dtype, device=x.device).expand(B, n, d, d)
    fb = fbar.reshape(B, n, d)
    dFi = dF_dxi.reshape(B, n, d)
    E3 = err.reshape(B, n, d)
    return LieTerms(
        V=0.5 * _dot(E3, E3), LfV=_dot(E3, fb), LgV=E3, Lf2V=_dot(dFi, fb), LgLfV=dFi, LfLgV=fb,
        Lg2V=eye, cross_f=cross_f, cross_g=cross_g, edges=e, fbar=fb, g=eye,
    )
