"""Fuzz: random teams, couplings, weights, gains, rule options, bounds and states through
:func:`netalt.simulate`, checked against the invariants of ``scripts/fuzz.py`` (see its
docstring). The CI budget is a few dozen hypothesis examples (< 60 s); the long campaign is
``.venv/bin/python scripts/fuzz.py --minutes 10``. Also: solver fault injection at the
simulation level (qpth returning NaN / garbage) and the fuzz findings as regressions.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator, Unicycle,
                    simulate)
from netalt.metrics import compute_metrics
from netalt.qp.types import FALLBACK_EXACT, FALLBACK_NONE, SOLVER_QPTH
from support import crash_filter_at_call, load_script

fuzz = load_script("scripts/fuzz.py", "netalt_fuzz")

DT = torch.float64
_FUZZ = settings(max_examples=25, deadline=None, derandomize=True, database=None,
                 suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


def _in_hypothesis() -> bool:
    from hypothesis.control import currently_in_test_context

    return currently_in_test_context()


def _run(case, **kw):
    if _in_hypothesis():
        note(json.dumps(case))
    res = fuzz.run_case(case, bounds_rtol=fuzz.BOUNDS_RTOL, **kw)
    assert res["status"] != "fail", (res["errors"], res.get("traceback"))
    # The generator only makes valid inputs: a rejection is a validation false positive.
    assert res["status"] == "pass", res["errors"]
    return res


# ----------------------------------------------------------------------------- the campaign, bounded
@_FUZZ
@given(data=st.data())
def test_fuzz_random_cases(data):
    """Any team / coupling / weights / gains / options / bounds / states: no exception, finite
    trajectory (or a cut with a reason), the rule holds wherever feasible, inputs in U,
    Theorem 1 wherever simulate checks it."""
    case = fuzz.draw_case(fuzz.HypPick(data), max_n=8, max_steps=3)
    _run(case)


@settings(_FUZZ, max_examples=15)
@given(data=st.data())
def test_fuzz_theorem1_undirected(data):
    """The paper's rule on undirected graphs only (repulsion, undirected formation): Theorem 1,
    ``sum_i w_i phi2_i <= 0`` up to the solver residuals, on every checked step."""
    case = fuzz.draw_case(fuzz.HypPick(data), max_n=8, max_steps=3, allow_qpth=False)
    case["rule"] = dict(enabled=True, order="second", quadratic=True, rate="backward", accounting="out")
    for c in case["couplings"]:
        c["directed"] = False
    _run(case)


@pytest.mark.parametrize("seed", [3, 8, 15, 42, 77])
def test_fuzz_fixed_seeds(seed):
    """A handful of campaign seeds, replayed exactly (``scripts/fuzz.py --case SEED``)."""
    _run(fuzz.draw_case(fuzz.RngPick(seed), max_steps=3))


def test_fuzz_theorem1_is_exercised():
    """The Theorem 1 monitor really runs on fuzz cases (not vacuously skipped), and every one
    of those checked steps passes."""
    checked = 0
    for seed in range(40):
        case = fuzz.draw_case(fuzz.RngPick(10_000 + seed), max_n=6, max_steps=2, allow_qpth=False)
        if case["team"] != "si":
            continue
        case["rule"] = dict(enabled=True, order="second", quadratic=True, rate="backward", accounting="out")
        case["bounds"] = dict(kind="none")
        case["couplings"] = [c for c in case["couplings"] if c["type"] == "repulsion"]
        checked += _run(case)["consistency_checked"]
    assert checked >= 5


def test_fuzz_script_runs(capsys):
    """``scripts/fuzz.py`` prints the case count, the failures and a summary."""
    # seeds 9-11 (seeds 5 and 8 meet the open solver finding below, test_qp_degenerate_box_finding)
    rc = fuzz.main(["--minutes", "0.5", "--max-cases", "3", "--start", "9"])
    out = capsys.readouterr().out
    assert "3 cases" in out and "pass 3, fail 0, rejected 0" in out and rc == 0


# ----------------------------------------------------------------------------- fuzz findings
@pytest.mark.parametrize("kind", ["norm", "box"])
def test_fuzz_finding_bounds_are_not_rounded_to_float32(kind):
    r = 0.24471254029334247  # not a float32
    lo = -0.7601619699828691
    x0 = torch.tensor([[0.0, 0.0], [3.0, 0.2]], dtype=DT)
    net = Network(SingleIntegrator(), n=2, couplings=[], certificate=QuadraticGoal(torch.tensor([[-5.0, 0.0], [3.0, 5.0]], dtype=DT)))
    bounds = InputBounds("norm", radius=r) if kind == "norm" else InputBounds("box", lower=[lo, lo], upper=[1.0, 1.0])
    tr = simulate(HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, bounds=bounds), x0, steps=2)
    u = tr.steps["u"]
    if kind == "norm":
        assert np.linalg.norm(u, axis=-1).max() <= r * (1 + 1e-12)
    else:
        assert u.min() >= lo * (1 + 1e-12)


# ----------------------------------------------------------------------------- solver faults
def _garbage(kind):
    def fake(Q, q, G, h, stats):
        stats.calls += 1
        if kind == "nan":
            return torch.full_like(q, float("nan"))
        if kind == "inf":
            return torch.full_like(q, float("inf"))
        if kind == "huge":
            return torch.full_like(q, 1e30)
        if kind == "raise":
            stats.errors.append("RuntimeError('injected')")
            return torch.full_like(q, float("nan"))
        return torch.randn(q.shape, dtype=q.dtype, generator=torch.Generator().manual_seed(0)) * 1e3  # "random"
    return fake


def _team(agent, n=4):
    ang = torch.arange(n, dtype=DT) * 2 * math.pi / n
    pos = torch.stack([torch.cos(ang), torch.sin(ang)], -1) * 0.3
    x0 = pos if isinstance(agent, SingleIntegrator) else torch.cat([pos, (ang + math.pi)[:, None]], -1)
    net = Network(agent, n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(-pos))
    return net, x0


@pytest.mark.parametrize("kind", ["nan", "inf", "huge", "random", "raise"])
@pytest.mark.parametrize("team", ["single_integrator", "unicycle"])
def test_qpth_fault_injection_in_simulation(monkeypatch, kind, team):
    """qpth returns NaN / inf / 1e30 / random points / fails: the run completes, every recorded
    array is finite, the fallback codes say what happened (2 = qpth_failed_exact where the exact
    solver applies, which is every agent since the exact solver takes any H: single integrators
    and unicycles alike) and compute_metrics counts them."""
    from netalt.qp import _qpth

    agent = SingleIntegrator() if team == "single_integrator" else Unicycle(0.1)
    net, x0 = _team(agent)
    filt = HamiltonFilter(net, weights=[1.0, 10.0, 100.0, 1e3], dt=0.01, solver="qpth",
                          bounds=InputBounds("norm", radius=1.0))
    monkeypatch.setattr(_qpth, "qp_call", _garbage(kind))
    steps = 4
    tr = simulate(filt, x0, steps=steps)
    assert not tr.cut and tr.T == steps
    assert np.isfinite(tr.x).all()
    for k in ("u", "phi2", "rule_lhs", "sum_w_phi2"):
        assert np.isfinite(tr.steps[k]).all(), k
    assert (tr.steps["solver"] == SOLVER_QPTH).all()
    expected = FALLBACK_EXACT
    fb = tr.steps["fallback"]
    # every agent's qpth answer is garbage, so nobody keeps it; agents with an empty rule set
    # get 1 (infeasible) from the exact solver / violation minimiser instead
    assert not (fb == FALLBACK_NONE).any()
    assert (fb == expected).sum() > 0
    assert np.isin(fb, [1, expected]).all()
    # the ball bounds what the robot receives (bounds_on="command", the default)
    assert (np.linalg.norm(tr.steps["command"], axis=-1) <= 1.0 + 1e-6).all()
    m = compute_metrics(tr)
    name = "qpth_failed_exact"
    assert m["fallback"][name] == int((fb[:, 0] == expected).sum()) > 0
    assert m["fallback"]["none"] == 0
    assert sum(m["fallback"].values()) == steps * net.n
    if team == "single_integrator":
        # the exact answer replaces qpth's: the same run as solver='exact'
        ref = simulate(HamiltonFilter(net, weights=[1.0, 10.0, 100.0, 1e3], dt=0.01, solver="exact",
                                      bounds=InputBounds("norm", radius=1.0)), x0, steps=steps)
        np.testing.assert_allclose(tr.x, ref.x, rtol=0, atol=1e-12)
    else:
        # the safe input meets the rule wherever the run says feasible
        feas = tr.steps["feasible"].astype(bool)
        assert (tr.steps["rule_lhs"][feas] <= 1e-6).all()


def test_qpth_fault_injection_recorded_in_run_files(monkeypatch, tmp_path):
    """The fallback survives the trajectory file round trip (what `netalt run` writes)."""
    from netalt import Trajectory
    from netalt.qp import _qpth

    net, x0 = _team(Unicycle(0.1))
    monkeypatch.setattr(_qpth, "qp_call", _garbage("nan"))
    tr = simulate(HamiltonFilter(net, weights=[1.0] * 4, dt=0.01, solver="qpth"), x0, steps=2)
    tr.save(tmp_path / "t.npz")
    back = Trajectory.load(tmp_path / "t.npz")
    np.testing.assert_array_equal(back.steps["fallback"], tr.steps["fallback"])
    assert compute_metrics(back)["fallback"] == compute_metrics(tr)["fallback"]
    assert compute_metrics(back)["fallback"]["qpth_failed_exact"] > 0


# ----------------------------------------------------------------------------- degenerate runs
def test_vanishing_normal_is_counted_and_harmless():
    """Agents on their goals with the first-order rule (or quadratic=False): p = 0 and H = 0, the
    rule reads ``s <= 0`` with s = 0, every input satisfies it, the nominal input (0) is kept."""
    from netalt import RuleOptions

    x0 = torch.tensor([[0.0, 0.0], [2.0, 0.0]], dtype=DT)
    for rule in (RuleOptions(order="first"), RuleOptions(quadratic=False)):
        net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(x0.clone()))
        tr = simulate(HamiltonFilter(net, weights=[1.0, 1e6], dt=0.01, rule=rule), x0, steps=3)
        assert (tr.steps["vanishing_normal"] == 2).all() and (tr.steps["at_goal"] == 2).all()
        assert tr.steps["feasible"].all() and (tr.steps["fallback"] == 0).all()
        assert (tr.steps["u"] == 0).all() and (tr.x == x0.numpy()).all()


@pytest.mark.parametrize("solver", ["exact", "qpth"])
def test_vanishing_normal_with_positive_constant_is_infeasible(solver):
    """``0.u + 1 <= 0`` has no solution: feasible False, fallback 1, and the input is the
    projection of u_nom onto U (nothing changes the rule)."""
    from netalt.qp import FALLBACK_INFEASIBLE, solve

    u_nom = torch.tensor([[3.0, 4.0]], dtype=DT)
    r = solve(torch.zeros(1, 2, 2, dtype=DT), torch.zeros(1, 2, dtype=DT), torch.ones(1, dtype=DT), u_nom,
              bounds=InputBounds("norm", radius=1.0), solver=solver)
    assert not bool(r.feasible[0]) and int(r.fallback[0]) == FALLBACK_INFEASIBLE
    assert torch.allclose(r.u, torch.tensor([[0.6, 0.8]], dtype=DT), atol=1e-6)


def test_crash_mid_run_keeps_completed_steps_and_resumes(monkeypatch):
    """An exception at step 5 raises SimulationError carrying the 5 completed steps (cut, with the
    reason), the checkpoint gets them too, and resuming from them equals an uninterrupted run."""
    net, x0 = _team(SingleIntegrator())
    make = lambda: HamiltonFilter(net, weights=[1.0, 10.0, 100.0, 1e3], dt=0.01, bounds=InputBounds("norm", radius=1.0))
    full = simulate(make(), x0, steps=12)
    real = crash_filter_at_call(monkeypatch, 6)
    saved = []
    with pytest.raises(netalt_SimulationError(), match=r"error at step 5: RuntimeError: boom") as info:
        simulate(make(), x0, steps=12, checkpoint=saved.append, checkpoint_every=0)
    part = info.value.trajectory
    assert part.cut and part.T == 5 and part.cut_reason == "error at step 5: RuntimeError: boom"
    assert len(saved) == 1 and saved[0].T == 5
    monkeypatch.setattr(HamiltonFilter, "__call__", real)
    resumed = simulate(make(), x0, steps=12, resume=part)
    assert not resumed.cut and resumed.T == 12
    np.testing.assert_array_equal(resumed.x, full.x)
    np.testing.assert_array_equal(resumed.steps["u"], full.steps["u"])


def netalt_SimulationError():
    from netalt import SimulationError

    return SimulationError


class _Exploding(SingleIntegrator):
    """x' = exp(x) - 1 + u: finite-time blow-up that a bounded input cannot stop."""

    def f(self, x):
        return torch.exp(x) - 1


def test_non_finite_state_cuts_the_run_with_a_reason():
    x0 = torch.tensor([[3.0, 0.0], [0.0, 0.0]], dtype=DT)
    net = Network(_Exploding(), n=2, couplings=[], certificate=QuadraticGoal(torch.zeros(2, 2, dtype=DT)))
    tr = simulate(HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01, bounds=InputBounds("norm", radius=1.0)), x0, steps=10)
    assert tr.cut and tr.cut_reason == "non-finite state at step 5 (t=0.05), scenario 0, agent 0" and tr.T == 5
    assert np.isfinite(tr.x).all()  # the non-finite step is not recorded
    for k in fuzz.FINITE_FIELDS:
        assert np.isfinite(tr.steps[k]).all()
    assert compute_metrics(tr)["cut"] is True


def test_non_finite_rule_rows_raise_simulation_error():
    """A finite state whose Lie terms overflow (x' = 1e200 x) is not a cut but an error: the QP
    layer rejects the non-finite row, naming only its field ('s'), at the step it happens."""
    class Huge(SingleIntegrator):
        def f(self, x):
            return 1e200 * x

    x0 = torch.tensor([[1.0, 0.0], [0.0, 1.0]], dtype=DT)
    net = Network(Huge(), n=2, couplings=[], certificate=QuadraticGoal(torch.zeros(2, 2, dtype=DT)))
    with pytest.raises(netalt_SimulationError(), match=r"error at step 0: ValueError: Invalid value for s: non-finite"):
        simulate(HamiltonFilter(net, weights=[1.0, 1.0], dt=0.01), x0, steps=3)


# ----------------------------------------------------------------------------- second campaign (issue 12)
def _invariants():
    import fuzz_invariants

    return fuzz_invariants


def test_divergence_invariant_can_fail_and_passes_with_the_monitor():
    """The campaign's 'no finite divergence reported as success' flags an unmonitored blow-up
    and accepts the same run with the run-health monitor on (which cuts it)."""
    from test_health import UNSTABLE, _run

    inv = _invariants()
    assert any("finite divergence" in e for e in inv.check_divergence({}, _run({**UNSTABLE, "steps": 100}, health=False)))
    assert inv.check_divergence({}, _run({**UNSTABLE, "steps": 100})) == []


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_qp_answers_agree_with_clarabel(seed):
    """The last step's QP of a few campaign seeds, against cvxpy + Clarabel (sampled agents)."""
    case = fuzz.draw_case(fuzz.RngPick(seed), max_steps=3)
    inner, x0 = fuzz.build_case(case)
    filt = fuzz.RecordingFilter(inner)
    traj = simulate(filt, x0, steps=case["steps"], integrator=case["integrator"], progress=False)
    if filt.last is None:
        pytest.skip("rule disabled in this case")
    errs, checked = _invariants().check_qp(case, filt.last, samples=6, seed=seed)
    assert checked > 0 and errs == [], errs


def _last_qp(seed, max_steps):
    case = fuzz.draw_case(fuzz.RngPick(seed), max_steps=max_steps)
    inner, x0 = fuzz.build_case(case)
    filt = fuzz.RecordingFilter(inner)
    simulate(filt, x0, steps=case["steps"], integrator=case["integrator"], progress=False)
    return case, filt


def test_fuzz_finding_seed0_feasible_rule_is_solved():
    """Seed 0 (qpth path, box bounds, a rule with s = 0 that u = 0 meets): on the earlier solver
    the safe input was returned with feasible=False; since the exact fallback for any H
    (fallback 2) every agent is solved and agrees with Clarabel."""
    case, filt = _last_qp(0, 6)
    errs, checked = _invariants().check_qp(case, filt.last, samples=8, seed=0)
    assert checked == 7 and errs == [], errs
    assert filt.last["feasible"].all()


def test_qp_check_poses_the_command_mode_qp():
    """Seed 4 (norm bounds on the command u + u_N, repulsion): netalt's answers agree with
    Clarabel once the check bounds the command; bounding u alone (the check's earlier form)
    reports a false mismatch, so the shift is what the check depends on."""
    case, filt = _last_qp(4, 3)
    assert filt.bounds_on == "command" and np.abs(filt.last["c"]).max() > 0.1
    inv = _invariants()
    assert inv.check_qp(case, filt.last, samples=8, seed=4) == ([], 7)
    wrong = {k: v for k, v in filt.last.items() if k != "c"}
    assert inv.check_qp(case, wrong, samples=8, seed=4)[0] != []


def test_qp_degenerate_box_finding():
    """Finding of the second campaign (seed 5), fixed: Proj_U(u_t) meeting the rule exactly is
    the optimum without a certificate (the general one failed on the zero-width box). Minimal form of seed 5 (a unicycle's command box [-0.0056, 0] x [0, 0], linear rule):
    U = [-1, 0] x [0, 0], rule u1 + u2 - 1 <= 0, target (2, 2). The optimum is u = (0, 0)
    (the projection of the target, rule value -1); the same problem with U = [-1, 0] x
    [0, 1e-12] is answered feasible with fallback 0."""
    from netalt.qp import InputBounds, solve

    res = solve(torch.zeros(1, 2, 2, dtype=DT), torch.tensor([[1.0, 1.0]], dtype=DT), torch.tensor([-1.0], dtype=DT),
                torch.tensor([[2.0, 2.0]], dtype=DT), solver="exact",
                bounds=InputBounds("box", lower=torch.tensor([-1.0, 0.0], dtype=DT), upper=torch.zeros(2, dtype=DT)))
    np.testing.assert_allclose(res.u[0].numpy(), [0.0, 0.0], atol=1e-12)
    assert bool(res.feasible[0]) and int(res.fallback[0]) == 0
