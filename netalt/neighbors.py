"""Neighbour search: which agents lie within a radius of each other.

Two exact methods that return bit-identical edge sets:

* ``"dense"`` -- all pairwise distances per scenario, ``O(B n^2)`` time, chunked memory.
* ``"grid"``  -- a uniform cell grid (cell side ~ radius), fully vectorized in torch,
  ``O(N log N + candidates)`` time and memory linear in ``N + candidates``, ``N = B n``.

Both compute the squared distance with the same float64 operations
(``sum_d (y_i[d] - y_j[d])**2`` accumulated over ``d`` in order) and compare it with
``radius * radius``, so they agree exactly, including at distance == radius.
"""
from __future__ import annotations

import itertools
import math

import torch

from .edges import EdgeIndex
from .suggest import suggest

__all__ = ["radius_edges", "NeighborCache"]

_METHODS = ("auto", "dense", "grid")
_DENSE_MAX_N = 256  # "auto" uses dense up to this many agents per scenario
_CHUNK = 1 << 21  # elements (dense) / candidate pairs (grid) handled at once
_EPS = torch.finfo(torch.float64).eps
# NeighborCache measures each unordered candidate pair once (see _halves) when the previous
# candidate list measured more than this many queries: building the half list costs about 9
# queries' savings (about 70 ms against 7-8 ms per query at 10^5 agents; an Euler run measures
# about 4 queries per rebuild, an RK4 run about 16).
_HALVE_QUERIES = 10


def _check_radius(radius) -> float:
    try:
        if isinstance(radius, (bool, str)):
            raise TypeError
        r = float(radius)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"radius must be a positive finite number, got radius={radius!r}") from None
    if not (math.isfinite(r) and r > 0):
        raise ValueError(f"radius must be positive and finite, got radius={r!r}")
    r2 = r * r
    if not (math.isfinite(r2) and r2 >= torch.finfo(torch.float64).tiny):
        raise ValueError(f"radius**2 must be a normal float64 (about 1.5e-154 <= radius <= 1.3e154), got radius={r!r}")
    return r


def sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``sum_d (a[..., d] - b[..., d])**2``, accumulated in a fixed order (shared by both methods)."""
    p = a.shape[-1]
    if p == 0:
        return torch.zeros(torch.broadcast_shapes(a.shape[:-1], b.shape[:-1]), dtype=a.dtype, device=a.device)
    # Starting from the first square rather than from 0 + it: the same numbers (squares are
    # never -0), one pass fewer.
    diff = a[..., 0] - b[..., 0]
    out = diff * diff
    for d in range(1, p):
        diff = a[..., d] - b[..., d]
        out = out + diff * diff
    return out


def keep_within(d2: torch.Tensor, r2: float, strict: bool) -> torch.Tensor:
    return d2 < r2 if strict else d2 <= r2


def radius_edges(
    y: torch.Tensor,
    radius: float,
    *,
    strict: bool = False,
    method: str = "auto",
    include_self: bool = False,
) -> EdgeIndex:
    """All ordered pairs ``j -> i`` of agents of one scenario within ``radius`` of each other.

    Parameters
    ----------
    y : (B, n, p) tensor
        Positions of ``n`` agents in ``B`` scenarios (computed in float64; any ``p``).
    radius : float
        Interaction radius, ``> 0``, finite, with ``radius**2`` a normal float64.
    strict : bool
        Use ``|y_i - y_j| < radius`` instead of ``<= radius``.
    method : {"auto", "dense", "grid"}
        ``"auto"`` is dense when ``n <= 256``, else grid.  Both give identical results.
    include_self : bool
        Also return the self-pairs ``i -> i``.

    Returns
    -------
    EdgeIndex
        Both directions of every neighbouring pair (``i != j`` unless ``include_self``),
        sorted by (batch, dst, src).  Identical positions are neighbours (distance 0).

    Raises
    ------
    ValueError
        Bad radius, ``y`` not 3-D, non-finite positions, or unknown method.

    Notes
    -----
    The grid cell side is ``radius * (1 + 1e-9) + 16 * eps * span`` per scenario and
    dimension (``span`` = extent of the positions), which guarantees that no pair that
    passes the float64 distance test is missed.  Cell coordinates are taken relative to
    the per-scenario minimum, compressed per dimension and combined level by level into
    dense int64 ids, so no coordinate range can overflow.  No gradients are tracked.
    """
    r = _check_radius(radius)
    y = check_outputs(y, method)
    with torch.no_grad():
        return _search(y, r, strict, method, include_self)


def check_outputs(y, method: str) -> torch.Tensor:
    """Validate ``method`` and ``y``; return ``y`` detached, float64, (B, n, p)."""
    if method not in _METHODS:
        raise ValueError(f"unknown method={method!r}, expected one of {_METHODS}{suggest(method, _METHODS)}")
    if not torch.is_tensor(y):
        y = torch.as_tensor(y)
    if y.dim() != 3:
        raise ValueError(f"y must have shape (B, n, p), got y.shape={tuple(y.shape)}")
    with torch.no_grad():
        y = y.detach().to(torch.float64)
        if not bool(torch.isfinite(y).all()):
            bad = ~torch.isfinite(y).all(dim=-1)
            b, i = (int(v) for v in bad.nonzero()[0])
            raise ValueError(f"y has non-finite position in scenario {b}, agent {i}: y[{b}, {i}] = {y[b, i].tolist()}")
    return y


def _search(y: torch.Tensor, r: float, strict: bool, method: str, include_self: bool) -> EdgeIndex:
    B, n, _ = y.shape
    if B == 0 or n == 0:
        return EdgeIndex.empty(B, n, device=y.device)
    if method == "auto":
        method = "dense" if n <= _DENSE_MAX_N else "grid"
    fn = _dense if method == "dense" else _grid
    batch, dst, src = fn(y, r * r, strict, include_self)
    # EdgeIndex.sorted(), with index_select gathers (several times faster than a[order] on
    # long index vectors).
    key = dst * n + src if B == 1 else (batch * n + dst) * n + src
    order = torch.sort(key, stable=True).indices
    return EdgeIndex(batch.index_select(0, order), src.index_select(0, order), dst.index_select(0, order), B, n)


class NeighborCache:
    """A Verlet list: :func:`radius_edges` answered from a cached, wider candidate list.

    The first query at positions ``y0`` searches with radius ``radius + skin`` and keeps the
    candidates.  A later query at ``y`` whose largest displacement ``max_i |y_i - y0_i|`` is
    below ``skin / 2`` (with a rounding margin) can miss no pair: ``|y0_i - y0_j| <=
    |y_i - y_j| + 2 max displacement <= radius + skin``.  It only re-tests the candidates with
    the exact distance test of :func:`radius_edges` (same float64 operations, same
    comparison), so the answer is *bit-identical* to ``radius_edges(y, radius, ...)``,
    including the (batch, dst, src) order, whatever the cache held before.  Otherwise, or when
    the shape or any option changes, the candidates are rebuilt at ``y``.

    Parameters
    ----------
    skin : float
        Extra search radius as a fraction of ``radius`` (``> 0``).  A wider skin means fewer
        rebuilds and more candidates to re-test per query (their number grows as
        ``(1 + skin)^p``).

    Attributes
    ----------
    queries, rebuilds : int
        Counters (a rebuild is a full grid/dense search).
    """

    def __init__(self, skin: float = 0.25):
        if not (isinstance(skin, (int, float)) and math.isfinite(skin) and skin > 0):
            raise ValueError(f"skin must be a finite number > 0, got skin={skin!r}")
        self.skin = float(skin)
        self.queries = 0
        self.rebuilds = 0
        self._since = 0  # queries measured since the last rebuild
        self.clear()

    def clear(self) -> None:
        """Forget the cached candidates (the next query rebuilds)."""
        self._key = None
        self._y0 = None
        self._cand = None
        self._last = None

    def __call__(self, y, radius: float, *, strict: bool = False, method: str = "auto",
                 include_self: bool = False) -> EdgeIndex:
        """Same arguments, checks and result as :func:`radius_edges`."""
        r = _check_radius(radius)
        y = check_outputs(y, method)
        self.queries += 1
        with torch.no_grad():
            B, n, p = y.shape
            if B == 0 or n == 0:
                return EdgeIndex.empty(B, n, device=y.device)
            key = (tuple(y.shape), y.device, r, bool(strict), method, bool(include_self))
            last = self._last
            if last is not None and last[0] == key and torch.equal(last[1], y):
                return last[2]  # the same positions again (the filter, then the integrator's first stage)
            self._since += 1
            skin = self.skin * r
            if key != self._key or not moved_less_than(y, self._y0, 0.5 * skin):
                rc = r + skin
                if not math.isfinite(rc * rc):
                    return _search(y, r, strict, method, include_self)
                e = _search(y, rc, False, method, include_self)
                halve = self._since > _HALVE_QUERIES  # (this query included)
                self._cand = (e, *_halves(e)) if halve else (e, e.dst_flat, e.src_flat, None)
                self._since = 1
                self._y0 = y.clone()
                self._key = key
                self.rebuilds += 1
            e, dst_half, src_half, of_half = self._cand
            yf = y.reshape(B * n, p)
            # A distance and its reverse are the same float64 number ((a - b)^2 == (b - a)^2),
            # so each unordered candidate pair is measured once and both directions read it.
            ok = keep_within(sq_dist(yf.index_select(0, dst_half), yf.index_select(0, src_half)), r * r, strict)
            ok = ok if of_half is None else ok[of_half]
            keep = ok.nonzero().squeeze(-1)
            batch = e.batch.index_select(0, keep) if B > 1 else torch.zeros_like(keep)
            out = EdgeIndex(batch, e.src.index_select(0, keep), e.dst.index_select(0, keep), B, n)
            self._last = (key, y.clone(), out)
            return out

    def __getstate__(self):  # pickles/deep copies start with an empty cache
        state = dict(self.__dict__)
        state.update(_key=None, _y0=None, _cand=None, _last=None)
        return state

    def __repr__(self) -> str:
        return f"NeighborCache(skin={self.skin}, queries={self.queries}, rebuilds={self.rebuilds})"


def _halves(e: EdgeIndex):
    """``(dst_flat, src_flat, of)`` of the candidate pairs with ``src <= dst`` (one per unordered
    pair of a radius search, whose pairs come both ways) and, for each pair of ``e``, the
    position of itself or of its reverse among them: ``(E_half,), (E_half,), (E,)``; every pair
    and ``of = None`` if some pair came one way only."""
    n = e.num_agents
    first = e.src <= e.dst
    half = first.nonzero().squeeze(-1)
    pos = torch.cumsum(first, 0) - 1  # position in the half list (for the pairs in it)
    lo, up = (e.src < e.dst).nonzero().squeeze(-1), (e.src > e.dst).nonzero().squeeze(-1)
    if lo.numel() != up.numel():
        return e.dst_flat, e.src_flat, None  # not both ways (never for a radius search): measure every pair
    # The pairs src > dst ordered by (batch, src, dst) are, one by one, the reverses of the pairs
    # src < dst in the list's (batch, dst, src) order.
    key = (e.batch.index_select(0, up) * n + e.src.index_select(0, up)) * n + e.dst.index_select(0, up)
    up = up.index_select(0, torch.sort(key, stable=True).indices)
    if not (torch.equal(e.src.index_select(0, up), e.dst.index_select(0, lo))
            and torch.equal(e.dst.index_select(0, up), e.src.index_select(0, lo))
            and torch.equal(e.batch.index_select(0, up), e.batch.index_select(0, lo))):
        return e.dst_flat, e.src_flat, None
    of = pos.index_put((up,), pos.index_select(0, lo))
    return e.dst_flat.index_select(0, half), e.src_flat.index_select(0, half), of


def moved_less_than(y: torch.Tensor, y0, limit: float) -> bool:
    """Every agent moved less than ``limit`` from ``y0`` (0.1 % margin for rounding)."""
    if y0 is None or y0.shape != y.shape:
        return False
    d2 = sq_dist(y, y0)
    return bool(d2.max() <= (0.999 * limit) ** 2)


def _dense(y: torch.Tensor, r2: float, strict: bool, include_self: bool):
    B, n, _ = y.shape
    out = []
    if n * n <= _CHUNK:  # whole scenarios at a time
        step = max(1, _CHUNK // (n * n))
        blocks = [(b0, min(B, b0 + step), 0, n) for b0 in range(0, B, step)]
    else:  # rows of one scenario at a time
        step = max(1, _CHUNK // n)
        blocks = [(b, b + 1, i0, min(n, i0 + step)) for b in range(B) for i0 in range(0, n, step)]
    for b0, b1, i0, i1 in blocks:
        mask = keep_within(sq_dist(y[b0:b1, i0:i1, None, :], y[b0:b1, None, :, :]), r2, strict)
        if not include_self:
            rows = torch.arange(i0, i1, device=y.device)
            mask[:, rows - i0, rows] = False
        b, i, j = mask.nonzero(as_tuple=True)
        out.append((b + b0, i + i0, j))
    return tuple(torch.cat(t) for t in zip(*out))


def _compress(c: torch.Tensor) -> torch.Tensor:
    """Map integer values to ``[0, 2N)`` keeping "differ by exactly 1" and order."""
    uniq, inv = torch.unique(c, sorted=True, return_inverse=True)
    step = torch.where(uniq.diff() == 1, 1, 2)
    rank = torch.cat([step.new_zeros(1), step.cumsum(0)])
    return rank[inv]


class _Cells:
    """Agents sorted by grid cell (cell side ``>= radius / 2``), with a look-up of neighbour cells.

    ``order: (N,)`` flat agent of each sorted position; ``key: (N,)`` cell id of each sorted
    position; ``count, start: (K,)`` agents per occupied cell and the cell's first sorted
    position; ``batch: (N,)`` scenario of each flat agent.
    """

    def __init__(self, y: torch.Tensor, r: float):
        B, n, p = y.shape
        N, dev = B * n, y.device
        # Cell coordinates relative to the per-scenario minimum.  Halving first keeps every
        # difference finite even for positions near +-1.8e308 (exact except for subnormals).
        lo, hi = y.amin(dim=1, keepdim=True), y.amax(dim=1, keepdim=True)
        t = y * 0.5 - lo * 0.5  # (B, n, p), >= 0
        half_span = hi * 0.5 - lo * 0.5  # (B, 1, p)
        h = 0.5 * r * (1.0 + 1e-9) + 16.0 * _EPS * half_span  # (B, 1, p); cells per dim <= 2**48
        cells = torch.floor(t / h).to(torch.int64).reshape(N, p)
        comp = torch.stack([_compress(cells[:, d]) for d in range(p)], dim=1) + 1 if p else cells
        self.batch = torch.arange(B, device=dev).repeat_interleave(n)
        # Level-by-level dense ids: key_d = id of (key_{d-1}, comp_d); key_0 = batch.
        self.levels, key = [], self.batch
        for d in range(p):
            m = int(comp[:, d].max()) + 2
            uniq, key = torch.unique(key * m + comp[:, d], sorted=True, return_inverse=True)
            self.levels.append((m, uniq))
        num_cells = int(key.max()) + 1
        self.order = torch.argsort(key, stable=True)  # agents sorted by cell; work in sorted positions
        self.key = key.index_select(0, self.order)
        self.count = torch.bincount(key, minlength=num_cells)
        self.start = self.count.cumsum(0) - self.count
        rep = self.order.index_select(0, self.start)  # one agent per cell
        self.comp = comp.index_select(0, rep)
        self._found = {(): (self.batch.index_select(0, rep), torch.ones(num_cells, dtype=torch.bool, device=dev))}

    def neighbour(self, offset: tuple) -> tuple[torch.Tensor, torch.Tensor]:
        """``(K,)`` id of cell ``c + offset`` for every occupied cell ``c``, and whether it exists."""
        if offset not in self._found:
            q, valid = self.neighbour(offset[:-1])
            d = len(offset) - 1
            m, uniq = self.levels[d]
            code = q * m + (self.comp[:, d] + offset[d])
            pos = torch.searchsorted(uniq, code).clamp_(max=uniq.numel() - 1)
            self._found[offset] = (pos, valid & (uniq.index_select(0, pos) == code))
        return self._found[offset]


def _grid(y: torch.Tensor, r2: float, strict: bool, include_self: bool):
    B, n, p = y.shape
    cells = _Cells(y, math.sqrt(r2))
    ys = y.reshape(B * n, p).index_select(0, cells.order)
    out = []
    # Half of the offsets (zero, and those whose first non-zero entry is +1): the pairs
    # found through offset -o are the mirror images of those found through o.
    for offset in itertools.product((-1, 0, 1), repeat=p):
        if next((o for o in offset if o), 1) < 0:
            continue
        mirror = any(offset)
        for dst, src in _offset_pairs(cells, offset, ys, r2, strict, self_pairs=include_self or mirror):
            dst, src = cells.order.index_select(0, dst), cells.order.index_select(0, src)
            out.append((dst, src))
            if mirror:
                out.append((src, dst))
    if not out:
        z = torch.zeros(0, dtype=torch.int64, device=y.device)
        return z, z.clone(), z.clone()
    dst, src = (torch.cat(t) for t in zip(*out))
    if B == 1:  # flat index == agent index (and int64 division is slow)
        return torch.zeros_like(dst), dst, src
    agent = torch.arange(n, device=y.device).repeat(B)  # flat -> (batch, agent) by table look-up
    return cells.batch.index_select(0, dst), agent.index_select(0, dst), agent.index_select(0, src)


def _offset_pairs(cells: _Cells, offset: tuple, ys: torch.Tensor, r2: float, strict: bool, *, self_pairs: bool):
    """The pairs ``(dst, src)`` of sorted positions within the radius, ``src`` in the cell at
    ``offset`` from ``dst``'s, in chunks of about ``_CHUNK`` candidate pairs."""
    q, valid = cells.neighbour(offset)
    cnt = torch.where(valid, cells.count.index_select(0, q), 0).index_select(0, cells.key)  # (N,) candidates per agent
    start = cells.start.index_select(0, q).index_select(0, cells.key)
    csum = cnt.cumsum(0)
    total = int(csum[-1])
    if total == 0:
        return
    N, dev = ys.shape[0], ys.device
    cuts = torch.searchsorted(csum, torch.arange(1, -(-total // _CHUNK), device=dev) * _CHUNK)
    bounds = [0, *sorted(set(int(c) + 1 for c in cuts)), N]
    for a, b in zip(bounds[:-1], bounds[1:]):
        if a >= b:
            continue
        c = cnt[a:b]
        dst = torch.arange(a, b, device=dev).repeat_interleave(c)
        first = torch.cumsum(c, 0) - c
        src = (start[a:b] - first).repeat_interleave(c) + torch.arange(dst.numel(), device=dev)
        ok = keep_within(sq_dist(ys.index_select(0, dst), ys.index_select(0, src)), r2, strict)
        if not self_pairs:
            ok &= src != dst
        keep = ok.nonzero().squeeze(-1)
        yield dst.index_select(0, keep), src.index_select(0, keep)
