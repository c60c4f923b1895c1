"""Displacement-based formation springs on a fixed directed graph."""
from __future__ import annotations

import math
from typing import Sequence

import torch

from ..edges import EdgeIndex
from .base import Coupling

__all__ = ["Formation"]


class Formation(Coupling):
    """Induced spring ``u_{N_i} = k sum_{j in N_i^+} ((y_j - y_i) - (o_j - o_i))``.

    Agent ``i`` is pulled so that its displacement from each in-neighbour ``j`` matches the
    formation offsets ``o``.  The graph is fixed; pass an undirected ``nx.Graph`` for mutual
    springs or a ``nx.DiGraph`` for leader-follower chains (edge ``(j, i)``: ``j`` pulls ``i``).

    Parameters
    ----------
    graph : networkx.Graph or networkx.DiGraph
        Who pulls whom. Undirected graphs give both directions.
    offsets : (n, p) array
        Formation shape ``o_i`` (only differences matter); ``p`` must be the agents'
        output size (checked when the :class:`~netalt.network.Network` is built).
    nodelist : sequence
        The graph node of agent ``0, 1, ..., n-1`` (networkx insertion order is never used).
        Default ``range(n)``.
    gain : float
        Spring constant ``k > 0``.
    """

    kind = "induced"

    def __init__(self, graph, offsets, *, nodelist: Sequence | None = None, gain: float = 1.0):
        if not (isinstance(gain, (int, float)) and math.isfinite(gain) and gain > 0):
            raise ValueError(f"Formation: gain must be a finite number > 0, got {gain!r}")
        off = torch.as_tensor(offsets, dtype=torch.float64)
        if off.ndim != 2:
            raise ValueError(f"Formation: offsets must have shape (n, p), got {tuple(off.shape)}")
        if not torch.isfinite(off).all():
            raise ValueError("Formation: offsets must be finite")
        n = off.shape[0]
        nodelist = list(range(n)) if nodelist is None else list(nodelist)
        if len(nodelist) != n:
            raise ValueError(f"Formation: nodelist has {len(nodelist)} nodes but offsets has {n} rows")
        self.symmetric = not graph.is_directed()
        dg = graph.to_directed() if self.symmetric else graph
        from ..edges import fixed_edges_from_digraph

        one = fixed_edges_from_digraph(dg, nodelist, 1)
        self._src, self._dst = one.src, one.dst
        self.offsets, self.gain, self.n = off, float(gain), n

    def is_symmetric(self) -> bool:
        return self.symmetric

    def check(self, n: int, p: int) -> None:
        """``offsets`` must be ``(n, p)``: one row per agent, ``p`` = the agents' output size."""
        if n != self.n:
            raise ValueError(f"Formation was built for n = {self.n} agents, the network has {n}")
        if self.offsets.shape[1] != p:
            raise ValueError(
                f"Invalid shape for Formation offsets: got {tuple(self.offsets.shape)}, expected (n, p) = "
                f"{(n, p)} (one row per agent, p = the agents' output_dim)"
            )

    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        B, n = x.shape[:2]
        # Network checks at construction (``check``); this covers a Formation used on its own
        self.check(n, y.shape[-1])
        return EdgeIndex.from_pairs(self._src.to(x.device), self._dst.to(x.device), B, n)

    def pair(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex) -> torch.Tensor:
        off = self.offsets.to(dtype=y_dst.dtype, device=y_dst.device)
        target = off[edges.src] - off[edges.dst]
        return self.gain * ((y_src - y_dst) - target)
