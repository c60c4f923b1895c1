"""Autograd Lie terms (`netalt.terms.lie_terms`) against independent references.

* hand-derived single-integrator formulas (`netalt.analytic`) for Repulsion and Formation;
* finite differences of ``F_i = dV_i/dx_i . fbar_i`` and ``G_i = dV_i/dx_i g_i`` for
  state-dependent ``g`` (unicycle), heterogeneous teams and directed graphs.
"""
from __future__ import annotations

import math

import networkx as nx
import pytest
import torch
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st

from netalt import analytic
from netalt.agents import SingleIntegrator, Unicycle
from netalt.certificates import QuadraticGoal
from netalt.couplings import Formation, Repulsion
from netalt.network import Network
from netalt.terms import lie_terms
from support import F_and_G, assert_close_scaled, assert_matches_fd, fd_jacobians, fd_terms  # noqa: F401

DT = torch.float64
FIELDS = ("V", "LfV", "LgV", "Lf2V", "LgLfV", "LfLgV", "Lg2V", "cross_f", "cross_g", "fbar")
SETTINGS = dict(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# ----------------------------------------------------------------------------- helpers
def separated_points(gen: torch.Generator, B: int, n: int, dim: int, box: float, min_dist: float = 0.05):
    """``(B, n, dim)`` uniform points in ``[0, box]^dim`` with pairwise distance >= min_dist.

    Sequential rejection sampling (deterministic given ``gen``), so hypothesis never has to
    reject a whole example for a near-coincident pair.
    """
    out = torch.empty(B, n, dim, dtype=DT)
    for b in range(B):
        pts: list[torch.Tensor] = []
        while len(pts) < n:
            p = torch.rand(dim, generator=gen, dtype=DT) * box
            if all(float((p - q).norm()) >= min_dist for q in pts):
                pts.append(p)
        out[b] = torch.stack(pts)
    return out


# ----------------------------------------------------------------------------- analytic references
@settings(**SETTINGS)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 30),
    B=st.integers(1, 3),
    dim=st.sampled_from([2, 3]),
    gamma=st.floats(0.01, 2.0),
    delta=st.floats(0.2, 1.5),
)
def test_repulsion_matches_analytic(seed, n, B, dim, gamma, delta):
    gen = torch.Generator().manual_seed(seed)
    # box so that each agent has a few neighbours on average
    box = delta * max(1.0, (n / 4.0) ** (1.0 / dim))
    x = separated_points(gen, B, n, dim, box)
    goals = torch.rand(n, dim, generator=gen, dtype=DT) * box
    net = Network(SingleIntegrator(dim), n=n, couplings=[Repulsion(gamma, delta)], certificate=QuadraticGoal(goals))
    edges = net.edges(x)
    got = lie_terms(net, x, edges=edges)
    want = analytic.repulsion_terms(x, goals, edges[0], gamma)
    assert torch.equal(got.edges.src, want.edges.src) and torch.equal(got.edges.dst, want.edges.dst)
    assert torch.equal(got.edges.batch, want.edges.batch)
    for name in FIELDS:
        assert_close_scaled(getattr(got, name), getattr(want, name), name)


def _random_graph(kind: str, n: int, p: float, seed: int):
    if kind == "directed":
        return nx.gnp_random_graph(n, p, seed=seed, directed=True)
    return nx.gnp_random_graph(n, p, seed=seed)


@settings(**SETTINGS)
@given(
    seed=st.integers(0, 2**31 - 1),
    n=st.integers(2, 20),
    B=st.integers(1, 3),
    dim=st.sampled_from([1, 2, 3]),
    p=st.floats(0.05, 0.9),
    gain=st.floats(0.05, 3.0),
    kind=st.sampled_from(["directed", "undirected"]),
)
def test_formation_matches_analytic(seed, n, B, dim, p, gain, kind):
    gen = torch.Generator().manual_seed(seed)
    g0 = _random_graph(kind, n, p, seed)
    # relabel the nodes with strings and give them in a shuffled order: agent k is nodelist[k]
    perm = torch.randperm(n, generator=gen).tolist()
    graph = nx.relabel_nodes(g0, {v: f"node{v}" for v in g0.nodes})
    nodelist = [f"node{v}" for v in perm]
    offsets = torch.randn(n, dim, generator=gen, dtype=DT)
    goals = torch.randn(n, dim, generator=gen, dtype=DT)
    x = torch.randn(B, n, dim, generator=gen, dtype=DT)
    coupling = Formation(graph, offsets, nodelist=nodelist, gain=gain)
    net = Network(SingleIntegrator(dim), n=n, couplings=[coupling], certificate=QuadraticGoal(goals))
    edges = net.edges(x)
    # the edge list is the graph's, read through nodelist
    agent = {v: k for k, v in enumerate(nodelist)}
    want_pairs = {(agent[u], agent[v]) for u, v in (graph.to_directed() if kind == "undirected" else graph).edges}
    e0 = edges[0]
    got_pairs = {(int(s), int(t)) for s, t, b in zip(e0.src, e0.dst, e0.batch) if b == 0}
    assert got_pairs == want_pairs
    assert e0.num_edges == B * len(want_pairs)
    got = lie_terms(net, x, edges=edges)
    want = analytic.formation_terms(x, goals, e0, offsets, gain)
    for name in FIELDS:
        assert_close_scaled(getattr(got, name), getattr(want, name), name)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 12), B=st.integers(1, 3), dim=st.integers(1, 6))
def test_Lg2V_is_identity_for_single_integrators(seed, n, B, dim):
    """docs/theory.md erratum 1: ``L_g^2 V_i = g^T Hess(V_i) g = I`` for ``V = 0.5|x* - x|^2``, ``g = I``
    (the paper's ``eq:Lgi2_eq_0`` claims 0)."""
    gen = torch.Generator().manual_seed(seed)
    goals = torch.randn(n, dim, generator=gen, dtype=DT)
    x = torch.randn(B, n, dim, generator=gen, dtype=DT)
    net = Network(SingleIntegrator(dim), n=n, certificate=QuadraticGoal(goals))
    t = lie_terms(net, x)
    assert torch.equal(t.Lg2V, torch.eye(dim, dtype=DT).expand(B, n, dim, dim))


# ----------------------------------------------------------------------------- unicycle: dg/dx part
def _unicycle_net(n, gen, lookahead=0.3, couplings=()):
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    return Network(Unicycle(lookahead), n=n, couplings=list(couplings), certificate=QuadraticGoal(goals))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 4), lookahead=st.floats(0.05, 1.0))
def test_unicycle_Lg2V_includes_dg_dx(seed, n, lookahead):
    gen = torch.Generator().manual_seed(seed)
    net = _unicycle_net(n, gen, lookahead)
    x = torch.randn(1, n, 3, generator=gen, dtype=DT) * 2
    edges = net.edges(x)
    terms, ref, _ = fd_terms(net, x, edges)
    # L_g^2 V against d(L_g V)/dx g by central differences
    assert_close_scaled(terms.Lg2V, ref["Lg2V"], "Lg2V", rel=1e-6)
    # ... and it is NOT the plain g^T Hess(V) g: the dg/dx part is there and nonzero
    hess = torch.zeros(1, n, 3, 3, dtype=DT)
    for i in range(n):
        def Vi(xi, i=i):
            xx = x.clone()
            xx[0, i] = xi
            return net.V(xx)[0, i]
        hess[0, i] = torch.autograd.functional.hessian(Vi, x[0, i].clone())
    plain = torch.einsum("bndk,bnde,bnel->bnkl", terms.g, hess, terms.g)
    dg_part = terms.Lg2V - plain
    # the dg/dx part is sum_c dV/dx_c d g_{c,k}/dtheta g_{theta,l}: only the column l = omega
    # (g[theta, omega] = 1), and d g/dtheta moves the position along (-sin, cos) * v
    with torch.enable_grad():
        X = x.clone().requires_grad_(True)
        (gradV,) = torch.autograd.grad(net.V(X).sum(), X)
    th = x[0, :, 2]
    expect = torch.zeros(n, 2, 2, dtype=DT)
    expect[:, 0, 1] = gradV[0, :, 0] * -torch.sin(th) + gradV[0, :, 1] * torch.cos(th)
    assert_close_scaled(dg_part[0], expect, "dg/dx part", rel=1e-10)
    assert float(dg_part.abs().max()) > 1e-3, "the dg/dx part should be nonzero at a generic state"


# ----------------------------------------------------------------------------- cross terms by FD
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(2, 6), cutoff=st.sampled_from(["hard", "smooth"]))
def test_cross_terms_match_fd_single_integrators(seed, n, cutoff):
    gen = torch.Generator().manual_seed(seed)
    x = separated_points(gen, 1, n, 2, box=0.8, min_dist=0.1)
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    net = Network(SingleIntegrator(2), n=n, couplings=[Repulsion(0.2, 0.6, cutoff=cutoff)], certificate=QuadraticGoal(goals))
    edges = net.edges(x)
    terms, ref, dF = fd_terms(net, x, edges)
    assert_matches_fd(terms, ref)
    _assert_edge_local(terms, dF, n)


def _assert_edge_local(terms, dF, n):
    """dF_i/dx_k vanishes unless k == i or (k -> i) is an edge: the terms are edge-local."""
    e = terms.edges
    allowed = torch.eye(n, dtype=torch.bool).unsqueeze(0).repeat(dF.shape[0], 1, 1)
    allowed[e.batch, e.dst, e.src] = True
    off = dF.abs().amax(-1)[~allowed]
    assert off.numel() == 0 or float(off.max()) < 1e-8


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), n_si=st.integers(1, 3), n_uni=st.integers(1, 3), cutoff=st.sampled_from(["hard", "smooth"]))
@example(seed=14625, n_si=2, n_uni=2, cutoff="hard")
def test_heterogeneous_team(seed, n_si, n_uni, cutoff):
    gen = torch.Generator().manual_seed(seed)
    n = n_si + n_uni
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    net = Network(
        [(SingleIntegrator(2), n_si), (Unicycle(0.2), n_uni)],
        couplings=[Repulsion(0.2, 0.8, cutoff=cutoff)],
        certificate=QuadraticGoal(goals),
    )
    assert (net.d, net.m, net.p) == (3, 2, 2)
    # outputs (the unicycles' look-ahead points) well separated, random headings; SI padding
    # coordinate 0. Separating the unicycles' positions instead left look-ahead points almost
    # coincident (Lf2V ~ 6e4 at seed 14625), where the FD reference's O(h^2) error exceeds the
    # tolerance.
    y = separated_points(gen, 1, n, 2, box=0.9, min_dist=0.15)
    th = torch.rand(n_uni, generator=gen, dtype=DT) * 2 * math.pi
    x = torch.zeros(1, n, 3, dtype=DT)
    x[..., :2] = y
    x[0, n_si:, 2] = th
    x[0, n_si:, :2] -= 0.2 * torch.stack([torch.cos(th), torch.sin(th)], -1)
    assert torch.allclose(net.output(x), y, atol=1e-12)
    edges = net.edges(x)
    terms, ref, dF = fd_terms(net, x, edges)
    for name in FIELDS:
        assert torch.isfinite(getattr(terms, name)).all(), name
    assert_matches_fd(terms, ref)
    _assert_edge_local(terms, dF, n)
    # single integrators' padding slot: no drift, no input
    assert float(terms.fbar[0, :n_si, 2].abs().max()) == 0.0
    assert float(terms.g[0, :n_si, 2].abs().max()) == 0.0


def test_heterogeneous_team_has_edges_between_types():
    """A fixed configuration where a single integrator and a unicycle are neighbours both ways."""
    goals = torch.tensor([[2.0, 0.0], [-2.0, 0.0]], dtype=DT)
    net = Network([SingleIntegrator(2), Unicycle(0.2)], couplings=[Repulsion(0.3, 1.0)], certificate=QuadraticGoal(goals))
    x = torch.tensor([[[0.0, 0.0, 0.0], [0.5, 0.2, 2.5]]], dtype=DT)
    edges = net.edges(x)
    terms, ref, _ = fd_terms(net, x, edges)
    assert {(int(s), int(d)) for s, d in zip(terms.edges.src, terms.edges.dst)} == {(0, 1), (1, 0)}
    assert float(terms.cross_g.abs().min()) > 1e-3
    assert_matches_fd(terms, ref)


def test_directed_chain_edges_only_on_graph_edges():
    """Formation on the DiGraph 0 -> 1 -> 2: cross terms only on (0, 1) and (1, 2)."""
    graph = nx.DiGraph([(0, 1), (1, 2)])
    offsets = torch.tensor([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0]], dtype=DT)
    goals = torch.tensor([[3.0, 1.0], [4.0, 1.0], [5.0, 1.0]], dtype=DT)
    net = Network(
        SingleIntegrator(2), n=3, couplings=[Formation(graph, offsets, nodelist=[0, 1, 2], gain=0.7)],
        certificate=QuadraticGoal(goals),
    )
    x = torch.tensor([[[0.1, 0.2], [0.9, -0.3], [2.3, 0.4]]], dtype=DT)
    edges = net.edges(x)
    terms, ref, dF = fd_terms(net, x, edges)
    pairs = [(int(s), int(d)) for s, d in zip(terms.edges.src, terms.edges.dst)]
    assert sorted(pairs) == sorted(graph.edges)
    assert terms.cross_f.shape == (2,) and terms.cross_g.shape == (2, 2)
    assert_matches_fd(terms, ref)
    # the reverse directions: no edge and a zero derivative (the leader ignores its follower)
    assert float(dF[0, 0, 1].abs().max()) < 1e-8 and float(dF[0, 1, 2].abs().max()) < 1e-8
    assert float(dF[0, 1, 0].abs().max()) > 1e-2 and float(dF[0, 2, 1].abs().max()) > 1e-2
    # the agent with no in-neighbour has zero drift
    assert float(terms.fbar[0, 0].abs().max()) == 0.0


def test_fd_helper_can_fail():
    """Guard against a vacuous comparison: a wrong term is caught by the FD reference."""
    gen = torch.Generator().manual_seed(3)
    net = _unicycle_net(2, gen, couplings=[Repulsion(0.3, 5.0)])
    x = torch.randn(1, 2, 3, generator=gen, dtype=DT)
    terms, ref, _ = fd_terms(net, x, net.edges(x))
    terms.cross_g = terms.cross_g * (1 + 1e-4)
    with pytest.raises(AssertionError):
        assert_matches_fd(terms, ref)


def test_two_couplings_on_the_same_pair_add_up():
    """Repulsion + Formation both on 0 <-> 1: one edge per coupling; their cross terms sum to
    the finite-difference derivative of the combined drift."""
    graph = nx.Graph([(0, 1), (1, 2)])
    offsets = torch.tensor([[0.0, 0.0], [0.5, 0.0], [1.0, 0.0]], dtype=DT)
    goals = torch.tensor([[1.0, 1.0], [2.0, 1.0], [3.0, 0.0]], dtype=DT)
    net = Network(
        SingleIntegrator(2), n=3,
        couplings=[Repulsion(0.2, 0.8), Formation(graph, offsets, nodelist=[0, 1, 2], gain=0.4)],
        certificate=QuadraticGoal(goals),
    )
    x = torch.tensor([[[0.0, 0.0], [0.3, 0.2], [1.5, 0.1]]], dtype=DT)
    edges = net.edges(x)
    terms, ref, dF = fd_terms(net, x, edges)
    e = terms.edges
    assert e.num_edges == edges[0].num_edges + edges[1].num_edges == 2 + 4
    # per (dst, src): sum of the couplings' terms vs the FD of the total
    key = e.dst * 3 + e.src
    for name, val in (("cross_f", terms.cross_f), ("cross_g", terms.cross_g)):
        tot = torch.zeros((9, *val.shape[1:]), dtype=DT).index_add(0, key, val)
        want = torch.zeros_like(tot).index_add(0, key, ref[name]) / torch.bincount(key, minlength=9).clamp(min=1).reshape(-1, *[1] * (val.ndim - 1))
        assert_close_scaled(tot, want, name, rel=1e-6)
    for name in ("Lf2V", "LgLfV", "LfLgV", "Lg2V"):
        assert_close_scaled(getattr(terms, name), ref[name], name, rel=1e-6)


# ----------------------------------------------------------------------------- u_N from the drift
def _induced_cases():
    from netalt import CruiseGoal, DoubleIntegrator, LookaheadGoal, Rider
    from netalt.couplings import Drafting

    gen = torch.Generator().manual_seed(5)
    g2 = torch.randn(6, 2, generator=gen, dtype=DT)
    hetero = Network([(SingleIntegrator(2), 3), (Unicycle(0.2), 3)],
                     couplings=[Repulsion(0.2, 0.8), Formation(nx.path_graph(6), torch.zeros(6, 2, dtype=DT),
                                                               nodelist=list(range(6)), gain=0.3)],
                     certificate=QuadraticGoal(g2))
    x_h = torch.cat([torch.rand(2, 6, 2, generator=gen, dtype=DT) * 1.5, torch.randn(2, 6, 1, generator=gen, dtype=DT)], -1)
    x_h[:, :3, 2] = 0.0  # single integrators' padding slot
    dbl = Network(DoubleIntegrator(2), n=5, couplings=[Repulsion(0.1, 0.6)], certificate=LookaheadGoal(g2[:5]))
    x_d = torch.randn(1, 5, 4, generator=gen, dtype=DT) * 0.3
    si = Network(SingleIntegrator(2), n=4, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(g2[:4]))
    far = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [0.0, 3.0], [3.0, 3.0]]], dtype=DT)  # no edge in range
    riders = Network(Rider(), n=3, couplings=[Drafting(0.3, 3.0, mode="all")], certificate=CruiseGoal([11.0, 10.5, 10.0]))
    x_r = torch.tensor([[[0.0, 10.0], [3.0, 10.5], [6.5, 11.0]]], dtype=DT)
    return {"hetero, two induced couplings": (hetero, x_h), "double integrators": (dbl, x_d),
            "induced, no edge now": (si, far), "natural only": (riders, x_r)}


@pytest.mark.parametrize("case", list(_induced_cases()))
def test_terms_induced_is_the_induced_input(case):
    """``LieTerms.induced`` (the filter's ``u_N``, taken from the drift lie_terms evaluates) is
    ``Network.induced_input`` at the same state: the same values, None without an induced
    coupling, zeros when no induced coupling has an edge; and under ``create_graph`` the same
    derivative with respect to the state."""
    net, x = _induced_cases()[case]
    edges = net.edges(x)
    want = net.induced_input(x, edges)
    got = lie_terms(net, x, edges=edges).induced
    if case == "natural only":
        assert want is None and got is None
        return
    if case == "induced, no edge now":
        assert all(e.num_edges == 0 for e in edges) and float(want.abs().max()) == 0.0
    else:
        assert sum(e.num_edges for e in edges) >= 4 and float(want.abs().max()) > 1e-3
    assert got.shape == (x.shape[0], net.n, net.m) and not got.requires_grad
    torch.testing.assert_close(got, want, rtol=1e-14, atol=0.0)
    xg = x.clone().requires_grad_(True)
    gx = lie_terms(net, xg, edges=edges, create_graph=True).induced
    probe = torch.randn(gx.shape, generator=torch.Generator().manual_seed(1), dtype=DT)
    if gx.requires_grad:
        (d_got,) = torch.autograd.grad((gx * probe).sum(), xg)
        (d_want,) = torch.autograd.grad((net.induced_input(xg, edges) * probe).sum(), xg)
        assert float(d_want.abs().max()) > 1e-3
        torch.testing.assert_close(d_got, d_want, rtol=1e-12, atol=1e-14)
    else:
        assert case == "induced, no edge now"
