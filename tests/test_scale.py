"""The performance paths of the Scale issue give the same answers as the plain ones."""
import copy
import math
import pickle

import numpy as np
import pytest
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator, simulate
from netalt.ops import dot, vec_mat
from netalt.neighbors import NeighborCache, radius_edges


def same(a, b):
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("batch", "src", "dst")) and \
        (a.num_batch, a.num_agents) == (b.num_batch, b.num_agents)


@pytest.mark.parametrize("strict", [False, True])
@pytest.mark.parametrize("include_self", [False, True])
@pytest.mark.parametrize("n", [30, 400])
@pytest.mark.parametrize("B", [1, 2])
@pytest.mark.parametrize("halve", [0, 10**9])
def test_cache_is_bit_identical_to_a_fresh_search(strict, include_self, n, B, halve, monkeypatch):
    """Each unordered pair measured once (after every rebuild: halve = 0) or every pair."""
    from netalt import neighbors

    monkeypatch.setattr(neighbors, "_HALVE_QUERIES", halve)
    gen = torch.Generator().manual_seed(n)
    y = torch.rand(B, n, 2, generator=gen, dtype=torch.float64) * math.sqrt(n) * 0.4
    cache = NeighborCache(skin=0.25)
    for k in range(40):
        # mostly small moves (cache hits), sometimes a jump (rebuild), sometimes the same y twice
        if k % 7 == 3:
            step = torch.randn(y.shape, generator=gen, dtype=torch.float64) * 0.3
        elif k % 5 == 2:
            step = torch.zeros_like(y)
        else:
            step = torch.randn(y.shape, generator=gen, dtype=torch.float64) * 0.01
        y = y + step
        if k == 20:  # exact-distance ties: lattice points at spacing == radius
            y = torch.round(y / 0.5) * 0.5
        got = cache(y, 0.5, strict=strict, include_self=include_self)
        assert same(got, radius_edges(y, 0.5, strict=strict, include_self=include_self))
    assert 1 <= cache.rebuilds < cache.queries
    assert (cache._cand[3] is not None) == (halve == 0)  # distances measured once per unordered pair


def test_cache_halves_map_each_pair_to_itself_or_its_reverse():
    """The cache measures each unordered candidate pair once (``src <= dst``); every candidate
    reads the distance of the half-list pair with the same two agents. A list whose pairs do
    not all come both ways is measured pair by pair (``of = None``)."""
    from netalt.edges import EdgeIndex
    from netalt.neighbors import _halves

    gen = torch.Generator().manual_seed(2)
    y = torch.rand(3, 50, 2, generator=gen, dtype=torch.float64) * 3
    e = radius_edges(y, 0.6, include_self=True)
    dst, src, of = _halves(e)
    n = e.num_agents
    assert of is not None and 2 * dst.numel() > e.num_edges >= dst.numel()
    assert bool((src % n <= dst % n).all())
    pair = torch.stack([torch.minimum(e.src_flat, e.dst_flat), torch.maximum(e.src_flat, e.dst_flat)])
    assert torch.equal(pair, torch.stack([src[of], dst[of]]))
    drop = int((e.src != e.dst).nonzero()[-1])  # a pair between two agents, its reverse kept
    keep = torch.arange(e.num_edges) != drop
    one_way = EdgeIndex(e.batch[keep], e.src[keep], e.dst[keep], 3, n)
    assert _halves(one_way)[2] is None


def test_cache_shape_change_errors_and_pickle():
    cache = NeighborCache()
    y = torch.rand(1, 50, 2, dtype=torch.float64)
    assert same(cache(y, 0.3), radius_edges(y, 0.3))
    y3 = torch.rand(1, 50, 3, dtype=torch.float64)
    assert same(cache(y3, 0.3), radius_edges(y3, 0.3))
    assert same(cache(y3, 0.2), radius_edges(y3, 0.2))
    with pytest.raises(ValueError, match="non-finite"):
        cache(torch.full((1, 3, 2), float("nan"), dtype=torch.float64), 0.3)
    with pytest.raises(ValueError, match="radius"):
        cache(y, -1.0)
    with pytest.raises(ValueError, match="skin"):
        NeighborCache(skin=0.0)
    c2 = pickle.loads(pickle.dumps(cache))
    assert c2._cand is None and same(c2(y3, 0.2), radius_edges(y3, 0.2))
    assert copy.deepcopy(Repulsion()).neighbors._cand is None


def _run(cached: bool, integrator: str):
    n = 60
    gen = torch.Generator().manual_seed(1)
    x0 = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 3
    goals = torch.rand(n, 2, generator=gen, dtype=torch.float64) * 3
    rep = Repulsion(0.1, 0.5)
    if not cached:
        rep.neighbors = None
    net = Network(SingleIntegrator(), n=n, couplings=[rep], certificate=QuadraticGoal(goals))
    filt = HamiltonFilter(net, weights=1 + torch.arange(n, dtype=torch.float64), dt=0.01,
                          bounds=InputBounds("norm", radius=1.0))
    return simulate(filt, x0, steps=15, integrator=integrator), rep


@pytest.mark.parametrize("integrator", ["euler", "rk4"])
def test_simulation_with_cache_equals_without(integrator):
    a, rep = _run(True, integrator)
    b, _ = _run(False, integrator)
    assert np.array_equal(a.x, b.x)
    for k in ("u", "phi2", "rule_lhs"):
        assert np.array_equal(a.steps[k], b.steps[k])
    assert rep.neighbors.rebuilds < rep.neighbors.queries


def test_ops_match_torch():
    """netalt.ops.dot / vec_mat give torch's sum and einsum, values and derivatives (twice)."""
    gen = torch.Generator().manual_seed(0)
    for shape in [(5, 1), (7, 2), (3, 4, 3), (6, 4), (5, 6), (0, 2)]:
        a = torch.randn(shape, generator=gen, dtype=torch.float64, requires_grad=True)
        b = torch.randn(shape, generator=gen, dtype=torch.float64, requires_grad=True)
        assert torch.allclose(dot(a, b), (a * b).sum(-1), rtol=1e-15, atol=1e-15)
        if a.numel():
            torch.autograd.gradgradcheck(lambda a, b: dot(a, b) ** 2, (a, b))
    # two coordinates: the same single rounding as p0 + p1
    a, b = torch.randn(50, 2, generator=gen, dtype=torch.float64), torch.randn(50, 2, generator=gen, dtype=torch.float64)
    assert torch.equal(dot(a, b), a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1])
    M = torch.randn(4, 3, 2, generator=gen, dtype=torch.float64)
    v = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    assert torch.allclose(vec_mat(v, M), torch.einsum("nd,ndm->nm", v, M), rtol=1e-15, atol=1e-15)
    M0 = M[0]
    assert torch.allclose(vec_mat(v, None, M0), torch.einsum("nd,dm->nm", v, M0), rtol=1e-15, atol=1e-15)
    assert vec_mat(v, None, torch.eye(3, dtype=torch.float64), eye=True) is v


def test_gather_rows_is_index_select():
    """Both branches of netalt.ops.gather_rows copy the rows of index_select exactly, and the
    gradient branch differentiates like it (twice)."""
    from netalt.ops import gather_rows

    gen = torch.Generator().manual_seed(0)
    for k in (1, 2, 3):
        x = torch.randn(20, k, generator=gen, dtype=torch.float64)
        idx = torch.randint(0, 20, (90,), generator=gen)
        assert torch.equal(gather_rows(x, idx), x.index_select(0, idx))
        xg = x.clone().requires_grad_(True)
        w = torch.randn(90, k, generator=gen, dtype=torch.float64)
        got = torch.autograd.grad((gather_rows(xg, idx) * w).sum(), xg)[0]
        assert torch.equal(got, torch.zeros(20, k, dtype=torch.float64).index_add(0, idx, w))
        torch.autograd.gradgradcheck(lambda t: gather_rows(t, idx) ** 3, (xg,))
