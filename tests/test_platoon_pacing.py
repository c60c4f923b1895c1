"""The pacing designs of docs/platoon.md ("A goal that pulls the leader"): the nominal of a goal of
its own (netalt.nominal.OwnGoalCLF), and the headline on the 300 m course."""
import importlib.util
import pathlib

import pytest
import torch

from netalt import CruiseGoal
from netalt.nominal import MinNormCLF, OwnGoalCLF
from netalt.scenarios import build, get_builtin
from netalt.terms import lie_terms

EX = pathlib.Path(__file__).resolve().parents[1] / "examples"


def _platoon(speeds):
    spec = get_builtin("platoon")
    spec["certificate"]["speeds"] = speeds
    return build(spec)


def _terms(b, x):
    return lie_terms(b.filter.net, x, edges=b.filter.net.edges(x))


def _states():
    g = torch.Generator().manual_seed(3)
    s = torch.arange(4, dtype=torch.float64) * 2.3 + 0.4 * torch.rand(5, 4, generator=g, dtype=torch.float64)
    v = 10.0 + 2.0 * torch.rand(5, 4, generator=g, dtype=torch.float64)
    return torch.stack([s, v], -1)  # (5, 4, 2): five single-file states


def test_own_goal_equals_min_norm_clf_of_that_certificate():
    """Steering to W with the network's certificate V equals MinNormCLF on a network whose
    certificate is W (same model and coupled drift), at states with and without drafting."""
    x = _states()
    other = [11.2, 11.2, 11.0, 10.8]
    b_v, b_w = _platoon([14.0, 10.5, 10.5, 10.5]), _platoon(other)
    w = b_w.filter.net.certificate
    u_own = OwnGoalCLF(w)(b_v.filter.net, x, _terms(b_v, x), 0.0)
    u_ref = MinNormCLF()(b_w.filter.net, x, _terms(b_w, x), 0.0)
    assert u_own.shape == (5, 4, 1)
    assert torch.allclose(u_own, u_ref, rtol=1e-10, atol=1e-12)
    assert (u_own.abs() > 1e-3).any()  # not the trivial zero input
    # its own certificate gives MinNormCLF back
    u_same = OwnGoalCLF(b_v.filter.net.certificate)(b_v.filter.net, x, _terms(b_v, x), 0.0)
    assert torch.allclose(u_same, MinNormCLF()(b_v.filter.net, x, _terms(b_v, x), 0.0), rtol=1e-10, atol=1e-12)


def test_own_goal_closed_form_for_a_rider():
    """For ``W = 0.5 (v* - v)^2`` below the target: ``u = (sigma1 e / 2 - fbar_v) / g_v`` with
    ``e = v* - v`` (the min-norm input that makes ``W' = -sigma1 W``)."""
    b = _platoon([14.0, 10.5, 10.5, 10.5])
    x = _states()
    terms = _terms(b, x)
    w = CruiseGoal([13.0] * 4, sigma1=0.7, sigma2=0.5)
    u = OwnGoalCLF(w)(b.filter.net, x, terms, 0.0)[..., 0]
    e = 13.0 - x[..., 1]
    expect = torch.clamp(0.7 * e / 2 - terms.fbar[..., 1], min=0.0) / terms.g[..., 1, 0]
    assert torch.allclose(u, expect, rtol=1e-10, atol=1e-12)


def test_own_goal_rejects_a_non_certificate():
    with pytest.raises(TypeError, match="certificate"):
        OwnGoalCLF([11.0, 11.0])


# ---- the headline on a short course (examples/platoon_wheel.py --headline, finish 500 m) ----
KW = dict(finish=500.0, steps=540)
#: float rounding of an arrival time interpolated between 0.1 s steps (about 50 s of course)
ROUND = 1e-9


@pytest.fixture(scope="module")
def pw():
    spec = importlib.util.spec_from_file_location("platoon_wheel", EX / "platoon_wheel.py")
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


@pytest.fixture(scope="module")
def runs(pw):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        goal = pw.leader_goal()
        pacing = dict(helper_speed=goal, max_gap=0.5)
        rule = dict(rule_opts=pw.HEADLINE_RULE)
        paper = dict(rule_opts={"cross_drift": "source"})
        return {
            "base": pw.run_one(1.0, rule=False, **KW),  # the paper's nominal: domestiques at 10.5 m/s
            "off": pw.run_one(1e3, rule=False, **KW, **pacing),
            "on": pw.run_one(1e3, rule=True, **KW, **pacing, **rule),
            "equal_off": pw.run_one(1.0, rule=False, **KW, **pacing),
            "equal_on": pw.run_one(1.0, rule=True, **KW, **pacing, **rule),
            "high_off": pw.run_one(1e6, rule=False, **KW, **pacing),
            "high_on": pw.run_one(1e6, rule=True, **KW, **pacing, **rule),
            "paper_on": pw.run_one(1e3, rule=True, **KW, **pacing, **paper),
            "nominal_only": pw.run_one(1e3, rule=True, **KW, pace=goal, max_gap=0.5, **paper),
        }
    finally:
        torch.set_num_threads(n)


def _t(r):
    return r["leader_arrival_s"]


def test_pacing_headline_on_the_short_course(runs, pw):
    """The issue's done-when on 500 m, the headline's rule (receiver's accounting) at w = 1e3:
    the leader >= 5 % sooner than the paper's no-rule baseline, under 3 m behind the wheel it
    follows at the finish (never more than the barrier's 0.5 m on the way), never slower than
    the same design without the rule (to float rounding, no slack), and equal weights change
    nothing (within 0.1 %) and are not slower either; nor is w = 1e6."""
    base = _t(runs["base"])
    assert 46.0 < base < 50.0  # the paper's nominal, 10.5 m/s domestiques
    on, off = _t(runs["on"]), _t(runs["off"])
    assert (base - on) / base >= 0.05
    assert runs["on"]["gap_at_finish_m"] < 3.0 and pw.largest_gap(runs["on"]) <= 0.5 + 0.02
    assert runs["on"]["barrier_violated_steps"] == 0
    assert on <= off + ROUND, (on, off)
    assert abs(_t(runs["equal_on"]) - _t(runs["equal_off"])) / _t(runs["equal_off"]) <= 0.001
    assert _t(runs["equal_on"]) <= _t(runs["equal_off"]) + ROUND
    assert _t(runs["high_on"]) <= _t(runs["high_off"]) + ROUND  # and at w = 1e6


def test_the_papers_accounting_costs_the_leader_time(runs):
    """The same design with the paper's accounting (``cross_drift = "source"``): the helpers'
    rules are infeasible and their violation minimisers stretch the line; the leader arrives
    later than without the rule (docs/platoon.md, "Why the receiver's accounting")."""
    assert _t(runs["paper_on"]) > _t(runs["off"]) + 1e-3


def test_the_altruism_is_in_the_goal_not_the_rule(runs, pw):
    """The same pace in the domestiques' nominal only (their certificate keeps 10.5 m/s), the
    paper's accounting: the rule at w = 1e3 judges the pacing against their own goal and the
    leader is dropped (gap > 3 m) and arrives later than the paper's baseline."""
    r = runs["nominal_only"]
    assert pw.largest_gap(r) > 3.0 and r["gap_at_finish_m"] > 3.0
    assert _t(r) > _t(runs["base"])
