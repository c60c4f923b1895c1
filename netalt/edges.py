"""Edge lists: who interacts with whom, for a batch of scenarios.

Convention (used everywhere in netalt): an edge ``(src, dst)`` means *src affects dst*,
i.e. ``x_src`` enters the dynamics of ``dst``.  In the paper's notation
``src in N_dst^+`` (the in-neighbours, graph predecessors) and ``dst in N_src^-``
(the out-neighbours, graph successors).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import torch

__all__ = ["EdgeIndex", "scatter_nodes", "fixed_edges_from_digraph"]


@dataclass(frozen=True)
class EdgeIndex:
    """A flat list of directed edges over a batch of ``B`` scenarios of ``n`` agents.

    Attributes
    ----------
    batch : (E,) int64
        Scenario of each edge, in ``[0, B)``.
    src : (E,) int64
        Agent that affects, in ``[0, n)``.
    dst : (E,) int64
        Agent that is affected, in ``[0, n)``.
    num_batch, num_agents : int
        ``B`` and ``n``.
    """

    batch: torch.Tensor
    src: torch.Tensor
    dst: torch.Tensor
    num_batch: int
    num_agents: int

    @property
    def num_edges(self) -> int:
        return int(self.src.shape[0])

    # Computed once per edge list (every step reads them several times); with one scenario
    # the flat index is the agent index itself.  Do not modify the returned tensors in place.
    @functools.cached_property
    def src_flat(self) -> torch.Tensor:
        """(E,) index of the source into a ``(B * n)`` flattened node axis."""
        return self.src if self.num_batch == 1 else self.batch * self.num_agents + self.src

    @functools.cached_property
    def dst_flat(self) -> torch.Tensor:
        """(E,) index of the destination into a ``(B * n)`` flattened node axis."""
        return self.dst if self.num_batch == 1 else self.batch * self.num_agents + self.dst

    @staticmethod
    def empty(num_batch: int, num_agents: int, *, device=None) -> "EdgeIndex":
        z = torch.zeros(0, dtype=torch.int64, device=device)
        return EdgeIndex(z, z.clone(), z.clone(), num_batch, num_agents)

    @staticmethod
    def from_pairs(src: torch.Tensor, dst: torch.Tensor, num_batch: int, num_agents: int) -> "EdgeIndex":
        """Replicate one scenario's edge list ``src -> dst`` (each (E0,)) over ``num_batch`` scenarios."""
        src = torch.as_tensor(src, dtype=torch.int64)
        dst = torch.as_tensor(dst, dtype=torch.int64)
        e0 = src.shape[0]
        batch = torch.arange(num_batch, dtype=torch.int64, device=src.device).repeat_interleave(e0)
        return EdgeIndex(batch, src.repeat(num_batch), dst.repeat(num_batch), num_batch, num_agents)

    def cat(self, other: "EdgeIndex") -> "EdgeIndex":
        """Union (concatenation, duplicates kept) of two edge lists over the same batch."""
        if (self.num_batch, self.num_agents) != (other.num_batch, other.num_agents):
            raise ValueError(
                f"cannot join edge lists over (B, n) = {(self.num_batch, self.num_agents)} "
                f"and {(other.num_batch, other.num_agents)}"
            )
        return EdgeIndex(
            torch.cat([self.batch, other.batch]),
            torch.cat([self.src, other.src]),
            torch.cat([self.dst, other.dst]),
            self.num_batch,
            self.num_agents,
        )

    def has_reverse(self) -> torch.Tensor:
        """(E,) bool: edge ``src -> dst`` of scenario ``b`` comes with ``dst -> src`` in this list."""
        if self.num_edges == 0:
            return torch.zeros(0, dtype=torch.bool, device=self.src.device)
        n = self.num_agents
        fwd = (self.batch * n + self.src) * n + self.dst
        rev = (self.batch * n + self.dst) * n + self.src
        fs = torch.sort(fwd).values
        pos = torch.searchsorted(fs, rev).clamp(max=fs.numel() - 1)
        return fs[pos] == rev

    def sorted(self) -> "EdgeIndex":
        """The same edges ordered by (batch, dst, src): a deterministic order."""
        n = self.num_agents
        key = (self.batch * n + self.dst) * n + self.src
        order = torch.argsort(key, stable=True)
        return EdgeIndex(self.batch[order], self.src[order], self.dst[order], self.num_batch, n)


def scatter_nodes(values: torch.Tensor, index_flat: torch.Tensor, B: int, n: int) -> torch.Tensor:
    """Sum edge values onto nodes: row ``e`` of ``values`` is added to node ``index_flat[e]``.

    ``values: (E, ...)``, ``index_flat: (E,)`` into the ``B * n`` flattened node axis (an
    :class:`EdgeIndex`'s ``src_flat`` or ``dst_flat``) ``-> (B, n, ...)``.  Differentiable to any order.
    """
    out = values.new_zeros((B * n, *values.shape[1:])).index_add_(0, index_flat, values)
    return out.reshape(B, n, *values.shape[1:])


def fixed_edges_from_digraph(graph, nodelist: list, num_batch: int) -> EdgeIndex:
    """Convert a networkx ``DiGraph`` into an :class:`EdgeIndex` replicated over a batch.

    Parameters
    ----------
    graph : networkx.DiGraph
        Edge ``(u, v)`` means ``u`` affects ``v``.  Parallel edges of a multigraph are merged.
    nodelist : list
        Agent order: node ``nodelist[k]`` is agent ``k`` (graph insertion order is ignored).
        Nodes of ``nodelist`` absent from the graph are isolated agents.
    num_batch : int
        Number of scenarios ``B`` to replicate the edges over.

    Returns
    -------
    EdgeIndex
        ``B * E0`` edges over ``n = len(nodelist)`` agents, sorted by (batch, dst, src).

    Raises
    ------
    TypeError
        ``graph`` is undirected.
    ValueError
        Duplicated ``nodelist`` entries, graph nodes missing from ``nodelist``, self-loops,
        or a negative ``num_batch``.
    """
    if not graph.is_directed():
        raise TypeError("graph must be a networkx.DiGraph (use graph.to_directed() for both directions)")
    if isinstance(num_batch, bool) or int(num_batch) != num_batch or num_batch < 0:
        raise ValueError(f"num_batch must be a non-negative integer, got num_batch={num_batch!r}")
    nodelist = list(nodelist)
    index: dict = {}
    dups = []
    for k, node in enumerate(nodelist):
        if node in index:
            dups.append(node)
        index.setdefault(node, k)
    if dups:
        raise ValueError(f"nodelist has duplicated entries: {dups!r}")
    missing = [v for v in graph.nodes if v not in index]
    if missing:
        raise ValueError(f"graph nodes not in nodelist: {missing!r}")
    loops = sorted({u for u, v in graph.edges() if u == v}, key=index.__getitem__)
    if loops:
        raise ValueError(f"graph has self-loops at nodes: {loops!r}")
    n = len(nodelist)
    pairs = sorted({(index[u], index[v]) for u, v in graph.edges()})
    src = torch.tensor([s for s, _ in pairs], dtype=torch.int64)
    dst = torch.tensor([d for _, d in pairs], dtype=torch.int64)
    return EdgeIndex.from_pairs(src, dst, int(num_batch), n).sorted()
