"""The capability ``m_i = min_{u in U} l_i(u)`` of a rule with an indefinite H (unicycles, the
README's state-dependent agent) is that of the rule as given, which the filter's QP solves
exactly (netalt/qp/_gtrs.py); before, it was the convexified rule's, which is higher: the
Theorem-1 monitor counted as infeasible rules that the QP met."""
import pytest
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, Unicycle, simulate
from netalt.capability import capability
from netalt.qp import solve
from netalt.rule import RuleRows

F64 = torch.float64
BOUNDS = {"norm": InputBounds("norm", radius=0.8), "box": InputBounds("box", lower=[-0.6, -0.9], upper=[0.7, 0.5])}

pytestmark = pytest.mark.usefixtures("one_thread")


def _rows(H, p, s):
    return RuleRows(H=H[None], p=p[None], s=s[None], r=None)


def test_saddle_rule_met_by_the_qp_is_not_called_infeasible():
    """l(u) = u_1^2 - u_2^2 + 0.5 on |u| <= 1: its least value is -0.5 at (0, +-1), and the
    exact solve meets it; the convexified rule u_1^2 + 0.5 has least value 0.5 > 0 (before:
    capability said 0.5, an infeasible rule)."""
    H = torch.diag(torch.tensor([1.0, -1.0], dtype=F64))[None]
    p = torch.zeros(1, 2, dtype=F64)
    s = torch.tensor([0.5], dtype=F64)
    t = torch.tensor([[0.3, 0.1]], dtype=F64)
    bounds = InputBounds("norm", radius=1.0)
    res = solve(H, p, s, t, bounds=bounds)
    assert bool(res.feasible[0]) and float(res.rule_value[0]) <= 1e-9
    m, u = capability(_rows(H, p, s), t[None], bounds=bounds)
    assert float(m) == pytest.approx(-0.5, abs=1e-12)
    assert float(u.norm()) == pytest.approx(1.0, abs=1e-12) and abs(float(u[0, 0, 0])) <= 1e-12
    mc, _ = capability(_rows(H, p, s), t[None], bounds=bounds, convex=True)
    assert float(mc) == pytest.approx(0.5, abs=1e-12)  # the convexified rule's, on request


def _grid(kind, k=401):
    a = torch.linspace(-1.0, 1.0, k, dtype=F64)
    g = torch.stack(torch.meshgrid(a, a, indexing="ij"), -1).reshape(-1, 2)
    if kind == "norm":
        g = g * 0.8
        g = g[g.norm(dim=-1) <= 0.8]
        ang = torch.linspace(0, 2 * torch.pi, 4001, dtype=F64)
        return torch.cat([g, 0.8 * torch.stack([ang.cos(), ang.sin()], -1)])
    lo, hi = torch.tensor([-0.6, -0.9], dtype=F64), torch.tensor([0.7, 0.5], dtype=F64)
    return lo + (g + 1) / 2 * (hi - lo)


@pytest.mark.parametrize("kind", ["norm", "box"])
def test_indefinite_capability_is_the_least_value_over_U(kind):
    """Random indefinite H (and p = 0, the hard case of the ball): the returned minimiser lies
    in U, its value is the reported m, and no point of a fine grid of U does better (to the
    grid's resolution); where the QP meets the rule, m <= 0."""
    g = torch.Generator().manual_seed(5)
    N = 40
    Q, _ = torch.linalg.qr(torch.randn(N, 2, 2, generator=g, dtype=F64))
    d = torch.stack([-torch.rand(N, generator=g, dtype=F64) * 2 - 0.1, torch.rand(N, generator=g, dtype=F64) * 2], -1)
    H = Q @ torch.diag_embed(d) @ Q.transpose(-1, -2)
    H = 0.5 * (H + H.transpose(-1, -2))
    p = torch.randn(N, 2, generator=g, dtype=F64)
    p[:5] = 0.0
    s = torch.randn(N, generator=g, dtype=F64)
    t = torch.randn(N, 2, generator=g, dtype=F64)
    bounds = BOUNDS[kind]
    m, u = capability(RuleRows(H=H[None], p=p[None], s=s[None], r=None), t[None], bounds=bounds)
    m, u = m[0], u[0]
    val = torch.einsum("ni,nij,nj->n", u, H, u) + (p * u).sum(-1) + s
    torch.testing.assert_close(val, m, rtol=1e-12, atol=1e-12)
    if kind == "norm":
        assert bool((u.norm(dim=-1) <= 0.8 * (1 + 1e-12)).all())
    else:
        assert bool(((u >= torch.tensor([-0.6, -0.9], dtype=F64) - 1e-12) & (u <= torch.tensor([0.7, 0.5], dtype=F64) + 1e-12)).all())
    G = _grid(kind)
    vals = torch.einsum("gi,nij,gj->ng", G, H, G) + p @ G.T + s[:, None]
    assert bool((m <= vals.amin(-1) + 1e-12).all())
    res = solve(H, p, s, t, bounds=bounds)
    met = res.feasible & (res.rule_value <= 1e-9)
    assert bool(met.any())
    assert bool((m[met] <= 1e-9).all())


def test_monitor_counts_no_deficit_where_the_unicycles_rules_are_met():
    """Unicycles (indefinite H) with a norm bound: no agent-step whose rule the QP met (feasible,
    rule value <= 0) is counted as a deficit by the Theorem-1 monitor, and the monitor never
    counts more deficits than there are infeasible agents (before: 47 deficits for 36 infeasible
    agent-steps in this run, 11 steps with more)."""
    n = 6
    g = torch.Generator().manual_seed(0)
    x0 = torch.cat([torch.rand(1, n, 2, generator=g, dtype=F64) * 4 - 2, torch.rand(1, n, 1, generator=g, dtype=F64) * 6], -1)
    net = Network(Unicycle(), n=n, couplings=[Repulsion(gamma=0.1, delta=0.8)], certificate=QuadraticGoal(-x0[0, :, :2]))
    filt = HamiltonFilter(net, weights=torch.linspace(1, 3, n, dtype=F64), dt=0.05, bounds=InputBounds("norm", radius=2.0),
                          bounds_on="input")
    traj = simulate(filt, x0, steps=15, progress=False)
    infeasible = (~traj.steps["feasible"].astype(bool)).sum(-1)
    assert (traj.steps["deficit_agents"] <= infeasible).all(), (traj.steps["deficit_agents"], infeasible)
