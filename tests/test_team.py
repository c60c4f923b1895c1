"""The team rule (netalt.team): the bound, equality with the paper's filter, optimality."""
import math

import cvxpy as cp
import numpy as np
import pytest
import torch
from hypothesis import given, settings, strategies as st

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, RuleOptions,
                    SingleIntegrator)
from netalt.cclf import phi
from netalt.edges import EdgeIndex
from netalt.qp import solve
from netalt.rule import RuleRows, input_rate
from netalt.team import capability, connected_components, team_inputs

TOL = 1e-9


def _rows(seed, B, n, m, deficit_frac):
    """Random scalar rules ``h |u|^2 + p.u + s`` with some rules infeasible in the unit ball."""
    g = torch.Generator().manual_seed(seed)
    h = torch.rand(B, n, generator=g, dtype=torch.float64) * 2 * (torch.rand(B, n, generator=g) > 0.3)
    p = torch.randn(B, n, m, generator=g, dtype=torch.float64) * 3
    # s: below or above the rule's least value in the ball, so that D is a random subset.
    pn = p.norm(dim=-1)
    least = torch.where(h > 0, torch.where(pn / (2 * h.clamp(min=1e-12)) <= 1, -pn ** 2 / (4 * h.clamp(min=1e-12)), h - pn), -pn)
    bad = torch.rand(B, n, generator=g, dtype=torch.float64) < deficit_frac
    gap = torch.rand(B, n, generator=g, dtype=torch.float64) * 2
    s = torch.where(bad, -least + gap, -least - gap - 0.1)
    H = h[..., None, None] * torch.eye(m, dtype=torch.float64)
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 2.5)
    u_nom = torch.randn(B, n, m, generator=g, dtype=torch.float64)
    return RuleRows(H=H, p=p, s=s, r=torch.zeros(0, dtype=torch.float64)), w, u_nom


def _paper(rows, u_nom, bounds):
    B, n, m = u_nom.shape
    res = solve(rows.H.reshape(-1, m, m), rows.p.reshape(-1, m), rows.s.reshape(-1), u_nom.reshape(-1, m),
                bounds=bounds, solver="exact", tol=TOL)
    return res.u.reshape(B, n, m), res.feasible.reshape(B, n)


def _cvx_team(rows, w, u_nom, fixed, mcap, r, b):
    """The team QP of scenario b by cvxpy + Clarabel (an independent solver), the agents
    ``fixed`` (B, n) bool accounted at their capability ``mcap``: ``(status, value, the other
    agents, their inputs)``. ``H = h I`` is posed as ``h |u|^2``, a general PSD ``H`` as a
    quadratic form."""
    idx = [i for i in range(w.shape[1]) if not bool(fixed[b, i])]
    beta = -float(sum(float(w[b, i] * mcap[b, i]) for i in range(w.shape[1]) if bool(fixed[b, i])))
    U = cp.Variable((len(idx), u_nom.shape[-1]))
    cons, spend, obj = [], 0, 0
    for k, i in enumerate(idx):
        H = rows.H[b, i]
        if torch.equal(H, H[0, 0] * torch.eye(H.shape[0], dtype=H.dtype)):
            quad = float(H[0, 0]) * cp.sum_squares(U[k])
        else:
            quad = cp.quad_form(U[k], cp.psd_wrap(H.numpy()))
        li = quad + rows.p[b, i].numpy() @ U[k] + float(rows.s[b, i])
        cons += [li <= 0, cp.norm(U[k]) <= r]
        spend = spend + float(w[b, i]) * li
        obj = obj + cp.sum_squares(U[k] - u_nom[b, i].numpy())
    cons.append(spend <= beta)
    prob = cp.Problem(cp.Minimize(obj), cons)
    try:
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    except cp.error.SolverError:
        return "error", None, idx, None
    return prob.status, prob.value, idx, U.value


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 7), m=st.sampled_from([1, 2, 3]),
       frac=st.sampled_from([0.0, 0.2, 0.5]), r=st.sampled_from([0.5, 1.0, 2.0]))
def test_team_bound_equality_and_optimality(seed, n, m, frac, r):
    B = 3
    rows, w, u_nom = _rows(seed, B, n, m, frac)
    bounds = InputBounds("norm", radius=r)
    u_own, feas = _paper(rows, u_nom, bounds)
    res = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="global", tol=TOL)
    u = res.u
    lval = rows.value(u)
    mcap, _ = capability(rows, u_nom, bounds=bounds, tol=TOL)
    torch.testing.assert_close(res.capability, mcap, rtol=0, atol=0)
    assert torch.equal(res.deficit, ~feas)
    # Bounds and own rules (the deficit agents apply argmin l, whose value is m_i).
    assert bool((u.norm(dim=-1) <= r * (1 + 1e-12)).all())
    scale = 1 + (w * (lval.abs() + rows.p.norm(dim=-1) * u.norm(dim=-1) + rows.s.abs())).sum(-1)
    assert bool((lval[~res.deficit] <= TOL * (1 + rows.p.norm(dim=-1) + rows.s.abs())[~res.deficit]).all())
    torch.testing.assert_close(lval[res.deficit], mcap[res.deficit], rtol=1e-12, atol=1e-12)
    # The bound, on every scenario; with equality where the budget is infeasible.
    total = (w * lval).sum(-1)
    bound = (w * mcap).sum(-1).clamp(min=0)
    torch.testing.assert_close(res.bound, bound)
    assert bool((total <= bound + 1e-10 * scale).all()), (total, bound)
    nofeas = ~res.budget_feasible
    torch.testing.assert_close(total[nofeas], bound[nofeas], rtol=1e-10, atol=1e-10 * float(scale.max()))
    for b in range(B):
        if not bool(res.deficit[b].any()):
            assert torch.equal(u[b], u_own[b])  # bit for bit the paper's filter
            assert float(res.price[b].abs().max()) == 0.0
        elif bool(res.budget_feasible[b]):
            status, val, idx, _ = _cvx_team(rows, w, u_nom, res.deficit, mcap, r, b)
            if status != cp.OPTIMAL:
                continue  # Clarabel could not certify (the budget is met only in a limit)
            ours = float(((u[b, idx] - u_nom[b, idx]) ** 2).sum())
            # ours is feasible (checked above); optimal to the independent solver's accuracy
            assert ours <= val + 1e-6 * (1 + abs(val)), (ours, val)
            assert ours >= val - 1e-6 * (1 + abs(val)), (ours, val)


def test_team_matches_clarabel_where_the_budget_binds():
    """Fixed draws, so that the comparison is not vacuous: the budget binds (price > 0) on many
    scenarios, and there the team's inputs are Clarabel's optimum (unique: strictly convex)."""
    compared = binding = 0
    for seed in range(30):
        n, m, r = 2 + seed % 6, 1 + seed % 3, [0.5, 1.0, 2.0][seed % 3]
        rows, w, u_nom = _rows(seed, 3, n, m, 0.5)
        bounds = InputBounds("norm", radius=r)
        u_own, _ = _paper(rows, u_nom, bounds)
        res = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="global", tol=TOL)
        for b in range(3):
            if not bool(res.deficit[b].any()) or not bool(res.budget_feasible[b]):
                continue
            status, val, idx, U = _cvx_team(rows, w, u_nom, res.deficit, res.capability, r, b)
            if status != cp.OPTIMAL:
                continue
            compared += 1
            binding += int(bool((res.price[b] > 0).any()))
            ours = res.u[b, idx]
            assert abs(float(((ours - u_nom[b, idx]) ** 2).sum()) - val) <= 1e-8 * (1 + abs(val))
            np.testing.assert_allclose(ours.numpy(), U, atol=1e-4)
    assert compared >= 20 and binding >= 10, (compared, binding)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(3, 8))
def test_connected_budget_per_component(seed, n):
    """Each connected component meets its own bound; with one component it equals the global rule."""
    B, m = 2, 2
    rows, w, u_nom = _rows(seed, B, n, m, 0.4)
    bounds = InputBounds("norm", radius=1.0)
    u_own, _ = _paper(rows, u_nom, bounds)
    g = torch.Generator().manual_seed(seed + 1)
    pairs = [(i, j) for i in range(n) for j in range(n) if i != j and torch.rand(1, generator=g).item() < 0.3]
    src = torch.tensor([a for a, _ in pairs], dtype=torch.int64)
    dst = torch.tensor([c for _, c in pairs], dtype=torch.int64)
    edges = EdgeIndex.from_pairs(src, dst, B, n)
    res = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="connected", edges=edges, tol=TOL)
    lab = connected_components(edges)
    lval = rows.value(res.u)
    guarantee = torch.zeros(B, dtype=torch.float64)
    for b in range(B):
        for c in lab[b].unique():
            sel = lab[b] == c
            tot = float((w[b, sel] * lval[b, sel]).sum())
            bnd = max(0.0, float((w[b, sel] * res.capability[b, sel]).sum()))
            sc = 1 + float((w[b, sel] * (lval[b, sel].abs() + rows.p[b, sel].norm(dim=-1) + rows.s[b, sel].abs())).sum())
            assert tot <= bnd + 1e-10 * sc
            guarantee[b] += bnd
    torch.testing.assert_close(res.guarantee, guarantee)
    assert bool((res.guarantee >= res.bound - 1e-12).all())
    full = EdgeIndex.from_pairs(torch.arange(n).repeat_interleave(n), torch.arange(n).repeat(n), B, n)
    one = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="connected", edges=full, tol=TOL)
    glob = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="global", tol=TOL)
    assert torch.equal(one.u, glob.u)


def test_connected_components_labels():
    edges = EdgeIndex(torch.tensor([0, 0, 1]), torch.tensor([0, 3, 1]), torch.tensor([1, 2, 2]), 2, 4)
    lab = connected_components(edges)
    assert lab.tolist() == [[0, 0, 2, 2], [4, 5, 5, 7]]


def _scene(seed, n=6, B=2):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(B, n, 2, generator=g, dtype=torch.float64) * 1.0
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 0.5
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 3)
    u_prev = torch.randn(B, n, 2, generator=g, dtype=torch.float64)
    net = Network(SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.6)],
                  certificate=QuadraticGoal(goals, sigma1=0.7, sigma2=1.3))
    return net, x, w, u_prev


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 100_000), radius=st.sampled_from([0.3, 1.0, 3.0]))
def test_filter_team_rule_bounds_sum_w_phi2(seed, radius):
    """Through HamiltonFilter on a repulsion scene: sum_i w_i phi2_i <= max(0, sum_i w_i m_i) on
    every scenario, and the paper's filter bit for bit where no rule is infeasible."""
    net, x, w, u_prev = _scene(seed)
    bounds = InputBounds("norm", radius=radius)
    kw = dict(weights=w, dt=0.01, bounds=bounds)
    paper = HamiltonFilter(net, rule=RuleOptions(), **kw)(x, u_prev)
    team = HamiltonFilter(net, rule=RuleOptions(team="global"), **kw)(x, u_prev)
    s1, s2 = net.certificate.gains(*w.shape)
    parts = phi(team.terms, team.u, team.udot, s1, s2)
    total = (w * parts.phi2).sum(-1)
    t = team.team
    lhs = team.rows.value(team.u)
    scale = 1 + (w * (parts.phi2.abs() + lhs.abs() + team.rows.p.norm(dim=-1) * team.u.norm(dim=-1)
                      + team.rows.s.abs())).sum(-1)
    assert bool((total <= t.bound + 1e-9 * scale).all()), (total, t.bound)
    for b in range(w.shape[0]):
        if not bool(t.deficit[b].any()):
            assert torch.equal(team.u[b], paper.u[b])


def _general_rows(seed, B, n, m, deficit_frac, r):
    """Random PSD, non-scalar H (rank-deficient on some agents) with a random subset infeasible in
    the ball of radius r; the least value from the module is only used to place s."""
    g = torch.Generator().manual_seed(seed)
    R = torch.randn(B, n, m, m, generator=g, dtype=torch.float64)
    H = R @ R.transpose(-1, -2) * torch.rand(B, n, 1, 1, generator=g, dtype=torch.float64)
    H[:, 0] = torch.outer(R[0, 0, 0], R[0, 0, 0])  # rank one: a flat direction
    p = torch.randn(B, n, m, generator=g, dtype=torch.float64) * 3
    rows0 = RuleRows(H=H, p=p, s=torch.zeros(B, n, dtype=torch.float64), r=torch.zeros(0))
    least, _ = capability(rows0, torch.zeros(B, n, m, dtype=torch.float64), bounds=InputBounds("norm", radius=r))
    bad = torch.rand(B, n, generator=g, dtype=torch.float64) < deficit_frac
    gap = torch.rand(B, n, generator=g, dtype=torch.float64) * 2
    s = torch.where(bad, -least + gap + 0.01, -least - gap - 0.1)
    w = torch.exp(torch.randn(B, n, generator=g, dtype=torch.float64) * 2.5)
    u_nom = torch.randn(B, n, m, generator=g, dtype=torch.float64)
    return RuleRows(H=H, p=p, s=s, r=torch.zeros(0)), w, u_nom


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 100_000), n=st.integers(2, 6), m=st.sampled_from([2, 3]),
       frac=st.sampled_from([0.0, 0.3, 0.6]), r=st.sampled_from([0.5, 1.0, 2.0]))
def test_team_rule_with_non_scalar_H(seed, n, m, frac, r):
    """Non-scalar PSD H (unicycles' L_g^2 V): the bound on every scenario, the paper's filter bit
    for bit where D is empty, and the team QP's optimum against cvxpy + Clarabel."""
    B = 2
    rows, w, u_nom = _general_rows(seed, B, n, m, frac, r)
    bounds = InputBounds("norm", radius=r)
    u_own, _ = _paper(rows, u_nom, bounds)
    res = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="global", tol=TOL)
    u, lval = res.u, rows.value(res.u)
    assert bool((u.norm(dim=-1) <= r * (1 + 1e-12)).all())
    size = 1 + torch.einsum("bni,bnij,bnj->bn", u.abs(), rows.H.abs(), u.abs()) + rows.p.norm(dim=-1) * u.norm(dim=-1) + rows.s.abs()
    scale = 1 + (w * size).sum(-1)
    total = (w * lval).sum(-1)
    assert bool((total <= res.bound + 1e-9 * scale).all()), (total, res.bound)
    fixed = res.deficit | res.repaired
    assert bool((lval[~fixed] <= 1e-9 * size[~fixed]).all())
    for b in range(B):
        if not bool(fixed[b].any()):
            assert torch.equal(u[b], u_own[b])
        elif bool(res.budget_feasible[b]) and bool((res.price[b] > 0).any()) and bool(torch.isfinite(res.price[b]).all()):
            status, val, idx, _ = _cvx_team(rows, w, u_nom, fixed, res.capability, r, b)
            if status != cp.OPTIMAL:
                continue
            ours = float(((u[b, idx] - u_nom[b, idx]) ** 2).sum())
            assert abs(ours - val) <= 1e-6 * (1 + abs(val)), (ours, val)


def test_team_rule_non_scalar_H_matches_clarabel_where_the_budget_binds():
    """Fixed draws, so that the comparison above is not vacuous: the budget binds on several
    scenarios and there the team's inputs reach Clarabel's optimal value."""
    compared = 0
    for seed in range(12):
        n, m, r = 2 + seed % 5, 2 + seed % 2, [0.5, 1.0, 2.0][seed % 3]
        rows, w, u_nom = _general_rows(seed, 2, n, m, 0.5, r)
        bounds = InputBounds("norm", radius=r)
        u_own, _ = _paper(rows, u_nom, bounds)
        res = team_inputs(rows, w, u_nom, u_own, bounds=bounds, mode="global", tol=TOL)
        fixed = res.deficit | res.repaired
        for b in range(2):
            if not (bool(res.budget_feasible[b]) and bool((res.price[b] > 0).any()) and bool(torch.isfinite(res.price[b]).all())):
                continue
            status, val, idx, _ = _cvx_team(rows, w, u_nom, fixed, res.capability, r, b)
            if status != cp.OPTIMAL:
                continue
            compared += 1
            ours = float(((res.u[b, idx] - u_nom[b, idx]) ** 2).sum())
            assert abs(ours - val) <= 1e-8 * (1 + abs(val)), (ours, val)
    assert compared >= 3, compared


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 100_000), m=st.sampled_from([2, 3]), kind=st.sampled_from(["norm", "box", "none"]),
       lam=st.sampled_from([0.0, 0.3, 5.0, 1e6, 1e300]))
def test_lagrangian_minimiser_against_clarabel(seed, m, kind, lam):
    """u(lam) = argmin_U |u - t|^2 + lam l(u) for non-scalar PSD H, against cvxpy + Clarabel
    (compared on the scaled objective |u - t|^2 / (1 + lam) + lam / (1 + lam) l(u))."""
    from netalt.capability import rule_problem
    from netalt.lagrangian import Lagrangian

    g = torch.Generator().manual_seed(seed)
    N = 5
    R = torch.randn(1, N, m, m, generator=g, dtype=torch.float64)
    H = R @ R.transpose(-1, -2)
    p = torch.randn(1, N, m, generator=g, dtype=torch.float64) * 2
    s = torch.randn(1, N, generator=g, dtype=torch.float64)
    t = torch.randn(1, N, m, generator=g, dtype=torch.float64)
    bounds = {"norm": InputBounds("norm", radius=0.7), "box": InputBounds("box", lower=-0.5, upper=0.8),
              "none": InputBounds()}[kind]
    P = rule_problem(RuleRows(H=H, p=p, s=s, r=torch.zeros(0)), t, bounds, TOL)
    u = Lagrangian(P)(torch.full((N,), lam, dtype=torch.float64))
    a, bta = lam / (1 + lam), 1 / (1 + lam)
    for i in range(N):
        x = cp.Variable(m)
        cons = {"norm": [cp.norm(x) <= 0.7], "box": [x >= -0.5, x <= 0.8], "none": []}[kind]
        f = bta * cp.sum_squares(x - t[0, i].numpy()) + a * (cp.quad_form(x, cp.psd_wrap(H[0, i].numpy())) + p[0, i].numpy() @ x)
        prob = cp.Problem(cp.Minimize(f), cons)
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            continue
        if prob.status != cp.OPTIMAL:
            continue
        ui = u[i].numpy()
        ours = bta * float(((ui - t[0, i].numpy()) ** 2).sum()) + a * float(ui @ H[0, i].numpy() @ ui + p[0, i].numpy() @ ui)
        assert ours <= prob.value + 1e-7 * (1 + abs(prob.value)), (i, ours, prob.value)
        if kind == "norm":
            assert np.linalg.norm(ui) <= 0.7 * (1 + 1e-12)
        if kind == "box":
            assert (ui >= -0.5).all() and (ui <= 0.8).all()


def test_team_rule_on_unicycles_meets_the_bound():
    """Through HamiltonFilter with unicycles (L_g^2 V not h I): every step of a short run meets
    the bound, and the run differs from the paper's filter only where some rule is infeasible."""
    from netalt import Unicycle, simulate

    g = torch.Generator().manual_seed(2)
    n, B = 5, 2
    ang = torch.rand(B, n, generator=g, dtype=torch.float64) * 6.28
    x0 = torch.stack([torch.cos(ang), torch.sin(ang), ang + 3.14], -1)
    goals = -x0[..., :2]
    w = torch.exp(torch.rand(B, n, generator=g, dtype=torch.float64) * 6.9)
    net = Network(Unicycle(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(goals))
    kw = dict(weights=w, dt=0.01, bounds=InputBounds("norm", radius=1.0))
    tr = simulate(HamiltonFilter(net, rule=RuleOptions(team="global"), **kw), x0, steps=40, record_edges=False)
    st_ = tr.steps
    assert st_["bound_holds"].all(), int((~st_["bound_holds"]).sum())
    assert (st_["deficit_agents"] > 0).any(), "the run should have infeasible rules"
    assert not st_["residual_alarm"].any()


def test_team_option_validation():
    with pytest.raises(ValueError, match="rule.team must be one of"):
        RuleOptions(team="globl")
    with pytest.raises(ValueError, match="needs rule.enabled=true"):
        RuleOptions(team="global", enabled=False)


def test_damping_minimises_the_damped_objective():
    """RuleOptions(damping=d): each agent's input minimises |u - u_nom|^2 + d |u - u_prev|^2 under
    its rule and |u| <= r (checked with cvxpy + Clarabel); d = 0 is the paper's filter bit for bit."""
    net, x, w, u_prev = _scene(11)
    bounds = InputBounds("norm", radius=1.0)
    kw = dict(weights=w, dt=0.01, bounds=bounds, bounds_on="input")  # |u| <= 1, as posed to cvxpy
    base = HamiltonFilter(net, rule=RuleOptions(), **kw)(x, u_prev)
    zero = HamiltonFilter(net, rule=RuleOptions(damping=0.0), **kw)(x, u_prev)
    assert torch.equal(base.u, zero.u)
    d = 3.0
    out = HamiltonFilter(net, rule=RuleOptions(damping=d), **kw)(x, u_prev)
    assert not torch.equal(out.u, base.u)
    rows = out.rows
    checked = 0
    for b in range(w.shape[0]):
        for i in range(w.shape[1]):
            if not bool(out.qp.feasible.reshape(w.shape)[b, i]):
                continue
            u = cp.Variable(2)
            H = rows.H[b, i].numpy()
            cons = [cp.quad_form(u, H) + rows.p[b, i].numpy() @ u + float(rows.s[b, i]) <= 0, cp.norm(u) <= 1.0]
            obj = cp.sum_squares(u - out.u_nom[b, i].numpy()) + d * cp.sum_squares(u - u_prev[b, i].numpy())
            prob = cp.Problem(cp.Minimize(obj), cons)
            prob.solve(solver=cp.CLARABEL)
            if prob.status != cp.OPTIMAL:
                continue
            ui = out.u[b, i].numpy()
            ours = float(((ui - out.u_nom[b, i].numpy()) ** 2).sum() + d * ((ui - u_prev[b, i].numpy()) ** 2).sum())
            assert abs(ours - prob.value) <= 1e-6 * (1 + prob.value), (ours, prob.value)
            np.testing.assert_allclose(ui, u.value, atol=1e-4)
            checked += 1
    assert checked >= 6
    with pytest.raises(ValueError, match="rule.damping must be a finite number >= 0"):
        RuleOptions(damping=-1.0)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 100_000), m=st.sampled_from([2, 3]), kind=st.sampled_from(["norm", "box", "none"]))
def test_capability_general_H_against_clarabel(seed, m, kind):
    """m_i = min_U l_i for non-scalar PSD H (unicycles): eigenbasis trust region, box faces, or
    the unconstrained minimum, against cvxpy + Clarabel."""
    g = torch.Generator().manual_seed(seed)
    N = 6
    R = torch.randn(N, m, m, generator=g, dtype=torch.float64)
    H = R @ R.transpose(-1, -2) * torch.rand(N, 1, 1, generator=g, dtype=torch.float64)
    H[0, :, 0] = 0.0
    H[0, 0, :] = 0.0  # a flat direction
    p = torch.randn(N, m, generator=g, dtype=torch.float64) * 2
    if kind == "none":
        p[0, 0] = 0.0  # bounded along the flat direction
    s = torch.randn(N, generator=g, dtype=torch.float64)
    rows = RuleRows(H=H[None], p=p[None], s=s[None], r=torch.zeros(0))
    bounds = {"norm": InputBounds("norm", radius=0.7), "box": InputBounds("box", lower=-0.5, upper=0.8),
              "none": InputBounds()}[kind]
    f, u = capability(rows, torch.zeros(1, N, m, dtype=torch.float64), bounds=bounds)
    for i in range(N):
        x = cp.Variable(m)
        cons = {"norm": [cp.norm(x) <= 0.7], "box": [x >= -0.5, x <= 0.8], "none": []}[kind]
        prob = cp.Problem(cp.Minimize(cp.quad_form(x, cp.psd_wrap(H[i].numpy())) + p[i].numpy() @ x + float(s[i])), cons)
        try:
            prob.solve(solver=cp.CLARABEL)
        except cp.error.SolverError:
            continue
        if prob.status == cp.UNBOUNDED:
            assert float(f[0, i]) == -math.inf
            continue
        if prob.status != cp.OPTIMAL:
            continue
        assert abs(float(f[0, i]) - prob.value) <= 1e-6 * (1 + abs(prob.value)), (i, float(f[0, i]), prob.value)
        # the minimiser is admissible and attains the value
        assert float(rows.value(u)[0, i]) == pytest.approx(float(f[0, i]), rel=1e-9, abs=1e-9)


def _degenerate_rows():
    """Scenario 1, step 128 of the directed 'random rho=0' formation (examples/directed_study.py):
    agents 2-4 rest near their goals, their rule balls have radius^2 ~ -1e-11 (m_i ~ 1e-11 <=
    tol, so D is empty) and the solver returned Proj_U(u_t) there, violating the rule by up to 4."""
    p = torch.tensor([[0.0, 0.0], [0.0, 0.0], [1.5899467018520852e-06, -2.361844873011165e-06],
                      [-1.011599472411362e-05, 1.948760507342051e-05], [3.510275244783534e-07, -9.487898404714201e-07],
                      [-0.5, 0.2]], dtype=torch.float64)
    s = torch.tensor([-1.0, -0.5, 4.863665026277886e-12, 4.982454449020679e-10, 7.16315895488151e-13, -0.05],
                     dtype=torch.float64)
    target = torch.tensor([[0.3, 0.1], [0.0, -0.2], [1.8776205820731957, 1.429575809378134],
                           [0.48012555919175504, 0.37881707571183265], [0.0313901373194862, -1.3799897671281693],
                           [0.4, 0.4]], dtype=torch.float64)
    H = torch.eye(2, dtype=torch.float64).expand(6, 2, 2).clone()
    w = torch.tensor([4.39, 4.12, 896.36, 7.12, 7.58, 3.01], dtype=torch.float64)
    return RuleRows(H=H[None], p=p[None], s=s[None], r=torch.zeros(0)), w[None], target[None]


def test_team_repairs_a_paper_answer_that_violates_a_feasible_rule():
    """An agent not in D whose paper-filter input violates its rule is repaired (argmin l) and
    counted against the budget; the bound then holds.  u_own is given (the violating inputs), so
    the test does not depend on what the solver does on these rows."""
    rows, w, target = _degenerate_rows()
    bounds = InputBounds("norm", radius=2.0)
    u_bad, _ = _paper(rows, target, bounds)
    u_bad[0, 2:5] = target[0, 2:5]  # the solver's Proj_U(u_t) fallback of the measured step
    res = team_inputs(rows, w, target, u_bad, bounds=bounds, mode="global", tol=TOL)
    assert not bool(res.deficit.any())
    assert res.repaired[0].tolist() == [False, False, True, True, True, False]
    lval = rows.value(res.u)
    assert bool((lval[0, 2:5] <= 1e-9).all()), lval
    total = float((w * lval).sum())
    before = float((w * rows.value(u_bad)).sum())
    assert before > 1.0  # the paper's inputs were far above the bound
    assert total <= float(res.bound[0]) + 1e-9, (total, float(res.bound[0]))
    # agents whose answers were fine are untouched
    assert torch.equal(res.u[0, [0, 1, 5]], u_bad[0, [0, 1, 5]])


def test_team_rule_meets_the_bound_on_the_degenerate_rows_with_the_solver():
    """The same rows through the exact solver and the team rule: whatever the solver answers,
    the team's inputs meet every feasible rule within tol and the bound."""
    rows, w, target = _degenerate_rows()
    bounds = InputBounds("norm", radius=2.0)
    u_own, _ = _paper(rows, target, bounds)
    res = team_inputs(rows, w, target, u_own, bounds=bounds, mode="global", tol=TOL)
    lval = rows.value(res.u)
    size = 1 + (res.u ** 2).sum(-1) + rows.p.norm(dim=-1) * res.u.norm(dim=-1) + rows.s.abs()
    assert bool((lval[~res.deficit] <= TOL * size[~res.deficit]).all()), lval
    assert float((w * lval).sum()) <= float(res.bound[0]) + 1e-9


@pytest.mark.parametrize("kind", ["scalar", "general"])
def test_team_inputs_of_a_scenario_do_not_depend_on_its_batch(kind):
    """Each scenario of a batch gets, bit for bit, the inputs and price it gets alone: a group
    whose price bracket has closed (and an agent whose trust-region multiplier has converged)
    stops there.  Before: bisecting on while the batch mates closed theirs moved 2 of 36
    scalar and 7 of 36 non-scalar scenarios in the last bits (up to 4e-16)."""
    r = 1.0
    bounds = InputBounds("norm", radius=r)
    for seed in range(6):
        B, n, m = 6, 5, 2
        rows, w, u_nom = _rows(seed, B, n, m, 0.4) if kind == "scalar" else _general_rows(seed, B, n, m, 0.4, r)
        u_own, _ = _paper(rows, u_nom, bounds)
        res = team_inputs(rows, w, u_nom, u_own, bounds=bounds)
        assert bool((res.price > 0).any()), "some budget should bind"
        for b in range(B):
            one = RuleRows(H=rows.H[b:b + 1], p=rows.p[b:b + 1], s=rows.s[b:b + 1], r=rows.r)
            alone = team_inputs(one, w[b:b + 1], u_nom[b:b + 1], u_own[b:b + 1], bounds=bounds)
            assert torch.equal(alone.u[0], res.u[b]), (seed, b)
            assert torch.equal(alone.price[0], res.price[b]), (seed, b)
