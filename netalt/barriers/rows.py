"""Barrier constraints as rows ``A u <= b`` of the agents' QPs, shared by importance.

A pairwise constraint ``c_a u_a + c_b u_b + d >= 0`` (centralized: it couples two agents'
inputs) is split into one row per agent, as in the decentralized barrier certificates of
Wang, Ames and Egerstedt (2017)::

    -c_a u_a <= rho_a d,      -c_b u_b <= rho_b d,      rho_a + rho_b = 1

so that the two rows together imply the centralized constraint (add them).  ``split="equal"``
takes ``rho = 1/2``.  ``split="importance"`` gives the more important agent the smaller part
of a burden and the larger part of a slack::

    d < 0 (the inputs must act):   rho_a = w_b / (w_a + w_b)
    d >= 0 (room to spare):        rho_a = w_a / (w_a + w_b)

(continuous at ``d = 0``, where both rows are ``-c u <= 0``).  An agent without authority over
the constraint (``c = 0``, e.g. masked inputs) hands its whole share to the other.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from .base import Barrier
from .terms import BarrierTerms

__all__ = ["BarrierRows", "shares", "barrier_rows"]

#: ``|c| <= AUTHORITY_TOL (1 + |d|)``: the agent's input does not move the constraint
AUTHORITY_TOL = 1e-12
#: padding rows ``e_1 u <= PAD (1 + |u_nom|)``: inactive half-spaces (never a zero row)
PAD = 1e3


@dataclass
class BarrierRows:
    """Every agent's barrier rows, padded to ``k`` rows per agent.

    Attributes
    ----------
    A : (B, n, k, m)
    b : (B, n, k)
    real : (B, n, k) bool, which rows are constraints (the rest is padding)
    uncontrollable : int, constraints no agent's input can move (not enforceable; reported)
    """

    A: torch.Tensor
    b: torch.Tensor
    real: torch.Tensor
    uncontrollable: int

    @property
    def k(self) -> int:
        return self.A.shape[2]

    def residual(self, u: torch.Tensor) -> torch.Tensor:
        """Max violation ``(A u - b)^+`` of each agent's real rows. ``u: (B, n, m) -> (B, n)``."""
        if self.k == 0:
            return u.new_zeros(u.shape[:2])
        r = torch.einsum("bnkm,bnm->bnk", self.A, u) - self.b
        return torch.where(self.real, r, torch.full_like(r, -torch.inf)).amax(-1).clamp(min=0)


def shares(d: torch.Tensor, w_a: torch.Tensor, w_b: torch.Tensor, *, split: str = "importance") -> tuple[torch.Tensor, torch.Tensor]:
    """``(rho_a, rho_b)``, each ``(K,)``, summing to 1, for drift parts ``d: (K,)`` and weights ``(K,)``."""
    if split == "equal":
        half = torch.full_like(d, 0.5)
        return half, half.clone()
    tot = w_a + w_b
    rho_a = torch.where(d < 0, w_b / tot, w_a / tot)
    return rho_a, 1.0 - rho_a


def barrier_rows(terms: list[BarrierTerms], barriers: list[Barrier], weights: torch.Tensor,
                 input_mask: torch.Tensor, u_nom: torch.Tensor) -> BarrierRows:
    """Stack every barrier's shared rows per agent.

    ``weights: (B, n)``, ``input_mask: (n, m)`` bool, ``u_nom: (B, n, m)`` (sets the padding).
    """
    B, n, m = u_nom.shape
    agent, rows_A, rows_b = [], [], []
    uncontrollable = 0
    mask = input_mask.to(u_nom.dtype)
    for t, bar in zip(terms, barriers):
        i = t.index
        if i.num == 0:
            continue
        pair = i.pairwise
        bb = i.b.clamp(min=0)
        ca = t.c_a * mask[i.a]
        cb = t.c_b * mask[bb] * pair.unsqueeze(-1).to(ca.dtype)
        tiny = AUTHORITY_TOL * (1.0 + t.d.abs())
        act_a = torch.linalg.vector_norm(ca, dim=-1) > tiny
        act_b = pair & (torch.linalg.vector_norm(cb, dim=-1) > tiny)
        rho_a, rho_b = shares(t.d, weights[i.batch, i.a], weights[i.batch, bb], split=bar.split)
        rho_a = torch.where(act_a & act_b, rho_a, act_a.to(rho_a.dtype))
        rho_b = torch.where(act_a & act_b, rho_b, act_b.to(rho_b.dtype))
        uncontrollable += int((~act_a & ~act_b).sum())
        for who, c, rho, act in ((i.a, ca, rho_a, act_a), (bb, cb, rho_b, act_b)):
            sel = act.nonzero().squeeze(-1)
            agent.append(i.batch[sel] * n + who[sel])
            rows_A.append(-c[sel])
            rows_b.append(rho[sel] * t.d[sel])
    return _pack(agent, rows_A, rows_b, B, n, m, u_nom, uncontrollable)


def _pack(agent, rows_A, rows_b, B, n, m, u_nom, uncontrollable) -> BarrierRows:
    """Scatter the rows into ``(B*n, k, m)`` blocks, agent by agent (stable order)."""
    dt, dev = u_nom.dtype, u_nom.device
    if not agent or sum(a.numel() for a in agent) == 0:
        z = torch.zeros(B, n, 0, dtype=torch.bool, device=dev)
        return BarrierRows(u_nom.new_zeros(B, n, 0, m), u_nom.new_zeros(B, n, 0), z, uncontrollable)
    ag, A, b = torch.cat(agent), torch.cat(rows_A), torch.cat(rows_b)
    order = torch.sort(ag, stable=True).indices
    ag, A, b = ag[order], A[order], b[order]
    counts = torch.bincount(ag, minlength=B * n)
    start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(ag.numel(), device=dev) - start[ag]
    k = int(counts.max())
    pad_b = PAD * (1.0 + torch.linalg.vector_norm(u_nom.reshape(B * n, m), dim=-1))
    A_all = torch.zeros(B * n, k, m, dtype=dt, device=dev)
    A_all[..., 0] = 1.0
    b_all = pad_b.unsqueeze(-1).expand(B * n, k).clone()
    real = torch.zeros(B * n, k, dtype=torch.bool, device=dev)
    A_all[ag, slot] = A
    b_all[ag, slot] = b
    real[ag, slot] = True
    return BarrierRows(A_all.reshape(B, n, k, m), b_all.reshape(B, n, k), real.reshape(B, n, k), uncontrollable)
