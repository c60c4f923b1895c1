"""Actuator limits on what the robot receives: ``bounds_on="command"`` bounds ``u + u_N``.

For an induced coupling the robot receives the filtered input plus the coupling's input
command ``u_N`` (``Network.induced_input``).  By default the bounds hold for that total;
``bounds_on="input"`` keeps the paper's meaning (``u`` alone in ``U``).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.optimize import minimize

from netalt import (DoubleIntegrator, HamiltonFilter, InputBounds, LookaheadGoal, Network, QuadraticGoal, Repulsion,
                    SingleIntegrator, Unicycle, simulate)
from netalt.filter import _in_command
from netalt.scenarios import ScenarioError, apply_overrides, build, get_builtin, validate_spec

F64 = torch.float64
LO = torch.tensor([-0.5, -2.0], dtype=F64)
HI = torch.tensor([0.5, 2.0], dtype=F64)


def _box_violation(a: torch.Tensor) -> torch.Tensor:
    return torch.clamp(torch.maximum(LO - a, a - HI), min=0).amax(-1)


def _unicycle_ring(n=4, radius=0.3):
    ang = torch.arange(n, dtype=F64) * 2 * math.pi / n
    x0 = torch.stack([radius * torch.cos(ang), radius * torch.sin(ang), ang + math.pi + 0.6], -1)
    net = Network(Unicycle(0.1), n=n, couplings=[Repulsion(0.1, 0.5)],
                  certificate=QuadraticGoal(-x0[:, :2], sigma1=0.3, sigma2=0.3))
    return net, x0


def _swap8():
    n = 8
    ang = torch.arange(n, dtype=F64) * 2 * math.pi / n
    x0 = torch.stack([torch.cos(ang), torch.sin(ang)], -1)
    net = Network(SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(-x0))
    return net, x0, [1e6, 1e3] + [1.0] * 6


@pytest.fixture(scope="module")
def unicycle_runs():
    net, x0 = _unicycle_ring()
    out = {}
    for on in ("input", "command"):
        filt = HamiltonFilter(net, weights=[1.0 + k for k in range(net.n)], dt=0.01,
                              bounds=InputBounds("box", lower=LO, upper=HI), bounds_on=on)
        out[on] = simulate(filt, x0, steps=12)
    return out


def test_unicycle_total_command_within_box(unicycle_runs):
    tr = unicycle_runs["command"]
    cmd = torch.as_tensor(tr.command)
    assert not tr.cut
    assert float(_box_violation(cmd).max()) <= 1e-9
    # The coupling is active: the filtered input alone leaves the box, the total does not.
    assert float(_box_violation(torch.as_tensor(tr.u)).max()) > 0.1
    feas = tr.feasible.astype(bool)
    assert feas.mean() > 0.9 and float(tr.rule_lhs[feas].max()) <= 1e-8


def test_unicycle_input_mode_keeps_the_old_meaning(unicycle_runs):
    """``bounds_on="input"``: ``u`` in the box, and the total command then leaves it (the issue)."""
    tr = unicycle_runs["input"]
    assert float(_box_violation(torch.as_tensor(tr.u)).max()) <= 1e-9
    assert float(_box_violation(torch.as_tensor(tr.command)).max()) > 0.05


def test_command_is_u_plus_induced_input():
    net, x0 = _unicycle_ring()
    filt = HamiltonFilter(net, weights=[1.0] * net.n, dt=0.01, bounds=InputBounds("box", lower=LO, upper=HI))
    x = x0.unsqueeze(0)
    out = filt(x, torch.zeros(1, net.n, 2, dtype=F64))
    u_n = net.induced_input(x, net.edges(x))
    y = net.output(x)[0]
    th = x[0, :, 2]
    assert u_n.shape == (1, net.n, 2)
    torch.testing.assert_close(out.command, out.u + u_n)
    # Moving the output with the induced velocity: T(theta) u_N = sum of pair() over in-edges.
    T = torch.stack([torch.stack([torch.cos(th), -0.1 * torch.sin(th)], -1),
                     torch.stack([torch.sin(th), 0.1 * torch.cos(th)], -1)], -2)
    e = out.edges[0]
    pair = net.couplings[0].pair(x[0, e.dst], x[0, e.src], y[e.dst], y[e.src], e)
    want = torch.zeros(net.n, 2, dtype=F64).index_add(0, e.dst, pair)
    assert e.num_edges > 0
    torch.testing.assert_close((T @ u_n[0].unsqueeze(-1)).squeeze(-1), want)


@pytest.mark.parametrize("on", ["input", "command"])
def test_double_integrator_total_command_within_box(on):
    """Issue 10's other induced case: double integrators whose repulsion becomes an acceleration
    command (``velocity_to_input``: ``(v - x_vel) / tau``). Four on a ring of 0.3 under
    ``|a| <= 0.5``: with "command" every total command is in the box while the filtered input
    alone leaves it (measured 1.84); with "input" ``u`` is in it and the total reaches 0.83."""
    n = 4
    ang = torch.arange(n, dtype=F64) * 2 * math.pi / n
    pos = torch.stack([0.3 * torch.cos(ang), 0.3 * torch.sin(ang)], -1)
    x0 = torch.cat([pos, torch.zeros(n, 2, dtype=F64)], -1)
    net = Network(DoubleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=LookaheadGoal(-pos, tau=0.5))
    filt = HamiltonFilter(net, weights=[1.0 + k for k in range(n)], dt=0.01,
                          bounds=InputBounds("box", lower=-0.5, upper=0.5), bounds_on=on)
    tr = simulate(filt, x0, steps=12)
    assert not tr.cut
    over_u = float(np.abs(tr.u).max()) - 0.5
    over_cmd = float(np.abs(tr.command).max()) - 0.5
    if on == "command":
        assert over_cmd <= 1e-9 and over_u > 0.1
        feas = tr.feasible.astype(bool)
        assert feas.all() and float(tr.rule_lhs.max()) <= 1e-8
    else:
        assert over_u <= 1e-9 and over_cmd > 0.1


@pytest.mark.parametrize("on", ["input", "command"])
def test_norm_bound_on_single_integrator_commands(on):
    """The paper's two-agent swap (first-order rule, go-to-goal nominal) under |.| <= 1: in
    "command" mode the total command stays in the ball; in "input" mode u does, and the
    total reaches 1.19 while the agents pass each other."""
    spec = apply_overrides(get_builtin("swap2-weighted"), [f"bounds.on={on}", "steps=200"])
    b = build(spec)
    tr = simulate(b.filter, b.x0, steps=b.steps)
    assert not tr.cut and tr.feasible.all()
    assert float(tr.rule_lhs.max()) <= 1e-9
    speed_u, speed_cmd = np.linalg.norm(tr.u, axis=-1).max(), np.linalg.norm(tr.command, axis=-1).max()
    if on == "command":
        assert speed_cmd <= 1.0 + 1e-9
    else:
        assert speed_u <= 1.0 + 1e-9 and speed_cmd > 1.1


def test_baseline_projects_the_command():
    net, x0, w = _swap8()
    from netalt import RuleOptions

    filt = HamiltonFilter(net, weights=w, dt=0.01, rule=RuleOptions(enabled=False), bounds=InputBounds("norm", radius=0.3))
    tr = simulate(filt, x0, steps=60)
    assert float(np.linalg.norm(tr.command, axis=-1).max()) <= 0.3 + 1e-12
    # Where the nominal total is inside the ball, nothing is changed.
    inside = np.linalg.norm(tr.u_nom + (tr.command - tr.u), axis=-1) <= 0.3
    np.testing.assert_allclose(tr.u[inside], tr.u_nom[inside], atol=1e-12)


def test_against_slsqp_in_command_mode():
    """One step of the filter equals an independent solve of min |u - u_nom|^2 s.t. the rule
    and |u + u_N| <= r (scipy SLSQP from several starts)."""
    net, x0, w = _swap8()
    r = 0.8
    filt = HamiltonFilter(net, weights=w, dt=0.01, bounds=InputBounds("norm", radius=r))
    x = (0.45 * x0).unsqueeze(0)  # close enough for the repulsion to act
    u_prev = 0.3 * torch.randn(1, net.n, 2, dtype=F64, generator=torch.Generator().manual_seed(3))
    out = filt(x, u_prev)
    u_n = (out.command - out.u)[0]
    assert float(u_n.norm(dim=-1).max()) > 0.05
    rows = out.rows
    checked = 0
    for i in range(net.n):
        if not bool(out.qp.feasible[i]):
            continue
        H, p, s = rows.H[0, i].numpy(), rows.p[0, i].numpy(), float(rows.s[0, i])
        un, c = out.u_nom[0, i].numpy(), u_n[i].numpy()
        # The rule in units of its own size (|s| reaches 3e5 here): feasibility to 1e-9 relative,
        # as the solver certifies it, not absolute (which is below the rounding of the terms).
        scale = 1.0 + abs(s) + float(np.abs(p).sum()) + float(np.abs(H).sum())
        cons = [{"type": "ineq", "fun": lambda u: -(u @ H @ u + p @ u + s) / scale},
                {"type": "ineq", "fun": lambda u: r * r - (u + c) @ (u + c)}]
        best = None
        for start in (np.zeros(2), -c, un, out.u[0, i].numpy() + 0.1):
            res = minimize(lambda u: (u - un) @ (u - un), start, constraints=cons, method="SLSQP",
                           options={"ftol": 1e-14, "maxiter": 500})
            ok = res.success and min(f["fun"](res.x) for f in cons) >= -1e-9
            if ok and (best is None or res.fun < best.fun):
                best = res
        assert best is not None
        got = out.u[0, i].numpy()
        assert np.linalg.norm(got - best.x) <= 1e-5 * (1 + np.linalg.norm(best.x)), (i, got, best.x)
        checked += 1
    assert checked >= 6


def test_in_command_rewrites_the_rule_exactly():
    """``u^T H u + p.u + s`` at ``u`` equals the rewritten rule at ``v = u + c``, for random
    symmetric (indefinite) H."""
    from netalt.rule import RuleRows

    g = torch.Generator().manual_seed(0)
    B, n, m = 3, 4, 3
    A = torch.randn(B, n, m, m, dtype=F64, generator=g)
    H = A + A.transpose(-1, -2)
    p, c, u = (torch.randn(B, n, m, dtype=F64, generator=g) for _ in range(3))
    s = torch.randn(B, n, dtype=F64, generator=g)
    rows = RuleRows(H=H, p=p, s=s, r=torch.zeros(0, dtype=F64))
    shifted = _in_command(rows, c)
    torch.testing.assert_close(rows.value(u), shifted.value(u + c))
    assert shifted.H is H


def test_no_induced_coupling_command_is_u():
    net = Network(SingleIntegrator(), n=2, certificate=QuadraticGoal([[1.0, 0.0], [-1.0, 0.0]]))
    filt = HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=0.5))
    x = torch.tensor([[[-1.0, 0.0], [1.0, 0.0]]], dtype=F64)
    out = filt(x, torch.zeros(1, 2, 2, dtype=F64))
    assert net.induced_input(x, out.edges) is None
    assert out.command is out.u


def test_bounds_on_validated():
    net, x0, w = _swap8()
    with pytest.raises(ValueError, match=r"Invalid value for bounds_on: got 'total'"):
        HamiltonFilter(net, weights=w, dt=0.01, bounds_on="total")
    spec = get_builtin("swap8")
    spec["bounds"]["on"] = "comand"
    with pytest.raises(ScenarioError, match=r"bounds.on must be one of .* got 'comand'; did you mean 'command'"):
        validate_spec(spec)


def test_paper_scenarios_bound_the_filtered_input():
    """The paper's scenarios keep ``u_i in U_i``; other scenarios default to the command."""
    for name in ("swap2", "swap2-weighted", "swap2-offset", "swap8", "swap8-weighted"):
        assert build(get_builtin(name)).filter.bounds_on == "input", name
    assert build(get_builtin("formation-chain")).filter.bounds_on == "command"


def test_actuator_limits_script_quick(tmp_path, capsys):
    """The script behind docs/rule.md's figure runs (CI size) and its table says what the doc says."""
    import runpy
    from pathlib import Path

    mod = runpy.run_path(str(Path(__file__).resolve().parent.parent / "examples" / "actuator_limits.py"))
    mod["main"](["--out", str(tmp_path), "--quick"])
    out = capsys.readouterr().out
    assert (tmp_path / "actuator_limits.png").stat().st_size > 10_000
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in out.splitlines() if line.startswith("| `")}
    assert rows["`command`"][1] == "0.0 %" and rows["`input`"][0] == "0.0 %"
    assert float(rows["`input`"][1].rstrip(" %")) > 0


def test_barriers_in_command_mode():
    """With barriers the re-solve is posed in the command too: commands stay in the ball and the
    barrier's minimum distance holds (the separation is measured, not taken from the rows)."""
    from netalt.barriers import PairwiseDistance

    net, x0, w = _swap8()
    filt = HamiltonFilter(net, weights=w, dt=0.01, bounds=InputBounds("norm", radius=1.0),
                          barriers=[PairwiseDistance(0.3, alpha1=2.0)])
    tr = simulate(filt, x0, steps=150)
    assert not tr.cut
    assert float(np.linalg.norm(tr.command, axis=-1).max()) <= 1.0 + 1e-9
    y = tr.y[:, 0]
    gaps = np.linalg.norm(y[:, :, None] - y[:, None], axis=-1) + np.eye(8)[None] * 9
    assert gaps.min() >= 0.3 - 1e-3
    assert int(tr.barrier_resolved.sum()) > 100  # the barrier acted (without it the gap falls to 0.04)
