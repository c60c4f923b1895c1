"""The Theorem 1 monitor (netalt.monitor): the fields, and an alarm that can fire."""
import dataclasses

import numpy as np
import pytest
import torch

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, RuleOptions,
                    SingleIntegrator, simulate)
from netalt.metrics import compute_metrics
from netalt.monitor import MONITOR_FIELDS
from netalt.rule import input_rate
from netalt.scenarios import build, get_builtin


def _scene(n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    x0 = torch.rand(1, n, 2, generator=g, dtype=torch.float64) * 0.6
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * 2 - 1
    net = Network(SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)],
                  certificate=QuadraticGoal(goals, sigma1=1.0, sigma2=1.0))
    return net, x0


class _Liar(HamiltonFilter):
    """A filter that reports agent 0 feasible but applies an input that breaks its rule:
    the input is pushed along the rule's gradient until ``l_0(u) >= 0.1``."""

    def __call__(self, x, u_prev, t=0.0, *, create_graph=False):
        out = super().__call__(x, u_prev, t, create_graph=create_graph)
        rows, u = out.rows, out.u.clone()
        g = 2 * torch.einsum("bkl,bl->bk", rows.H[:, 0], u[:, 0]) + rows.p[:, 0]
        lval = rows.value(u)[:, 0]
        step = (0.1 - lval).clamp(min=0) / g.norm(dim=-1).clamp(min=1e-12)
        u[:, 0] = u[:, 0] + step.unsqueeze(-1) * g / g.norm(dim=-1, keepdim=True).clamp(min=1e-12)
        udot = input_rate(u, u_prev=u_prev, u_nom=out.u_nom, dt=self.dt, options=self.rule)
        return dataclasses.replace(out, u=u, udot=udot)


def test_monitor_fires_on_an_agent_reported_feasible_with_a_violated_rule():
    net, x0 = _scene()
    kw = dict(weights=[1.0, 3.0, 1.0, 10.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=5.0))
    honest = simulate(HamiltonFilter(net, **kw), x0, steps=40)
    lying = simulate(_Liar(net, **kw), x0, steps=40)
    assert set(MONITOR_FIELDS) <= set(lying.steps)
    assert not honest.residual_alarm.any()
    reported = lying.feasible[:, 0, 0]
    assert reported.sum() >= 30  # agent 0 is reported feasible on most steps
    np.testing.assert_array_equal(lying.residual_alarm[:, 0], reported)
    np.testing.assert_allclose(lying.rule_residual[reported, 0, 0], lying.rule_lhs[reported, 0, 0])
    assert (lying.rule_residual[reported, 0, 0] >= 0.1 - 1e-12).all()
    # The old check cannot see it: with exact accounting sum w phi2 = sum w lhs <= sum w max(lhs, 0).
    assert lying.consistency_checked.any() and not lying.consistency_violation.any()
    # The honest filter meets Theorem 1's conclusion wherever every rule was feasible.
    assert not honest.sum_w_phi2_positive[honest.feasible[:, 0].all(-1), 0].any()


def test_monitor_fields_against_their_definitions():
    """team_bound, deficits and the identity sum w phi2 = sum w l_i, on a run with infeasible steps."""
    net, x0 = _scene(n=6, seed=3)
    w = [1e4, 1.0, 1.0, 30.0, 1.0, 1.0]
    filt = HamiltonFilter(net, weights=w, dt=0.01, bounds=InputBounds("norm", radius=0.3))
    tr = simulate(filt, x0, steps=120)
    s = {k: v[:, 0] for k, v in tr.steps.items()}
    wts = s["weights"]
    np.testing.assert_allclose(s["sum_w_phi2"], (wts * s["rule_lhs"]).sum(-1), rtol=1e-9,
                               atol=1e-9 * float(np.abs(wts * s["rule_lhs"]).sum(-1).max() + 1))
    deficit = ~s["feasible"]
    np.testing.assert_array_equal(s["deficit_agents"], deficit.sum(-1))
    assert deficit.any(), "the scene must have infeasible steps"
    # Infeasible agents apply argmin l, so their rule value is their capability m_i.
    np.testing.assert_allclose(s["total_deficit"], (wts * np.where(deficit, s["rule_lhs"], 0)).sum(-1),
                               rtol=1e-9, atol=1e-12)
    assert (s["team_bound"] >= 0).all()
    # Where every rule is feasible the paper's filter meets the bound (Theorem 1).
    ok = s["deficit_agents"] == 0
    assert s["bound_holds"][ok].all()
    m = compute_metrics(tr)
    assert m["deficit_steps"] == int((s["deficit_agents"] > 0).sum())
    assert m["bound_holds_steps"] == int(s["bound_holds"].sum())


def test_team_rule_on_swap8_weighted_meets_the_bound_on_every_step():
    """Issue 13's target: the bound on 1000/1000 steps (the paper's filter misses it on some),
    blue's (w = 1e6) path unchanged within 1 %."""
    torch.set_num_threads(1)
    runs = {}
    for team in ("off", "global"):
        spec = get_builtin("swap8-weighted")
        spec["rule"] = {"team": team}
        b = build(spec)
        runs[team] = simulate(b.filter, b.x0, steps=b.steps)
    paper, team = runs["off"], runs["global"]
    assert team.bound_holds.all() and team.T == 1000
    assert not paper.bound_holds.all()
    assert not team.residual_alarm.any() and not paper.residual_alarm.any()
    dev = np.linalg.norm(team.x[:, 0, 0, :2] - paper.x[:, 0, 0, :2], axis=-1).max()
    length = np.linalg.norm(np.diff(paper.x[:, 0, 0, :2], axis=0), axis=-1).sum()
    assert dev <= 0.01 * length, (dev, length)


def test_monitor_capability_in_command_mode_matches_the_team_rule():
    """With bounds on the command u + u_N (bounds_on="command"), the monitor's m_i (computed from
    the rule rows shifted by u_N) equals the team rule's, which works in the command."""
    from netalt.monitor import monitor_step, undirected
    from netalt.step import take_step
    from netalt.integrators import INTEGRATORS

    net, x0 = _scene(n=6, seed=5)
    kw = dict(weights=[1e3, 1.0, 1.0, 30.0, 1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=0.4),
              bounds_on="command")
    paper, team = HamiltonFilter(net, **kw), HamiltonFilter(net, rule=RuleOptions(team="global"), **kw)
    x, u_prev = x0, torch.zeros(1, 6, 2, dtype=torch.float64)
    for k in range(30):
        s = take_step(paper, x, u_prev, k, k * 0.01, integrate=INTEGRATORS["rk4"])
        mon = monitor_step(s.out, s.parts, s.lhs, s.feasible, s.fallback, s.sigma1, s.sigma2,
                           undirected(s.out.terms.edges), bounds=kw["bounds"], exact=True, on_command=True)
        t = team(x, u_prev, k * 0.01)
        torch.testing.assert_close(mon["team_bound"], t.team.bound, rtol=1e-10, atol=1e-10)
        x, u_prev = s.x_new, s.out.u


def _monitor_both_ways(filt, x0, steps):
    """The monitor's fields on every step of a run of ``filt``, with the team rule's capability
    reused and computed again; also the number of agent-steps with an indefinite ``H``."""
    from netalt.integrators import INTEGRATORS
    from netalt.monitor import monitor_step, undirected
    from netalt.step import take_step

    x, u_prev = x0, torch.zeros(x0.shape[0], x0.shape[1], filt.net.m, dtype=torch.float64)
    pairs, indefinite = [], 0
    for k in range(steps):
        s = take_step(filt, x, u_prev, k, k * filt.dt, integrate=INTEGRATORS["rk4"])
        und = undirected(s.out.terms.edges)
        args = (s.out, s.parts, s.lhs, s.feasible, s.fallback, s.sigma1, s.sigma2, und)
        kw = dict(bounds=filt.bounds, exact=True, on_command=filt.bounds_on == "command")
        pairs.append((monitor_step(*args, reuse_team=True, **kw), monitor_step(*args, reuse_team=False, **kw)))
        indefinite += int(s.out.team.indefinite.sum())
        x, u_prev = s.x_new, s.out.u
    return pairs, indefinite


def _assert_same_monitor(pairs, *, exact=True):
    for k, (a, b) in enumerate(pairs):
        for name in MONITOR_FIELDS:
            if exact or a[name].dtype == torch.bool or not a[name].is_floating_point():
                assert torch.equal(a[name], b[name]), (k, name, a[name], b[name])
            else:
                torch.testing.assert_close(a[name], b[name], rtol=1e-12, atol=1e-12)


def test_monitor_reusing_the_team_capability_changes_nothing_psd():
    """Single integrators (H = h I, PSD), the team rule on, a run with infeasible rules, U on
    the input: every monitor field is bit for bit the same whether the team rule's capability
    is reused or the capability is solved again."""
    net, x0 = _scene(n=6, seed=3)
    w = [1e4, 1.0, 1.0, 30.0, 1.0, 1.0]
    filt = HamiltonFilter(net, weights=w, dt=0.01, bounds=InputBounds("norm", radius=0.3),
                          rule=RuleOptions(team="global"), bounds_on="input")
    pairs, indefinite = _monitor_both_ways(filt, x0, 40)
    assert indefinite == 0
    assert sum(int(a["deficit_agents"].sum()) for a, _ in pairs) > 0, "the run should have infeasible rules"
    _assert_same_monitor(pairs)


def test_monitor_reusing_the_team_capability_changes_nothing_indefinite():
    """Unicycles (indefinite L_g^2 V on some agent-steps), box and ball: the same fields either
    way; the indefinite agents are solved on the rule as given, not the team's convexified rule."""
    from netalt import Unicycle

    g = torch.Generator().manual_seed(2)
    n, B = 5, 2
    ang = torch.rand(B, n, generator=g, dtype=torch.float64) * 6.28
    x0 = torch.stack([torch.cos(ang), torch.sin(ang), ang + 3.14], -1)
    w = torch.exp(torch.rand(B, n, generator=g, dtype=torch.float64) * 6.9)
    net = Network(Unicycle(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(-x0[..., :2]))
    for bounds in (InputBounds("norm", radius=1.0), InputBounds("box", lower=[-0.6, -0.9], upper=[0.7, 0.5])):
        filt = HamiltonFilter(net, weights=w, dt=0.01, bounds=bounds, rule=RuleOptions(team="global"),
                              bounds_on="input")
        pairs, indefinite = _monitor_both_ways(filt, x0, 20)
        assert indefinite > 0
        assert sum(int(a["deficit_agents"].sum()) for a, _ in pairs) > 0
        _assert_same_monitor(pairs)


def test_monitor_reusing_the_team_capability_in_command_mode():
    """bounds_on="command": the team rule works in the command with the exact u_N, the monitor
    shifts the rows by command - u (equal to round-off): verdicts identical, values to 1e-12."""
    net, x0 = _scene(n=6, seed=5)
    filt = HamiltonFilter(net, weights=[1e3, 1.0, 1.0, 30.0, 1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=0.4),
                          bounds_on="command", rule=RuleOptions(team="global"))
    pairs, _ = _monitor_both_ways(filt, x0, 30)
    assert sum(int(a["deficit_agents"].sum()) for a, _ in pairs) > 0
    _assert_same_monitor(pairs, exact=False)


def test_monitor_keeps_the_saddle_rule_feasible_next_to_psd_rules():
    """One batch: the saddle l(u) = u_1^2 - u_2^2 + 0.5 on |u| <= 1 (least value -0.5, the
    convexified rule's is 0.5) between two PSD rules, one of them infeasible (least value 0.25).
    With the team's capability reused the monitor still gives -0.5 for the saddle (and counts one
    deficit, not two), and the same as without reuse; the team's own value there is 0.5."""
    import types

    from netalt.monitor import step_capability
    from netalt.rule import RuleRows
    from netalt.team import team_inputs

    F = torch.float64
    H = torch.stack([torch.eye(2, dtype=F), torch.diag(torch.tensor([1.0, -1.0], dtype=F)),
                     torch.tensor([[2.0, 0.5], [0.5, 1.0]], dtype=F)])[None]
    p = torch.tensor([[[0.0, 0.0], [0.0, 0.0], [0.3, -0.2]]], dtype=F)
    s = torch.tensor([[0.25, 0.5, -0.1]], dtype=F)
    rows = RuleRows(H=H, p=p, s=s, r=None)
    u = torch.tensor([[[0.1, 0.0], [0.3, 0.1], [0.0, 0.2]]], dtype=F)
    bounds = InputBounds("norm", radius=1.0)
    team = team_inputs(rows, torch.ones(1, 3, dtype=F), u, u, bounds=bounds)
    assert team.indefinite.tolist() == [[False, True, False]]
    assert float(team.capability[0, 1]) == pytest.approx(0.5, abs=1e-12)
    out = types.SimpleNamespace(rows=rows, u=u, command=None, team=team)
    reused = step_capability(out, bounds=bounds, reuse_team=True)
    again = step_capability(out, bounds=bounds, reuse_team=False)
    assert torch.equal(reused, again)
    assert float(reused[0, 0]) == pytest.approx(0.25, abs=1e-12)
    assert float(reused[0, 1]) == pytest.approx(-0.5, abs=1e-12)
    assert int((reused > 1e-9).sum()) == 1
