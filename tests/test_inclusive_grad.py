"""HamiltonFilter(objective="inclusive") in differentiable runs: the rule's minimiser over U is
solved once (no QP) and carries its implicit derivative, checked against central differences;
where no minimiser exists a gradient request raises, naming the option."""
import pytest
import torch

import netalt.filter as filter_module
from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator
from netalt.capability import least_values
from netalt.diff import rollout, weighted_goal_cost
from netalt.inclusive import attach_least
from netalt.qp import validate

F64 = torch.float64
GOALS = torch.tensor([[0.6, 0.0], [-0.6, 0.0]], dtype=F64)

pytestmark = pytest.mark.usefixtures("one_thread")


def _cost(x0, w, bounds, steps=5):
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=0.1, delta=0.8, cutoff="smooth")],
                  certificate=QuadraticGoal(GOALS, sigma1=1.0, sigma2=1.0))
    filt = HamiltonFilter(net, weights=w, dt=0.05, bounds=bounds, objective="inclusive")
    run = rollout(filt, x0, steps=steps)
    return weighted_goal_cost(run, torch.tensor([1.0, 5.0], dtype=F64), dt=0.05).sum(), run


@pytest.mark.parametrize("bounds", [InputBounds("norm", radius=5.0), InputBounds("box", lower=-3.0, upper=2.0)],
                         ids=["norm", "box"])
def test_inclusive_rollout_gradient_matches_central_differences(bounds):
    """Before: ``run['u']`` had no graph (the minimiser was computed under no_grad), so the
    gradient missed every path through the inputs (0 for the weights, where FD gives 1e-2)."""
    x0 = torch.tensor([[-0.6, 0.05], [0.6, -0.05]], dtype=F64, requires_grad=True)
    w = torch.tensor([1.0, 5.0], dtype=F64, requires_grad=True)
    c, run = _cost(x0, w, bounds)
    assert run["u"].requires_grad
    gx, gw = torch.autograd.grad(c, (x0, w))
    h = 1e-6
    with torch.no_grad():
        fdx = torch.zeros_like(x0)
        for i in range(2):
            for j in range(2):
                e = torch.zeros_like(x0)
                e[i, j] = h
                fdx[i, j] = (_cost(x0 + e, w, bounds)[0] - _cost(x0 - e, w, bounds)[0]) / (2 * h)
        fdw = torch.zeros_like(w)
        for i in range(2):
            e = torch.zeros_like(w)
            e[i] = h
            fdw[i] = (_cost(x0, w + e, bounds)[0] - _cost(x0, w - e, bounds)[0]) / (2 * h)
    assert fdw.abs().max() > 1e-6  # the weights do move the inputs here (only through u)
    torch.testing.assert_close(gx, fdx, rtol=1e-6, atol=1e-8)
    torch.testing.assert_close(gw, fdw, rtol=1e-6, atol=1e-8)


def _problems(kind):
    """Random one-row problems (N = 12, m = 2 or 3): scalar and general PSD H, some with a flat
    direction (H of rank one), around targets that some minimisers are chosen closest to."""
    g = torch.Generator().manual_seed({"none": 1, "box": 2, "norm": 3}[kind])
    out = []
    for m in (2, 3):
        N = 12
        L = torch.randn(N, m, m, generator=g, dtype=F64)
        H = L @ L.transpose(-1, -2) * 0.5 + 0.1 * torch.eye(m, dtype=F64)  # PD well inside (FD stays convex)
        H[:3] = torch.eye(m, dtype=F64) * torch.rand(3, 1, 1, generator=g, dtype=F64)
        v = torch.randn(N, m, generator=g, dtype=F64)
        if kind != "none":  # rank one: flat directions (the minimiser closest to the target)
            H[3:6] = v[3:6, :, None] * v[3:6, None, :]
        p = torch.randn(N, m, generator=g, dtype=F64) * 2
        if kind != "none":  # p in the range of H: the flat directions are flat for l too
            p[3:6] = v[3:6] * torch.randn(3, 1, generator=g, dtype=F64)
        s = torch.randn(N, generator=g, dtype=F64)
        t = torch.randn(N, m, generator=g, dtype=F64)
        bounds = {"none": InputBounds(), "box": InputBounds("box", lower=-0.7, upper=0.5),
                  "norm": InputBounds("norm", radius=0.6)}[kind]
        out.append((H, p, s, t, bounds))
    return out


def _least(H, p, s, t, bounds, grad):
    P = validate(H, p, s, t, bounds, None, None, 1e-9, 50)
    with torch.no_grad():
        u, f = least_values(P)
    return attach_least(P, u) if grad else u


@pytest.mark.parametrize("kind", ["none", "box", "norm"])
def test_attach_least_matches_central_differences(kind):
    """The implicit derivative of argmin_U l(u) with respect to H, p and the target, agent by
    agent, against central differences of the no-grad minimiser (least_values)."""
    for H, p, s, t, bounds in _problems(kind):
        N, m = t.shape
        base = _least(H, p, s, t, bounds, False)
        h = 1e-6
        for name in ("H", "p", "t"):
            data = {"H": H, "p": p, "t": t}
            x = data[name].clone().requires_grad_(True)
            args = {**data, name: x}
            Hs = 0.5 * (args["H"] + args["H"].transpose(-1, -2))
            u = _least(Hs, args["p"], s, args["t"], bounds, True)
            assert torch.equal(u.detach(), base)  # the value bit for bit
            d = torch.randn(x.shape, generator=torch.Generator().manual_seed(7), dtype=F64)
            if name != "t" and kind != "none":  # H, p of rank-one agents only along their structure
                d[3:6] = 0.0  # (leaving it, the minimiser jumps to a bound: no derivative exists)
            # directional derivative per agent: d/de sum_k u_k(x + e d)
            (gx,) = torch.autograd.grad(u.sum(), x)
            ad = (gx * d).flatten(1).sum(-1)
            with torch.no_grad():
                def at(sign):
                    a = {**data, name: data[name] + sign * h * d}
                    return _least(0.5 * (a["H"] + a["H"].transpose(-1, -2)), a["p"], s, a["t"], bounds, False).sum(-1)
                fd = (at(1) - at(-1)) / (2 * h)
            torch.testing.assert_close(ad, fd, rtol=1e-5, atol=1e-6, msg=lambda msg: f"{kind} m={m} d/d{name}: {msg}")


def test_inclusive_solves_no_qp(monkeypatch):
    """The inclusive answer is computed once: the QP the old filter solved and then discarded
    is not called, and the step's QPResult is the verdict at the applied input."""
    def no_qp(*a, **k):
        raise AssertionError("objective='inclusive' must not solve the tracking QP")

    monkeypatch.setattr(filter_module, "solve", no_qp)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=0.1, delta=0.8)], certificate=QuadraticGoal(GOALS))
    filt = HamiltonFilter(net, weights=[1.0, 5.0], dt=0.05, bounds=InputBounds("norm", radius=1.0), objective="inclusive")
    x = torch.tensor([[[-0.6, 0.05], [0.6, -0.05]]], dtype=F64)
    out = filt(x, torch.zeros(1, 2, 2, dtype=F64))
    rv = out.rows.value(out.u).reshape(-1)
    torch.testing.assert_close(out.qp.rule_value, rv)
    assert torch.equal(out.qp.feasible, out.qp.fallback == 0)
    assert torch.equal(out.qp.u.reshape(out.u.shape), out.u)


def test_inclusive_gradient_without_a_minimiser_raises():
    """No bounds and a linear rule (h = 0: the first-order rule of single integrators): the
    rule is unbounded below, there is no minimiser, so a gradient request raises, naming the option."""
    from netalt import RuleOptions

    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=0.1, delta=0.8)], certificate=QuadraticGoal(GOALS))
    w = torch.tensor([1.0, 5.0], dtype=F64, requires_grad=True)
    filt = HamiltonFilter(net, weights=w, dt=0.05, objective="inclusive", rule=RuleOptions(order="first"))
    x = torch.tensor([[[-0.6, 0.05], [0.6, -0.05]]], dtype=F64)
    with pytest.raises(ValueError, match="objective='inclusive'"):
        filt(x, torch.zeros(1, 2, 2, dtype=F64), create_graph=True)
    with torch.no_grad():  # without a gradient the run goes on as before
        filt(x, torch.zeros(1, 2, 2, dtype=F64))
