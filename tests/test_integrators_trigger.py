"""The rk4 guard's trigger measures the stages' disagreement where it matters: in the output,
whose distance to the nearest agent it is compared with. A unicycle's heading rate (rad/s,
``v / l`` of its look-ahead point's velocity) varies fast near a neighbour; compared with a
distance as if it were one, it redid a third of the benchmark's 512 unicycles at every step."""
import math

import torch

from netalt import Network, QuadraticGoal, Repulsion, Unicycle
from netalt import integrators
from netalt.integrators import dopri5, rk4

f64 = torch.float64


def _unicycles(n, seed):
    """``n`` unicycles spread at about three neighbours each, random headings and held inputs
    (speeds of a few units, as the filter commands near neighbours)."""
    g = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 3.0)
    x = torch.cat([torch.rand(n, 2, generator=g, dtype=f64) * side,
                   2 * math.pi * torch.rand(n, 1, generator=g, dtype=f64)], -1)[None]
    net = Network(Unicycle(0.1), n=n, couplings=[Repulsion(0.1, 0.5)],
                  certificate=QuadraticGoal(torch.zeros(n, 2, dtype=f64)))
    return net, x, 3 * torch.randn(1, n, 2, generator=g, dtype=f64)


def _stages(net, x, u, dt):
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    return (k1, k2, k3, k4), x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def test_trusted_unicycle_steps_are_accurate_and_the_heading_alone_no_longer_triggers():
    """On dense unicycle teams: every agent the guard trusts has a classical step within 1 % of
    its gap to the nearest agent of an accurate solution (dopri5 at 1e-9), including the agents
    the state-entry trigger flagged only for their heading's rate; those exist, and the guard
    now redoes fewer agents than that trigger did."""
    dt, flagged_before, flagged_now = 0.01, 0, 0
    for seed in (0, 1):
        net, x, u = _unicycles(64, seed)
        ks, classical = _stages(net, x, u, dt)
        near = integrators._nearest_neighbour(net, x)
        # the former trigger: the state entries' spread against their size and, times dt, the gap
        k = torch.stack(ks)
        spread, size = (k.amax(0) - k.amin(0)).amax(-1), k.abs().amax(0).amax(-1)
        old = ~((spread <= 0.5 * size) | (dt * spread <= 0.1 * near))
        bad = integrators._troubled(net, ks, x, dt, net.edges(x))
        bad = torch.zeros_like(old) if bad is None else bad
        exact = dopri5(net, x, u, dt)
        err = (net.output(classical) - net.output(exact)).norm(dim=-1)
        assert bool((err[~bad] <= 0.01 * near[~bad]).all()), float((err / near)[~bad].max())
        assert bool((old | ~bad).all())  # nothing is flagged that the former trigger trusted
        flagged_before, flagged_now = flagged_before + int(old.sum()), flagged_now + int(bad.sum())
    assert flagged_now < flagged_before / 2, (flagged_now, flagged_before)


def test_near_coincident_unicycles_are_still_redone():
    """Two unicycles whose look-ahead points are 1e-9 apart, at rest: the guard redoes the
    pair, which separates by the field's exact amount (the look-ahead points move like single
    integrators, ``r^2 = r0^2 + 4 gamma t``, at any heading)."""
    l, dt, gamma = 0.1, 0.01, 0.1
    for th in ((0.3, 2.0), (0.0, math.pi / 2)):
        net = Network(Unicycle(l), n=2, couplings=[Repulsion(gamma, 0.5)],
                      certificate=QuadraticGoal(torch.zeros(2, 2, dtype=f64)))
        heading = torch.tensor(th, dtype=f64)
        y = torch.tensor([[0.0, 0.0], [1e-9, 0.0]], dtype=f64)
        x = torch.cat([y - l * torch.stack([heading.cos(), heading.sin()], -1), heading[:, None]], -1)[None]
        u = torch.zeros(1, 2, 2, dtype=f64)
        ks, classical = _stages(net, x, u, dt)
        bad = integrators._troubled(net, ks, x, dt, net.edges(x))
        assert bad is not None and bool(bad.all())
        yc = net.output(classical)[0]
        assert float((yc[0] - yc[1]).norm()) > 1.0  # what the guard is for: the classical step jumps
        yn = net.output(rk4(net, x, u, dt))[0]
        r = float((yn[0] - yn[1]).norm())
        assert abs(r - math.sqrt(1e-18 + 4 * gamma * dt)) <= 1e-3 * r, r


def test_guard_errors_are_measured_by_how_far_they_move_the_output():
    """The substeps' error scale per state entry is the gap over the output's sensitivity to
    it: a unicycle's heading (look-ahead l) gets gap / l, positions the gap, and a double
    integrator's velocity, which moves the output only through the position, the gap."""
    from netalt import DoubleIntegrator

    l = 0.1
    net, x, u = _unicycles(16, 3)
    sens = integrators._output_sensitivity(net, x)
    torch.testing.assert_close(sens, torch.tensor([1.0, 1.0, l], dtype=f64).expand_as(x), rtol=1e-15, atol=0)
    field = integrators._Field(net, u)
    near = integrators._nearest_neighbour(net, x)
    expect = torch.minimum(1 + x.abs(), near.unsqueeze(-1) / torch.tensor([1.0, 1.0, l], dtype=f64))
    torch.testing.assert_close(field.scale(x), expect, rtol=1e-15, atol=0)
    dnet = Network(DoubleIntegrator(), n=3, couplings=[Repulsion(0.1, 0.5)],
                   certificate=QuadraticGoal(torch.zeros(3, 2, dtype=f64)))
    xd = torch.randn(1, 3, 4, generator=torch.Generator().manual_seed(0), dtype=f64)
    assert torch.equal(integrators._output_sensitivity(dnet, xd), torch.ones_like(xd))
