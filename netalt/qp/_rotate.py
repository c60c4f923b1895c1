"""A Problem in the eigenbasis of its convexified rule, with rounding-level eigenvalues set to
exactly zero (internal).

``u = V w`` with ``H+ = V diag(d) V^T``: the rule becomes ``sum d_i w_i^2 + (V^T p).w + s``,
the target ``V^T u_t``, extra rows ``A V`` (still unit rows), a norm bound ``|w| <= r``
(rotation keeps lengths); no bounds stay no bounds. A box is not rotated (it would become
2m general rows).

Why: in the matrix form, ``|H+| |u|`` (the size against which every relative test of the
interior point and the certificate is made) includes the cancellation of ``H+ u`` along the
null directions of ``H+``: at ``|u| = 5e7`` on them it was 1e8, and a rule gradient of
``|p| = 5e-6`` there passed for rounding; the least violation was missed by 2e3 (s = 2.2e7,
campaign seed 1 agent 23). In the eigenbasis those directions have exactly zero curvature and
their gradient is ``V^T p`` itself.

Rounding level: an eigenvalue ``|d_i| <= m eps max|d|`` is what ``eigh`` returns for an
exactly singular matrix stored in float64 (its backward error is ``~ m eps |H|``), so it is
set to 0; negative ones are clipped (the convexified rule). On the directions of a zero
eigenvalue, components of ``V^T p`` at its rounding level (``|q_i| <= m eps max|q|``) are 0.
"""
from __future__ import annotations

import torch

from ._common import Problem, scalar_part

__all__ = ["eigenbasis", "to_original", "zeroed_rule", "ROTATABLE"]

#: bounds kinds the rotation keeps exact
ROTATABLE = ("none", "norm")


def eigenbasis(P: Problem):
    """``(Pr, V)``: agents ``P`` (kind ``'none'`` or ``'norm'``) in the eigenbasis of ``P.Hc``,
    ``V (N, m, m)`` orthogonal with ``u = V w``; ``Pr.H = Pr.Hc`` diagonal."""
    if P.kind not in ROTATABLE:
        raise ValueError(f"Invalid value for kind: got {P.kind!r}, expected one of {ROTATABLE}")
    d, V = torch.linalg.eigh(P.Hc)
    m = P.m
    eps = torch.finfo(d.dtype).eps
    top = d.abs().amax(-1, keepdim=True)
    d = torch.where(d.abs() <= m * eps * top, torch.zeros_like(d), d).clamp(min=0)
    Hr = torch.diag_embed(d)
    Vt = V.transpose(-1, -2)
    A = None if P.A is None else P.A @ V
    h, is_scalar = scalar_part(Hr)
    q = (Vt @ P.p.unsqueeze(-1)).squeeze(-1)
    # the gradient on a zero eigenvalue's direction at the rounding level of V^T p is zero too:
    # an exactly rank-one rule with p in its range (the rule's least value positive) had
    # q ~ eps |p| there, and a "feasible" point 1e15 away along it
    q = torch.where((d == 0) & (q.abs() <= m * eps * q.abs().amax(-1, keepdim=True)), torch.zeros_like(q), q)
    Pr = Problem(H=Hr, Hc=Hr.clone(), p=q, s=P.s,
                 u_nom=(Vt @ P.u_nom.unsqueeze(-1)).squeeze(-1), kind=P.kind, lo=None, hi=None,
                 r=P.r, A=A, b=P.b, convexified=torch.zeros_like(P.convexified), h_scalar=h,
                 is_scalar=is_scalar)
    return Pr, V


def to_original(V: torch.Tensor, w: torch.Tensor) -> torch.Tensor:
    """``u = V w`` ``(N, m)``."""
    return (V @ w.unsqueeze(-1)).squeeze(-1)


def zeroed_rule(P: Problem, u: torch.Tensor) -> torch.Tensor:
    """``(N,)``: the convexified rule at ``u: (N, m)`` with the rounding-level eigenvalues of
    ``H+`` set to zero (module docstring), evaluated in the eigenbasis. Far from the origin the
    matrix form's value is decided by those eigenvalues: at ``|u| = 3e5`` eigenvalues of
    ``-3e-11`` (of a rule of 1.6e5) are worth -3, and a rule that no point meets within 1e7
    trust radii looked met (campaign seed 1 agent 133)."""
    Pr, V = eigenbasis(P) if P.kind in ROTATABLE else _eigenbasis_any(P)
    w = (V.transpose(-1, -2) @ u.unsqueeze(-1)).squeeze(-1)
    d = torch.diagonal(Pr.Hc, dim1=-2, dim2=-1)
    return (d * w * w).sum(-1) + (Pr.p * w).sum(-1) + Pr.s


def _eigenbasis_any(P: Problem):
    """The rotation of :func:`eigenbasis` for any bounds kind (the rule only: bounds dropped)."""
    Pn = Problem(H=P.H, Hc=P.Hc, p=P.p, s=P.s, u_nom=P.u_nom, kind="none", lo=None, hi=None, r=None,
                 A=None, b=None, convexified=P.convexified, h_scalar=P.h_scalar, is_scalar=P.is_scalar)
    return eigenbasis(Pn)
