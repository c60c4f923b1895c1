"""End-to-end: scenarios, the trajectory file, the CLI, and the paper's weighted behaviour."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from netalt import HamiltonFilter, load_trajectory, simulate
from netalt.cclf import phi
from netalt.cli import main as cli_main
from netalt.runner import run_scenario
from netalt.scenarios import ScenarioError, apply_overrides, build, get_builtin, validate_spec
from netalt.terms import lie_terms
from netalt.rule import RuleOptions, rule_rows


@pytest.fixture(scope="module")
def swap8w(tmp_path_factory):
    out = tmp_path_factory.mktemp("swap8w")
    res = run_scenario(get_builtin("swap8-weighted"), str(out), baseline=True, figures=True, progress=False)
    return out, res


def test_swap8_weighted_most_important_agent_detours_least(swap8w):
    out, res = swap8w
    m = res["rule"]["metrics"]
    detour = np.array(m["detour"])
    assert m["all_arrived"], m["arrival_time"]
    # blue (agent 0, w = 1e6) has the smallest detour; orange (w = 1e3) detours less than
    # the unit-weight agents do on average.
    assert np.argmin(detour) == 0, detour
    assert detour[1] < detour[2:].mean(), detour
    # Arrival: blue is not slowed by the others.
    assert m["arrival_time"][0] <= np.median(m["arrival_time"])


def test_swap8_baseline_deadlocks_without_rule(swap8w):
    _, res = swap8w
    mb = res["baseline"]["metrics"]
    assert not mb["all_arrived"]


def test_theorem1_holds_on_undirected_runs(swap8w):
    _, res = swap8w
    m = res["rule"]["metrics"]
    assert m["consistency_checked_steps"] > 0.5 * m["steps"]
    assert m["consistency_violations"] == 0


def test_rule_holds_wherever_feasible(swap8w):
    out, _ = swap8w
    z = load_trajectory(out / "trajectory.npz")
    ok = z["feasible"] & (z["fallback"] == 0)
    assert ok.mean() > 0.8
    assert np.all(z["rule_lhs"][ok] <= 1e-8)


def test_trajectory_file_layout(swap8w):
    out, _ = swap8w
    z = load_trajectory(out / "trajectory.npz")
    T, n = z["u"].shape[:2]
    assert z["t"].shape == (T + 1,)
    assert z["x"].shape == (T + 1, n, 2)
    for k in ("u", "u_nom", "udot"):
        assert z[k].shape == (T, n, 2)
    for k in ("phi2", "rule_lhs", "weights", "feasible"):
        assert z[k].shape == (T, n)
    assert z["goals"].shape == (n, 2)
    for k in ("dt", "rule", "sigma1", "sigma2", "u_init", "spec"):
        assert k in z["meta"]
    assert z["meta"]["spec"]["couplings"][0]["gamma"] > 0
    assert not z["cut"]
    for f in ("trajectories.png", "phi2.png", "metrics.json", "comparison.png", "baseline/trajectory.npz"):
        assert (out / f).exists(), f


def test_phi2_recomputes_from_the_file_alone(swap8w):
    """meta holds every parameter needed: rebuild the network, recompute phi2 at a few steps."""
    out, _ = swap8w
    z = load_trajectory(out / "trajectory.npz")
    b = build(z["meta"]["spec"])
    for k in (0, 37, 250, 400):
        x = torch.as_tensor(z["x"][k]).unsqueeze(0)
        t = lie_terms(b.net, x)
        s1, s2 = b.net.certificate.gains(1, b.net.n)
        u = torch.as_tensor(z["u"][k]).unsqueeze(0)
        u_prev = torch.as_tensor(z["u"][k - 1] if k else np.array(z["meta"]["u_init"])).unsqueeze(0)
        udot = (u - u_prev) / z["meta"]["dt"]
        p2 = phi(t, u, udot, s1, s2).phi2[0].numpy()
        np.testing.assert_allclose(p2, z["phi2"][k], rtol=1e-9, atol=1e-9)


def test_metrics_json(swap8w):
    out, _ = swap8w
    m = json.loads((out / "metrics.json").read_text())
    for k in ("arrival_time", "path_length", "detour", "min_separation", "infeasible_steps", "consistency_violations"):
        assert k in m


def test_scenario_validation_names_field_and_suggests():
    spec = get_builtin("swap2")
    spec["stpes"] = 10
    with pytest.raises(ScenarioError, match="unknown key 'stpes'.*did you mean 'steps'"):
        validate_spec(spec)
    spec = get_builtin("swap2")
    spec["rule"]["quadratik"] = False
    with pytest.raises(ScenarioError, match="rule.'quadratik'.*did you mean 'quadratic'"):
        validate_spec(spec)
    for key, val, msg in (("dt", 0, "dt must be"), ("steps", 0, "steps must be")):
        spec = get_builtin("swap2")
        spec[key] = val
        with pytest.raises(ScenarioError, match=msg):
            validate_spec(spec)
    spec = get_builtin("swap2")
    spec["agents"]["weights"] = [1.0, -2.0]
    with pytest.raises(ScenarioError, match="weights must be > 0"):
        build(spec)


def test_overrides():
    spec = apply_overrides(get_builtin("swap8"), ["rule.quadratic=false", "couplings.0.gamma=0.2", "dt=0.02"])
    assert spec["rule"]["quadratic"] is False and spec["couplings"][0]["gamma"] == 0.2 and spec["dt"] == 0.02
    with pytest.raises(ScenarioError, match="did you mean 'steps'"):
        apply_overrides(get_builtin("swap8"), ["stepz=3"])


def test_toml_scenario_and_cli(tmp_path, capsys):
    toml = tmp_path / "two.toml"
    toml.write_text(
        'dt = 0.02\nsteps = 40\n[agents]\ninitial = [[-1.0, 0.1], [1.0, -0.1]]\ngoals = [[1.0, 0.1], [-1.0, -0.1]]\n'
        'weights = [1.0, 3.0]\n[[couplings]]\ntype = "repulsion"\ngamma = 0.1\ndelta = 0.5\n'
        '[bounds]\nkind = "norm"\nradius = 1.0\n'
    )
    assert cli_main(["run", str(toml), "--out", str(tmp_path / "o"), "--quiet", "--no-figures"]) == 0
    z = load_trajectory(tmp_path / "o" / "trajectory.npz")
    assert z["x"].shape == (41, 2, 2)
    assert cli_main(["run", "swap9", "--out", str(tmp_path / "p")]) == 2
    assert "did you mean" in capsys.readouterr().err


def test_cli_list_subprocess():
    out = subprocess.run([sys.executable, "-m", "netalt.cli", "list"], capture_output=True, text=True, check=True).stdout
    for name in ("swap2", "swap2-weighted", "swap2-offset", "swap8", "swap8-weighted"):
        assert name in out


def test_interrupt_keeps_completed_steps(tmp_path, monkeypatch):
    """A KeyboardInterrupt mid-run returns (and checkpoints) every completed step, flagged as cut."""
    b = build(apply_overrides(get_builtin("swap2"), ["steps=50"]))
    calls = {"n": 0}
    real = b.filter.__class__.__call__

    def flaky(self, x, u_prev, t=0.0, **kw):
        calls["n"] += 1
        if calls["n"] == 21:
            raise KeyboardInterrupt
        return real(self, x, u_prev, t, **kw)

    monkeypatch.setattr(HamiltonFilter, "__call__", flaky)
    saved = []
    traj = simulate(b.filter, b.x0, steps=50, checkpoint=lambda tr: saved.append(tr.T))
    assert traj.cut and "interrupted" in traj.cut_reason
    assert traj.T == 20 and saved == [20]
