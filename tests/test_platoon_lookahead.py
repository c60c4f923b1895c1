"""Look-ahead benefit terms with the others' inputs not held: netalt.lookahead.LineFollowing."""
import pytest
import torch

from netalt import CruiseGoal, Drafting, HamiltonFilter, Network, Rider, lie_terms
from netalt.lookahead import LineFollowing, horizon_cross_g


def _line():
    """Four riders in single file near 10.5 m/s, the leader (0) at the back wanting 11.16 m/s."""
    net = Network(Rider(), n=4, couplings=[Drafting(0.30, 3.0, range=10.0, mode="all", guard_gap=0.3)],
                  certificate=CruiseGoal([11.16, 10.5, 10.5, 10.5], sigma1=0.5, sigma2=0.5))
    x = torch.tensor([[[0.0, 10.5], [2.6, 10.5], [4.9, 10.5], [7.2, 10.5]]], dtype=torch.float64)
    u = torch.tensor([[[3.0], [1.4], [1.4], [1.4]]], dtype=torch.float64)
    return net, x, u


def test_policy_is_zero_at_the_start_and_follows_the_one_ahead():
    net, x, _ = _line()
    pol = LineFollowing(kp=1.0, kd=2.0)
    u0 = torch.full((1, 4, 1), 1.5, dtype=torch.float64)
    torch.testing.assert_close(pol(net, x, x, u0), u0)
    idx, has = pol.ahead(x)
    assert idx[0, :3].tolist() == [1, 2, 3] and has[0].tolist() == [True, True, True, False]
    z = x.clone()
    z[0, 3, 0] += 0.5  # the front rider 0.5 m further: rider 2 closes with kp * 0.5 m/s^2
    extra = pol(net, z, x, u0)[0, :, 0] - 1.5
    gv = float(net.g(z)[0, 2, 1, 0])
    assert abs(float(extra[2]) - 0.5 / gv) < 1e-12 and float(extra[3]) == 0.0 and float(extra[1]) == 0.0
    capped = LineFollowing(kp=1.0, kd=2.0, lower=0.0, upper=[[3.0], [4.5], [1.6], [4.5]])(net, z, x, u0)[0, :, 0]
    assert float(capped[2]) == 1.6 and float(capped[3]) == 1.5  # an agent at its limit cannot follow


def test_line_following_gives_the_front_rider_the_lines_effect():
    """Inputs held (the option's default): over 3 s the front rider's effect on the leader is its
    wake over three wheels, tiny; with the line following, the front moves the whole line and its
    effect is the largest, while a push by a rider inside the line is taken back by its own
    gap keeping (it runs into the wheel ahead)."""
    net, x, u = _line()
    edges = net.edges(x)
    t = lie_terms(net, x, edges=edges)
    e = t.edges
    to_leader = {int(s): k for k, s in enumerate(e.src.tolist()) if int(e.dst[k]) == 0}
    held = horizon_cross_g(net, x, u, edges, t, horizon=3.0, substeps=30)[:, 0]
    line = horizon_cross_g(net, x, u, edges, t, horizon=3.0, substeps=30, policy=LineFollowing())[:, 0]
    front, inside = line[to_leader[3]], line[to_leader[2]]
    assert front < 0 and abs(front) > 50 * abs(held[to_leader[3]])
    assert abs(inside) < 0.2 * abs(front)
    # its size is the leader's error times how much faster the line rides after T:
    # dV_0/du_3 ~ -e_0 dv_0(T)/du_3 ~ -e_0 g_3 T (drag neglected), scaled by 2 / T^2
    e0 = 11.16 - 10.5
    g3 = float(net.g(x)[0, 3, 1, 0])
    estimate = (2 / 3.0**2) * e0 * g3 * 3.0
    assert 0.5 * estimate <= abs(front) <= 2 * estimate


def test_filter_options_validated():
    net, _, _ = _line()
    with pytest.raises(ValueError, match="horizon_policy"):
        HamiltonFilter(net, weights=[1.0] * 4, dt=0.1, horizon=2.0, horizon_policy="line")
    with pytest.raises(ValueError, match="horizon_substeps"):
        HamiltonFilter(net, weights=[1.0] * 4, dt=0.1, horizon=2.0, horizon_substeps=0)
    with pytest.raises(ValueError, match="kp"):
        LineFollowing(kp=0.0)
