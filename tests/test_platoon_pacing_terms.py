"""examples/platoon_pacing_terms.py: the measurement behind docs/platoon.md's "where the 0.1 % goes"."""
import importlib.util
import pathlib

import numpy as np
import pytest
import torch
from hypothesis import given, strategies as st

EX = pathlib.Path(__file__).resolve().parents[1] / "examples"


def _load(name):
    spec = importlib.util.spec_from_file_location(name, EX / f"{name}.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


MOD = _load("platoon_pacing_terms")


@given(h=st.floats(0.0, 10.0), p=st.floats(-10.0, 10.0), c=st.floats(-5.0, 5.0), lo=st.floats(-3.0, 0.0), w=st.floats(0.0, 5.0))
def test_box_min_is_the_least_value_on_a_grid(h, p, c, lo, w):
    hi = lo + w
    T = lambda v: torch.tensor([v], dtype=torch.float64)  # noqa: E731
    arg, least = MOD._box_min(T(h), T(p), T(c), T(lo), T(hi))
    grid = np.linspace(lo, hi, 20001)
    vals = h * grid**2 + p * grid + c
    assert lo <= float(arg) <= hi
    assert float(least) == pytest.approx(h * float(arg) ** 2 + p * float(arg) + c, abs=1e-12)
    assert float(least) <= vals.min() + 1e-12
    assert float(least) >= vals.min() - (abs(p) + 2 * h * max(abs(lo), abs(hi))) * (w / 20000) - 1e-12


@pytest.fixture(scope="module")
def short():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield MOD.measure(1e3, finish=60.0, steps=80, rule_opts={"cross_drift": "source"})
    finally:
        torch.set_num_threads(n)


@pytest.fixture(scope="module")
def receiver():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield MOD.measure(1e3, finish=60.0, steps=80)  # the headline's rule: the receiver's accounting
    finally:
        torch.set_num_threads(n)


def test_infeasible_rules_apply_the_rules_minimiser(short):
    """The doc's mechanism, the paper's accounting: where a helper's rule is infeasible over the power box (and the
    barrier did not re-solve), the applied input is the rule's minimiser, not the nominal."""
    s = short[True]["st"]
    hard = (s["least"] > 1e-9) & (s["barrier_resolved"] == 0)
    hard[:, 0] = False  # the leader's rule has no benefit term
    assert hard[:, 2:].mean() > 0.5  # helpers 2 and 3: infeasible most of the time
    np.testing.assert_allclose(s["u"][hard], s["arg_rule"][hard], atol=1e-8)
    assert np.abs(s["u"][hard] - s["u_nom"][hard]).max() > 0.1  # and that is not the nominal
    # the own-part minimiser plus the slope's move is the rule's minimiser (the split the doc reports)
    assert (s["arg_rule"] >= s["arg_own"] - 1e-12)[:, 1:].all()  # the benefit slope is <= 0: it only pushes up
    assert (s["slope"][:, 1:] <= 1e-15).all()


def test_without_the_rule_the_nominal_is_applied(short):
    s = short[False]["st"]
    free = s["barrier_resolved"] == 0
    lim = np.array([3.0, 4.5, 4.5, 4.5])
    inside = free & (s["u_nom"] >= 0) & (s["u_nom"] <= lim)
    np.testing.assert_allclose(s["u"][inside], s["u_nom"][inside], atol=1e-12)


def test_receiver_accounting_helpers_rules_are_met_at_the_nominal(receiver, short):
    """The headline's rule (docs/platoon.md, "Why the receiver's accounting"): without the
    frame-dependent state part the front two helpers' rules are feasible almost always and their
    nominal is applied where it meets the rule; the leader's rule carries the drift and is the
    one that is infeasible."""
    s, p = receiver[True]["st"], short[True]["st"]
    hard = s["least"] > 1e-9
    assert hard[:, 2:].mean() < 0.2 < 0.5 < ((p["least"] > 1e-9)[:, 2:]).mean()
    assert hard[:, 0].mean() > 0.5
    free = ~hard & (s["barrier_resolved"] == 0)
    lim = np.array([3.0, 4.5, 4.5, 4.5])
    rule_at_nom = s["own_nom"] + s["ben_nom"]
    met = free & (rule_at_nom <= 0) & (s["u_nom"] >= 0) & (s["u_nom"] <= lim)
    assert met[:, 2:].mean() > 0.5
    np.testing.assert_allclose(s["u"][met], s["u_nom"][met], atol=1e-8)
    # where the leader's rule is infeasible it applies its rule's minimiser over its box
    lead = hard[:, 0] & (s["barrier_resolved"][:, 0] == 0)
    np.testing.assert_allclose(s["u"][lead, 0], s["arg_rule"][lead, 0], atol=1e-8)


def test_theorem1_monitor_on_both_accountings(receiver, short):
    """The monitor reports on the rule as built: no residual alarm with either accounting, and
    fewer infeasible rules with the receiver's (the helpers' frame-dependent state part is gone)."""
    r, p = receiver[True]["st"], short[True]["st"]
    assert r["residual_alarm"].sum() == 0 and p["residual_alarm"].sum() == 0
    assert r["deficit_agents"].mean() < p["deficit_agents"].mean() - 0.5
    # infeasible rules are counted as the recorder's own least values say
    np.testing.assert_array_equal(r["deficit_agents"], (r["least"] > 1e-9).sum(-1))
