"""The sampled-data margin of the barrier rows (netalt.barriers.sampled), checked against the exact
arc of a unicycle under a held input."""
import math

import numpy as np
import pytest
import torch

from netalt import DoubleIntegrator, Network, QuadraticGoal, Repulsion, SingleIntegrator, Unicycle
from netalt.barriers import PairwiseDistance, barrier_terms
from netalt.barriers.sampled import held_deviation, with_held_margin
from netalt.terms import lie_terms

F64 = torch.float64


def _arc(x, u, l, dt):
    """Look-ahead point of unicycles ``x: (n, 3)`` after ``u = (v, omega): (n, 2)`` held over ``dt``
    (the closed-form arc of radius ``v / omega``). ``-> (n, 2)``."""
    px, py, th = x[:, 0], x[:, 1], x[:, 2]
    v, w = u[:, 0], u[:, 1]
    th1 = th + w * dt
    turn = np.abs(w) > 1e-12
    ws = np.where(turn, w, 1.0)
    qx = np.where(turn, px + v / ws * (np.sin(th1) - np.sin(th)), px + v * dt * np.cos(th))
    qy = np.where(turn, py - v / ws * (np.cos(th1) - np.cos(th)), py + v * dt * np.sin(th))
    return np.stack([qx + l * np.cos(th1), qy + l * np.sin(th1)], -1)


def _uni_net(n, l, goals=None):
    goals = torch.zeros(n, 2, dtype=F64) if goals is None else goals
    return Network(Unicycle(l), n=n, certificate=QuadraticGoal(goals))


def test_held_deviation_is_the_unicycle_closed_form_and_zero_for_single_integrators():
    """For a unicycle under (v, omega) held, y'' = omega J y' and the deviation bound is
    s |omega| dt^2 / 2 with s = |(v, l omega)|; the exact arc ends within it, and within 1 %
    for small turns. Single integrators: exactly 0; double integrators: |u| dt^2 / 2."""
    rng = np.random.default_rng(3)
    l, dt, n = 0.2, 0.05, 64
    x = np.concatenate([rng.uniform(-1, 1, (n, 2)), rng.uniform(-math.pi, math.pi, (n, 1))], -1)
    u = np.stack([rng.uniform(-3, 3, n), 10 ** rng.uniform(-2, 1.5, n) * rng.choice([-1, 1], n)], -1)
    dev = held_deviation(_uni_net(n, l), torch.as_tensor(x)[None], torch.as_tensor(u)[None], dt)[0].numpy()
    s = np.hypot(u[:, 0], l * u[:, 1])
    np.testing.assert_allclose(dev, s * np.abs(u[:, 1]) * dt**2 / 2, rtol=1e-12, atol=0)
    y0 = x[:, :2] + l * np.stack([np.cos(x[:, 2]), np.sin(x[:, 2])], -1)
    ydot = np.stack([np.cos(x[:, 2]) * u[:, 0] - l * np.sin(x[:, 2]) * u[:, 1],
                     np.sin(x[:, 2]) * u[:, 0] + l * np.cos(x[:, 2]) * u[:, 1]], -1)
    off = np.linalg.norm(_arc(x, u, l, dt) - y0 - dt * ydot, axis=-1)
    assert (off <= dev * (1 + 1e-9) + 1e-15).all()
    small = np.abs(u[:, 1]) * dt < 0.05
    assert small.sum() > 5 and (off[small] >= 0.99 * dev[small]).all()
    si = Network(SingleIntegrator(), n=3, certificate=QuadraticGoal(torch.zeros(3, 2, dtype=F64)))
    z = torch.randn(2, 3, 2, dtype=F64)
    assert (held_deviation(si, z, torch.randn(2, 3, 2, dtype=F64), dt) == 0).all()
    di = Network(DoubleIntegrator(), n=3, certificate=QuadraticGoal(torch.zeros(3, 2, dtype=F64)))
    ud = torch.randn(2, 3, 2, dtype=F64)
    torch.testing.assert_close(held_deviation(di, torch.randn(2, 3, 4, dtype=F64), ud, dt),
                               ud.norm(dim=-1) * dt**2 / 2, rtol=1e-12, atol=0)


def _pair_case(rng, l, D):
    """Two unicycles whose look-ahead points are 1.0-1.3 D apart, random headings."""
    ya = rng.uniform(-1, 1, 2)
    ang = rng.uniform(-math.pi, math.pi)
    yb = ya + D * rng.uniform(1.0, 1.3) * np.array([math.cos(ang), math.sin(ang)])
    th = rng.uniform(-math.pi, math.pi, 2)
    x = np.zeros((2, 3))
    for i, y in enumerate((ya, yb)):
        x[i] = [y[0] - l * math.cos(th[i]), y[1] - l * math.sin(th[i]), th[i]]
    return x


def test_margined_row_keeps_h_at_the_next_sample_under_a_held_turn():
    """The discrete-time CBF condition h(dt) >= (1 - alpha1 dt) h on the exact arcs of two
    unicycles, for random held commands that meet the centralized pairwise row: with the margin it
    holds wherever the row does (to the neglected third-order term); without it, the row alone
    lets it fail (the look-ahead turn the relative-degree-one row does not see)."""
    rng = np.random.default_rng(11)
    l, D, a1, dt = 0.15, 0.3, 4.0, 0.05
    bar = PairwiseDistance(D, alpha1=a1)
    net = _uni_net(2, l)
    broke_without, held_with = 0, 0
    for _ in range(400):
        x = _pair_case(rng, l, D)
        u = np.stack([rng.uniform(-2, 2, 2), rng.uniform(-40, 40, 2)], -1)
        X, U = torch.as_tensor(x)[None], torch.as_tensor(u)[None]
        edges = net.edges(X)
        T = lie_terms(net, X, edges=edges)
        t = barrier_terms(net, bar, X, edges=edges, fbar=T.fbar, g=T.g)
        dev = held_deviation(net, X, U, dt)
        (tm,) = with_held_margin([t], dev, dt)
        row = float(t.value(U)[0])
        row_m = float(tm.value(U)[0])
        h0 = float(t.h[0])
        y1 = _arc(x, u, l, dt)
        h1 = float(((y1[0] - y1[1]) ** 2).sum() - D**2)
        want = (1 - a1 * dt) * h0
        if row >= 0 and h1 < want - 1e-12:
            broke_without += 1
        if row_m >= 0:
            # neglected: the change of dh/dy over the step times the deviation, 2 dt |e'| (delta_a + delta_b)
            edot = float(np.linalg.norm(T.g[0, 0, :2] @ U[0, 0] - T.g[0, 1, :2] @ U[0, 1]))
            speeds = np.hypot(u[:, 0], l * u[:, 1])
            slack = 2 * dt * (edot + speeds.sum()) * float(dev.sum()) + 1e-12
            assert h1 >= want - slack, (h1, want, slack)
            held_with += 1
    assert held_with > 30 and broke_without > 10


def test_rows_of_single_and_double_integrators_are_unchanged():
    """The margin is 0 for single integrators (y'' = 0 under a held input, couplings included in
    the rows as before) and for every constraint of relative degree two (double integrators),
    whose held deviation |u| dt^2 / 2 is not 0: d is the same bit for bit."""
    torch.manual_seed(0)
    bar = PairwiseDistance(0.3, alpha1=2.0, alpha2=3.0)
    si = Network(SingleIntegrator(), n=4, couplings=[Repulsion(0.1, 0.5)],
                 certificate=QuadraticGoal(torch.zeros(4, 2, dtype=F64)))
    di = Network(DoubleIntegrator(), n=4, certificate=QuadraticGoal(torch.zeros(4, 2, dtype=F64)))
    for net, d in ((si, 2), (di, 4)):
        x = torch.randn(3, 4, d, dtype=F64)
        u = torch.randn(3, 4, 2, dtype=F64)
        edges = net.edges(x)
        T = lie_terms(net, x, edges=edges)
        t = barrier_terms(net, bar, x, edges=edges, fbar=T.fbar, g=T.g)
        dev = held_deviation(net, x, u, 0.05)
        (tm,) = with_held_margin([t], dev, 0.05)
        assert torch.equal(tm.d, t.d) and (tm.margin == 0).all()
        assert (dev == 0).all() if net is si else ((dev > 0).all() and (t.degree == 2).all())


@pytest.mark.parametrize("heading, command", [(0.0, (1.0, 1e160)), (0.3, (1e160, 1e160))], ids=["inf", "nan"])
def test_a_deviation_that_overflows_gives_a_finite_row_no_input_meets(heading, command):
    """A held turn of omega = 1e160: its deviation overflows to inf ("inf"), or, with v = 1e160
    at a heading of 0.3 rad, y'' to inf - inf = NaN ("nan", taken as inf). The margin is capped,
    the row stays finite and the agent keeps its authority over it (the constraint is not
    dropped as uncontrollable); enforced within |u| <= 2, the row is reported violated and the
    input is finite, in U. Before: inf dropped the constraint as uncontrollable; the NaN margin
    dropped its rows silently and let the input 1e160 through unconstrained."""
    from netalt.barriers import barrier_rows, enforce
    from netalt.barriers.sampled import MARGIN_MAX
    from netalt.qp import InputBounds

    net = _uni_net(2, 0.1)
    bar = PairwiseDistance(0.3)
    x = torch.tensor([[[0.0, 0.0, heading], [0.5, 0.0, 1.0]]], dtype=F64)
    u = torch.tensor([[list(command), [0.0, 0.0]]], dtype=F64)
    edges = net.edges(x)
    T = lie_terms(net, x, edges=edges)
    t = barrier_terms(net, bar, x, edges=edges, fbar=T.fbar, g=T.g)
    dev = held_deviation(net, x, u, 0.05)
    assert math.isinf(float(dev[0, 0])) and float(dev[0, 1]) == 0.0
    (tm,) = with_held_margin([t], dev, 0.05)
    assert float(tm.margin[0]) == MARGIN_MAX * (1 + abs(float(t.d[0]))) and math.isfinite(float(tm.d[0]))
    rows = barrier_rows([tm], [bar], torch.ones(1, 2, dtype=F64), net.input_mask(), u)
    assert rows.uncontrollable == 0 and int(rows.real.sum()) == 2 and torch.isfinite(rows.b).all()
    v, out = enforce([tm], rows, u, torch.zeros_like(u), None, bounds=InputBounds("norm", radius=2.0), solver="auto",
                     mask=net.input_mask())
    assert torch.isfinite(v).all() and float(v.abs().max()) <= 2.0 * (1 + 1e-12) and bool(out.violated.any())
