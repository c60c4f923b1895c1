"""Nominal controllers: what each agent would do on its own, before the rule filters it."""
from __future__ import annotations

import math

import torch

from .checks import real
from .network import Network
from .terms import LieTerms

__all__ = ["NominalController", "MinNormCLF", "OwnGoalCLF", "GoToGoal", "NOMINALS"]


def _eps(eps, who: str) -> float:
    # below 0 the guard |L_g V|^2 > eps passes at the goal (|L_g V|^2 = 0) and the input is 0/0
    eps = real(eps, f"{who}: eps")
    if not eps >= 0:
        raise ValueError(f"{who}: eps must be >= 0, got {eps!r}")
    return eps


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
        self.eps = _eps(eps, "MinNormCLF")

    def __call__(self, net, x, terms, t):
        s1, _ = net.certificate.gains(*terms.V.shape, dtype=x.dtype, device=x.device)
        need = torch.clamp(terms.LfV + s1 * terms.V, min=0.0)
        n2 = (terms.LgV * terms.LgV).sum(-1)
        scale = torch.where(n2 > self.eps, need / torch.where(n2 > self.eps, n2, torch.ones_like(n2)), torch.zeros_like(n2))
        return -scale.unsqueeze(-1) * terms.LgV


class OwnGoalCLF(NominalController):
    """The min-norm CLF input of :class:`MinNormCLF` for a goal of the nominal's own.

    The rule judges every input against the network's certificate ``V_i``; this nominal steers
    towards another certificate ``W_i`` (e.g. a domestique whose nominal paces its leader at the
    leader's draft speed while its own certificate still prefers a slower cruise, docs/platoon.md)::

        u = -max(0, L_f W + sigma1_W W) / |L_g W|^2  L_g W^T

    ``L_f W = dW/dx . fbar`` and ``L_g W = dW/dx g`` along the coupled drift ``fbar`` of the
    network's terms (by autograd), so ``W_i`` must depend on agent ``i``'s own state only.

    In a scenario: ``[nominal] type = "own_goal"`` with ``certificate = {type = ..., ...}``, a
    certificate table like ``[certificate]`` (the goals or finish lines are the scenario's).

    Parameters
    ----------
    certificate : Certificate
        ``W``; ``W(x, y): (B, n)`` for ``x: (B, n, d)``, ``y: (B, n, p)``; its ``sigma1`` is used.
    eps : float
        Where ``|L_g W|^2 <= eps`` the input is 0.
    """

    def __init__(self, certificate, *, eps: float = 1e-12):
        if not (hasattr(certificate, "V") and hasattr(certificate, "gains")):
            raise TypeError(f"OwnGoalCLF: certificate must be a Certificate (with V and gains), got {type(certificate).__name__}")
        self.certificate, self.eps = certificate, _eps(eps, "OwnGoalCLF")

    def __call__(self, net, x, terms, t):
        with torch.enable_grad():
            xr = x.detach().requires_grad_(True)
            W = self.certificate.V(xr, net.output(xr))
            (dW,) = torch.autograd.grad(W.sum(), xr)
        W = W.detach()
        LfW = (dW * terms.fbar.detach()).sum(-1)
        LgW = (dW.unsqueeze(-1) * terms.g.detach()).sum(-2)
        s1, _ = self.certificate.gains(*W.shape, dtype=x.dtype, device=x.device)
        need = torch.clamp(LfW + s1 * W, min=0.0)
        n2 = (LgW * LgW).sum(-1)
        scale = torch.where(n2 > self.eps, need / torch.where(n2 > self.eps, n2, torch.ones_like(n2)), torch.zeros_like(n2))
        return -scale.unsqueeze(-1) * LgW

    def to_dict(self) -> dict:
        cert = self.certificate
        return {"type": "OwnGoalCLF", "eps": self.eps, "certificate": type(cert).__name__,
                **({"speeds": cert.speeds.tolist()} if hasattr(cert, "speeds") else {})}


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


NOMINALS = {"clf": MinNormCLF, "goto": GoToGoal, "own_goal": OwnGoalCLF}
