"""Reliability: resume, determinism, degenerate states, bad input."""
import json

import numpy as np
import pytest
import torch

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator,
                    Trajectory, simulate)
from netalt.runner import run_scenario
from support import crash_filter_at_call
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
    # the request must be the saved scenario (tests/test_validation.py checks that another one is refused)
    assert main(["run", "swap8-weighted", "--out", str(tmp_path / "o"), "--resume", "--quiet", "--no-figures",
                 "--set", "steps=40", "--set", "agents.initial=" + json.dumps(spec["agents"]["initial"])]) == 0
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
    assert tr.steps["consistency_violation"].sum() == 0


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


# ----------------------------------------------------------------------------- added with docs/reliability.md
def test_qpth_non_convergence_falls_back_and_is_counted():
    """qpth's SQP stopped after one batched call (max_iter=1) has not converged for most
    agents: those fail the certificate and get the exact answer (fallback 2), for H = h I and
    for any other H alike (the exact solver takes every agent); QPResult.counts() reports them."""
    from netalt import qp as Q

    rng = np.random.default_rng(7)
    N, m = 64, 2
    p = torch.tensor(rng.normal(size=(N, m)) * 2.5)
    s = torch.tensor(rng.normal(size=N) * 1.5)
    u0 = torch.tensor(rng.normal(size=(N, m)) * 2.0)
    b = InputBounds("norm", radius=1.0)
    H = torch.eye(m, dtype=torch.float64).expand(N, m, m).clone()  # a ball rule: needs several cuts
    ex = Q.solve(H, p, s, u0, bounds=b, solver="exact")
    r = Q.solve(H, p, s, u0, bounds=b, solver="qpth", max_iter=1)
    c = r.counts()
    assert c["fallback:qpth_failed_exact"] > N // 4 and r.info["qpth_check_failed"] >= c["fallback:qpth_failed_exact"]
    assert torch.equal(r.feasible, ex.feasible)
    assert (r.u - ex.u).norm(dim=-1).max() < 1e-8
    # H not h I: the exact (interior point) answer replaces the failures too
    Hd = torch.diag(torch.tensor([1.0, 3.0], dtype=torch.float64)).expand(N, m, m).clone()
    r2 = Q.solve(Hd, p, s, u0, bounds=b, solver="qpth", max_iter=1)
    ex2 = Q.solve(Hd, p, s, u0, bounds=b, solver="exact")
    assert r2.counts()["fallback:qpth_failed_exact"] > 0 and r2.counts()["fallback:qpth_failed_safe"] == 0
    assert torch.equal(r2.feasible, ex2.feasible) and (r2.u - ex2.u).norm(dim=-1).max() < 1e-8
    assert torch.isfinite(r2.u).all() and (r2.u.norm(dim=-1) <= 1.0 + 1e-9).all()
    assert (r2.rule_value[r2.feasible] <= 1e-6).all()


def test_degenerate_events_counted_in_metrics():
    """Coincident agents, agents on their goals and the weight ratio are reported by compute_metrics."""
    from netalt.metrics import compute_metrics

    x0 = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.5, 0.0]], dtype=torch.float64)
    goals = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.5, 0.0]], dtype=torch.float64)  # agent 2 on its goal
    tr = simulate(_two(x0, goals, weights=[1.0, 1e12, 1.0]), x0, steps=3)
    ev = compute_metrics(tr)["events"]
    assert ev["coincident_pair_steps"] == 1  # only step 0: the repulsion pushes them apart
    assert ev["at_goal_agent_steps"] >= 1
    assert ev["weight_ratio_max"] == 1e12


def test_sweep_resume_skips_finished_scenarios(monkeypatch):
    """``sweep(..., done=...)`` (what ``netalt sweep --resume`` passes) runs only the missing
    scenarios, and their rows equal those of an uninterrupted sweep."""
    import netalt.sweep as S

    base = apply_overrides(get_builtin("swap2"), ["steps=12"])
    grid = {"agents.weights.1": [1.0, 10.0]}
    full = {r["index"]: r for r in S.sweep(base, grid, seeds=[0, 1], progress=False)}
    assert sorted(full) == [0, 1, 2, 3]
    ran = []
    real = S.run_batch

    def counting(specs, points, **kw):
        ran.extend(p["index"] for p in points)
        return real(specs, points, **kw)

    monkeypatch.setattr(S, "run_batch", counting)
    rows = S.sweep(base, grid, seeds=[0, 1], progress=False, done={0, 2})
    assert sorted(ran) == [1, 3] and sorted(r["index"] for r in rows) == [1, 3]
    for r in rows:
        assert json.dumps(r, sort_keys=True, default=str) == json.dumps(full[r["index"]], sort_keys=True, default=str)
    ran.clear()
    assert S.sweep(base, grid, seeds=[0, 1], progress=False, done={0, 1, 2, 3}) == [] and ran == []


def test_cli_ctrl_c_then_resume_equals_uninterrupted(tmp_path, monkeypatch, capsys):
    """Ctrl-C during ``netalt run``: exit code 130, a valid trajectory file (finite, cut=True,
    every completed step); ``--resume`` then gives exactly the uninterrupted run."""
    from netalt.cli import main

    args = ["swap2", "--quiet", "--no-figures", "--set", "steps=30"]
    assert main(["run", *args, "--out", str(tmp_path / "full")]) == 0
    full = Trajectory.load(tmp_path / "full" / "trajectory.npz")
    real = HamiltonFilter.__call__
    calls = {"n": 0}

    def ctrl_c(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 12:
            raise KeyboardInterrupt
        return real(self, *a, **kw)

    monkeypatch.setattr(HamiltonFilter, "__call__", ctrl_c)
    assert main(["run", *args, "--out", str(tmp_path / "o")]) == 130
    assert "run cut short: interrupted at step 11" in capsys.readouterr().err
    part = Trajectory.load(tmp_path / "o" / "trajectory.npz")
    assert part.cut and part.T == 11 and part.cut_reason == "interrupted at step 11"
    assert np.isfinite(part.x).all() and part.x.shape[0] == 12
    np.testing.assert_array_equal(part.x, full.x[:12])
    monkeypatch.setattr(HamiltonFilter, "__call__", real)
    assert main(["run", *args, "--out", str(tmp_path / "o"), "--resume"]) == 0
    got = Trajectory.load(tmp_path / "o" / "trajectory.npz")
    assert not got.cut and got.T == 30
    np.testing.assert_array_equal(got.x, full.x)
    for k in ("u", "phi2", "rule_lhs", "fallback"):
        np.testing.assert_array_equal(got.steps[k], full.steps[k])


def test_cli_crash_saves_partial_outputs(tmp_path, monkeypatch, capsys):
    """An exception mid-run in ``netalt run``: exit code 1, the completed steps saved (cut, with the reason)."""
    from netalt.cli import main

    crash_filter_at_call(monkeypatch, 6)
    assert main(["run", "swap2", "--quiet", "--no-figures", "--set", "steps=30", "--out", str(tmp_path / "o")]) == 1
    assert "run failed, partial trajectory saved" in capsys.readouterr().err
    part = Trajectory.load(tmp_path / "o" / "trajectory.npz")
    assert part.cut and part.T == 5 and part.cut_reason == "error at step 5: RuntimeError: boom"
    assert np.isfinite(part.x).all()
