"""HamiltonFilter(objective="inclusive"): every agent applies argmin_{u in U} of its rule's left side."""
import pytest
import torch
from hypothesis import given, settings, strategies as st

from netalt import HamiltonFilter, InputBounds
from netalt.cclf import phi
from support import riders

DT = 0.1


def _riders(seed):
    net, x, g = riders(seed, 3)
    B, n = 3, 4
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 3)
    u_prev = torch.rand(B, n, 1, generator=g, dtype=torch.float64) * 4.5
    return net, x, w, u_prev, g


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_inclusive_inputs_minimise_each_rule_and_the_weighted_phi2_sum(seed):
    """Against a grid over U = [0, 4.5]: each agent's applied input gives its rule's least value
    (to the grid's resolution), and sum_i w_i phi2_i (from netalt.cclf) is no larger than at the
    tracking filter's inputs or at any grid input applied by all agents."""
    net, x, w, u_prev, g = _riders(seed)
    bounds = InputBounds(kind="box", lower=0.0, upper=4.5)
    inc = HamiltonFilter(net, weights=w, dt=DT, bounds=bounds, objective="inclusive")(x, u_prev)
    trk = HamiltonFilter(net, weights=w, dt=DT, bounds=bounds)(x, u_prev)
    assert torch.all(inc.u >= -1e-12) and torch.all(inc.u <= 4.5 + 1e-12)
    grid = torch.linspace(0.0, 4.5, 901, dtype=torch.float64)
    vals = torch.stack([inc.rows.value(torch.full_like(inc.u, float(c))) for c in grid])  # (G, B, n)
    least = vals.amin(0)
    got = inc.rows.value(inc.u)
    assert torch.all(got <= least + 1e-9 * (1 + least.abs()))
    B, n = w.shape
    s1, s2 = net.certificate.gains(B, n)

    def total(out):
        return (w * phi(out.terms, out.u, out.udot, s1, s2).phi2).sum(-1)

    t_inc, t_trk = total(inc), total(trk)
    assert torch.all(t_inc <= t_trk + 1e-9 * (1 + t_trk.abs()))
    uniform = (w * vals).sum(-1)  # sum_i w_i l_i = sum_i w_i phi2_i at a common input
    assert torch.all(t_inc <= uniform.amin(0) + 1e-9 * (1 + uniform.abs().amin(0)))


def test_inclusive_differs_from_tracking_where_the_rule_is_feasible_at_the_nominal():
    """Tracking keeps a nominal input that meets the rule; the inclusive input does not stop there."""
    net, x, w, u_prev, _ = _riders(1)
    bounds = InputBounds(kind="box", lower=0.0, upper=4.5)
    inc = HamiltonFilter(net, weights=w, dt=DT, bounds=bounds, objective="inclusive")(x, u_prev)
    trk = HamiltonFilter(net, weights=w, dt=DT, bounds=bounds)(x, u_prev)
    met = trk.rows.value(trk.u_nom.clamp(0.0, 4.5)) < -1e-6
    assert bool(met.any())
    assert torch.allclose(trk.u[met], trk.u_nom.clamp(0.0, 4.5)[met])
    lower, kept = inc.rows.value(inc.u)[met], trk.rows.value(trk.u)[met]
    assert bool((lower <= kept + 1e-12).all()) and int((lower < kept - 1e-3).sum()) >= 3


def test_objective_validated():
    net, _, w, _, _ = _riders(0)
    with pytest.raises(ValueError, match="inclusive"):
        HamiltonFilter(net, weights=w, dt=DT, objective="inclusiv")
