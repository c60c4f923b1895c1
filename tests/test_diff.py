"""Differentiable runs (netalt.diff) and the implicit derivative of the exact QP solver:
autograd gradients against central finite differences."""
import warnings

import pytest
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator
from netalt.diff import rollout, soft_time_to_goal, weighted_arrival_cost, weighted_goal_cost
from netalt.qp import solve

DT = torch.float64
I2 = torch.eye(2, dtype=DT)


pytestmark = pytest.mark.usefixtures("one_thread")


def _t(*v):
    return torch.tensor(v, dtype=DT)


# ---- QP level ----------------------------------------------------------------------------

# (name, h, p, s, u_nom, bounds, expected active set)
QP_CASES = [
    ("inactive, no bound", 1.0, _t(1.0, -0.5), -2.0, _t(0.3, 0.2), InputBounds(), "inactive"),
    ("inactive, norm bound active", 1.0, _t(1.0, -0.5), -2.0, _t(1.3, 0.2), InputBounds("norm", radius=1.0), "inactive"),
    ("rule only: ball", 1.0, _t(1.0, -0.5), -0.2, _t(1.0, 0.8), InputBounds(), "rule"),
    ("rule only: half-space", 0.0, _t(1.0, -0.5), -0.2, _t(1.0, 0.8), InputBounds(), "rule"),
    ("rule only: ball, norm bound slack", 1.0, _t(1.0, -0.5), -0.2, _t(0.6, 0.5), InputBounds("norm", radius=2.0), "rule"),
    ("rule only: ball, box slack", 0.5, _t(1.0, -0.5), -0.2, _t(0.6, 0.5), InputBounds("box", lower=-2.0, upper=2.0), "rule"),
    ("rule + norm bound: ball", 1.0, _t(2.0, 0.3), -0.2, _t(1.0, 2.0), InputBounds("norm", radius=_t(0.6)[0]), "both"),
    ("rule + norm bound: half-space", 0.0, _t(3.0, -0.5), 0.5, _t(2.0, 1.5), InputBounds("norm", radius=1.0), "both"),
    ("rule + box face: half-space", 0.0, _t(1.0, 0.2), -0.5, _t(2.0, 1.5), InputBounds("box", lower=-1.0, upper=1.0), "both"),
    ("rule + box face: ball", 1.0, _t(2.0, 0.3), -0.2, _t(1.0, 2.0), InputBounds("box", lower=-1.0, upper=0.5), "both"),
    ("infeasible (fallback 1)", 1.0, _t(1.0, -0.5), 3.0, _t(0.6, 0.5), InputBounds("norm", radius=1.0), "infeasible"),
]


def _solve(h, p, s, u0, bounds):
    return solve((h * I2)[None], p[None], s.reshape(1), u0[None], bounds=bounds, solver="exact")


def _active_set(res, bounds):
    u = res.u[0].detach()
    on_rule = abs(float(res.rule_value[0].detach())) <= 1e-9
    if bounds.kind == "norm":
        on_bound = abs(float(u.norm()) - float(bounds.radius)) <= 1e-9
    elif bounds.kind == "box":
        on_bound = bool(((u - bounds.lower).abs() <= 1e-12).any() | ((u - bounds.upper).abs() <= 1e-12).any())
    else:
        on_bound = False
    if not bool(res.feasible[0]):
        return "infeasible"
    return "both" if on_rule and on_bound else "rule" if on_rule else "inactive"


@pytest.mark.parametrize("name,h,p,s,u0,bounds,expected", QP_CASES, ids=[c[0] for c in QP_CASES])
def test_exact_qp_derivative_matches_finite_differences(name, h, p, s, u0, bounds, expected):
    theta = torch.cat([_t(h), p, _t(s), u0])  # (h, p, s, u_nom)

    def u_of(th):
        return _solve(th[0], th[1:3], th[3], th[4:6], bounds).u[0]

    th = theta.clone().requires_grad_(True)
    res = _solve(th[0], th[1:3], th[3], th[4:6], bounds)
    assert _active_set(res, bounds) == expected
    # the differentiable answer is the no-grad answer, bit for bit
    plain = _solve(theta[0], theta[1:3], theta[3], theta[4:6], bounds)
    assert not plain.u.requires_grad
    assert torch.equal(res.u.detach(), plain.u)
    J = torch.stack([torch.autograd.grad(res.u[0, k], th, retain_graph=True)[0] for k in range(2)])
    eps = 1e-6
    Jfd = torch.zeros_like(J)
    with torch.no_grad():
        for j in range(theta.numel()):
            e = torch.zeros_like(theta)
            e[j] = eps
            if j == 0 and h == 0.0:  # h >= 0 is the solver's domain: one-sided at h = 0
                Jfd[:, j] = (-3 * u_of(theta) + 4 * u_of(theta + e) - u_of(theta + 2 * e)) / (2 * eps)
            else:
                Jfd[:, j] = (u_of(theta + e) - u_of(theta - e)) / (2 * eps)
    if expected == "inactive" and bounds.kind == "none":
        assert torch.equal(J[:, 4:6], I2)  # u = u_nom
    assert torch.isfinite(J).all()
    # measured: max |J - Jfd| <= 1e-9 over these cases (FD truncation + rounding at eps = 1e-6)
    torch.testing.assert_close(J, Jfd, rtol=1e-7, atol=1e-8)


def test_exact_qp_derivative_batched_random():
    g = torch.Generator().manual_seed(3)
    N = 8
    h = torch.rand(N, generator=g, dtype=DT)
    p = torch.randn(N, 2, generator=g, dtype=DT) * 2
    s = torch.randn(N, generator=g, dtype=DT)
    u0 = torch.randn(N, 2, generator=g, dtype=DT) * 2
    for bounds in (InputBounds(), InputBounds("norm", radius=1.0), InputBounds("box", lower=-1.0, upper=1.0)):
        pg, sg, ug = (t.clone().requires_grad_(True) for t in (p, s, u0))
        u = solve(h[:, None, None] * I2, pg, sg, ug, bounds=bounds, solver="exact").u
        wts = torch.randn(N, 2, generator=g, dtype=DT)
        grads = torch.autograd.grad((wts * u).sum(), (pg, sg, ug))
        for k, (base, gr) in enumerate(zip((p, s, u0), grads)):
            fd = torch.zeros_like(base)
            for idx in range(base.numel()):
                e = torch.zeros_like(base).reshape(-1)
                e[idx] = 1e-6
                e = e.reshape(base.shape)
                args = [p, s, u0]
                args[k] = base + e
                up = solve(h[:, None, None] * I2, *args, bounds=bounds, solver="exact").u
                args[k] = base - e
                um = solve(h[:, None, None] * I2, *args, bounds=bounds, solver="exact").u
                fd.reshape(-1)[idx] = ((wts * (up - um)).sum() / 2e-6)
            torch.testing.assert_close(gr, fd, rtol=1e-7, atol=1e-8)  # measured <= 3.2e-10


# ---- rollouts -----------------------------------------------------------------------------

X0 = torch.tensor([[-1.0, 0.05], [1.0, -0.05], [0.05, 1.0]], dtype=DT)
GOALS = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]], dtype=DT)
DT_STEP = 0.05


def _run(w, s1, gamma, bounds, steps, integrator):
    net = Network(SingleIntegrator(), n=3, couplings=[Repulsion(gamma=gamma, delta=0.8, cutoff="smooth")],
                  certificate=QuadraticGoal(GOALS, sigma1=s1, sigma2=1.0))
    filt = HamiltonFilter(net, weights=w, dt=DT_STEP, solver="exact", bounds=bounds)
    return rollout(filt, X0, steps=steps, integrator=integrator)


@pytest.mark.parametrize("bounds,integrator,steps", [
    (InputBounds("norm", radius=1.0), "euler", 30),
    (InputBounds(), "rk4", 20),
])
def test_rollout_gradient_matches_finite_differences(bounds, integrator, steps, monkeypatch):
    """d cost / d (w, sigma1, gamma) of a 3-agent swap through filter, exact QP and integrator."""
    theta0 = _t(1.0, 3.0, 2.0, 1.0, 0.1)  # w (3), sigma1, gamma

    def cost(th):
        run = _run(th[:3], th[3], th[4], bounds, steps, integrator)
        return weighted_goal_cost(run, th[:3], dt=DT_STEP).sum() + 3.0 * weighted_arrival_cost(run).sum(), run

    th = theta0.clone().requires_grad_(True)
    c, run = cost(th)
    (grad,) = torch.autograd.grad(c, th)
    # the scenario exercises the rule: active rules and interactions along the way
    active = ((run["u"] - run["u_nom"]).norm(dim=-1) > 1e-9).sum()
    assert int(active) >= 10
    assert run["x"].shape == (steps + 1, 1, 3, 2) and run["u"].shape == (steps, 1, 3, 2)
    fd = torch.zeros_like(theta0)
    with torch.no_grad():
        for j in range(theta0.numel()):
            hstep = 1e-6 * float(theta0[j])
            e = torch.zeros_like(theta0)
            e[j] = hstep
            fd[j] = (cost(theta0 + e)[0] - cost(theta0 - e)[0]) / (2 * hstep)
    # measured: relative error <= 4e-10 (euler) and 3e-9 (rk4) at a relative step of 1e-6
    torch.testing.assert_close(grad, fd, rtol=1e-7, atol=1e-9)
    # The check has teeth: without the QP's implicit derivative (u treated as a constant of
    # the data) the gradient is wrong by far more than the tolerance.
    import netalt.qp._exact

    monkeypatch.setattr(netalt.qp._exact, "attach_gradients", lambda P, u, feasible, infeas: u.detach())
    th = theta0.clone().requires_grad_(True)
    (cut,) = torch.autograd.grad(cost(th)[0], th)
    assert float(((cut - fd).abs() / fd.abs()).max()) > 1e-2


def test_lie_terms_keep_the_neighbours_influence():
    """With create_graph=True and x on the graph, d(terms)/dx includes the source states of the
    edges (the per-edge leaves of the term computation must stay connected to x)."""
    from netalt.terms import lie_terms

    net = Network(SingleIntegrator(), n=3, couplings=[Repulsion(gamma=0.1, delta=0.8, cutoff="smooth")],
                  certificate=QuadraticGoal(GOALS))
    x0 = torch.tensor([[[-0.2, 0.05], [0.2, -0.05], [0.05, 0.3]]], dtype=DT)

    def terms(x):
        t = lie_terms(net, x, create_graph=True)
        return torch.cat([t.LfV.reshape(-1), t.Lf2V.reshape(-1), t.cross_f, t.cross_g.reshape(-1),
                          t.LgLfV.reshape(-1)])

    x = x0.clone().requires_grad_(True)
    y = terms(x)
    J = torch.stack([torch.autograd.grad(y[k], x, retain_graph=True)[0].reshape(-1) for k in range(y.numel())])
    Jfd = torch.zeros_like(J)
    for j in range(6):
        e = torch.zeros(6, dtype=DT)
        e[j] = 1e-6
        Jfd[:, j] = (terms((x0.reshape(-1) + e).reshape(1, 3, 2)) - terms((x0.reshape(-1) - e).reshape(1, 3, 2))).detach() / 2e-6
    assert bool((Jfd[:3, 2:].abs() > 0.1).any())  # neighbours matter here
    torch.testing.assert_close(J, Jfd, rtol=1e-7, atol=1e-8)  # measured max |J - Jfd| 2.7e-10


def test_importance_keeps_graph_and_values_match_simulate():
    from netalt import simulate

    w = _t(1.0, 3.0, 2.0).requires_grad_(True)
    run = _run(w, 1.0, 0.1, InputBounds("norm", radius=1.0), 25, "rk4")
    assert run["weights"].requires_grad
    soft_time_to_goal(run, dt=DT_STEP, radius=1.0, temperature=0.5).sum().backward()
    assert w.grad is not None and torch.isfinite(w.grad).all() and bool((w.grad != 0).any())
    # the differentiable rollout computes the same run as the simulator
    net = Network(SingleIntegrator(), n=3, couplings=[Repulsion(gamma=0.1, delta=0.8, cutoff="smooth")],
                  certificate=QuadraticGoal(GOALS, sigma1=1.0, sigma2=1.0))
    traj = simulate(HamiltonFilter(net, weights=w.detach(), dt=DT_STEP, solver="exact",
                                   bounds=InputBounds("norm", radius=1.0)), X0, steps=25, integrator="rk4")
    assert torch.equal(run["x"].detach()[:, 0], torch.as_tensor(traj.x[:, 0]))


def test_qpth_path_carries_the_exact_solvers_gradient():
    """The qpth path's answers carry the implicit derivative of the optimum: equal to the exact
    solver's (checked against finite differences in tests/test_qp_general.py) and to central
    differences of the qpth path itself, on agents away from an active-set switch."""
    import numpy as np
    from netalt.qp import InputBounds as QB

    rng = np.random.default_rng(4)
    N, m = 10, 2
    M = rng.normal(size=(N, m, m))
    H = torch.tensor(M @ M.transpose(0, 2, 1) / m + 0.1 * np.eye(m))  # not h I
    p0 = torch.tensor(rng.normal(size=(N, m)))
    s = torch.tensor(rng.uniform(-0.5, 0.5, size=N))
    u0 = torch.tensor(rng.normal(size=(N, m)) * 2)
    c = torch.tensor(rng.normal(size=(N, m)))
    bounds = QB("box", lower=-1.5, upper=1.5)
    grads, vals = {}, {}
    for solver in ("qpth", "exact"):
        p = p0.clone().requires_grad_(True)
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no "not differentiable" warning any more
            res = solve(H, p, s, u0, bounds=bounds, solver=solver)
        assert res.u.requires_grad
        ok = res.feasible & (res.fallback == 0)
        (grads[solver],) = torch.autograd.grad((c * res.u)[ok].sum(), p)
        vals[solver] = (res.u.detach(), ok)
    both = vals["qpth"][1] & vals["exact"][1]
    assert both.sum() >= N // 2
    assert torch.allclose(vals["qpth"][0][both], vals["exact"][0][both], atol=1e-7)
    assert torch.allclose(grads["qpth"][both], grads["exact"][both], rtol=1e-5, atol=1e-7)
    assert bool((grads["qpth"][both] != 0).any())
    h = 1e-4
    for j in range(m):
        e = torch.zeros_like(p0)
        e[:, j] = h
        up = solve(H, p0 + e, s, u0, bounds=bounds, solver="qpth").u
        um = solve(H, p0 - e, s, u0, bounds=bounds, solver="qpth").u
        u_c = vals["qpth"][0]
        fd = (c * (up - um)).sum(-1) / (2 * h)
        smooth = (c * (up + um - 2 * u_c)).sum(-1).abs() < 1e-6
        sel = both & smooth
        assert sel.sum() >= 3
        assert torch.allclose(grads["qpth"][sel, j], fd[sel], rtol=1e-4, atol=1e-6), (j, grads["qpth"][sel, j], fd[sel])
