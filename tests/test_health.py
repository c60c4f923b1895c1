"""Run health (issue 12 class 1): a finite divergence is flagged, cut with a reason, exits 1, keeps
its data, and is never reported as success; healthy runs are untouched."""
import json

import numpy as np
import pytest
import torch

from netalt import simulate
from netalt.cli import main as cli_main
from netalt.health import RunHealth
from netalt.metrics import compute_metrics
from netalt.scenarios import build
from netalt.sweep import run_batch

# A single unicycle, every default (no bounds): |u| ~ 3e4 by step 5 and states > 1e20 by step 18.
UNICYCLE = {"name": "uni", "dt": 0.05, "steps": 25,
            "agents": {"type": "unicycle", "initial": [[1.651, 0.427, 0.918]], "goals": [[0.174, 1.74]]}}
# Double integrators with the go-to nominal, rule.rate = "nominal": the rule feeds itself.
DOUBLE = {"name": "di", "dt": 0.01, "steps": 300, "rule": {"rate": "nominal"}, "nominal": {"type": "goto"},
          "agents": {"type": "double_integrator", "initial": [[-1.0, 0.1, 0.0, 0.0], [1.0, -0.1, 0.0, 0.0]],
                     "goals": [[1.0, 0.1], [-1.0, -0.1]]}}


def _run(spec, **kw):
    b = build(spec)
    return simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator, progress=False, **kw)


@pytest.mark.parametrize("spec", [UNICYCLE, DOUBLE], ids=["unicycle", "double_integrator_nominal_rate"])
def test_divergence_is_real_without_the_monitor(spec):
    """The reproduction: without the checks these runs end 'fine' with absurd finite states."""
    traj = _run(spec, health=False)
    assert not traj.cut and np.isfinite(traj.x).all()
    assert np.abs(traj.x).max() > 1e20


@pytest.mark.parametrize("spec", [UNICYCLE, DOUBLE], ids=["unicycle", "double_integrator_nominal_rate"])
def test_divergence_is_cut_with_a_reason_and_not_a_success(spec):
    traj = _run(spec)
    assert traj.cut and traj.cut_reason.startswith("run health: ")
    k = int(np.nonzero(traj.health[:, 0])[0][0])
    assert traj.T == k + 1  # the run ends at the flagged step, which is kept as evidence
    assert np.abs(traj.x[:k + 1]).max() < 1e3 * (1 + np.abs(traj.x[0]).max())
    m = compute_metrics(traj)
    assert m["cut"] and not m["all_arrived"] and m["health"]["flag"] in ("state_growth", "input_growth", "jump")
    assert m["health"]["step"] == k and m["steps"] == k
    json.dumps(m, allow_nan=False)


def test_double_integrator_that_arrived_then_diverged_is_not_all_arrived():
    off = compute_metrics(_run(DOUBLE, health=False))
    assert off["all_arrived"]  # what used to be reported, with states of 1e39
    on = compute_metrics(_run(DOUBLE))
    assert not on["all_arrived"] and on["cut"]


def test_cli_exits_1_and_keeps_the_partial_trajectory(tmp_path):
    toml = tmp_path / "uni.toml"
    toml.write_text('dt = 0.05\nsteps = 25\n[agents]\ntype = "unicycle"\ninitial = [[1.651, 0.427, 0.918]]\n'
                    'goals = [[0.174, 1.74]]\n')
    out = tmp_path / "o"
    assert cli_main(["run", str(toml), "--out", str(out), "--quiet", "--no-figures"]) == 1
    z = np.load(out / "trajectory.npz")
    assert bool(z["cut"]) and z["x"].shape[0] > 1 and np.isfinite(z["x"]).all()
    m = json.loads((out / "metrics.json").read_text())
    assert m["cut"] and "run health" in m["cut_reason"] and m["health"]["ok"] is False


def test_sweep_rows_carry_the_flag_and_healthy_rows_are_unchanged():
    """A batch with one divergent scenario: its row is cut with the flag; the other scenario
    goes on and its row equals the row of its own single run."""
    bad = {**UNICYCLE, "steps": 8}  # flagged at step 5
    good = {**bad, "agents": {"type": "unicycle", "initial": [[1.263, -1.989, 1.43]], "goals": [[-1.866, 0.919]]}}
    rows = run_batch([bad, good])
    assert rows[0]["cut"] is True and rows[0]["health"] != "ok" and "run health" in rows[0]["cut_reason"]
    assert rows[1]["cut"] is False and rows[1]["health"] == "ok"
    alone = run_batch([good])[0]
    assert alone["all_arrived"] == rows[1]["all_arrived"]
    for k in ("detour_0", "arrival_max"):
        assert alone[k] == pytest.approx(rows[1][k], rel=1e-9, nan_ok=True), k


def test_healthy_builtin_is_bit_identical_with_and_without_the_monitor():
    from netalt.scenarios import get_builtin, apply_overrides

    spec = apply_overrides(get_builtin("swap8-weighted"), ["steps=200"])
    a, b = _run(spec), _run(spec, health=False)
    assert not a.cut and not a.health.any()
    np.testing.assert_array_equal(a.x, b.x)


def test_resume_uses_the_saved_scales(tmp_path):
    full = _run(DOUBLE)
    b = build({**DOUBLE, "steps": 20})
    part = simulate(b.filter, b.x0, steps=20, progress=False)
    part.save(tmp_path / "t.npz")
    from netalt import Trajectory

    again = simulate(build(DOUBLE).filter, b.x0, steps=300, resume=Trajectory.load(tmp_path / "t.npz"), progress=False)
    assert again.meta["health"]["u_scale"] == full.meta["health"]["u_scale"]
    assert again.T == full.T and again.cut_reason == full.cut_reason


def test_options_are_checked():
    with pytest.raises(ValueError, match="growth"):
        RunHealth(growth=0)
    with pytest.raises(TypeError, match="health"):
        _run({**UNICYCLE, "steps": 2}, health="yes")
