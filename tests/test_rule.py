"""Hamilton's rule rows, the first-order rule, nominal controllers and Theorem 1 algebra."""
import math

import networkx as nx
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from netalt import (Formation, HamiltonFilter, InputBounds, MinNormCLF, Network, QuadraticGoal,
                    Repulsion, RuleOptions, SingleIntegrator, Unicycle, lie_terms)
from netalt.cclf import a_edges, b_nodes, phi
from netalt.rule import input_rate, rule_rows

DT = 0.01


def _config(seed, n=6, B=2, spread=1.2):
    g = torch.Generator().manual_seed(seed)
    while True:
        x = torch.rand(B, n, 2, generator=g, dtype=torch.float64) * spread
        d = torch.cdist(x, x) + torch.eye(n, dtype=torch.float64) * 10
        if d.min() > 0.05:
            break
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 0.5
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 3)
    u_prev = torch.randn(B, n, 2, generator=g, dtype=torch.float64)
    u = torch.randn(B, n, 2, generator=g, dtype=torch.float64)
    return x, goals, w, u_prev, u


def _net(goals, coupling=None, agent=None):
    n = goals.shape[0]
    return Network(agent or SingleIntegrator(), n=n, couplings=[coupling or Repulsion(0.1, 0.6)],
                   certificate=QuadraticGoal(goals, sigma1=0.7, sigma2=1.3))


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), rate=st.sampled_from(["backward", "nominal"]))
def test_rule_rows_equal_b_plus_weighted_effects(seed, rate):
    """rows.value(u) == b_i(u_i, u_i') + sum_{j in N_i^-} (w_j/w_i) a_ji(u_i), edge by edge in Python."""
    x, goals, w, u_prev, u = _config(seed)
    net = _net(goals)
    t = lie_terms(net, x)
    assert t.edges.num_edges > 0
    B, n = w.shape
    s1, s2 = net.certificate.gains(B, n)
    u_nom = torch.randn_like(u)
    opts = RuleOptions(rate=rate)
    rows = rule_rows(t, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=DT, options=opts)
    udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=DT, options=opts)
    b = b_nodes(t, u, udot, s1, s2)
    a = a_edges(t, u)
    expect = b.clone()
    e = t.edges
    for k in range(e.num_edges):
        bb, i, j = int(e.batch[k]), int(e.src[k]), int(e.dst[k])
        expect[bb, i] += w[bb, j] / w[bb, i] * a[k]
    torch.testing.assert_close(rows.value(u), expect, rtol=1e-12, atol=1e-9)


def test_first_order_rule_matches_paper_two_agent_formula():
    """eq:alt_cond_example: ((x_i*-x_i)^T + dQ_j/dx_i) u_i >= -dQ_j/dx_i u_Ni, with r_ij = 1."""
    x = torch.tensor([[[-0.2, 0.01], [0.15, -0.02]]], dtype=torch.float64)
    goals = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=torch.float64)
    gamma = 0.1
    net = _net(goals, Repulsion(gamma, 0.5))
    t = lie_terms(net, x)
    w = torch.ones(1, 2, dtype=torch.float64)
    s1, s2 = net.certificate.gains(1, 2)
    rows = rule_rows(t, w, s1, s2, u_prev=torch.zeros(1, 2, 2), u_nom=torch.zeros(1, 2, 2), dt=DT,
                     options=RuleOptions(order="first"))
    xi, xj = x[0, 0], x[0, 1]

    def Qj(xi_):
        z = xj - xi_
        return gamma * torch.dot(goals[1] - xj, z / torch.dot(z, z))

    dQ = torch.autograd.functional.jacobian(Qj, xi)
    z = xi - xj
    u_N = gamma * z / torch.dot(z, z)
    # paper: (e_i + dQ) u >= -dQ u_N   <=>   -(e_i + dQ) u - dQ u_N <= 0
    torch.testing.assert_close(rows.p[0, 0], -((goals[0] - xi) + dQ), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(rows.s[0, 0], -torch.dot(dQ, u_N), rtol=1e-12, atol=1e-12)
    assert torch.all(rows.H == 0)


def test_min_norm_clf_meets_clf_condition():
    x, goals, w, _, _ = _config(3)
    net = _net(goals)
    t = lie_terms(net, x)
    u = MinNormCLF()(net, x, t, 0.0)
    s1, _ = net.certificate.gains(*w.shape)
    lhs = t.LfV + (t.LgV * u).sum(-1) + s1 * t.V
    assert torch.all(lhs <= 1e-10)
    need = t.LfV + s1 * t.V > 0
    torch.testing.assert_close(lhs[need], torch.zeros_like(lhs[need]), atol=1e-10, rtol=0)


def _theorem1_gap(net, x, w, u_prev, rule=RuleOptions()):
    filt = HamiltonFilter(net, weights=w, dt=DT, rule=rule)
    out = filt(x, u_prev)
    B, n = w.shape
    s1, s2 = net.certificate.gains(B, n)
    parts = phi(out.terms, out.u, out.udot, s1, s2)
    lhs = out.rows.value(out.u)
    feasible = out.qp.feasible.reshape(B, n).all(-1)
    total = (w * parts.phi2).sum(-1)
    slack = (w * lhs.clamp(min=0)).sum(-1)
    return total, slack, feasible, out


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_theorem1_on_undirected_repulsion(seed):
    x, goals, w, u_prev, _ = _config(seed, spread=0.8)
    net = _net(goals)
    total, slack, feasible, _ = _theorem1_gap(net, x, w, u_prev)
    scale = 1e-9 * (1 + w.sum(-1) * 1e4)
    assert torch.all(~feasible | (total <= slack + scale))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_weighted_sum_bounded_on_directed_chain_with_out_accounting(seed):
    """The telescoping of Theorem 1 relabelled edge by edge needs no symmetry (docs/theory.md)."""
    x, goals, w, u_prev, _ = _config(seed, n=5)
    G = nx.DiGraph([(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)])
    net = _net(goals, Formation(G, goals, nodelist=list(range(5)), gain=1.5))
    total, slack, feasible, out = _theorem1_gap(net, x, w, u_prev)
    assert out.terms.edges.num_edges == 2 * 5
    assert torch.all(~feasible | (total <= slack + 1e-9 * (1 + w.sum(-1) * 1e4)))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_in_out_accounting_bound(seed):
    """With in-neighbour accounting the rules sum to  sum w phi2 <= slack - sum_e w_src a_e(u_prev)."""
    x, goals, w, u_prev, _ = _config(seed, n=5)
    G = nx.DiGraph([(0, 1), (1, 2), (2, 3), (3, 4)])
    net = _net(goals, Formation(G, goals, nodelist=list(range(5)), gain=1.5))
    total, slack, feasible, out = _theorem1_gap(net, x, w, u_prev, RuleOptions(accounting="in_out"))
    e = out.terms.edges
    a_prev = a_edges(out.terms, u_prev)
    extra = torch.zeros_like(total).index_add(0, e.batch, w[e.batch, e.src] * a_prev)
    assert torch.all(~feasible | (total <= slack - extra + 1e-9 * (1 + w.sum(-1) * 1e4)))


def test_baseline_applies_nominal_within_bounds():
    x, goals, w, u_prev, _ = _config(5)
    net = _net(goals)
    filt = HamiltonFilter(net, weights=w, dt=DT, rule=RuleOptions(enabled=False), bounds=InputBounds("norm", radius=0.3),
                          bounds_on="input")
    out = filt(x, u_prev)
    assert out.qp is None
    nrm = out.u_nom.norm(dim=-1, keepdim=True)
    torch.testing.assert_close(out.u, out.u_nom * torch.clamp(0.3 / nrm, max=1.0))
    # Default: the total command u + u_N is the nominal total, clipped to the ball.
    filt = HamiltonFilter(net, weights=w, dt=DT, rule=RuleOptions(enabled=False), bounds=InputBounds("norm", radius=0.3))
    out = filt(x, u_prev)
    tot = out.u_nom + net.induced_input(x, out.edges)
    torch.testing.assert_close(out.command, tot * torch.clamp(0.3 / tot.norm(dim=-1, keepdim=True), max=1.0))


def test_rule_holds_at_applied_input_for_unicycles():
    """Unicycles: H = sym(L_g^2 V) is not a multiple of I; 'auto' is the exact solver (interior
    point), which takes it."""
    g = torch.Generator().manual_seed(1)
    n = 4
    x = torch.cat([torch.rand(1, n, 2, generator=g, dtype=torch.float64) * 0.6,
                   torch.rand(1, n, 1, generator=g, dtype=torch.float64) * 6], -1)
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2
    net = Network(Unicycle(0.2), n=n, couplings=[Repulsion(0.1, 0.6)], certificate=QuadraticGoal(goals))
    out = HamiltonFilter(net, weights=[1.0, 2.0, 3.0, 4.0], dt=DT)(x, torch.zeros(1, n, 2, dtype=torch.float64))
    lhs = out.rows.value(out.u)
    feas = out.qp.feasible.reshape(1, n)
    assert torch.all(~feas | (lhs <= 1e-7))
    assert bool((out.qp.solver == 0).all())


def test_rule_options_validation_suggests():
    with pytest.raises(ValueError, match="rule.rate.*did you mean 'backward'"):
        RuleOptions(rate="backwards")
