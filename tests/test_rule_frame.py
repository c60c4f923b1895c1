"""Who carries an edge's drift-only cross term, seen from a moving frame (docs/platoon.md,
"Drift to the receiver"): the riders' dynamics depend on positions only through the gaps, so
the same physical state can be written on the road (``s' = v``) or in a frame moving at speed
``c`` (``s' = v - c``). ``phi2`` and every input's effect are physics and do not change; the
paper's split of ``a_ij`` between source and receiver does: the source's ``L_fj L_fi V_i``
holds ``dR/ds_j * (v_j - c)``. The receiver's accounting gives every rider the same rule in
every frame."""
import pytest
import torch
from hypothesis import given, settings, strategies as st

from netalt import Network, Rider, RuleOptions, lie_terms
from netalt.cclf import phi
from netalt.rule import input_rate, rule_rows
from support import riders

DT = 0.1


class FrameRider(Rider):
    """A rider whose position is measured in a frame moving at ``c`` [m/s]: ``s' = v - c``."""

    def __init__(self, c: float):
        super().__init__()
        self.c = float(c)

    def f(self, x):
        f = super().f(x)
        return torch.stack([f[:, 0] - self.c, f[:, 1]], -1)


def _rows_and_phi(net, x, w, u, u_prev, u_nom, options):
    B, n, _ = x.shape
    t = lie_terms(net, x)
    s1, s2 = net.certificate.gains(B, n)
    rows = rule_rows(t, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=DT, options=options)
    udot = input_rate(u, u_prev=u_prev, u_nom=u_nom, dt=DT, options=options)
    return rows, phi(t, u, udot, s1, s2).phi2


def _case(seed, c):
    road, x, g = riders(seed, 3)
    moving = Network(FrameRider(c), n=road.n, couplings=road.couplings, certificate=road.certificate)
    B, n, _ = x.shape
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 3)
    u, u_prev, u_nom = (4.5 * torch.rand(B, n, 1, generator=g, dtype=torch.float64) for _ in range(3))
    return road, moving, x, w, u, u_prev, u_nom


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), c=st.floats(-12.0, 12.0).filter(lambda c: abs(c) > 0.5))
def test_receiver_rules_are_frame_independent_the_papers_split_is_not(seed, c):
    road, moving, x, w, u, u_prev, u_nom = _case(seed, c)
    rcv, src = RuleOptions(cross_drift="receiver"), RuleOptions()
    r_road, phi_road = _rows_and_phi(road, x, w, u, u_prev, u_nom, rcv)
    r_mov, phi_mov = _rows_and_phi(moving, x, w, u, u_prev, u_nom, rcv)
    s_road, _ = _rows_and_phi(road, x, w, u, u_prev, u_nom, src)
    s_mov, _ = _rows_and_phi(moving, x, w, u, u_prev, u_nom, src)
    # phi2 (the true V'' + gains) is the same physics in both frames
    assert torch.allclose(phi_road, phi_mov, rtol=1e-9, atol=1e-9)
    # the receiver's rows: the same rule for every rider, every input
    for a, b in ((r_road.H, r_mov.H), (r_road.p, r_mov.p), (r_road.s, r_mov.s)):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-8)
    # the paper's rows: the input parts agree, the state parts move with the frame ...
    assert torch.allclose(s_road.p, s_mov.p, rtol=1e-9, atol=1e-8)
    shift = (s_road.s - s_mov.s).abs()
    assert shift.max() > 1e-3 * (1.0 + s_road.s.abs().max())
    # ... by terms that cancel in the team's sum sum_i w_i l_i (Theorem 1's sum is unchanged)
    tot = lambda rows: (w * rows.value(u)).sum(-1)
    assert torch.allclose(tot(s_road), tot(s_mov), rtol=1e-9, atol=1e-7 * float(w.sum(-1).max()))
    assert torch.allclose(tot(s_road), tot(r_road), rtol=1e-9, atol=1e-7 * float(w.sum(-1).max()))


def test_the_papers_state_part_is_the_gap_opening_at_road_speed():
    """Analytic check, two riders (the leader behind, the helper ahead): the paper's state part
    of the helper's rule, ``r L_f1 L_f0 V_0``, holds ``-r e_0 dfbar_0/ds_1 (v_1 - c)``, the gap
    the helper opens at its speed in the frame; between two frames it differs by exactly
    ``-r e_0 dfbar_0/ds_1 (c_b - c_a)`` (``e_0 = v_0* - v_0``)."""
    road, x, g = riders(7, 1)
    x = x[:, :2].clone()
    from netalt import CruiseGoal
    cert = CruiseGoal(road.certificate.speeds[:2], sigma1=0.5, sigma2=0.5)
    two = lambda agent: Network(agent, n=2, couplings=road.couplings, certificate=cert)
    w = torch.tensor([[1e3, 1.0]], dtype=torch.float64)
    z = torch.zeros(1, 2, 1, dtype=torch.float64)
    ca, cb = 3.0, 9.0
    ra, _ = _rows_and_phi(two(FrameRider(ca)), x, w, z, z, z, RuleOptions())
    rb, _ = _rows_and_phi(two(FrameRider(cb)), x, w, z, z, z, RuleOptions())
    # dfbar_0/ds_1 by autograd on the coupled drift
    net = two(Rider())
    xs = x.clone().requires_grad_(True)
    fb = net.drift(xs, net.edges(x))[0, 0, 1]
    (d,) = torch.autograd.grad(fb, xs)
    e0 = float(cert.speeds[0] - x[0, 0, 1])
    expect = -1e3 * e0 * float(d[0, 1, 0]) * (cb - ca)
    assert abs(expect) > 1.0  # the leader's shelter falls off with the gap: a real term
    assert float(ra.s[0, 1] - rb.s[0, 1]) == pytest.approx(expect, rel=1e-9)


def test_own_part_at_the_goal_is_the_squared_acceleration():
    """A rider at its target speed (e_i = 0): every sigma term and the rate term vanish and its
    own part is b_i(u) = (fbar_i,v + g_i u)^2 >= 0, zero where it holds its speed; the edges into
    it add nothing (they carry e_i), so its own phi2 is the same square."""
    from netalt.cclf import b_nodes, scatter_nodes

    road, x, g = riders(11, 2)
    x = x.clone()
    x[..., 1] = road.certificate.speeds  # every rider at its goal
    B, n, _ = x.shape
    t = lie_terms(road, x)
    s1, s2 = road.certificate.gains(B, n)
    u = 4.5 * torch.rand(B, n, 1, generator=g, dtype=torch.float64)
    udot = torch.randn(B, n, 1, generator=g, dtype=torch.float64)
    acc = t.fbar[..., 1] + t.g[..., 1, 0] * u[..., 0]
    b = b_nodes(t, u, udot, s1, s2)
    assert torch.allclose(b, acc**2, rtol=1e-10, atol=1e-12)
    assert (acc.abs() > 1e-3).any()  # not trivially zero
    hold = (-t.fbar[..., 1] / t.g[..., 1, 0]).unsqueeze(-1)
    assert torch.allclose(b_nodes(t, hold, udot, s1, s2), torch.zeros(B, n, dtype=torch.float64), atol=1e-12)
    ph = phi(t, u, udot, s1, s2)
    assert torch.allclose(ph.phi2, acc**2, rtol=1e-10, atol=1e-12)
    assert torch.allclose(scatter_nodes(ph.a, t.edges.dst_flat, B, n), torch.zeros(B, n, dtype=torch.float64), atol=1e-12)
