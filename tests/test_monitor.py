"""The Theorem 1 monitor (netalt.monitor): the fields, and an alarm that can fire."""
import dataclasses

import numpy as np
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
