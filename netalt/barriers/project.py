"""The barrier's own fallback: the closest point to the target in ``U ∩ {A u <= b}``.

Used where the QP's answer breaks a barrier row (a solver failure whose fallback ignored the
rows): the rule is dropped, the barrier kept.  Dykstra's alternating projections onto the
half-spaces and ``U`` (each in closed form) converge to the exact Euclidean projection onto
the intersection; every answer is checked (rows and bounds to ``tol``) before it is used.
"""
from __future__ import annotations

import torch

__all__ = ["project_rows"]


def _project_U(u, kind, lo, hi, r):
    if kind == "box":
        return torch.minimum(torch.maximum(u, lo), hi)
    if kind == "norm":
        nrm = torch.linalg.vector_norm(u, dim=-1, keepdim=True)
        return u * torch.clamp(r.unsqueeze(-1) / torch.clamp(nrm, min=1e-300), max=1.0)
    return u


def project_rows(t: torch.Tensor, A: torch.Tensor, b: torch.Tensor, *, kind: str = "none", lo=None, hi=None, r=None,
                 iters: int = 5000, tol: float = 1e-9) -> tuple[torch.Tensor, torch.Tensor]:
    """Project ``t: (N, m)`` onto ``{A u <= b} ∩ U`` (``A: (N, k, m)``, ``b: (N, k)``).

    ``U`` is ``kind`` with ``lo, hi: (N, m)`` or ``r: (N,)``.  Iterates until a sweep moves no
    point by more than ``1e-13 (1 + |u|)``, at most ``iters`` sweeps.  Returns ``(u, ok)``:
    ``ok: (N,)`` where every row holds to ``tol`` (rows normalised) and ``u`` lies in ``U``.
    """
    nrm = torch.linalg.vector_norm(A, dim=-1).clamp(min=1e-300)
    An, bn = A / nrm.unsqueeze(-1), b / nrm
    k = A.shape[1]
    sets = k + (kind != "none")
    incr = [torch.zeros_like(t) for _ in range(sets)]
    u = t.clone()
    for it in range(iters):
        u_last = u
        for j in range(sets):
            z = u + incr[j]
            if j < k:
                a = An[:, j]
                viol = torch.clamp((a * z).sum(-1) - bn[:, j], min=0.0)
                p = z - viol.unsqueeze(-1) * a
            else:
                p = _project_U(z, kind, lo, hi, r)
            incr[j] = z - p
            u = p
        # Stop when a whole sweep no longer moves the point (converged, not merely feasible).
        if it % 10 == 9:
            still = torch.linalg.vector_norm(u - u_last, dim=-1) > 1e-13 * (1 + torch.linalg.vector_norm(u, dim=-1))
            if not bool(still.any()) and bool((_residual(u, An, bn, kind, lo, hi, r) <= tol).all()):
                break
    ok = _residual(u, An, bn, kind, lo, hi, r) <= tol
    return u, ok


def _residual(u, An, bn, kind, lo, hi, r):
    res = torch.clamp(torch.einsum("nkm,nm->nk", An, u) - bn, min=0.0).amax(-1) if An.shape[1] else u.new_zeros(u.shape[0])
    if kind == "box":
        res = torch.maximum(res, torch.clamp(lo - u, min=0).amax(-1))
        res = torch.maximum(res, torch.clamp(u - hi, min=0).amax(-1))
    elif kind == "norm":
        res = torch.maximum(res, torch.clamp(torch.linalg.vector_norm(u, dim=-1) - r, min=0))
    return res
