"""Error-controlled Dormand-Prince 5(4) substeps over one step, and the size of the first one.

:func:`advance` is the loop behind :func:`netalt.integrators.dopri5` (the integrator) and the
rk4 guard's substeps; :func:`first_substep` sizes the guard's first trial from one extra
evaluation of the field, so that the trial of the whole step (rejected, at 6 evaluations, in
every guarded step of ``benchmarks/guard.py``) is not paid for. Neither changes what a
substep must satisfy to be accepted: its embedded error against the tolerance, entry by entry.
"""
from __future__ import annotations

import torch

__all__ = ["advance", "first_substep", "FIRST_SUBSTEP_CONSTANT"]

# Dormand-Prince 5(4) coefficients (the fifth-order solution is propagated).
A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
B5 = A[6] + (0.0,)
B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)

#: ``C`` of the embedded error model ``C h^5 |f| omega^4`` that :func:`first_substep` inverts
#: (``omega``: the rate at which the slope turns); fitted on the guard's substeps of
#: ``benchmarks/general.py``'s teams, where the trial of the whole step had errors 4 to 1600
#: times its tolerance.
FIRST_SUBSTEP_CONSTANT = 1e-3


def first_substep(field, x: torch.Tensor, dt: float, f0: torch.Tensor, tol: torch.Tensor, rtol: float) -> float:
    """A first trial substep for :func:`advance`, at most ``dt``, from one evaluation of ``field``.

    ``x, f0 = field(x), tol: (B, n, d)`` (``tol``: the error allowed in each entry, ``rtol`` of
    the entry's scale). The field is probed at ``x + h_p f0``, with ``h_p`` the time in which
    the fastest entry moves by ``0.1 / rtol`` of its tolerance (a tenth of its scale): the
    change of slope gives each entry's turning rate ``omega = |f1 - f0| / (h_p |f0| + h_p^2
    |f1 - f0| / h_p)``, and the trial is the largest ``h`` whose modelled error ``C h^5 |f0|
    omega^4`` (:data:`FIRST_SUBSTEP_CONSTANT`) is within ``tol`` in every entry. A trial that
    is too long is rejected and shortened as any other; one that is too short grows. Where the
    probe says nothing (a constant field, non-finite values) it is ``dt``, the old first trial."""
    with torch.no_grad():
        f0d = f0.detach().abs()
        speed = float((f0d * rtol / tol).amax()) if f0d.numel() else 0.0
        if not (speed > 0 and speed < float("inf")):
            return dt
        hp = min(dt, 0.1 / speed)
        a = (field(x + hp * f0).detach() - f0.detach()).abs() / hp
        # an entry whose slope is 0 and stays 0 does not turn (0/0 would make the trial dt); a
        # non-finite probe stays NaN and gives dt below
        om = torch.where(a == 0, torch.zeros_like(a), a / (f0d + a * hp))
        h = (tol / (FIRST_SUBSTEP_CONSTANT * f0d * om ** 4)) ** 0.2  # inf where the slope does not turn
        h = float(h.amin())
    return min(dt, h) if h > 0 else dt  # False for NaN: the old first trial


def advance(field, x, dt, *, rtol=1e-9, atol=1e-12, max_substeps, stall=False, scale=None, first=None,
            slope=None, no_growth_after_reject=False):
    """``(x(t), t)``: as far as ``max_substeps`` error-controlled substeps get towards ``dt``
    (with ``stall``: stop where 50 substeps did not triple ``t``). The error of an entry is
    held below ``atol + rtol max(|x|, |x'|)``, or ``atol + rtol min(scale(x), scale(x'))``
    with a ``scale``: ``(B, n, d) -> (B, n, d)``. ``first``: the first trial substep (default
    ``dt``); ``slope``: ``field(x)`` if the caller has it; ``no_growth_after_reject``: a
    substep accepted right after a rejection does not lengthen the next one (the usual rule of
    Hairer's DOPRI5: the rejection said the error grows faster than the model)."""
    t, h, t_mark, k_last = 0.0, dt if first is None else first, 0.0, slope
    sc_x, rejected = None, False
    for i in range(max_substeps):
        if dt - t <= 1e-12 * dt:
            break
        if stall and i and i % 50 == 0:
            if t < 3 * t_mark:
                break
            t_mark = t
        h = min(h, dt - t)
        # First same as last: the slope at x is the last stage of the substep that got there.
        ks = [field(x) if k_last is None else k_last]
        for a in A[1:6]:
            ks.append(field(x + h * sum(c * kk for c, kk in zip(a, ks))))
        x5 = x + h * sum(c * kk for c, kk in zip(B5, ks))
        ks.append(field(x5))
        err = h * sum((b5 - b4) * kk for b5, b4, kk in zip(B5, B4, ks))
        if scale is None:
            tol = atol + rtol * torch.maximum(x.detach().abs(), x5.detach().abs())
        else:
            sc_x = scale(x) if sc_x is None else sc_x  # the scale at an accepted x5 is kept for the next substep
            sc_5 = scale(x5)
            tol = atol + rtol * torch.minimum(sc_x, sc_5)
        ratio = float((err.detach().abs() / tol).amax()) if err.numel() else 0.0
        k_last = ks[0]
        if ratio <= 1.0:  # False for NaN
            t, x, k_last = t + h, x5, ks[-1]
            sc_x = None if scale is None else sc_5
        # The usual controller: safety 0.9, order 5, growth between 0.2 and 5.
        grow = h * (5.0 if ratio == 0.0 else min(5.0, max(0.2, 0.9 * ratio ** -0.2))) if ratio == ratio else h * 0.2
        h = min(grow, h) if (no_growth_after_reject and rejected and ratio <= 1.0) else grow
        rejected = not ratio <= 1.0
    return x, t
