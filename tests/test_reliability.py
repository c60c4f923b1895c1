"""Reliability: resume, determinism, degenerate states, bad input."""
import json

import numpy as np
import pytest
import torch

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator,
                    Trajectory, simulate)
from netalt.runner import run_scenario
from netalt.scenarios import apply_overrides, build, get_builtin


def _spec(steps=60):
    init = [[0.6 * float(np.cos(a)), 0.6 * float(np.sin(a))] for a in np.arange(8) * np.pi / 4]
    return apply_overrides(get_builtin("swap8-weighted"), [f"steps={steps}", "agents.initial=" + json.dumps(init)])


def test_resume_equals_uninterrupted(tmp_path):
    spec = _spec(60)
    full = run_scenario(spec, str(tmp_path / "full"), figures=False, progress=False)["rule"]["trajectory"]
    b = build(spec)
    part = simulate(b.filter, b.x0, steps=25)
    part.cut, part.cut_reason = True, "interrupted at step 25"
    part.meta["spec"] = b.spec
    path = tmp_path / "cut.npz"
    part.save(path)
    resumed = simulate(build(spec).filter, b.x0, steps=60, resume=Trajectory.load(path))
    assert resumed.T == 60 and not resumed.cut
    np.testing.assert_array_equal(resumed.x, full.x)
    for k in ("u", "phi2", "rule_lhs", "sum_w_phi2", "feasible"):
        np.testing.assert_array_equal(resumed.steps[k], full.steps[k])


def test_cli_resume(tmp_path):
    from netalt.cli import main

    spec = _spec(40)
    b = build(spec)
    part = simulate(b.filter, b.x0, steps=15)
    part.cut = True
    part.meta["spec"] = b.spec
    (tmp_path / "o").mkdir()
    part.save(tmp_path / "o" / "trajectory.npz")
    assert main(["run", "swap8-weighted", "--out", str(tmp_path / "o"), "--resume", "--quiet", "--no-figures",
                 "--set", "steps=40"]) == 0
    full = simulate(build(spec).filter, b.x0, steps=40)
    got = Trajectory.load(tmp_path / "o" / "trajectory.npz")
    np.testing.assert_array_equal(got.x, full.x)


def test_determinism_bit_identical():
    spec = _spec(40)
    a = simulate(build(spec).filter, build(spec).x0, steps=40)
    b = simulate(build(spec).filter, build(spec).x0, steps=40)
    np.testing.assert_array_equal(a.x, b.x)
    np.testing.assert_array_equal(a.steps["u"], b.steps["u"])


def _two(x0, goals, **kw):
    net = Network(SingleIntegrator(), n=len(x0), couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(goals))
    return HamiltonFilter(net, weights=kw.pop("weights", [1.0] * len(x0)), dt=0.01, bounds=InputBounds("norm", radius=1.0), **kw)


def test_coincident_agents_no_nan():
    x0 = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.3, 0.0]], dtype=torch.float64)
    goals = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0]], dtype=torch.float64)
    tr = simulate(_two(x0, goals), x0, steps=20)
    assert not tr.cut
    assert np.isfinite(tr.x).all() and np.isfinite(tr.steps["phi2"]).all()
    assert tr.steps["coincident_pairs"][0, 0] == 2  # both directions of the pair


def test_agents_on_goals_stay_and_are_counted():
    x0 = torch.tensor([[0.0, 0.0], [2.0, 0.0]], dtype=torch.float64)
    tr = simulate(_two(x0, x0.clone()), x0, steps=10)
    np.testing.assert_array_equal(tr.x[-1, 0], x0.numpy())
    assert (tr.steps["at_goal"] == 2).all()


def test_extreme_weight_ratio_finite():
    x0 = torch.tensor([[-0.3, 0.01], [0.3, -0.01]], dtype=torch.float64)
    goals = -x0
    tr = simulate(_two(x0, goals, weights=[1.0, 1e12]), x0, steps=80)
    assert not tr.cut and np.isfinite(tr.x).all() and np.isfinite(tr.steps["sum_w_phi2"]).all()
    assert tr.steps["theorem1_violation"].sum() == 0


@pytest.mark.parametrize("bad, match", [
    (dict(weights=[1.0, 0.0]), "weights must be > 0"),
    (dict(weights=[1.0, float("nan")]), "weights must be finite"),
    (dict(dt=-0.1), "dt must be a finite number > 0"),
])
def test_bad_filter_inputs(bad, match):
    x0 = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(-x0))
    kw = dict(weights=[1.0, 1.0], dt=0.01) | bad
    with pytest.raises(ValueError, match=match):
        HamiltonFilter(net, **kw)


def test_bounds_excluding_zero_rejected():
    x0 = torch.tensor([[0.0, 0.0], [1.0, 0.0]], dtype=torch.float64)
    net = Network(SingleIntegrator(), n=2, couplings=[], certificate=QuadraticGoal(-x0))
    with pytest.raises(ValueError, match="exclude u = 0"):
        HamiltonFilter(net, weights=[1, 1], dt=0.01, bounds=InputBounds("box", lower=[0.1, -1], upper=[1, 1]))


def test_nonfinite_state_and_bad_steps():
    x0 = torch.tensor([[0.0, float("inf")], [1.0, 0.0]], dtype=torch.float64)
    f = _two(torch.zeros(2, 2, dtype=torch.float64), torch.ones(2, 2, dtype=torch.float64))
    with pytest.raises(ValueError, match="x0 must be finite.*agent 0, coordinate 1"):
        simulate(f, x0, steps=3)
    with pytest.raises(ValueError, match="steps must be an int >= 1"):
        simulate(f, torch.zeros(2, 2, dtype=torch.float64), steps=0)


def test_wrong_V_shape_rejected():
    from netalt import Certificate

    class Bad(Certificate):
        def V(self, x, y):
            return (y * y).sum()

    with pytest.raises(ValueError, match=r"Invalid shape for V\(x, y\) of Bad"):
        Network(SingleIntegrator(), n=3, certificate=Bad()).V(torch.zeros(1, 3, 2, dtype=torch.float64))
