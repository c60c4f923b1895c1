"""Certificates that the input cannot move (``L_g V = 0`` everywhere) are rejected when the
filter is built, with the fix in the message, instead of a run that never sets off or blows up."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from netalt import (DoubleIntegrator, HamiltonFilter, LookaheadGoal, Network, QuadraticGoal, Repulsion, RuleOptions,
                    SingleIntegrator, Unicycle, simulate)
from netalt.cli import main
from netalt.nominal import GoToGoal

GOALS = [[1.0, 0.0], [-1.0, 0.05]]
X0 = torch.tensor([[-1.0, 0.0, 0.0, 0.0], [1.0, 0.05, 0.0, 0.0]], dtype=torch.float64)


def _di(cert):
    return Network(DoubleIntegrator(), n=2, couplings=[Repulsion(0.1, 0.5)], certificate=cert)


def test_double_integrator_position_goal_rejected():
    """The issue's case: L_g V = (p - p*, 0) [0; I] = 0, the min-norm nominal is 0."""
    net = _di(QuadraticGoal(GOALS))
    x = X0.unsqueeze(0).clone().requires_grad_(True)
    (dV,) = torch.autograd.grad(net.V(x).sum(), x)
    assert torch.all(torch.einsum("bnd,bndm->bnm", dV, net.g(x.detach())) == 0) and dV.abs().sum() > 0
    with pytest.raises(ValueError, match=r"Invalid certificate for DoubleIntegrator: L_g V = 0 at every probed state "
                                         r"for agents \[0, 1\] .*MinNormCLF.*Fix: .*LookaheadGoal\(goals, tau=0.5\)"):
        HamiltonFilter(net, weights=[1.0, 2.0], dt=0.01)


def test_first_order_rule_rejected_whatever_the_nominal():
    with pytest.raises(ValueError, match=r"first-order rule would have no input term"):
        HamiltonFilter(_di(QuadraticGoal(GOALS)), weights=[1.0, 2.0], dt=0.01, nominal=GoToGoal(), rule=RuleOptions(order="first"))


def test_working_pairs_build():
    HamiltonFilter(_di(LookaheadGoal(GOALS, tau=0.5)), weights=[1.0, 2.0], dt=0.01)
    # Relative degree two with a nominal that does not divide by L_g V: allowed (second-order rule).
    HamiltonFilter(_di(QuadraticGoal(GOALS)), weights=[1.0, 2.0], dt=0.01, nominal=GoToGoal())
    uni = Network(Unicycle(), n=2, certificate=QuadraticGoal(GOALS))
    HamiltonFilter(uni, weights=[1.0, 2.0], dt=0.01)
    # A sweep's per-scenario goals (B, n, p), far from the origin.
    batched = torch.tensor([GOALS, [[1e4, 0.0], [-1e4, 3.0]]], dtype=torch.float64)
    HamiltonFilter(Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(batched)), weights=[1.0, 2.0], dt=0.01)


def test_lookahead_double_integrator_sets_off():
    """The fix the message names works: the same swap with LookaheadGoal moves towards the goals."""
    tr = simulate(HamiltonFilter(_di(LookaheadGoal(GOALS, tau=0.5)), weights=[1.0, 2.0], dt=0.01), X0, steps=40)
    d0 = torch.as_tensor(tr.y[0, 0]) - torch.tensor(GOALS, dtype=torch.float64)
    d1 = torch.as_tensor(tr.y[-1, 0]) - torch.tensor(GOALS, dtype=torch.float64)
    assert bool((d1.norm(dim=-1) < d0.norm(dim=-1) - 0.01).all()) and not tr.cut


def test_heterogeneous_team_names_only_the_dead_agents():
    net = Network([(SingleIntegrator(), 1), (DoubleIntegrator(), 1)], certificate=QuadraticGoal(GOALS))
    with pytest.raises(ValueError, match=r"Invalid certificate for DoubleIntegrator: .* for agents \[1\] "):
        HamiltonFilter(net, weights=[1.0, 2.0], dt=0.01)


def test_probe_leaves_global_rng_alone():
    state = torch.get_rng_state()
    HamiltonFilter(_di(LookaheadGoal(GOALS)), weights=[1.0, 2.0], dt=0.01)
    assert torch.equal(state, torch.get_rng_state())


def test_scenario_rejected_with_exit_code_2(tmp_path, capsys):
    toml = tmp_path / "di.toml"
    toml.write_text('steps = 5\n[agents]\ntype = "double_integrator"\ninitial = [[-1.0, 0.0, 0.0, 0.0], [1.0, 0.05, 0.0, 0.0]]\n'
                    'goals = [[1.0, 0.0], [-1.0, 0.05]]\n')
    assert main(["run", str(toml), "--out", str(tmp_path / "o"), "--quiet", "--no-figures"]) == 2
    err = capsys.readouterr().err
    assert "L_g V = 0" in err and 'certificate.type = "lookahead"' in err


def test_second_order_rule_on_a_position_goal_needs_bounds():
    """What the message's second fix means (docs/custom_dynamics.md): one double integrator,
    QuadraticGoal on its position, GoToGoal, the second-order rule. Without bounds the rule asks
    for e.u <= -|v|^2 - ... as the agent passes its goal at speed; the input grows without bound
    and the run-health monitor cuts the run (measured: step 222 of 300, |u| = 1.04e4). With
    |u| <= 1 the same agent reaches its goal, through steps where the rule is infeasible."""
    from netalt.metrics import compute_metrics
    from netalt.scenarios import build

    spec = {"dt": 0.01, "steps": 300, "nominal": {"type": "goto"},
            "agents": {"type": "double_integrator", "initial": [[-1.0, 0.1, 0.0, 0.0]], "goals": [[1.0, 0.1]]},
            "bounds": {"kind": "none"}}
    b = build(spec)
    tr = simulate(b.filter, b.x0, steps=b.steps, progress=False)
    assert tr.cut and tr.cut_reason.startswith("run health: input_growth") and tr.T < 300
    assert not compute_metrics(tr)["all_arrived"]
    b = build({**spec, "steps": 1000, "bounds": {"kind": "norm", "radius": 1.0}})
    tr = simulate(b.filter, b.x0, steps=b.steps, progress=False)
    m = compute_metrics(tr)
    assert not tr.cut and m["all_arrived"] and m["final_distance"][0] < 0.05
    assert float(np.linalg.norm(tr.u, axis=-1).max()) <= 1.0 + 1e-9 and not tr.feasible.all()
