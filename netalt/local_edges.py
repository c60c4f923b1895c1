"""The edges into a few agents of a team, found without the whole team's neighbour query.

The rk4 guard (:mod:`netalt.integrators`) redoes a handful of agents with substeps; their
field needs only the edges into them. :class:`LocalEdges` gives exactly those of
:meth:`Network.edges` (the same pairs in the same order, so the same field bit for bit).
"""
from __future__ import annotations

import torch

from .edges import EdgeIndex
from .network import Network
from .neighbors import check_outputs, keep_within, moved_less_than, radius_edges, sq_dist

__all__ = ["LocalEdges", "candidate_pairs", "edges_into"]


class LocalEdges:
    """The edges into the active agents of one scenario (``active: (1, n)``), as
    ``edges_into(e, active)`` of :meth:`Network.edges` gives them (the same pairs in the same
    order, so the same field bit for bit), without the whole team's neighbour query.

    For a :class:`~netalt.couplings.Repulsion` (a radius search on the outputs) the candidates
    are the pairs into the active agents within ``1.5 delta`` of outputs ``y_c`` (at first the
    step's start ``x0``); a query at ``x`` where no agent's output moved by ``delta / 4`` from
    ``y_c`` re-tests only them with the exact test of :func:`~netalt.neighbors.radius_edges`
    (a pair within ``delta`` at ``x`` was within ``1.5 delta`` at ``y_c``: none is missed);
    elsewhere the candidates are found again at ``x`` (the active agents against the team,
    ``K n`` distances, or the grid search for large ``K n``) and kept beside those of the
    start. Other couplings answer by their own :meth:`edges`. Why: a guard's trial
    substeps near a singular pair move the pair far, and the team's Verlet list rebuilt at each
    of them (16 full searches per step of the benchmark's 512 unicycles, ``benchmarks/general.py``)."""

    def __init__(self, net: Network, x0: torch.Tensor, active: torch.Tensor):
        from .couplings.repulsion import Repulsion

        self.net, self.active = net, active
        with torch.no_grad():
            y0 = net.output(x0.detach())
            # per coupling: the candidates at the start and those found last (a rejected trial
            # substep far out, then the next one back near the start, keep both)
            self.cand = [[(y0, candidate_pairs(y0, 1.5 * c.delta, active))] * 2 if type(c) is Repulsion else None
                         for c in net.couplings]

    def __call__(self, x: torch.Tensor, y: torch.Tensor | None = None) -> list[EdgeIndex]:
        """The edges at ``x: (1, n, d)``; ``y: (1, n, p)`` its outputs if the caller has them."""
        with torch.no_grad():
            xd = x.detach()
            y = self.net.output(xd) if y is None else y.detach()
            out = []
            for i, c in enumerate(self.net.couplings):
                if self.cand[i] is None:
                    out.append(edges_into(c.edges(xd, y), self.active))
                    continue
                cand = next((e for ref, e in self.cand[i] if moved_less_than(y, ref, 0.25 * c.delta)), None)
                if cand is None:
                    check_outputs(y, "auto")  # non-finite outputs: the neighbour search's own error
                    cand = candidate_pairs(y, 1.5 * c.delta, self.active)
                    self.cand[i][1] = (y, cand)
                yf = y.reshape(-1, y.shape[-1])
                ok = keep_within(sq_dist(yf.index_select(0, cand.dst), yf.index_select(0, cand.src)),
                           c.delta * c.delta, c.cutoff == "smooth")
                keep = ok.nonzero().squeeze(-1)
                out.append(EdgeIndex(cand.batch.index_select(0, keep), cand.src.index_select(0, keep),
                                     cand.dst.index_select(0, keep), 1, cand.num_agents))
            return out


def candidate_pairs(y: torch.Tensor, radius: float, active: torch.Tensor) -> EdgeIndex:
    """The pairs ``src -> dst`` of one scenario (``y: (1, n, p)``) with ``dst`` in ``active: (1,
    n)``, ``src != dst`` and ``|y_dst - y_src| <= radius`` (a superset is enough: rounding
    margin 1e-9), sorted by (dst, src) as :func:`~netalt.neighbors.radius_edges` sorts."""
    n = y.shape[1]
    dst_all = active.reshape(-1).nonzero().squeeze(-1)
    if dst_all.numel() * n > 2**16:  # many active agents in a large team: the grid search
        return edges_into(radius_edges(y, radius), active)
    yf = y.reshape(n, -1)
    d2 = sq_dist(yf.index_select(0, dst_all).unsqueeze(1), yf.unsqueeze(0))  # (K, n)
    near = (d2 <= (radius * (1 + 1e-9)) ** 2) & (dst_all.unsqueeze(1) != torch.arange(n, device=y.device))
    k, src = near.nonzero().unbind(-1)  # row-major: (dst, src) order, dst ascending
    return EdgeIndex(torch.zeros_like(src), src, dst_all.index_select(0, k), 1, n)


def edges_into(e: EdgeIndex, active: torch.Tensor, b: int | None = None) -> EdgeIndex:
    """The edges of ``e`` whose destination is ``active: (B, n)``; with ``b``, those of scenario
    ``b`` only, as the edges of a batch of that one scenario."""
    keep = active.reshape(-1)[e.dst_flat]
    if b is not None:
        keep = keep & (e.batch == b)
    keep = keep.nonzero().squeeze(-1)
    batch = e.batch[keep] if b is None else torch.zeros_like(keep)
    return EdgeIndex(batch, e.src[keep], e.dst[keep], e.num_batch if b is None else 1, e.num_agents)
