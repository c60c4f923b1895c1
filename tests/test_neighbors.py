"""Tests for netalt.neighbors: grid == dense exactly, scipy cKDTree as a reference, digraphs."""
import networkx as nx
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from netalt.edges import fixed_edges_from_digraph
from netalt.neighbors import radius_edges

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def edge_set(e):
    return list(zip(e.batch.tolist(), e.dst.tolist(), e.src.tolist()))


def assert_same(a, b):
    assert (a.num_batch, a.num_agents) == (b.num_batch, b.num_agents)
    for f in ("batch", "src", "dst"):
        assert torch.equal(getattr(a, f), getattr(b, f)), f


def kdtree_set(y: np.ndarray, r: float):
    out = set()
    for b in range(y.shape[0]):
        if y.shape[1]:
            for i, j in cKDTree(y[b]).query_pairs(r):
                out |= {(b, i, j), (b, j, i)}
    return out


@st.composite
def configs(draw):
    """(y, radius): uniform, clustered, lattice (spacing == radius), with duplicates and offsets."""
    B = draw(st.integers(1, 3))
    n = draw(st.integers(0, 40))
    p = draw(st.integers(1, 3))
    r = draw(st.sampled_from([1.0, 0.1, 0.37, 1e-3, 2.5]))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    kind = draw(st.sampled_from(["uniform", "cluster", "lattice"]))
    if kind == "uniform":
        y = rng.uniform(-1, 1, (B, n, p)) * r * draw(st.sampled_from([0.5, 2.0, 5.0]))
    elif kind == "cluster":
        centers = rng.uniform(-3, 3, (B, 3, p)) * r
        y = centers[np.arange(B)[:, None], rng.integers(0, 3, (B, n))] + rng.normal(0, 0.3 * r, (B, n, p))
    else:  # integer lattice scaled by r: many pairs at distance exactly (about) r
        y = rng.integers(-3, 4, (B, n, p)) * r
    if n and draw(st.booleans()):  # duplicate some agents
        k = rng.integers(0, n, n // 2)
        y[:, k[: len(k) // 2]] = y[:, k[len(k) // 2 : 2 * (len(k) // 2)]]
    y = y + draw(st.sampled_from([0.0, -1e6, 1e9]))
    return torch.from_numpy(y), r


@SETTINGS
@given(cfg=configs(), strict=st.booleans(), include_self=st.booleans())
def test_grid_equals_dense(cfg, strict, include_self):
    y, r = cfg
    kw = dict(strict=strict, include_self=include_self)
    dense = radius_edges(y, r, method="dense", **kw)
    grid = radius_edges(y, r, method="grid", **kw)
    assert_same(dense, grid)
    assert_same(dense, radius_edges(y, r, **kw))
    # sorted by (batch, dst, src), no duplicates, no self-loops unless asked
    n = max(y.shape[1], 1)
    key = (dense.batch * n + dense.dst) * n + dense.src
    assert bool((key.diff() > 0).all())
    assert bool((dense.src == dense.dst).sum() == (y.shape[0] * y.shape[1] if include_self else 0))


@SETTINGS
@given(
    B=st.integers(1, 3), n=st.integers(0, 60), p=st.integers(1, 3), r=st.sampled_from([1.0, 2.0]),
    seed=st.integers(0, 2**32 - 1), method=st.sampled_from(["dense", "grid"]),
)
def test_integer_lattice_vs_kdtree(B, n, p, r, seed, method):
    # integer coordinates: all distances are sqrt(integer), computed exactly, so ties are exact
    y = np.random.default_rng(seed).integers(-4, 5, (B, n, p)).astype(np.float64)
    yt = torch.from_numpy(y)
    assert set(edge_set(radius_edges(yt, r, method=method))) == kdtree_set(y, r)
    # strict: d < r  <=>  d**2 <= r**2 - 1  <=>  d <= r - 1e-6
    assert set(edge_set(radius_edges(yt, r, method=method, strict=True))) == kdtree_set(y, r - 1e-6)


@SETTINGS
@given(cfg=configs())
def test_vs_kdtree_random(cfg):
    y, r = cfg
    y = y + torch.rand_like(y) * 0.3 * r
    got = set(edge_set(radius_edges(y, r, method="grid")))
    diff = got ^ kdtree_set(y.numpy(), r)
    # cKDTree uses other float operations: it may disagree only at distance ~= radius
    yn = y.numpy()
    assert all(abs(np.linalg.norm(yn[b, i] - yn[b, j]) - r) <= 1e-6 * r for b, i, j in diff)


def test_lattice_boundary_strict_vs_nonstrict():
    r = 0.5
    y = torch.tensor([[[0.0], [0.5], [1.0], [1.0]]], dtype=torch.float64)
    for method in ("dense", "grid"):
        e = radius_edges(y, r, method=method)
        assert edge_set(e) == [(0, 0, 1), (0, 1, 0), (0, 1, 2), (0, 1, 3), (0, 2, 1), (0, 2, 3), (0, 3, 1), (0, 3, 2)]
        s = radius_edges(y, r, method=method, strict=True)
        assert edge_set(s) == [(0, 2, 3), (0, 3, 2)]  # only the duplicate pair (distance 0)


def test_large_grid_vs_kdtree_and_many_in_one_cell():
    g = torch.Generator().manual_seed(0)
    n = 3000
    y = torch.rand(2, n, 2, generator=g, dtype=torch.float64) * (n * np.pi / 6) ** 0.5
    y[1, :500] = 0.25 * torch.rand(500, 2, generator=g, dtype=torch.float64)  # a dense clump
    e = radius_edges(y, 1.0)  # auto -> grid
    assert set(edge_set(e)) == kdtree_set(y.numpy(), 1.0)


def test_huge_ranges_and_negative_coordinates():
    g = torch.Generator().manual_seed(1)
    pts = torch.rand(1, 300, 3, generator=g, dtype=torch.float64) * 0.1 - 5e7
    far = torch.tensor([[[1.7e308, 0, 0], [-1.7e308, 1e300, -1e300], [1.7e308, 0, 1e-3]]], dtype=torch.float64)
    for y, r in [(torch.cat([pts, far], 1), 0.02), (pts * 1e15, 1e13), (pts * 1e-140, 1e-142)]:
        assert_same(radius_edges(y, r, method="dense"), radius_edges(y, r, method="grid"))
    e = radius_edges(far, 1e-2, method="grid")
    assert edge_set(e) == [(0, 0, 2), (0, 2, 0)]


def test_edge_cases_empty_and_single():
    for shape in [(0, 5, 2), (3, 0, 2), (2, 1, 3)]:
        for method in ("dense", "grid"):
            e = radius_edges(torch.zeros(shape, dtype=torch.float64), 1.0, method=method)
            assert e.num_edges == 0 and (e.num_batch, e.num_agents) == shape[:2]
    e = radius_edges(torch.zeros(2, 1, 2), 1.0, method="grid", include_self=True)
    assert edge_set(e) == [(0, 0, 0), (1, 0, 0)]


def test_no_grad_and_dtype():
    y = torch.rand(1, 20, 2, dtype=torch.float64, requires_grad=True)
    e = radius_edges(y, 0.3)
    assert not e.src.requires_grad and e.src.dtype == torch.int64
    assert_same(radius_edges(y.float(), 0.3), radius_edges(y.float().double(), 0.3))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(radius=0.0), "radius"),
        (dict(radius=-1.0), "radius"),
        (dict(radius=float("nan")), "radius"),
        (dict(radius=float("inf")), "radius"),
        (dict(radius="1"), "radius"),
        (dict(radius=1.0, method="grd"), "did you mean 'grid'"),
        (dict(radius=1.0, method="xyz"), "unknown method"),
    ],
)
def test_errors(kwargs, match):
    with pytest.raises(ValueError, match=match):
        radius_edges(torch.zeros(1, 3, 2, dtype=torch.float64), **kwargs)


def test_errors_shape_and_nonfinite():
    with pytest.raises(ValueError, match=r"y.shape=\(3, 2\)"):
        radius_edges(torch.zeros(3, 2), 1.0)
    y = torch.zeros(2, 4, 2, dtype=torch.float64)
    y[1, 2, 0] = float("nan")
    with pytest.raises(ValueError, match="scenario 1, agent 2"):
        radius_edges(y, 1.0)


def test_digraph_respects_nodelist_order():
    g = nx.DiGraph()
    g.add_edges_from([("c", "a"), ("a", "b"), ("b", "a")])
    g.add_node("d")
    nodelist = ["b", "d", "a", "c"]  # not insertion order
    e = fixed_edges_from_digraph(g, nodelist, num_batch=2)
    assert (e.num_batch, e.num_agents) == (2, 4)
    idx = {v: k for k, v in enumerate(nodelist)}
    want = sorted((b, idx[v], idx[u]) for b in range(2) for u, v in g.edges())
    assert edge_set(e) == want
    # isolated nodes in nodelist but not in the graph are fine
    assert fixed_edges_from_digraph(nx.DiGraph(), [1, 2], 3).num_edges == 0


def test_digraph_rejects_bad_graphs():
    g = nx.DiGraph([(0, 1), (1, 1)])
    with pytest.raises(ValueError, match=r"self-loops at nodes: \[1\]"):
        fixed_edges_from_digraph(g, [0, 1], 1)
    with pytest.raises(ValueError, match=r"not in nodelist: \['x'\]"):
        fixed_edges_from_digraph(nx.DiGraph([(0, "x")]), [0], 1)
    with pytest.raises(ValueError, match=r"duplicated entries: \[0\]"):
        fixed_edges_from_digraph(nx.DiGraph([(0, 1)]), [0, 1, 0], 1)
    with pytest.raises(TypeError, match="DiGraph"):
        fixed_edges_from_digraph(nx.Graph([(0, 1)]), [0, 1], 1)
