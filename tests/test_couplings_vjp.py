"""A coupling's closed-form per-edge derivatives (``pair_vjp``) against autograd of ``pair``.

Repulsion writes its derivatives by hand (the opt-in fast path); ``Repulsion(closed_form=False)``
differentiates the same ``pair`` by autograd (the plain reference).  Both must give the same
field, the same first and second derivatives and the same Lie terms, with and without
``create_graph``.
"""
from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from netalt.agents import DoubleIntegrator, SingleIntegrator, Unicycle
from netalt.certificates import LookaheadGoal, QuadraticGoal
from netalt.couplings import Formation, Repulsion, check_pair_vjp
from netalt.couplings.base import coupling_pair
from netalt.network import Network
from netalt.terms import lie_terms

DT = torch.float64
FIELDS = ("V", "LfV", "LgV", "Lf2V", "LgLfV", "LfLgV", "Lg2V", "cross_f", "cross_g", "fbar")


def _rel(a, b):
    return float((a - b).abs().max()) / max(1.0, float(b.abs().max())) if b.numel() else 0.0


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), cutoff=st.sampled_from(["hard", "smooth"]), eps=st.sampled_from([0.0, 0.05]),
       p=st.sampled_from([1, 2, 3]))
def test_repulsion_pair_vjp_matches_autograd(seed, cutoff, eps, p):
    gen = torch.Generator().manual_seed(seed)
    E = 40
    y_dst = torch.randn(E, p, generator=gen, dtype=DT) * 0.3
    y_src = torch.randn(E, p, generator=gen, dtype=DT) * 0.3
    y_src[:3] = y_dst[:3]  # coincident pairs: the masked branch
    x = torch.zeros(E, 1, dtype=DT)
    rep = Repulsion(0.3, 0.5, cutoff=cutoff, eps=eps)
    err = check_pair_vjp(rep, x, x, y_dst, y_src, None, rtol=1e-12)
    assert err <= 1e-12


def test_check_pair_vjp_catches_a_wrong_derivative():
    class Off(Repulsion):
        def pair_vjp(self, saved, edges, grad):
            gx, gs, gy, gys = super().pair_vjp(saved, edges, grad)
            return gx, gs, gy * (1 + 1e-6), gys

    gen = torch.Generator().manual_seed(1)
    y = torch.randn(10, 2, generator=gen, dtype=DT)
    x = torch.zeros(10, 2, dtype=DT)
    with pytest.raises(AssertionError, match="pair_vjp differs from autograd for y_dst"):
        check_pair_vjp(Off(0.3, 0.5), x, x, y, y.flip(0), None)


def test_closed_form_is_used_only_where_asked():
    gen = torch.Generator().manual_seed(2)
    y = torch.randn(6, 2, generator=gen, dtype=DT, requires_grad=True)
    x = torch.zeros(6, 2, dtype=DT)
    fused = coupling_pair(Repulsion(0.3, 0.5), x, x, y, y.flip(0), None)
    plain = coupling_pair(Repulsion(0.3, 0.5, closed_form=False), x, x, y, y.flip(0), None)
    tensor_gamma = coupling_pair(Repulsion(torch.tensor(0.3, dtype=DT)), x, x, y, y.flip(0), None)
    assert type(fused.grad_fn).__name__ == "_PairWithVJPBackward"
    assert type(plain.grad_fn).__name__ != "_PairWithVJPBackward"
    assert type(tensor_gamma.grad_fn).__name__ != "_PairWithVJPBackward"
    assert torch.allclose(fused, plain, rtol=1e-15, atol=0) and torch.allclose(tensor_gamma, plain, rtol=1e-15, atol=0)


def _team(kind: str, closed_form: bool, cutoff: str, gen):
    n = 7
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    rep = Repulsion(0.2, 0.9, cutoff=cutoff, closed_form=closed_form)
    if kind == "single":
        return Network(SingleIntegrator(2), n=n, couplings=[rep], certificate=QuadraticGoal(goals)), 2
    if kind == "double":
        return Network(DoubleIntegrator(2), n=n, couplings=[rep], certificate=LookaheadGoal(goals, tau=0.4)), 4
    import networkx as nx

    form = Formation(nx.path_graph(n), torch.randn(n, 2, generator=gen, dtype=DT), nodelist=list(range(n)), gain=0.5)
    team = [(SingleIntegrator(2), 3), (Unicycle(0.2), 4)]
    return Network(team, couplings=[rep, form], certificate=QuadraticGoal(goals)), 3


@pytest.mark.parametrize("kind", ["single", "double", "mixed"])
@pytest.mark.parametrize("cutoff", ["hard", "smooth"])
def test_lie_terms_closed_form_equal_plain(kind, cutoff):
    gen = torch.Generator().manual_seed(hash((kind, cutoff)) % 1000)
    net_a, d = _team(kind, True, cutoff, gen)
    gen = torch.Generator().manual_seed(hash((kind, cutoff)) % 1000)
    net_b, _ = _team(kind, False, cutoff, gen)
    x = torch.rand(2, net_a.n, d, generator=gen, dtype=DT) * 1.5
    edges = net_a.edges(x)
    assert edges[0].num_edges > 0
    a, b = lie_terms(net_a, x, edges=edges), lie_terms(net_b, x, edges=edges)
    for name in FIELDS:
        assert _rel(getattr(a, name), getattr(b, name)) <= 1e-12, name
    # a wrong coupling derivative would show: the cross terms are not trivially equal
    assert float(a.cross_f.abs().max()) > 1e-3


@pytest.mark.parametrize("cutoff", ["hard", "smooth"])
def test_lie_terms_closed_form_equal_plain_under_create_graph(cutoff):
    """The differentiable path (netalt.diff): d/dx of every term, through pair_vjp's own graph."""
    gen = torch.Generator().manual_seed(7)
    n = 6
    goals = torch.randn(n, 2, generator=gen, dtype=DT)
    x0 = torch.rand(1, n, 2, generator=gen, dtype=DT)
    w = {name: torch.randn(1, generator=gen, dtype=DT) for name in FIELDS}
    grads = []
    for closed in (True, False):
        net = Network(SingleIntegrator(2), n=n, couplings=[Repulsion(0.2, 0.8, cutoff=cutoff, closed_form=closed)],
                      certificate=QuadraticGoal(goals))
        x = x0.clone().requires_grad_(True)
        t = lie_terms(net, x, create_graph=True)
        loss = sum(float(w[k]) * (getattr(t, k) ** 2).sum() for k in FIELDS)
        (gx,) = torch.autograd.grad(loss, x)
        grads.append(gx)
    assert float(grads[1].abs().max()) > 1e-3
    assert _rel(grads[0], grads[1]) <= 1e-12
