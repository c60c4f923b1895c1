"""Safety barriers: terms against finite differences, the importance split, safety in runs."""
import math

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from netalt import (DoubleIntegrator, HamiltonFilter, InputBounds, LookaheadGoal, Network, QuadraticGoal, Repulsion,
                    SingleIntegrator, Unicycle, simulate)
from netalt.barriers import (ArenaWalls, Barrier, BarrierIndex, CircularObstacles, PairwiseDistance, barrier_rows,
                             barrier_terms, shares)
from netalt.scenarios import build
from netalt.scenarios.builtin import get_builtin
from netalt.terms import lie_terms

A1, A2 = 2.0, 3.0


def _terms(net, bar, x):
    edges = net.edges(x)
    T = lie_terms(net, x, edges=edges)
    return edges, barrier_terms(net, bar, x, edges=edges, fbar=T.fbar, g=T.g)


def _h_along(net, bar, idx, z):
    pair = idx.pairwise.to(z.dtype).unsqueeze(-1)
    y = net.output(z)
    bb = idx.b.clamp(min=0)
    return bar.h(z[idx.batch, idx.a], y[idx.batch, idx.a], z[idx.batch, bb] * pair, y[idx.batch, bb] * pair, idx)


def _fd_psi(net, bar, x, u, edges, idx, eps=1e-4):
    """h' + a1 h and h'' + (a1 + a2) h' + a1 a2 h by central differences along x' = fbar + g u."""
    def flow(z):
        return net.drift(z, edges) + net.g_times(z, u)

    def rk(z, dt):
        k1 = flow(z); k2 = flow(z + dt / 2 * k1); k3 = flow(z + dt / 2 * k2); k4 = flow(z + dt * k3)
        return z + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)

    hp, h0, hm = (_h_along(net, bar, idx, z) for z in (rk(x, eps), x, rk(x, -eps)))
    hd, hdd = (hp - hm) / (2 * eps), (hp - 2 * h0 + hm) / eps**2
    return hd + bar.alpha1 * h0, hdd + (bar.alpha1 + bar.alpha2) * hd + bar.alpha1 * bar.alpha2 * h0


CASES = {
    "double_integrator": (lambda n: Network(DoubleIntegrator(2), n=n, certificate=LookaheadGoal(torch.zeros(n, 2))), 4, 2),
    "single_integrator+repulsion": (lambda n: Network(SingleIntegrator(), n=n, couplings=[Repulsion(gamma=0.1, delta=2.0)],
                                                      certificate=QuadraticGoal(torch.zeros(n, 2))), 2, 1),
    "unicycle": (lambda n: Network(Unicycle(0.1), n=n, certificate=QuadraticGoal(torch.zeros(n, 2))), 3, 1),
}
BARS = {
    "pairwise": lambda: PairwiseDistance(0.3, alpha1=A1, alpha2=A2),
    "obstacles": lambda: CircularObstacles([[0.5, 0.5], [-1.0, 0.2]], [0.2, 0.3], alpha1=A1, alpha2=A2),
    "walls": lambda: ArenaWalls([-3.0, -2.0], [3.0, 2.5], alpha1=A1, alpha2=A2),
}


@pytest.mark.parametrize("case", sorted(CASES))
@pytest.mark.parametrize("kind", sorted(BARS))
def test_rows_are_the_cbf_condition_along_the_flow(case, kind):
    """c_a u_a + c_b u_b + d equals psi1 (degree 1) or psi2 (degree 2) of h along x' = fbar + g u."""
    make, d, degree = CASES[case]
    n = 4
    net, bar = make(n), BARS[kind]()
    gen = torch.Generator().manual_seed(3)
    x = torch.randn(2, n, d, generator=gen, dtype=torch.float64)
    u = torch.randn(2, n, 2, generator=gen, dtype=torch.float64)
    edges, bt = _terms(net, bar, x)
    assert bt.index.num > 0 and bool((bt.degree == degree).all())
    psi1, psi2 = _fd_psi(net, bar, x, u, edges, bt.index)
    fd = psi1 if degree == 1 else psi2
    lhs = bt.value(u)
    assert torch.allclose(lhs, fd, rtol=1e-6, atol=1e-6 * (1 + float(fd.abs().max())))


@given(d=st.floats(-1e3, 1e3), wa=st.floats(1e-3, 1e6), wb=st.floats(1e-3, 1e6))
def test_shares_sum_to_one_and_the_heavier_agent_yields_less(d, wa, wb):
    t = lambda v: torch.tensor([v], dtype=torch.float64)
    ra, rb = shares(t(d), t(wa), t(wb))
    assert float((ra + rb - 1).abs()) <= 1e-15
    assert 0 <= float(ra) <= 1
    if wa > wb * (1 + 1e-9):
        # the heavier agent takes the smaller part of a burden (d < 0), the larger part of a slack
        assert (float(ra) < float(rb)) if d < 0 else (float(ra) > float(rb))
    ea, eb = shares(t(d), t(wa), t(wb), split="equal")
    assert float(ea) == float(eb) == 0.5


def test_shared_rows_add_up_to_the_centralized_constraint():
    """For every pair the two agents' rows sum to -(c_a u_a + c_b u_b + d) <= 0, at any inputs."""
    n = 5
    net = Network(SingleIntegrator(), n=n, certificate=QuadraticGoal(torch.zeros(n, 2)))
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(1, n, 2, generator=gen, dtype=torch.float64)
    w = torch.tensor([[1.0, 10.0, 100.0, 1.0, 3.0]], dtype=torch.float64)
    bar = PairwiseDistance(0.5, alpha1=1.0)
    _, bt = _terms(net, bar, x)
    u_ref = torch.randn(1, n, 2, generator=gen, dtype=torch.float64)
    rows = barrier_rows([bt], [bar], w, net.input_mask(), u_ref)
    i = bt.index
    assert int(rows.real.sum()) == 2 * i.num  # one row per agent per pair
    for _ in range(5):
        u = torch.randn(1, n, 2, generator=gen, dtype=torch.float64)
        r = torch.einsum("bnkm,bnm->bnk", rows.A, u) - rows.b  # (1, n, k)
        # each agent's rows: its constraints as the first agent, then as the second, in order
        total = torch.zeros(i.num, dtype=torch.float64)
        slot = torch.zeros(n, dtype=torch.int64)
        for role in (i.a, i.b):
            for c in range(i.num):
                agent = int(role[c])
                total[c] += r[0, agent, slot[agent]]
                slot[agent] += 1
        assert torch.allclose(total, -bt.value(u), atol=1e-12)


def test_importance_split_in_a_head_on_encounter(one_thread):
    """Two agents head on: the one ten times more important deviates less from its nominal."""
    net = Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(torch.tensor([[2.0, 0.0], [-2.0, 0.0]])))
    x0 = torch.tensor([[[-1.0, 0.0], [1.0, 0.05]]], dtype=torch.float64)
    dev = {}
    for w in ([1.0, 1.0], [10.0, 1.0]):
        f = HamiltonFilter(net, weights=w, dt=0.02, rule=__import__("netalt").RuleOptions(enabled=False),
                           bounds=InputBounds("norm", radius=1.0), barriers=[PairwiseDistance(0.5, alpha1=2.0)])
        tr = simulate(f, x0, steps=60)
        d = (tr.steps["u"] - tr.steps["u_nom"])[:, 0]  # (T, n, m)
        dev[w[0]] = torch.as_tensor((d * d).sum(-1).sum(0))  # (n,)
        y = torch.as_tensor(tr.x[:, 0])
        assert float((y[:, 0] - y[:, 1]).norm(dim=-1).min()) >= 0.5 - 1e-3
    assert torch.allclose(dev[1.0][0], dev[1.0][1], rtol=0.05)  # symmetric split (up to the 5 cm offset)
    assert float(dev[10.0][0]) < 0.5 * float(dev[10.0][1])


#: the discretization tolerance of docs/barriers.md: the CBF holds in continuous time; with a
#: zero-order hold over dt the distance can dip below D by at most ~ max|h''| dt / (4 alpha1 D)
SWAP_TOL = 0.01


def test_swap8_with_pairwise_barriers_keeps_the_distance(one_thread):
    spec = get_builtin("swap8")
    b = build(spec)
    f = b.filter
    D = 0.5
    f2 = HamiltonFilter(f.net, weights=f.weights, dt=f.dt, rule=f.rule, nominal=f.nominal, bounds=f.bounds,
                        barriers=[PairwiseDistance(D, alpha1=5.0)])
    tr = simulate(f2, b.x0, steps=100, integrator=b.integrator)
    y = torch.as_tensor(tr.x[:, 0])
    dmin = float((torch.cdist(y, y) + 1e9 * torch.eye(8)).amin())
    tr0 = simulate(f, b.x0, steps=100, integrator=b.integrator)
    y0 = torch.as_tensor(tr0.x[:, 0])
    assert float((torch.cdist(y0, y0) + 1e9 * torch.eye(8)).amin()) < D - 0.2  # without: far closer
    assert dmin >= D - SWAP_TOL


def test_double_integrators_with_pairwise_barriers_hold_their_distance(one_thread):
    n = 4
    gen = torch.Generator().manual_seed(1)
    init = torch.tensor([[math.cos(2 * math.pi * k / n), math.sin(2 * math.pi * k / n), 0.0, 0.0] for k in range(n)],
                        dtype=torch.float64) + 0.01 * torch.randn(n, 4, generator=gen, dtype=torch.float64)
    net = Network(DoubleIntegrator(2), n=n, certificate=LookaheadGoal(-init[:, :2], tau=0.5))
    D = 0.4
    mins = {}
    for bars in ([], [PairwiseDistance(D, alpha1=3.0, alpha2=3.0)]):
        f = HamiltonFilter(net, weights=[10.0, 1, 1, 1], dt=0.02, bounds=InputBounds("norm", radius=2.0), barriers=bars)
        tr = simulate(f, init, steps=80)
        y = torch.as_tensor(tr.x[:, 0, :, :2])
        mins[len(bars)] = float((torch.cdist(y, y) + 1e9 * torch.eye(n)).amin())
        if bars:
            assert not tr.steps["barrier_violated"].any()
    assert mins[0] < D / 2
    assert mins[1] >= D - SWAP_TOL


def test_barrier_holds_and_the_rule_is_relaxed_when_both_cannot_hold(one_thread):
    """An agent on its way to a goal inside an obstacle: it stops at the obstacle (the rule says
    V must decrease, the barrier forbids it), and every such step is reported."""
    net = Network(SingleIntegrator(), n=1, certificate=QuadraticGoal(torch.tensor([[0.0, 0.0]])))
    obs = CircularObstacles([[0.0, 0.0]], 0.5, alpha1=5.0)
    f = HamiltonFilter(net, weights=[1.0], dt=0.02, bounds=InputBounds("norm", radius=1.0), barriers=[obs])
    tr = simulate(f, torch.tensor([[[-2.0, 0.0]]], dtype=torch.float64), steps=200)
    r = torch.as_tensor(tr.x[:, 0, 0]).norm(dim=-1)
    assert float(r.min()) >= 0.5 - 1e-3 and float(r[-1]) < 0.52  # it reached the obstacle and stays out
    assert tr.steps["rule_relaxed"][:, 0, 0].sum() > 50  # the rule was relaxed, and it was reported
    assert not tr.steps["barrier_violated"].any()


def test_walls_keep_agents_inside():
    net = Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(torch.tensor([[5.0, 0.0], [0.0, -5.0]])))
    f = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.05, bounds=InputBounds("norm", radius=1.0),
                       barriers=[ArenaWalls([-1.0, -1.0], [1.0, 1.0], alpha1=2.0)])
    tr = simulate(f, torch.zeros(1, 2, 2, dtype=torch.float64), steps=80)
    assert float(tr.x[..., 0].max()) <= 1.0 + 1e-6 and float(tr.x[..., 1].min()) >= -1.0 - 1e-6
    assert float(tr.x[-1, 0, 0, 0]) > 0.99  # pressed to the wall, not stopped short


class _Circle(Barrier):
    """A user's barrier in a few lines: stay inside the unit disc."""

    def constraints(self, x, y):
        B, n, _ = y.shape
        a = torch.arange(n).repeat(B)
        return BarrierIndex(torch.arange(B).repeat_interleave(n), a, torch.full_like(a, -1), torch.zeros_like(a))

    def h(self, x_a, y_a, x_b, y_b, index):
        return 1.0 - (y_a * y_a).sum(-1)


def test_user_barrier_and_errors():
    net = Network(SingleIntegrator(), n=1, certificate=QuadraticGoal(torch.tensor([[3.0, 0.0]])))
    f = HamiltonFilter(net, weights=[1.0], dt=0.05, barriers=[_Circle(alpha1=3.0)])
    tr = simulate(f, torch.zeros(1, 1, 2, dtype=torch.float64), steps=60)
    assert float(torch.as_tensor(tr.x).norm(dim=-1).max()) <= 1.0 + 1e-6
    with pytest.raises(TypeError, match=r"barriers\[0\]"):
        HamiltonFilter(net, weights=[1.0], dt=0.05, barriers=["pairwise"])
    with pytest.raises(ValueError, match="distance"):
        PairwiseDistance(-1.0)
    with pytest.raises(ValueError, match="alpha1"):
        PairwiseDistance(0.2, alpha1=float("nan"))
    with pytest.raises(ValueError, match="coordinates"):
        HamiltonFilter(net, weights=[1.0], dt=0.05, barriers=[CircularObstacles([[0.0, 0.0, 0.0]], 0.1)])


class _DetachedCircle(_Circle):
    """The same barrier written with ``torch.tensor([...])``, which takes h off the graph."""

    def h(self, x_a, y_a, x_b, y_b, index):
        return torch.tensor([1.0 - float(v) for v in (y_a * y_a).sum(-1).detach()], dtype=torch.float64)


def test_a_barrier_off_the_autograd_graph_is_a_clear_error():
    """h() not differentiable in the states (here built with torch.tensor([...])): a ValueError
    naming the barrier (before: a bare StopIteration from the output gradients, which a
    generator driving the run would have taken for its end)."""
    net = Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(torch.zeros(2, 2, dtype=torch.float64)))
    f = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.05, barriers=[_DetachedCircle()])
    with pytest.raises(ValueError, match=r"h\(\) of _DetachedCircle\(.*not on the autograd graph"):
        f(torch.zeros(1, 2, 2, dtype=torch.float64), torch.zeros(1, 2, 2, dtype=torch.float64))


def test_barriers_from_toml_tables():
    from netalt.scenarios import ScenarioError

    spec = get_builtin("swap8")
    spec["barriers"] = [{"type": "pairwise", "distance": 0.3, "alpha1": 5.0},
                        {"type": "walls", "lower": [-2.0, -2.0], "upper": [2.0, 2.0]}]
    b = build(spec)
    assert [type(x).__name__ for x in b.filter.barriers] == ["PairwiseDistance", "ArenaWalls"]
    assert b.filter.barriers[0].distance == 0.3 and b.filter.barriers[0].alpha1 == 5.0
    spec["barriers"] = [{"type": "pairwise", "distanse": 0.3}]
    with pytest.raises(ScenarioError, match=r"barriers\[0\].*distanse"):
        build(spec)
    spec["barriers"] = [{"type": "pairwize"}]
    with pytest.raises(ScenarioError, match="did you mean 'pairwise'"):
        build(spec)


def test_projection_fallback_matches_cvxpy():
    """The barrier's fallback projection onto U ∩ rows equals an independent convex solve."""
    import cvxpy as cp
    import numpy as np

    from netalt.barriers.project import project_rows

    gen = torch.Generator().manual_seed(5)
    N, k, m = 6, 3, 2
    A = torch.randn(N, k, m, generator=gen, dtype=torch.float64)
    b = torch.rand(N, k, generator=gen, dtype=torch.float64) * 0.5  # u = 0 is feasible
    t = 2 * torch.randn(N, m, generator=gen, dtype=torch.float64)
    r = torch.full((N,), 1.0, dtype=torch.float64)
    u, ok = project_rows(t, A, b, kind="norm", r=r, tol=1e-10)
    assert bool(ok.all())
    for i in range(N):
        v = cp.Variable(m)
        prob = cp.Problem(cp.Minimize(cp.sum_squares(v - t[i].numpy())), [A[i].numpy() @ v <= b[i].numpy(), cp.norm(v) <= 1.0])
        prob.solve(solver=cp.CLARABEL)
        # the same point (Clarabel is looser near the ball's boundary), and never farther from t
        assert np.allclose(u[i].numpy(), v.value, atol=1e-4)
        assert np.linalg.norm(u[i].numpy() - t[i].numpy()) <= np.linalg.norm(v.value - t[i].numpy()) + 1e-9


def test_wheel_gap_rows_on_drafting_riders_match_finite_differences():
    """Relative degree two through the drafting coupling (the leader's drift depends on the
    wheel ahead), checked against h'' along the coupled flow."""
    from netalt import CruiseGoal, Drafting, Rider
    from netalt.barriers import WheelGap

    n = 4
    net = Network(Rider(), n=n, couplings=[Drafting(0.3, 3.0, mode="all", guard_gap=0.3)],
                  certificate=CruiseGoal([11.0] + [10.5] * 3))
    gen = torch.Generator().manual_seed(2)
    s = torch.tensor([0.0, 2.5, 4.4, 7.0], dtype=torch.float64) + 0.3 * torch.rand(n, generator=gen, dtype=torch.float64)
    v = 10.0 + torch.rand(n, generator=gen, dtype=torch.float64)
    x = torch.stack([s, v], -1).unsqueeze(0)
    u = 4.0 * torch.rand(1, n, 1, generator=gen, dtype=torch.float64)
    bar = WheelGap(0, 1.0, alpha1=0.7, alpha2=0.4)
    edges, bt = _terms(net, bar, x)
    assert bt.index.num == 1 and int(bt.index.b[0]) == 1 and int(bt.degree[0]) == 2
    _, psi2 = _fd_psi(net, bar, x, u, edges, bt.index)
    assert torch.allclose(bt.value(u), psi2, rtol=1e-6, atol=1e-7)
    # the rider ahead's power opens the gap, the leader's closes it
    assert float(bt.c_a[0, 0]) > 0 > float(bt.c_b[0, 0])


def test_one_input_rows_folded_into_the_box_equal_the_solver_with_rows():
    """For m = 1 the barrier rows are folded into the box and solved exactly; the same answer
    as netalt.qp.solve with the rows passed as A u <= b."""
    from netalt.barriers.enforce import _fold_rows_1d
    from netalt.qp import solve

    gen = torch.Generator().manual_seed(7)
    N, k = 40, 3
    A = torch.randn(N, k, 1, generator=gen, dtype=torch.float64)
    b = torch.rand(N, k, generator=gen, dtype=torch.float64) + 0.05  # u = 0 feasible
    real = torch.rand(N, k, generator=gen) < 0.8
    A = torch.where(real.unsqueeze(-1), A, torch.ones_like(A))
    b = torch.where(real, b, torch.full_like(b, 1e3))
    H = torch.rand(N, 1, 1, generator=gen, dtype=torch.float64)
    p = torch.randn(N, 1, generator=gen, dtype=torch.float64)
    s = -torch.rand(N, generator=gen, dtype=torch.float64)
    t = 3 * torch.randn(N, 1, generator=gen, dtype=torch.float64)
    box = InputBounds("box", lower=-2.0, upper=2.0)
    folded = solve(H, p, s, t, bounds=_fold_rows_1d(A, b, real, box, t))
    direct = solve(H, p, s, t, bounds=box, A=A, b=b)
    assert torch.allclose(folded.u, direct.u, atol=1e-8)
    assert torch.equal(folded.feasible, direct.feasible)


def test_horizon_benefit_terms_tend_to_the_one_step_terms():
    """(2/T^2) dV_i(t+T)/du_j -> L_gj L_fi V_i as T -> 0 (drafting riders, a directed graph)."""
    from netalt import CruiseGoal, Drafting, Rider
    from netalt.lookahead import horizon_cross_g

    n = 3
    net = Network(Rider(), n=n, couplings=[Drafting(0.3, 3.0, mode="all")], certificate=CruiseGoal([11.5, 10.5, 10.5]))
    x = torch.tensor([[[0.0, 10.4], [2.4, 10.6], [4.9, 10.5]]], dtype=torch.float64)
    u = torch.tensor([[[2.5], [3.0], [3.5]]], dtype=torch.float64)
    edges = net.edges(x)
    T = lie_terms(net, x, edges=edges)
    assert T.edges.num_edges == 3 and float(T.cross_g.abs().min()) > 0
    errs = [float((horizon_cross_g(net, x, u, edges, T, horizon=h) - T.cross_g).abs().max()) for h in (0.04, 0.02)]
    assert errs[1] < 0.6 * errs[0] and errs[1] < 0.05 * float(T.cross_g.abs().max())


@given(d=st.floats(-10, 10), rho=st.floats(0, 1), ca=st.floats(0, 10), cb=st.floats(0, 10))
def test_a_share_beyond_an_agents_capacity_passes_to_the_other(d, rho, ca, cb):
    from netalt.barriers.rows import _within_capacity

    t = lambda v: torch.tensor([v], dtype=torch.float64)
    ra = float(_within_capacity(t(rho), t(d), t(ca), t(cb)))
    assert 0 <= ra <= 1
    burden = max(-d, 0.0)
    if burden == 0:
        assert ra == rho  # slack: untouched
    elif ca + cb >= burden:  # deliverable: each within its capacity
        assert ra * burden <= ca + 1e-9 and (1 - ra) * burden <= cb + 1e-9
        if rho * burden <= ca and (1 - rho) * burden <= cb:
            assert abs(ra - rho) <= 1e-12  # nothing to move
