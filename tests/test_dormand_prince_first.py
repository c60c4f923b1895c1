"""netalt.dormand_prince.first_substep (the rk4 guard's first trial substep) with a state entry
whose slope is exactly 0 and stays 0: that entry says nothing about the step size, and the
trial must still come from the entries that turn. Review finding (2026-12-15, main at
a025701): ``omega = |f1 - f0| / (h_p |f0| + ...)`` is 0/0 = NaN there, ``h.amin()`` propagates
the NaN, and the trial falls back to the whole step ``dt`` (0.01 here instead of 9.4e-4, the
trial of the same field without the constant entry). Such entries are common: a unicycle going
straight with no neighbour (heading rate 0), the padding coordinates of a heterogeneous team.
Performance only (a rejected trial costs 6 field evaluations). Fixed: such an entry's turning
rate is 0; a non-finite probe still gives dt (tested below)."""
import pytest
import torch

from netalt.dormand_prince import first_substep

F64 = torch.float64


def _field(c):
    def field(x):  # the first two entries turn at 50 rad/s, the third has the constant slope c
        return torch.stack([-50.0 * x[..., 1], 50.0 * x[..., 0], torch.full_like(x[..., 2], c)], -1)
    return field


def test_first_trial_from_the_turning_entries():
    x = torch.tensor([[[1.0, 0.3, 0.5]]], dtype=F64)
    tol = 1e-9 * (1 + x.abs())
    h = first_substep(_field(1.0), x, 0.01, _field(1.0)(x), tol, 1e-9)
    assert 1e-4 < h < 0.01 * 0.5  # the turning entries ask for a shorter trial than dt


def test_an_entry_with_zero_slope_does_not_discard_the_others():
    x = torch.tensor([[[1.0, 0.3, 0.5]]], dtype=F64)
    tol = 1e-9 * (1 + x.abs())
    ref = first_substep(_field(1e-300), x, 0.01, _field(1e-300)(x), tol, 1e-9)
    h = first_substep(_field(0.0), x, 0.01, _field(0.0)(x), tol, 1e-9)
    assert h == pytest.approx(ref, rel=1e-12) and h < 0.01


def test_a_non_finite_probe_still_gives_the_whole_step():
    x = torch.tensor([[[1.0, 0.3, 0.5]]], dtype=F64)
    tol = 1e-9 * (1 + x.abs())

    def field(z):  # finite at x, NaN at the probe point
        f = _field(1.0)(z)
        return f if torch.equal(z, x) else torch.full_like(f, float("nan"))
    assert first_substep(field, x, 0.01, _field(1.0)(x), tol, 1e-9) == 0.01
