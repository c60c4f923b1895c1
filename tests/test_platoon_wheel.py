"""The platoon with a wheel-holding barrier (examples/platoon_wheel.py) on its 300 m course."""
import importlib.util
import pathlib

import pytest
import torch

from netalt import Drafting, Rider

EX = pathlib.Path(__file__).resolve().parents[1] / "examples" / "platoon_wheel.py"


@pytest.fixture(scope="module")
def mod():
    spec = importlib.util.spec_from_file_location("platoon_wheel", EX)
    m = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(m)
    return m


@pytest.fixture(scope="module")
def runs(mod):
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        kw = dict(finish=300.0, steps=340)
        return {
            "base": mod.run_one(1.0, rule=False, **kw),
            "equal": mod.run_one(1.0, rule=True, **kw),
            "hi": mod.run_one(1e3, rule=True, **kw),
            "hi_nobarrier": mod.run_one(1e3, rule=True, max_gap=None, **kw),
        }
    finally:
        torch.set_num_threads(n)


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
