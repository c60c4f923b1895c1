"""Run health (issue 12 class 1): a finite divergence is flagged, cut with a reason, exits 1, keeps
its data, and is never reported as success; healthy runs are untouched."""
import copy
import json

import numpy as np
import pytest
import torch

from netalt import Trajectory, simulate
from netalt.agents import Agent
from netalt.cli import main as cli_main
from netalt.health import RunHealth
from netalt.metrics import compute_metrics
from netalt.scenarios import apply_overrides, build, get_builtin, register
from netalt.sweep import run_batch


class Unstable(Agent):
    """x' = 20 x + u in R^2: with |u| <= 1 only |x| < 0.05 can be held; beyond, x grows as e^(20 t)."""

    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return 20.0 * x

    def g(self, x):
        return torch.eye(2, dtype=x.dtype, device=x.device).expand(x.shape[0], 2, 2)


register("agent", "health_test_unstable", Unstable)

# Goal at the origin; agent 0 starts where no bounded input can hold it: a true finite blow-up.
UNSTABLE = {"name": "unstable", "dt": 0.01, "steps": 80, "bounds": {"kind": "norm", "radius": 1.0},
            "agents": {"type": "health_test_unstable", "initial": [[0.5, 0.2]], "goals": [[0.0, 0.0]]}}
# The same agent started inside the region its input can hold: it goes to the goal.
HELD = {**UNSTABLE, "agents": {**UNSTABLE["agents"], "initial": [[0.02, -0.01]]}}
# From issue 12: a single unicycle with every default; double integrators, go-to nominal,
# rule.rate = "nominal" (states 1e39 and "all_arrived" before the monitor).
UNICYCLES = [[[1.651, 0.427, 0.918]], [[-1.297, 1.453, 0.166]], [[0.548, -0.921, -1.836]]]
DOUBLE = {"name": "di", "dt": 0.01, "steps": 300, "rule": {"rate": "nominal"}, "nominal": {"type": "goto"},
          "agents": {"type": "double_integrator", "initial": [[-1.0, 0.1, 0.0, 0.0], [1.0, -0.1, 0.0, 0.0]],
                     "goals": [[1.0, 0.1], [-1.0, -0.1]]}}


def _run(spec, **kw):
    b = build(spec)
    return simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator, progress=False, **kw)


def test_the_blow_up_is_real_without_the_monitor():
    traj = _run(UNSTABLE, health=False)
    assert not traj.cut and np.isfinite(traj.x).all()
    # The exact solution leaves |x0| e^(20 t) - 1/20 (e^(20 t) - 1) >= 0.45 e^(20 t) at t = 0.8.
    assert np.abs(traj.x[-1]).max() > 1e6


def test_blow_up_is_cut_with_a_reason_and_not_a_success():
    traj = _run(UNSTABLE)
    # e^(20 t) moves the agent further than the scenario's extent in one step at t = 0.14.
    assert traj.cut and traj.cut_reason.startswith("run health: jump at step 14 ")
    k = int(np.nonzero(traj.health[:, 0])[0][0])
    assert traj.T == k + 1  # the run ends at the flagged step, which is kept as evidence
    assert np.abs(traj.x).max() < 20 and np.isfinite(traj.x).all()
    m = compute_metrics(traj)
    assert m["cut"] and not m["all_arrived"] and m["health"]["flag"] == "jump"
    assert m["health"]["step"] == k and m["steps"] == k
    json.dumps(m, allow_nan=False)


def test_held_agent_is_healthy_and_arrives():
    traj = _run(HELD)
    m = compute_metrics(traj)
    assert not traj.cut and not traj.health.any() and m["health"]["ok"] and m["all_arrived"]


def test_cli_exits_1_and_keeps_the_partial_trajectory(tmp_path):
    toml = tmp_path / "unstable.toml"
    toml.write_text('dt = 0.01\nsteps = 80\n[bounds]\nkind = "norm"\nradius = 1.0\n[agents]\n'
                    'type = "health_test_unstable"\ninitial = [[0.5, 0.2]]\ngoals = [[0.0, 0.0]]\n')
    out = tmp_path / "o"
    assert cli_main(["run", str(toml), "--out", str(out), "--quiet", "--no-figures"]) == 1
    z = np.load(out / "trajectory.npz")
    assert bool(z["cut"]) and z["x"].shape[0] > 1 and np.isfinite(z["x"]).all()
    m = json.loads((out / "metrics.json").read_text())
    assert m["cut"] and "run health" in m["cut_reason"] and m["health"]["ok"] is False


def test_sweep_rows_carry_the_flag_and_healthy_rows_are_unchanged():
    """A batch with one divergent scenario: its row is cut with the flag; the other scenario
    goes on and its row equals the row of its own single run."""
    rows = run_batch([UNSTABLE, HELD])
    assert rows[0]["cut"] is True and rows[0]["health"] == "jump" and "run health" in rows[0]["cut_reason"]
    assert rows[1]["cut"] is False and rows[1]["health"] == "ok" and rows[1]["all_arrived"]
    alone = run_batch([HELD])[0]
    for k in ("detour_0", "arrival_max"):
        assert alone[k] == pytest.approx(rows[1][k], rel=1e-9), k


def test_resume_uses_the_saved_scales(tmp_path):
    full = _run(UNSTABLE)
    part = _run({**UNSTABLE, "steps": 10})
    part.save(tmp_path / "t.npz")
    again = _run(UNSTABLE, resume=Trajectory.load(tmp_path / "t.npz"))
    assert again.meta["health"]["u_scale"] == full.meta["health"]["u_scale"]
    assert again.T == full.T and again.cut_reason == full.cut_reason


@pytest.mark.parametrize("initial", UNICYCLES)
def test_issue_unicycles_never_report_a_divergence_as_success(initial):
    """Before the monitor (and the exact QP solver) these ran to states of 1e21-1e24, exit 0."""
    spec = {"dt": 0.05, "steps": 25, "agents": {"type": "unicycle", "initial": initial, "goals": [[0.174, 1.74]]}}
    traj = _run(spec)
    if not traj.cut:
        assert np.abs(traj.x).max() < 1e3 * (1 + np.abs(traj.x[0]).max())
    else:
        assert traj.cut_reason.startswith("run health")


def test_issue_double_integrators_never_report_a_divergence_as_success():
    off = _run(DOUBLE, health=False)
    on = _run(DOUBLE)
    m = compute_metrics(on)
    if np.abs(off.x).max() > 1e6:  # the divergence of issue 12 (1e39 here before the monitor)
        assert on.cut and on.cut_reason.startswith("run health") and not m["all_arrived"]
    else:
        assert not on.cut and m["health"]["ok"]


def test_healthy_builtin_is_bit_identical_with_and_without_the_monitor():
    spec = apply_overrides(get_builtin("swap8-weighted"), ["steps=200"])
    a, b = _run(spec), _run(spec, health=False)
    assert not a.cut and not a.health.any()
    np.testing.assert_array_equal(a.x, b.x)


def test_options_are_checked():
    with pytest.raises(ValueError, match="growth"):
        RunHealth(growth=0)
    with pytest.raises(TypeError, match="health"):
        _run({**HELD, "steps": 2}, health="yes")
