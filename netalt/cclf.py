"""The collaborative CLF: ``q_i``, ``c_i``, ``a_ij``, ``b_i`` and ``phi0, phi1, phi2``.

Everything here is algebra on :class:`~netalt.terms.LieTerms` (``eq:HOCLF_funcs`` to
``eq:capability_node_i``, under Assumption 2: linear class-K gains).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .edges import scatter_nodes
from .terms import LieTerms

__all__ = ["q_c", "a_edges", "b_nodes", "phi", "Phi", "scatter_nodes"]


def q_c(terms: LieTerms, sigma1: torch.Tensor, sigma2: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``q_i`` (B, n, m) and ``c_i`` (B, n).

    ``q_i = L_f L_g V^T + L_g L_f V + (s1 + s2) L_g V``;
    ``c_i = L_f^2 V + (s1 + s2) L_f V + s1 s2 V``.  ``sigma1, sigma2: (B, n)``.
    """
    s = (sigma1 + sigma2)
    q = terms.LfLgV + terms.LgLfV + s.unsqueeze(-1) * terms.LgV
    c = terms.Lf2V + s * terms.LfV + sigma1 * sigma2 * terms.V
    return q, c


def a_edges(terms: LieTerms, u: torch.Tensor) -> torch.Tensor:
    """``a_{dst,src} = L_{f_src} L_{f_dst} V_dst + L_{g_src} L_{f_dst} V_dst u_src`` per edge.

    ``u: (B, n, m) -> (E,)``: the effect of each source's motion on its destination's goal.
    """
    e = terms.edges
    return terms.cross_f + (terms.cross_g * u[e.batch, e.src]).sum(-1)


def b_nodes(
    terms: LieTerms, u: torch.Tensor, udot: torch.Tensor, sigma1: torch.Tensor, sigma2: torch.Tensor,
    *, quadratic: bool = True,
) -> torch.Tensor:
    """``b_i = u^T L_g^2 V u + q_i u + L_g V u' + c_i`` (``eq:capability_node_i``).

    ``u, udot: (B, n, m) -> (B, n)``.  ``quadratic=False`` drops ``u^T L_g^2 V u`` as the
    paper's simulation section does (``eq:Lgi2_eq_0``).
    """
    q, c = q_c(terms, sigma1, sigma2)
    b = (q * u).sum(-1) + (terms.LgV * udot).sum(-1) + c
    if quadratic:
        b = b + torch.einsum("bnk,bnkl,bnl->bn", u, terms.Lg2V, u)
    return b


@dataclass
class Phi:
    """``phi0, phi1, phi2`` of every agent, each ``(B, n)``, and the edge effects ``a: (E,)``."""

    phi0: torch.Tensor
    phi1: torch.Tensor
    phi2: torch.Tensor
    a: torch.Tensor
    b: torch.Tensor


def phi(
    terms: LieTerms, u: torch.Tensor, udot: torch.Tensor, sigma1: torch.Tensor, sigma2: torch.Tensor,
    *, quadratic: bool = True,
) -> Phi:
    """The high-order CLF functions of ``eq:HOCLF_funcs`` at inputs ``u`` and rates ``udot``.

    ``phi2_i = sum_{j in N_i^+} a_ij + b_i``, which equals ``V_i'' + (s1+s2) V_i' + s1 s2 V_i``
    along the flow.  ``u, udot: (B, n, m)``, ``sigma1, sigma2: (B, n)``.
    """
    B, n = terms.V.shape
    phi0 = terms.V
    phi1 = terms.LfV + (terms.LgV * u).sum(-1) + sigma1 * phi0
    a = a_edges(terms, u)
    b = b_nodes(terms, u, udot, sigma1, sigma2, quadratic=quadratic)
    phi2 = b + scatter_nodes(a, terms.edges.dst_flat, B, n)
    return Phi(phi0=phi0, phi1=phi1, phi2=phi2, a=a, b=b)
