"""Goal certificates ``V_i`` (control Lyapunov functions) with their class-K gains."""
from __future__ import annotations

from abc import ABC, abstractmethod

import torch

from .checks import as_float64, real
from .ops import dot

__all__ = ["Certificate", "QuadraticGoal", "LookaheadGoal"]


def _as_gain(value, name: str) -> torch.Tensor:
    t = as_float64(value, name)
    if not torch.isfinite(t).all():
        raise ValueError(f"{name} must be finite, got {value!r}")
    if (t < 0).any():
        raise ValueError(f"{name} must be >= 0 (a linear class-K gain, Assumption 2), got {value!r}")
    return t


class Certificate(ABC):
    """A goal certificate ``V_i(x_i) >= 0``, zero at agent ``i``'s goal.

    Subclass it and write :meth:`V`.  ``V_i`` must depend on agent ``i``'s own state only
    (row ``i`` of ``x``); netalt differentiates it by autograd.

    Parameters
    ----------
    sigma1, sigma2 : float or (n,) array
        The linear class-K gains of ``phi1 = V' + sigma1 V`` and ``phi2 = phi1' + sigma2 phi1``
        (``eq:HOCLF_funcs`` under Assumption 2). ``sigma1`` is also the rate of the nominal
        min-norm CLF controller (``eq:CLF_sigma``).
    """

    def __init__(self, *, sigma1=1.0, sigma2=1.0):
        self.sigma1 = _as_gain(sigma1, "sigma1")
        self.sigma2 = _as_gain(sigma2, "sigma2")

    @abstractmethod
    def V(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """Certificate values. ``x: (B, n, d)`` states, ``y: (B, n, p)`` outputs ``-> (B, n)``."""

    def goal_output(self) -> torch.Tensor | None:
        """The goal in output space, ``(n, p)`` or ``(B, n, p)``, if the certificate has one."""
        return None

    def gains(self, B: int, n: int, *, dtype=torch.float64, device="cpu") -> tuple[torch.Tensor, torch.Tensor]:
        """``sigma1, sigma2`` broadcast to ``(B, n)``."""
        s1 = self.sigma1.to(dtype=dtype, device=device)
        s2 = self.sigma2.to(dtype=dtype, device=device)
        try:
            return s1.expand(B, n), s2.expand(B, n)
        except RuntimeError:
            raise ValueError(
                f"sigma1/sigma2 of shape {tuple(s1.shape)}/{tuple(s2.shape)} do not broadcast to (B, n) = ({B}, {n})"
            ) from None


class QuadraticGoal(Certificate):
    """The paper's certificate ``V_i = 0.5 |y_i* - y_i|^2`` on the agent's output ``y_i``.

    Parameters
    ----------
    goals : (n, p) or (B, n, p) array
        The goal point ``y_i*`` of every agent (per scenario when 3-D).
    sigma1, sigma2 : float or (n,) array
        Class-K gains, see :class:`Certificate`.
    """

    def __init__(self, goals, *, sigma1=1.0, sigma2=1.0):
        super().__init__(sigma1=sigma1, sigma2=sigma2)
        g = as_float64(goals, "goals")
        if g.ndim not in (2, 3):
            raise ValueError(f"goals must have shape (n, p) or (B, n, p), got {tuple(g.shape)}")
        if not torch.isfinite(g).all():
            bad = torch.nonzero(~torch.isfinite(g))[0].tolist()
            raise ValueError(f"goals must be finite, got {g[tuple(bad)].item()} at index {bad}")
        self.goals = g

    def goal_output(self) -> torch.Tensor:
        return self.goals

    def V(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        # y - y* rather than y* - y: the same squares, and a gradient without a negation.
        e = y - self.goals.to(dtype=y.dtype, device=y.device)
        return 0.5 * dot(e, e)


class LookaheadGoal(QuadraticGoal):
    """``V_i = 0.5 |y_i* - (p_i + tau v_i)|^2`` for agents whose state is ``(p, v)``.

    The look-ahead ``tau > 0`` gives the certificate relative degree one for double
    integrators (``L_g V = -tau (y* - p - tau v)^T``), so the CCLF machinery applies.
    """

    def __init__(self, goals, *, tau: float = 0.5, sigma1=1.0, sigma2=1.0):
        super().__init__(goals, sigma1=sigma1, sigma2=sigma2)
        if not real(tau, "LookaheadGoal: tau") > 0:
            raise ValueError(f"LookaheadGoal: tau must be > 0, got {tau!r}")
        self.tau = float(tau)

    def V(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        p = y.shape[-1]
        e = (x[..., :p] + self.tau * x[..., p : 2 * p]) - self.goals.to(dtype=x.dtype, device=x.device)
        return 0.5 * dot(e, e)

