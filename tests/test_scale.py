"""The performance paths of the Scale issue give the same answers as the plain ones."""
import copy
import math
import pickle

import numpy as np
import pytest
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator, simulate
from netalt._fast import dot, rowsum, scale_rows, vec_mat, mat_vec, constant_matrix, gather_rows, scatter_rows
from netalt.neighbors import NeighborCache, radius_edges


def same(a, b):
    return all(torch.equal(getattr(a, f), getattr(b, f)) for f in ("batch", "src", "dst")) and \
        (a.num_batch, a.num_agents) == (b.num_batch, b.num_agents)


@pytest.mark.parametrize("strict", [False, True])
@pytest.mark.parametrize("include_self", [False, True])
@pytest.mark.parametrize("n", [30, 400])
def test_cache_is_bit_identical_to_a_fresh_search(strict, include_self, n):
    gen = torch.Generator().manual_seed(n)
    y = torch.rand(2, n, 2, generator=gen, dtype=torch.float64) * math.sqrt(n) * 0.4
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


def test_fast_contractions_match_torch():
    gen = torch.Generator().manual_seed(0)
    for shape in [(5, 1), (7, 2), (3, 4, 3), (6, 4), (5, 6)]:
        a = torch.randn(shape, generator=gen, dtype=torch.float64, requires_grad=True)
        b = torch.randn(shape, generator=gen, dtype=torch.float64, requires_grad=True)
        s = torch.randn(shape[:-1], generator=gen, dtype=torch.float64, requires_grad=True)
        assert torch.allclose(dot(a, b), (a * b).sum(-1), rtol=1e-15, atol=1e-15)
        assert torch.equal(rowsum(a), a.sum(-1)) or torch.allclose(rowsum(a), a.sum(-1), rtol=1e-15)
        assert torch.equal(scale_rows(a, s), a * s.unsqueeze(-1))
        torch.autograd.gradgradcheck(lambda a, b, s: dot(scale_rows(a, s), b) + rowsum(a * b), (a, b, s))
    M = torch.randn(4, 3, 2, generator=gen, dtype=torch.float64)
    v = torch.randn(4, 3, generator=gen, dtype=torch.float64)
    u = torch.randn(4, 2, generator=gen, dtype=torch.float64)
    assert torch.allclose(vec_mat(v, M), torch.einsum("nd,ndm->nm", v, M))
    assert torch.allclose(mat_vec(M, u), torch.einsum("ndm,nm->nd", M, u))
    E = torch.eye(2, dtype=torch.float64).expand(5, 3, 2, 2)
    M0, eye = constant_matrix(E)
    assert eye and torch.equal(M0, torch.eye(2, dtype=torch.float64))
    assert constant_matrix(M)[0] is None


def test_gather_scatter_rows_match_index_ops():
    """The complex-view gather / scatter of 2-wide rows are bit-identical to index_select /
    index_add, values and gradients, and differentiable twice."""
    gen = torch.Generator().manual_seed(0)
    for k in (1, 2, 3):
        x = torch.randn(20, k, generator=gen, dtype=torch.float64, requires_grad=True)
        v = torch.randn(90, k, generator=gen, dtype=torch.float64, requires_grad=True)
        idx = torch.randint(0, 20, (90,), generator=gen)
        assert torch.equal(gather_rows(x, idx), x.index_select(0, idx))
        assert torch.equal(scatter_rows(v, idx, 20), v.new_zeros(20, k).index_add(0, idx, v))
        vt = torch.randn(k, 90, generator=gen, dtype=torch.float64).t()  # not contiguous
        assert torch.equal(scatter_rows(vt, idx, 20), vt.new_zeros(20, k).index_add(0, idx, vt))
        w, w2 = torch.randn(90, k, generator=gen, dtype=torch.float64), torch.randn(20, k, generator=gen, dtype=torch.float64)
        assert torch.equal(torch.autograd.grad((gather_rows(x, idx) * w).sum(), x)[0],
                           torch.autograd.grad((x.index_select(0, idx) * w).sum(), x)[0])
        assert torch.equal(torch.autograd.grad((scatter_rows(v, idx, 20) * w2).sum(), v)[0],
                           torch.autograd.grad((v.new_zeros(20, k).index_add(0, idx, v) * w2).sum(), v)[0])
        torch.autograd.gradgradcheck(lambda t: gather_rows(t, idx) ** 2, (x,))
        torch.autograd.gradgradcheck(lambda t: scatter_rows(t, idx, 20) ** 3, (v,))


def test_fused_hard_repulsion_is_the_composite():
    """Repulsion.pair's fused hard-cutoff node gives the composite field's values and first
    derivatives bit for bit, falls back to the composite for coincident agents, and stays
    twice differentiable (create_graph)."""
    from netalt.couplings import Repulsion
    from netalt.couplings.repulsion import _field, _hard_field

    gen = torch.Generator().manual_seed(0)
    for eps in (0.0, 0.05):
        rep = Repulsion(0.3, 0.5, eps=eps)
        diff = torch.randn(200, 2, generator=gen, dtype=torch.float64).requires_grad_(True)
        w = torch.randn(200, 2, generator=gen, dtype=torch.float64)
        fused = rep.pair(None, None, diff, torch.zeros_like(diff), None)
        comp = _field(diff, 0.3, eps**2, None)
        assert fused.grad_fn is not None and type(fused.grad_fn).__name__.startswith("_HardField")
        assert torch.equal(fused, comp)
        assert torch.equal(torch.autograd.grad((fused * w).sum(), diff)[0], torch.autograd.grad((comp * w).sum(), diff)[0])
        torch.autograd.gradgradcheck(lambda t: rep.pair(None, None, t, torch.zeros_like(t), None), (diff[:6].detach().requires_grad_(True),))
    z = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)  # coincident: composite (mask)
    assert _hard_field(z, 0.3, 0.0) is None
    out = Repulsion(0.3, 0.5).pair(None, None, z, torch.zeros_like(z), None)
    assert torch.equal(out, torch.zeros(3, 2, dtype=torch.float64))
    assert torch.equal(torch.autograd.grad(out.sum(), z)[0], torch.zeros(3, 2, dtype=torch.float64))


@pytest.mark.parametrize("engine", ["private", "public"])
@pytest.mark.parametrize("create_graph", [False, True])
def test_vjp_equals_autograd_grad(engine, create_graph, monkeypatch):
    """netalt._fast.vjp (the engine called directly, or the public fallback) gives
    torch.autograd.grad's answer, None for an unused input, and a graph under create_graph."""
    import netalt._fast as F

    if engine == "public":
        monkeypatch.setattr(F, "_ENGINE", None)
    elif F._ENGINE is None:
        pytest.skip("this torch has no usable private engine entry point")
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(5, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    b = torch.randn(5, 2, generator=gen, dtype=torch.float64, requires_grad=True)
    unused = torch.randn(3, dtype=torch.float64, requires_grad=True)
    out = (a * a * b).sum(-1)
    go = torch.randn(5, generator=gen, dtype=torch.float64)
    want = torch.autograd.grad(out, (a, b, unused), go, retain_graph=True, create_graph=create_graph, allow_unused=True)
    got = F.vjp((out,), (go,), (a, b, unused), retain_graph=True, create_graph=create_graph)
    assert got[2] is None and want[2] is None
    for g, w in zip(got[:2], want[:2]):
        assert torch.equal(g, w)
        assert g.requires_grad == create_graph
    if create_graph:  # second order through the returned gradient
        (h,) = torch.autograd.grad(got[0].sum(), b)
        assert torch.allclose(h, 2 * a.detach() * go[:, None], rtol=0, atol=1e-14)
