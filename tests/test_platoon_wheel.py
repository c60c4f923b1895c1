"""The platoon with a wheel-holding barrier (examples/platoon_wheel.py) on its 300 m course."""
import importlib.util
import pathlib

import pytest
import torch

from netalt import Drafting, Rider

EX = pathlib.Path(__file__).resolve().parents[1] / "examples"
KW = dict(finish=300.0, steps=340)


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EX / f"{name}.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


@pytest.fixture(scope="module")
def mod():
    return _load("platoon_wheel")


@pytest.fixture(scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def terms(one_thread):
    """The w = 1e3 run with the rule's terms recorded (examples/platoon_rule_terms.py)."""
    return _load("platoon_rule_terms").rule_terms(1e3, **KW)


@pytest.fixture(scope="module")
def runs(mod, terms, one_thread):
    return {
        "base": mod.run_one(1.0, rule=False, **KW),
        "equal": mod.run_one(1.0, rule=True, **KW),
        "hi": terms["run"],
        "hi_nobarrier": mod.run_one(1e3, rule=True, max_gap=None, **KW),
    }


def test_calibration_against_the_literature():
    """Two riders ~27 % at close spacing (0.15 m), the fourth rider of a line 30-50 %."""
    d = Drafting(0.30, 3.0, range=10.0, mode="all")
    two = float(d.reduction(torch.tensor([1.8 + 0.15])))
    line = float(d.reduction(torch.tensor([2.3, 4.6, 6.9])).sum())
    assert 0.25 <= two <= 0.31 and 0.30 <= line <= 0.50
    # the leader's goal is reachable: the speed it holds in one wheel's draft at 3 W/kg
    assert Rider().solo_speed(3.0) < Rider().draft_speed(3.0, float(d.reduction(torch.tensor([2.3])))) < Rider().solo_speed(4.5)


def test_wheel_gap_barrier_keeps_the_leader_in_the_wheel(runs):
    hi, free = runs["hi"], runs["hi_nobarrier"]
    assert hi["gap_at_finish_m"] <= 1.0 + 0.05  # max_gap = 1 m
    assert free["gap_at_finish_m"] > 2.0  # without the barrier the rule lets the leader drop back
    assert hi["leader_arrival_s"] < free["leader_arrival_s"]


def test_rule_never_slower_than_the_same_nominal_and_equal_weights_change_nothing(runs):
    base, eq, hi = runs["base"], runs["equal"], runs["hi"]
    assert hi["leader_arrival_s"] <= base["leader_arrival_s"]
    assert abs(eq["leader_arrival_s"] - base["leader_arrival_s"]) <= 1e-3 * base["leader_arrival_s"]


def test_why_the_gain_is_small_the_rules_terms(terms):
    """docs/platoon.md, "Why the gain is small at w = 1e3": every domestique's rule is infeasible
    (no power in U offsets the benefit term's state part), so each applies the violation
    minimiser; at a steady speed that holds the rider dt-ish above its own target, by
    |slope| sqrt(v^2 + v0^2) / (1/dt + sigma1 + sigma2), which the runs' medians must match."""
    excess = _load("platoon_rule_terms").excess
    helpers = range(1, 4)
    for i in helpers:
        assert terms["infeasible"][i] >= 0.85, i
        assert terms["ben_state"][i] > 10 * 4.5 * abs(terms["ben_slope"][i]), i  # far beyond what 0..4.5 W/kg offsets
    # the front rider sets the line's pace; its excess over its own target is predicted
    front = 3
    measured = (2 * terms["V"][front]) ** 0.5
    predicted = excess(terms["ben_slope"][front], terms["v"][front])
    assert abs(measured - predicted) <= 0.2 * predicted
    assert predicted < 0.05  # m/s: why the line (and the leader) gains so little at w = 1e3
    assert abs(terms["ben_slope"][front]) < abs(terms["ben_slope"][1]) / 5  # its wake reaches the leader over 5 m


def test_riders_that_can_brake_keep_the_leader_in_the_wheel_at_1e4(mod, one_thread):
    """Without brakes (u >= 0) the rider ahead cannot wait and the leader is dropped at w = 1e4."""
    free = mod.run_one(1e4, rule=True, **KW)
    brakes = mod.run_one(1e4, rule=True, brake=20.0, **KW)
    assert free["gap_at_finish_m"] > 3.0
    assert brakes["gap_at_finish_m"] <= 1.05 and brakes["barrier_violated_steps"] <= 10


def test_batch_of_wheel_holding_platoons_equals_the_single_builds(mod, one_thread):
    """The batched build of the barrier-carrying platoon (CruiseGoal + WheelGap, two weight ratios)
    runs like each single build, scenario by scenario (tests/test_spec_build.py covers the
    built-in scenarios, which have no barriers); scenarios with different barriers do not batch."""
    import numpy as np

    from netalt import CruiseGoal, simulate
    from netalt.scenarios import ScenarioError, build

    specs = [mod.spec_for(r, rule=True, max_gap=1.0, horizon=None, finish=300.0, steps=8) for r in (1.0, 1e3)]
    batch = build(specs, batched=True)
    assert isinstance(batch.net.certificate, CruiseGoal) and [type(b).__name__ for b in batch.filter.barriers] == ["WheelGap"]
    tb = simulate(batch.filter, batch.x0, steps=8)
    for i, spec in enumerate(specs):
        one = build(spec)
        ts = simulate(one.filter, one.x0, steps=8)
        np.testing.assert_allclose(tb.x[:, i], ts.x[:, 0], rtol=1e-12, atol=1e-12)
        for name in ("u", "phi2", "barrier_h_min", "barrier_resolved"):
            np.testing.assert_allclose(tb.steps[name][:, i], ts.steps[name][:, 0], rtol=1e-12, atol=1e-12, err_msg=name)
    assert not np.allclose(tb.steps["u"][:, 0], tb.steps["u"][:, 1])  # the two ratios do differ
    other = mod.spec_for(1.0, rule=True, max_gap=2.0, horizon=None, finish=300.0, steps=8)
    with pytest.raises(ScenarioError, match="batchable"):
        build([specs[0], other], batched=True)


def test_drift_to_the_receiver_leaves_the_nominal_in_place(mod, runs, one_thread):
    """docs/platoon.md, "Drift to the receiver": with cross_drift = "receiver" the domestiques' rules
    are met at their nominal inputs, so the filter applies the nominal (clipped to the power
    limits) on almost every step and the leader arrives as without the rule, even at w = 1e3."""
    import numpy as np

    rcv = mod.run_one(1e3, rule=True, rule_opts={"cross_drift": "receiver"}, **KW)
    base = runs["base"]
    assert abs(rcv["leader_arrival_s"] - base["leader_arrival_s"]) <= 1e-3 * base["leader_arrival_s"]
    st = rcv["_trajectory"].steps
    u, un = np.asarray(st["u"])[:, 0, 1:, 0], np.asarray(st["u_nom"])[:, 0, 1:, 0]
    kept = np.abs(u - np.clip(un, 0.0, 4.5)) < 1e-6
    assert kept.mean() >= 0.9
    # the paper's accounting at the same weights moves the helpers off their nominal on most steps
    st_hi = runs["hi"]["_trajectory"].steps
    u_hi, un_hi = np.asarray(st_hi["u"])[:, 0, 1:, 0], np.asarray(st_hi["u_nom"])[:, 0, 1:, 0]
    assert (np.abs(u_hi - np.clip(un_hi, 0.0, 4.5)) < 1e-6).mean() < 0.5
