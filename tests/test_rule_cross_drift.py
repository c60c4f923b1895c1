"""RuleOptions(cross_drift="receiver"): the drift-only cross term L_fj L_fi V_i carried by its
receiver i instead of inside the source's benefit term (docs/platoon.md, "Drift to the receiver")."""
import networkx as nx
import pytest
import torch
from hypothesis import given, settings, strategies as st

from netalt import Formation, HamiltonFilter, Network, QuadraticGoal, Repulsion, RuleOptions, SingleIntegrator, lie_terms
from netalt.cclf import a_edges, b_nodes, phi
from netalt.rule import input_rate, rule_rows
from support import riders

DT = 0.05


def _single(seed, directed):
    g = torch.Generator().manual_seed(seed)
    n, B = 5, 2
    x = torch.rand(B, n, 2, generator=g, dtype=torch.float64) * 0.8
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 0.5
    if directed:
        G = nx.DiGraph([(0, 1), (1, 2), (2, 3), (3, 4), (0, 4)])
        coupling = Formation(G, goals, nodelist=list(range(n)), gain=1.5)
    else:
        coupling = Repulsion(0.1, 0.6)
    net = Network(SingleIntegrator(), n=n, couplings=[coupling], certificate=QuadraticGoal(goals, sigma1=0.7, sigma2=1.3))
    return net, x, g


def _riders(seed):
    """Four riders in single file, drafting (a directed graph: the wake acts backwards only)."""
    return riders(seed, 2)


def _case(seed, kind):
    net, x, g = _riders(seed) if kind == "riders" else _single(seed, kind == "directed")
    B, n, _ = x.shape
    t = lie_terms(net, x)
    m = t.LgV.shape[-1]
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 3)
    u, u_prev, u_nom = (torch.randn(B, n, m, generator=g, dtype=torch.float64) for _ in range(3))
    return net, x, t, w, u, u_prev, u_nom


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["undirected", "directed", "riders"]),
       order=st.sampled_from(["second", "first"]))
def test_receiver_rows_edge_by_edge_and_the_same_weighted_sum(seed, kind, order):
    """Row by row (in Python, edge by edge): l_i = b_i + sum_{j in N_i^+} L_fj L_fi V_i
    + sum_{j in N_i^-} r_ij L_gi L_fj V_j u_i; and sum_i w_i l_i(u_i) equals the paper's
    accounting and sum_i w_i phi2_i at every u (the rows do differ agent by agent)."""
    net, x, t, w, u, u_prev, u_nom = _case(seed, kind)
    e = t.edges
    assert e.num_edges > 0
    B, n = w.shape
    s1, s2 = net.certificate.gains(B, n)
    src = RuleOptions(order=order)
    rcv = RuleOptions(order=order, cross_drift="receiver")
    rows_s = rule_rows(t, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=DT, options=src)
    rows_r = rule_rows(t, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=DT, options=rcv)
    if order == "second":
        expect = b_nodes(t, u, input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=DT, options=rcv), s1, s2)
    else:
        expect = (t.LgV * u).sum(-1)
    for k in range(e.num_edges):
        bb, j, i = int(e.batch[k]), int(e.src[k]), int(e.dst[k])  # edge j -> i: j's state enters i's dynamics
        expect[bb, i] += t.cross_f[k]
        expect[bb, j] += w[bb, i] / w[bb, j] * (t.cross_g[k] * u[bb, j]).sum()
    torch.testing.assert_close(rows_r.value(u), expect, rtol=1e-12, atol=1e-9)
    tot_s, tot_r = (w * rows_s.value(u)).sum(-1), (w * rows_r.value(u)).sum(-1)
    scale = (w * (rows_s.value(u).abs() + rows_r.value(u).abs())).sum(-1)
    torch.testing.assert_close(tot_r, tot_s, rtol=0, atol=float(1e-12 * scale.max() + 1e-12))
    if order == "second":
        udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=DT, options=rcv)
        total_phi2 = (w * phi(t, u, udot, s1, s2).phi2).sum(-1)
        torch.testing.assert_close(tot_r, total_phi2, rtol=0, atol=float(1e-12 * scale.max() + 1e-12))
    assert not torch.allclose(rows_r.value(u), rows_s.value(u))  # not the same rows renamed


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), kind=st.sampled_from(["undirected", "directed"]))
def test_theorem1_holds_where_every_receiver_rule_holds(seed, kind):
    """The filter with cross_drift="receiver": on every scenario where every agent's rule holds at
    the applied input, sum_i w_i phi2_i <= 0 (phi2 from netalt.cclf, not from the rows)."""
    net, x, g = _single(seed, kind == "directed")
    B, n, _ = x.shape
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 3)
    u_prev = torch.randn(B, n, 2, generator=g, dtype=torch.float64) * 0.1
    filt = HamiltonFilter(net, weights=w, dt=DT, rule=RuleOptions(cross_drift="receiver"))
    out = filt(x, u_prev)
    s1, s2 = net.certificate.gains(B, n)
    total = (w * phi(out.terms, out.u, out.udot, s1, s2).phi2).sum(-1)
    lhs = out.rows.value(out.u)
    holds = (lhs <= 1e-9 * (1 + lhs.abs())).all(-1)
    tol = 1e-8 * (1 + (w * lhs.abs()).sum(-1))
    assert torch.all(~holds | (total <= tol))


def test_receiver_makes_the_platoon_helpers_rules_feasible():
    """At the wheel-holding platoon's start (w_L/w_h = 1e3) the paper's accounting leaves no power in
    [0, 4.5] W/kg that meets helper 1's rule (the state part r L_f1 L_f0 V_0 is far beyond what its
    slope offsets); with the drift term at the receiver the same helper's rule is met."""
    net, _, _ = _riders(0)
    x = torch.tensor([[[0.0, 10.5], [2.3, 10.5], [4.6, 10.5], [6.9, 10.5]]], dtype=torch.float64)
    t = lie_terms(net, x)
    w = torch.tensor([[1e3, 1.0, 1.0, 1.0]], dtype=torch.float64)
    s1, s2 = net.certificate.gains(1, 4)
    u_prev = torch.full((1, 4, 1), 1.3, dtype=torch.float64)
    grid = torch.linspace(0, 4.5, 451, dtype=torch.float64)
    least = {}
    for mode in ("source", "receiver"):
        rows = rule_rows(t, w, s1, s2, u_prev=u_prev, u_nom=u_prev, dt=0.1, options=RuleOptions(cross_drift=mode))
        vals = torch.stack([rows.value(u_prev * 0 + c) for c in grid])  # (451, 1, 4)
        least[mode] = vals.amin(0)[0]
    assert least["source"][1] > 1.0 and least["receiver"][1] < 0.0


def test_cross_drift_validation():
    with pytest.raises(ValueError, match="cross_drift"):
        RuleOptions(cross_drift="sender")
    with pytest.raises(ValueError, match="accounting='out'"):
        RuleOptions(cross_drift="receiver", accounting="in_out")
