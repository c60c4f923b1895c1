"""Barrier constraints as rows ``A u <= b`` of the agents' QPs, shared by importance.

A pairwise constraint ``c_a u_a + c_b u_b + d >= 0`` (centralized: it couples two agents'
inputs) is split into one row per agent, as in the decentralized barrier certificates of
Wang, Ames and Egerstedt (2017).  With ``u_ref`` the inputs the agents would apply without the
barrier and ``d_ref = c_a u_ref_a + c_b u_ref_b + d`` the constraint's value there::

    c_a (u_a - u_ref_a) >= -rho_a d_ref,    c_b (u_b - u_ref_b) >= -rho_b d_ref,    rho_a + rho_b = 1

so the two rows together imply the centralized constraint (add them), and a constraint that
already holds at ``u_ref`` leaves both agents' inputs where they were.  ``split="equal"`` takes
``rho = 1/2`` (at ``u_ref = 0`` this is Wang et al.'s split of ``d``).  ``split="importance"``
gives the more important agent the smaller part of a burden and the larger part of a slack::

    d_ref < 0 (someone must yield):   rho_a = w_b / (w_a + w_b)
    d_ref >= 0 (room to spare):       rho_a = w_a / (w_a + w_b)

(continuous at ``d_ref = 0``).  A part of a burden that an agent cannot deliver within its input
set passes to the other.  An agent without authority over the constraint (``c = 0``, e.g.
masked inputs) hands its whole share to the other.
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
                 input_mask: torch.Tensor, u_ref: torch.Tensor, *, support=None) -> BarrierRows:
    """Stack every barrier's shared rows per agent.

    ``weights: (B, n)``, ``input_mask: (n, m)`` bool, ``u_ref: (B, n, m)`` the inputs the
    agents would apply without the barriers (the shares split what the constraint lacks, or has
    to spare, at ``u_ref``).  ``support(c, agent_flat) -> (K,)``, optional: ``max c.u`` over the
    agent's input set; with it a share larger than an agent can deliver passes to the other.
    """
    B, n, m = u_ref.shape
    agent, rows_A, rows_b = [], [], []
    uncontrollable = 0
    mask = input_mask.to(u_ref.dtype)
    uf = u_ref.reshape(B * n, m)
    for t, bar in zip(terms, barriers):
        i = t.index
        if i.num == 0:
            continue
        pair = i.pairwise
        bb = i.b.clamp(min=0)
        fa, fb = i.batch * n + i.a, i.batch * n + bb
        ca = t.c_a * mask[i.a]
        cb = t.c_b * mask[bb] * pair.unsqueeze(-1).to(ca.dtype)
        # authority against the constraint's own size, not its sampled-data margin (a large margin
        # must not make an agent's input count as unable to move the constraint)
        tiny = AUTHORITY_TOL * (1.0 + (t.d if t.margin is None else t.d + t.margin).abs())
        act_a = torch.linalg.vector_norm(ca, dim=-1) > tiny
        act_b = pair & (torch.linalg.vector_norm(cb, dim=-1) > tiny)
        ua, ub = (ca * uf[fa]).sum(-1), (cb * uf[fb]).sum(-1)
        d_ref = t.d + ua + ub  # the constraint's value at u_ref
        rho_a, rho_b = shares(d_ref, weights[i.batch, i.a], weights[i.batch, bb], split=bar.split)
        if support is not None:
            rho_a = _within_capacity(rho_a, d_ref, support(ca, fa) - ua, support(cb, fb) - ub)
            rho_b = 1.0 - rho_a
        rho_a = torch.where(act_a & act_b, rho_a, act_a.to(rho_a.dtype))
        rho_b = torch.where(act_a & act_b, rho_b, act_b.to(rho_b.dtype))
        uncontrollable += int((~act_a & ~act_b).sum())
        for who, c, rho, act, cu in ((i.a, ca, rho_a, act_a, ua), (bb, cb, rho_b, act_b, ub)):
            sel = act.nonzero().squeeze(-1)
            agent.append(i.batch[sel] * n + who[sel])
            rows_A.append(-c[sel])
            rows_b.append(rho[sel] * d_ref[sel] - cu[sel])
    return _pack(agent, rows_A, rows_b, B, n, m, u_ref, uncontrollable)


def _within_capacity(rho_a, d_ref, cap_a, cap_b):
    """Move the part of a burden (``d_ref < 0``) that one agent cannot deliver (its capacity
    ``cap = max c.u - c.u_ref`` over its input set) to the other; where the two together
    cannot, each delivers in proportion to its capacity."""
    burden = torch.clamp(-d_ref, min=0.0)
    pos = burden > 0
    safe = torch.where(pos, burden, torch.ones_like(burden))
    cap_a, cap_b = cap_a.clamp(min=0), cap_b.clamp(min=0)
    short = cap_a + cap_b < burden
    over_b = rho_a < 1 - cap_b / safe  # b's share (1 - rho_a) exceeds its capacity
    over_a = rho_a > cap_a / safe
    out = torch.where(over_b, 1 - cap_b / safe, rho_a)
    out = torch.where(over_a, cap_a / safe, out)
    tot = cap_a + cap_b
    out = torch.where(short, torch.where(tot > 0, cap_a / torch.where(tot > 0, tot, torch.ones_like(tot)), 0.5), out)
    return torch.where(pos, out, rho_a)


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


class _Support:
    """``max c.u`` over an agent's input set (box, ball or none): ``(c: (K, m), agent_flat: (K,)) -> (K,)``."""

    def __init__(self, bounds, n: int):
        self.bounds, self.n = bounds, n

    def __call__(self, c: torch.Tensor, agent_flat: torch.Tensor) -> torch.Tensor:
        b = self.bounds
        if b.kind == "none":
            return torch.where(c.abs().sum(-1) > 0, torch.inf, 0.0).to(c.dtype)
        if b.kind == "norm":
            r = torch.as_tensor(b.radius, dtype=c.dtype).reshape(-1)
            r = r.expand(agent_flat.shape) if r.numel() == 1 else r[agent_flat % self.n if r.numel() == self.n else agent_flat]
            return r * torch.linalg.vector_norm(c, dim=-1)
        lo, hi = (self._rows(torch.as_tensor(v, dtype=c.dtype), agent_flat, c.shape[-1]) for v in (b.lower, b.upper))
        return torch.maximum(c * lo, c * hi).sum(-1)

    def _rows(self, t, agent_flat, m):
        if t.ndim == 2 and t.shape[0] > 1:
            t = t[agent_flat % self.n] if t.shape[0] == self.n else t[agent_flat]
        return torch.broadcast_to(t, (agent_flat.shape[0], m))


def support_fn(bounds, n: int) -> _Support:
    """The support function of the input set ``bounds`` for a team of ``n`` (see :func:`barrier_rows`)."""
    return _Support(bounds, n)
