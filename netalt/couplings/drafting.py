"""Drafting in a bicycle platoon: a rider gains from the rider(s) ahead, never from those behind.

See docs/platoon.md for the model, units and the kind of measurements it follows.
"""
from __future__ import annotations

import math
from typing import Literal

import torch

from ..edges import EdgeIndex
from .base import Coupling

__all__ = ["Drafting"]


class Drafting(Coupling):
    """Natural, directed, state-dependent coupling: the aerodynamic drag a rider saves behind another.

    For riders with state ``(s, v)`` (:class:`~netalt.agents.Rider`), let rider ``j`` be ahead of
    rider ``i`` by the centre distance ``Delta = s_j - s_i`` and the wheel gap
    ``gap = Delta - bike_length``.  At equal speeds the trailing rider's drag falls by the factor

        R(Delta) = r_max exp(-max(gap, 0) / decay) * w_on(Delta) * w_off(gap)

    (``r_max`` at zero wheel gap, decaying over ``decay`` metres, as in wind-tunnel/CFD/track
    measurements of drafting cyclists).  ``w_off = (1 - (gap/range)^2)^3`` takes it smoothly to
    0 at ``gap = range``; ``w_on = (1 - (1 - Delta/L)^2)^3`` (for ``Delta < L``) takes it to 0 as
    the trailing rider comes level (overlapping wheels, alongside: no shelter).

    The shelter is modelled as a *wake* moving with a fraction ``eta`` of the leading rider's
    speed, so the trailing rider meets the air at ``v_i - eta v_j`` and its drag is
    ``k (v_i - eta v_j)^2`` instead of ``k v_i^2``; ``eta = 1 - sqrt(1 - R)`` makes the reduction
    exactly ``R`` at equal speeds.  The coupling term is the drag saved (a state-space drift)::

        c(x_i, x_j) = (0,  k [v_i|v_i| - (v_i - eta v_j)|v_i - eta v_j|])

    It depends on the leading rider's speed, so the leader's *input* enters the follower's
    ``V''`` (``L_gj L_fi V_i != 0``): a rider ahead can shelter the one behind by pedalling.

    Edge ``(j, i)`` (``j`` affects ``i``) exists iff ``0 < Delta < bike_length + range``: never
    from a rider behind (the few per cent a leading rider gains from a follower are neglected,
    which makes the graph strictly directed).

    Parameters
    ----------
    r_max : float in (0, 1)
        Drag reduction at zero wheel gap (default 0.45).
    decay : float
        e-folding length of the reduction with the wheel gap [m] (default 3.0).
    bike_length : float
        Centre-to-centre distance at zero wheel gap [m] (default 1.8).
    range : float
        Wheel gap beyond which there is no shelter [m] (default 10.0).
    mode : {"nearest", "all"}
        ``"nearest"`` (default): only the nearest rider ahead in range shelters (single file:
        the wake of riders further ahead is the one the nearest rider rides in).  ``"all"``:
        every rider ahead in range, savings added (pairwise-additive; can overstate deep
        in a group).
    guard_gap, guard_decel : float
        Optional wheel guard (default off, ``guard_gap = 0``): in single file a rider cannot
        ride through the wheel ahead, so below a wheel gap of ``guard_gap`` [m] the trailing
        rider brakes (soft-pedals) with ``guard_decel ((guard_gap - gap)/guard_gap)^2``
        [m/s^2].  Not aerodynamics: the follower's reflex, on the same directed edge.
    rho, cda, mass : float
        Air density [kg/m^3], drag area [m^2], rider + bike mass [kg]: ``k = 0.5 rho CdA / m``.
        Use the same values as the :class:`~netalt.agents.Rider`.
    """

    kind = "natural"

    def __init__(self, r_max: float = 0.45, decay: float = 3.0, *, bike_length: float = 1.8, range: float = 10.0,
                 mode: Literal["nearest", "all"] = "nearest",
                 guard_gap: float = 0.0, guard_decel: float = 3.0, rho: float = 1.225, cda: float = 0.30, mass: float = 75.0):
        if not (isinstance(r_max, (int, float)) and 0 < r_max < 1):
            raise ValueError(f"Drafting: r_max must be in (0, 1), got {r_max!r}")
        for name, val in (("decay", decay), ("bike_length", bike_length), ("range", range), ("rho", rho), ("cda", cda), ("mass", mass)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"Drafting: {name} must be a finite number > 0, got {val!r}")
        if mode not in ("nearest", "all"):
            raise ValueError(f"Drafting: mode must be 'nearest' or 'all', got {mode!r}")
        self.r_max, self.decay, self.bike_length, self.range = float(r_max), float(decay), float(bike_length), float(range)
        self.mode, self.rho, self.cda, self.mass = mode, float(rho), float(cda), float(mass)
        self.k = 0.5 * self.rho * self.cda / self.mass
        if not (isinstance(guard_gap, (int, float)) and math.isfinite(guard_gap) and guard_gap >= 0):
            raise ValueError(f"Drafting: guard_gap must be a finite number >= 0, got {guard_gap!r}")
        if not (isinstance(guard_decel, (int, float)) and math.isfinite(guard_decel) and guard_decel > 0):
            raise ValueError(f"Drafting: guard_decel must be a finite number > 0, got {guard_decel!r}")
        self.guard_gap, self.guard_decel = float(guard_gap), float(guard_decel)

    # ------------------------------------------------------------------ the drafting law
    def reduction(self, delta: torch.Tensor) -> torch.Tensor:
        """``R(Delta)``, the drag reduction at equal speeds, for centre distances ``delta`` [m]."""
        L = self.bike_length
        gap = torch.clamp(delta - L, min=0.0)
        t = torch.clamp(delta / L, min=0.0, max=1.0)
        w_on = (1.0 - (1.0 - t) ** 2) ** 3
        w_off = torch.clamp(1.0 - (gap / self.range) ** 2, min=0.0) ** 3
        return self.r_max * torch.exp(-gap / self.decay) * w_on * w_off

    def edges(self, x: torch.Tensor, y: torch.Tensor) -> EdgeIndex:
        s = x[..., 0].detach()
        B, n = s.shape
        delta = s.unsqueeze(1) - s.unsqueeze(2)  # [b, i, j] = s_j - s_i (j ahead of i when > 0)
        ok = (delta > 0) & (delta < self.bike_length + self.range)
        if self.mode == "nearest":
            masked = torch.where(ok, delta, torch.full_like(delta, math.inf))
            best = masked.argmin(-1)  # (B, n): nearest rider ahead of i
            has = torch.isfinite(masked.amin(-1))
            b, i = torch.nonzero(has, as_tuple=True)
            j = best[b, i]
        else:
            b, i, j = torch.nonzero(ok, as_tuple=True)
        return EdgeIndex(b, j, i, B, n).sorted()

    def pair(self, x_dst, x_src, y_dst, y_src, edges: EdgeIndex) -> torch.Tensor:
        vi, vj = x_dst[:, 1], x_src[:, 1]
        R = self.reduction(x_src[:, 0] - x_dst[:, 0])
        eta = 1.0 - torch.sqrt(1.0 - R)
        rel = vi - eta * vj
        saved = self.k * (vi * vi.abs() - rel * rel.abs())
        if self.guard_gap > 0:
            gap = x_src[:, 0] - x_dst[:, 0] - self.bike_length
            short = torch.clamp((self.guard_gap - gap) / self.guard_gap, min=0.0)
            saved = saved - self.guard_decel * short * short
        return torch.stack([torch.zeros_like(saved), saved], -1)

    def __repr__(self) -> str:
        return (f"Drafting(r_max={self.r_max}, decay={self.decay}, bike_length={self.bike_length}, range={self.range}, "
                f"mode={self.mode!r}, guard_gap={self.guard_gap}, guard_decel={self.guard_decel}, rho={self.rho}, cda={self.cda}, mass={self.mass})")
