"""The second campaign's Python API fuzz (scripts/fuzz_api.py): its findings (each raised an
error naming nothing, or a bare OverflowError, before), a bounded replay, and checks that its
invariant can fail."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from netalt import (GoToGoal, HamiltonFilter, InputBounds, LookaheadGoal, MinNormCLF, Network, QuadraticGoal, Repulsion, RuleOptions,
                    SingleIntegrator, simulate)
from netalt.barriers import PairwiseDistance
from support import load_script

fapi = load_script("scripts/fuzz_api.py", "netalt_fuzz_api")

F64 = torch.float64
GOALS = torch.tensor([[1.0, 0.0], [-1.0, 0.0]], dtype=F64)


def _net(**kw):
    return Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(GOALS, **kw))


def _filt(**kw):
    return HamiltonFilter(_net(), **{"weights": [1.0, 2.0], "dt": 0.02, **kw})


X0 = torch.tensor([[[-1.0, 0.0], [1.0, 0.1]]], dtype=F64)
# (what, a call, the words the message must hold); before: the message in the comment
CASES = [
    ("sigma1 string", lambda: _net(sigma1="out"), ("sigma1",)),  # new(): invalid data type 'str'
    ("sigma2 None", lambda: _net(sigma2=None), ("sigma2",)),  # must be real number, not NoneType
    ("goals table", lambda: QuadraticGoal({"a": 1}), ("goals",)),  # must be real number, not dict
    ("weights string", lambda: _filt(weights="connected"), ("weights",)),  # new(): invalid data type 'str'
    ("weights with None", lambda: _filt(weights=[math.nan, None]), ("weights",)),
    ("objective array", lambda: _filt(objective=np.ones(3)), ("objective",)),  # truth value ... ambiguous
    ("bounds_on array", lambda: _filt(bounds_on=np.ones(3)), ("bounds_on",)),
    ("rule.order array", lambda: RuleOptions(order=np.ones((2, 2))), ("rule.order",)),
    ("MinNormCLF eps list", lambda: MinNormCLF(eps=["x", 1.0]), ("eps",)),  # float() argument must be ...
    ("GoToGoal vmax string", lambda: GoToGoal(vmax="none"), ("vmax",)),  # '>' not supported between str and int
    ("Repulsion eps 1e308", lambda: Repulsion(eps=1e308), ("eps",)),  # OverflowError in the pair probe
    ("x0 with None", lambda: simulate(_filt(), [[[math.nan, None], [1.0, 0.0]]], steps=2, progress=False), ("x0",)),
    ("u_init strings", lambda: simulate(_filt(), X0, steps=2, u_init=["x", 1.0], progress=False), ("u_init",)),
    ("t0 table", lambda: simulate(_filt(), X0, steps=2, t0={"a": 1}, progress=False), ("t0",)),  # + dict and float
    ("t0 string", lambda: simulate(_filt(), X0, steps=2, t0="global", progress=False), ("t0",)),  # UFuncTypeError
    ("integrator list", lambda: simulate(_filt(), X0, steps=2, integrator=[1, 2], progress=False), ("integrator",)),
    ("Repulsion delta 1e308", lambda: Network(SingleIntegrator(), n=2, couplings=[Repulsion(delta=1e308)],
                                               certificate=QuadraticGoal(GOALS)), ("delta",)),  # radius**2 at step 0
    ("Repulsion cutoff array", lambda: Repulsion(cutoff=np.ones(2)), ("cutoff",)),  # truth value ... ambiguous
    ("LookaheadGoal tau string", lambda: LookaheadGoal(GOALS, tau="x"), ("tau",)),  # '>' not supported
    ("sigma2_range 0-d array", lambda: RuleOptions(sigma2_range=np.array(1.0)), ("sigma2_range",)),  # len() of 0-d
    ("PairwiseDistance 1e308", lambda: PairwiseDistance(1e308), ("distance",)),  # OverflowError at step 0
    ("checkpoint_every nan", lambda: simulate(_filt(), X0, steps=2, checkpoint_every=math.nan, progress=False),
     ("checkpoint_every",)),  # ignored without a word
    ("radius 1e308", lambda: _filt(bounds=InputBounds("norm", radius=1e308)), ("radius",)),  # lstsq INTERNAL ASSERT
    ("goals of another batch", lambda: simulate(HamiltonFilter(Network(SingleIntegrator(), n=2, certificate=QuadraticGoal(
        GOALS.repeat(2, 1, 1))), weights=[1.0, 2.0], dt=0.02), X0, steps=2, progress=False), ("goals",)),  # expand
    ("bounds kind array", lambda: InputBounds(kind=np.ones(2)), ("bounds.kind",)),  # truth value ... ambiguous
    ("Repulsion delta 1e-300", lambda: Repulsion(delta=1e-300), ("delta",)),  # radius**2 underflow at step 0
    ("Repulsion eps tensor", lambda: Repulsion(eps=torch.ones(3)), ("eps",)),  # Boolean value of Tensor ... ambiguous
    ("theorem_tol 0", lambda: simulate(_filt(), X0, steps=2, theorem_tol=0.0, progress=False), ("theorem_tol",)),
]


@pytest.mark.parametrize("what,call,words", CASES, ids=[c[0] for c in CASES])
def test_bad_api_values_are_named(what, call, words):
    with pytest.raises((TypeError, ValueError)) as exc:
        call()
    assert all(w in str(exc.value) for w in words), str(exc.value)


def test_numbers_still_accepted():
    """The checks take what was accepted before: 0-d tensors, NumPy scalars and arrays, ints,
    vmax = inf, per-agent gains, a gamma with a graph."""
    g = torch.tensor(0.1, dtype=F64, requires_grad=True)
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(g, 0.5, eps=np.float64(0.0))],
                  certificate=QuadraticGoal(GOALS.numpy(), sigma1=np.array([1.0, 2.0]), sigma2=torch.tensor(1.0)))
    filt = HamiltonFilter(net, weights=np.array([1, 2]), dt=0.02, nominal=GoToGoal(gain=2, vmax=math.inf))
    traj = simulate(filt, X0.numpy(), steps=3, t0=np.float64(1.0), progress=False)
    assert not traj.cut and np.isfinite(traj.x).all() and traj.t[0] == 1.0


def test_bounded_campaign_passes():
    bad = {s: e for s in range(120) if (e := fapi.judge(fapi.draw(s))[1])}
    assert not bad, bad


def test_invariant_can_fail():
    """A NaN that a run accepts, an error that names another parameter, a bare exception type."""
    case = dict(seed=0, base=dict(team="si", n=2, repulsion=False, barrier=False, bounds="none", nominal="clf"),
                mutations=[("agent", "tau", math.nan)], pos=1)
    assert fapi.judge(case)[0] == "FAIL"  # single integrators have no tau: the NaN is accepted (unseen)
    assert not fapi._names("steps must be an int >= 1, got 0", "HamiltonFilter", "weights")
    case["mutations"] = [("RuleOptions", "damping", object())]
    out, errs = fapi.judge(case)
    assert out in ("rejected", "FAIL") and (out == "rejected" or errs)
