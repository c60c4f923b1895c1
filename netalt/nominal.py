"""Nominal controllers: what each agent would do on its own, before the rule filters it."""
from __future__ import annotations

import math

import torch

from .checks import real
from .network import Network
from .terms import LieTerms

__all__ = ["NominalController", "MinNormCLF", "GoToGoal", "NOMINALS"]


class NominalController:
    """Base class. ``__call__(net, x, terms, t) -> u_nom: (B, n, m)`` for ``x: (B, n, d)``."""

    def __call__(self, net: Network, x: torch.Tensor, terms: LieTerms, t: float) -> torch.Tensor:
        raise NotImplementedError

    def to_dict(self) -> dict:
        return {"type": type(self).__name__, **{k: v for k, v in vars(self).items() if not k.startswith("_")}}


class MinNormCLF(NominalController):
    """The min-norm input meeting the CLF condition ``eq:CLF_sigma``, in closed form::

        u = -max(0, L_f V + sigma1 V) / |L_g V|^2  L_g V^T

    ``L_f V`` uses the coupled drift, so the input also compensates the coupling where it
    pushes the agent off its goal.  Where ``|L_g V|^2 <= eps`` (at the goal) the input is 0.
    """

    def __init__(self, *, eps: float = 1e-12):
        self.eps = real(eps, "MinNormCLF: eps")

    def __call__(self, net, x, terms, t):
        s1, _ = net.certificate.gains(*terms.V.shape, dtype=x.dtype, device=x.device)
        need = torch.clamp(terms.LfV + s1 * terms.V, min=0.0)
        n2 = (terms.LgV * terms.LgV).sum(-1)
        scale = torch.where(n2 > self.eps, need / torch.where(n2 > self.eps, n2, torch.ones_like(n2)), torch.zeros_like(n2))
        return -scale.unsqueeze(-1) * terms.LgV


class GoToGoal(NominalController):
    """Saturated go-to-goal: output velocity ``v = sat(k (y* - y), vmax)``, mapped to an input.

    Parameters
    ----------
    gain : float
        ``k > 0``.
    vmax : float
        Speed limit of the output, ``> 0`` (``inf`` for none).
    """

    def __init__(self, *, gain: float = 1.0, vmax: float = 1.0):
        gain, vmax = real(gain, "GoToGoal: gain"), real(vmax, "GoToGoal: vmax", allow_inf=True)
        if not (gain > 0 and math.isfinite(gain)):
            raise ValueError(f"GoToGoal: gain must be a finite number > 0, got {gain!r}")
        if not vmax > 0:
            raise ValueError(f"GoToGoal: vmax must be > 0, got {vmax!r}")
        self.gain, self.vmax = float(gain), float(vmax)

    def __call__(self, net, x, terms, t):
        goals = net.certificate.goal_output()
        if goals is None:
            raise ValueError("GoToGoal needs a certificate with goals (e.g. QuadraticGoal)")
        y = net.output(x)
        v = self.gain * (goals.to(x) - y)
        speed = v.norm(dim=-1, keepdim=True)
        if math.isfinite(self.vmax):
            v = v * torch.clamp(self.vmax / torch.clamp(speed, min=1e-300), max=1.0)
        return net.velocity_to_input(x, v)


NOMINALS = {"clf": MinNormCLF, "goto": GoToGoal}
