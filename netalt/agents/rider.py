"""A cyclist on a road: point mass with aerodynamic drag and rolling resistance.

See docs/platoon.md for the model, its units and where the numbers come from.
"""
from __future__ import annotations

import math

import torch

from ..certificates import Certificate
from .base import Agent

__all__ = ["Rider", "CruiseGoal", "drag_coefficient"]

G_EARTH = 9.81  # m/s^2


def drag_coefficient(rho: float = 1.225, cda: float = 0.30, mass: float = 75.0) -> float:
    """``k = 0.5 rho CdA / m`` [1/m]: the aerodynamic deceleration of a solo rider is ``k v^2``."""
    return 0.5 * rho * cda / mass


class Rider(Agent):
    """One rider on a straight flat road, state ``x = (s, v)``: position [m] and speed [m/s].

    ``s' = v``, ``v' = -k v^2 - c_rr g + u / sqrt(v^2 + v0^2)``.  The input ``u`` is the
    propulsive **power per mass** [W/kg] (so ``u = 5`` is 375 W for 75 kg of rider and bike);
    ``u / v`` is the propulsive acceleration, regularised by ``v0`` at standstill so that
    ``g(x)`` stays finite (0.3 % off at 13 m/s with the default ``v0 = 1 m/s``).

    Drafting (the drag saved behind another rider) is *not* in ``f``: it is the
    :class:`~netalt.couplings.Drafting` coupling.  The output is the position ``s``
    (``output_dim = 1``), which is where finish lines live.

    Parameters
    ----------
    rho : float, air density [kg/m^3] (1.225: sea level, 15 C)
    cda : float, drag area C_d A [m^2] (0.30: road bike, drops; 0.25 time-trial position)
    mass : float, rider + bike [kg]
    crr : float, rolling resistance coefficient (0.004: racing tyres on asphalt)
    v0 : float, speed regularisation of ``u / v`` [m/s]
    """

    state_dim, input_dim, output_dim = 2, 1, 1

    def __init__(self, *, rho: float = 1.225, cda: float = 0.30, mass: float = 75.0, crr: float = 0.004, v0: float = 1.0):
        for name, val in (("rho", rho), ("cda", cda), ("mass", mass), ("v0", v0)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val > 0):
                raise ValueError(f"Rider: {name} must be a finite number > 0, got {val!r}")
        if not (isinstance(crr, (int, float)) and math.isfinite(crr) and crr >= 0):
            raise ValueError(f"Rider: crr must be a finite number >= 0, got {crr!r}")
        self.rho, self.cda, self.mass, self.crr, self.v0 = float(rho), float(cda), float(mass), float(crr), float(v0)
        self.k = drag_coefficient(self.rho, self.cda, self.mass)

    def f(self, x: torch.Tensor) -> torch.Tensor:
        v = x[:, 1]
        # |v| v: drag always opposes motion (riders here never go backwards, but stay defined).
        return torch.stack([v, -self.k * v * v.abs() - self.crr * G_EARTH * torch.tanh(v / 0.1)], -1)

    def g(self, x: torch.Tensor) -> torch.Tensor:
        v = x[:, 1]
        inv = 1.0 / torch.sqrt(v * v + self.v0**2)
        return torch.stack([torch.zeros_like(inv), inv], -1).unsqueeze(-1)

    def solo_speed(self, power: float) -> float:
        """Steady speed [m/s] of a solo rider at ``power`` [W/kg] (bisection on the drift)."""
        return self.draft_speed(power, 0.0)

    def draft_speed(self, power: float, reduction: float) -> float:
        """Steady speed [m/s] at ``power`` [W/kg] with the drag reduced by ``reduction`` in [0, 1)
        (e.g. :meth:`~netalt.couplings.Drafting.reduction` of the wheel followed, at equal speeds)."""
        if not (0.0 <= reduction < 1.0):
            raise ValueError(f"Rider.draft_speed: reduction must be in [0, 1), got {reduction!r}")
        lo, hi = 0.0, 60.0
        for _ in range(100):
            v = 0.5 * (lo + hi)
            acc = (-self.k * (1.0 - reduction) * v * v - self.crr * G_EARTH * math.tanh(v / 0.1)
                   + power / math.sqrt(v * v + self.v0**2))
            lo, hi = (v, hi) if acc > 0 else (lo, v)
        return 0.5 * (lo + hi)

    def __repr__(self) -> str:
        return f"Rider(rho={self.rho}, cda={self.cda}, mass={self.mass}, crr={self.crr}, v0={self.v0})"


class CruiseGoal(Certificate):
    """``V_i = 0.5 (v_i* - v_i)^2``: rider ``i`` wants to ride at its target speed ``v_i*``.

    Relative degree one for :class:`Rider` (``L_g V = -(v* - v)/sqrt(v^2+v0^2)``).  The goal
    *output* (used by metrics for arrival times) is the finish line ``s = finish``.

    Parameters
    ----------
    speeds : (n,) array, target speeds [m/s]
    finish : float or (n,) array, finish line [m] (only for arrival metrics)
    sigma1, sigma2 : class-K gains [1/s]
    """

    def __init__(self, speeds, *, finish=1000.0, sigma1=1.0, sigma2=1.0):
        super().__init__(sigma1=sigma1, sigma2=sigma2)
        sp = torch.as_tensor(speeds, dtype=torch.float64)
        if sp.ndim != 1 or not torch.isfinite(sp).all():
            raise ValueError(f"CruiseGoal: speeds must be a finite (n,) array, got {speeds!r}")
        self.speeds = sp
        fin = torch.as_tensor(finish, dtype=torch.float64).expand(sp.shape[0]).clone()
        if not torch.isfinite(fin).all():
            raise ValueError(f"CruiseGoal: finish must be finite, got {finish!r}")
        self.finish = fin

    def goal_output(self) -> torch.Tensor:
        return self.finish.unsqueeze(-1)

    def V(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        e = self.speeds.to(dtype=x.dtype, device=x.device) - x[..., 1]
        return 0.5 * e * e
