"""The guard's first trial substep (``dormand_prince.first_substep``) against the largest first
substep the error test accepts, found by bisection, on the exact 1/r pair at gaps from 1e-6
to 0.02; and its fallbacks (a field that does not turn, a non-finite one) to the whole step."""
import math

import pytest
import torch

from netalt import Network, QuadraticGoal, Repulsion, SingleIntegrator
from netalt import integrators
from netalt.dormand_prince import A, B4, B5, first_substep

f64 = torch.float64
DT = 0.01


def _pair_field(r0):
    """The guard's field of two single integrators ``r0`` apart (both redone, u = 0)."""
    net = Network(SingleIntegrator(), n=2, couplings=[Repulsion(gamma=0.1, delta=0.5)],
                  certificate=QuadraticGoal(torch.zeros(2, 2, dtype=f64)))
    e, c = torch.tensor([0.6, 0.8], dtype=f64), torch.tensor([0.3, -0.2], dtype=f64)
    x = torch.stack([c + 0.5 * r0 * e, c - 0.5 * r0 * e])[None]
    field = integrators._Field(net, torch.zeros(1, 2, 2, dtype=f64), torch.ones(1, 2, dtype=torch.bool),
                               torch.zeros_like(x), None, x0=x)
    return field, x


def _error_ratio(field, x, h):
    """The embedded error of one Dormand-Prince substep of ``h`` from ``x`` over the guard's
    tolerance (accepted when <= 1), written out here from the tableau."""
    ks = [field(x)]
    for a in A[1:6]:
        ks.append(field(x + h * sum(c * k for c, k in zip(a, ks))))
    x5 = x + h * sum(c * k for c, k in zip(B5, ks))
    ks.append(field(x5))
    err = h * sum((b5 - b4) * k for b5, b4, k in zip(B5, B4, ks))
    tol = 1e-12 + integrators.GUARD_RTOL * torch.minimum(field.scale(x), field.scale(x5))
    return float((err.abs() / tol).amax())


@pytest.mark.parametrize("r0", [1e-6, 1e-3, 0.02])
def test_first_trial_is_accepted_and_near_the_largest_accepted(r0):
    field, x = _pair_field(r0)
    tol = 1e-12 + integrators.GUARD_RTOL * field.scale(x)
    h = first_substep(field, x, DT, field(x), tol, integrators.GUARD_RTOL)
    lo, hi = 1e-20, DT  # bisection (in log) for the largest accepted first substep
    for _ in range(60):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if _error_ratio(field, x, mid) <= 1 else (lo, mid)
    assert _error_ratio(field, x, h) <= 1  # not rejected (the whole step, the old first trial, is)
    assert _error_ratio(field, x, DT) > 1
    assert lo / 3 <= h <= lo  # measured: 0.73 of it at every gap


def test_first_trial_is_the_whole_step_where_the_probe_says_nothing():
    field, x = _pair_field(1.0)  # 1 apart, Delta = 0.5: no interaction, a constant field
    f0 = torch.full_like(x, 0.3)
    tol = torch.full_like(x, 1e-4)
    assert first_substep(lambda z: f0, x, DT, f0, tol, 1e-4) == DT  # a field that does not turn
    assert first_substep(lambda z: f0, x, DT, torch.zeros_like(x), tol, 1e-4) == DT  # at rest
    bad = f0.clone()
    bad[0, 0, 0] = float("nan")
    assert first_substep(lambda z: bad, x, DT, bad, tol, 1e-4) == DT  # non-finite: the old first trial
