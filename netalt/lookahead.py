"""Benefit terms that look ahead: the effect of a neighbour's input on an agent's goal over a
short open-loop rollout, as an option beside the paper's one-step terms.

The paper's edge effect ``a_ji(u_j) = L_fj L_fi V_i + L_gj L_fi V_i u_j`` is what ``u_j`` does to
``V_i''`` *now*.  Where the help pays later (a rider speeding up now so that the one behind can
follow faster in a few seconds), it can have the wrong sign for the whole manoeuvre.  With a
horizon ``T`` the input coefficient is replaced by

    L_gj L_fi V_i  ->  (2 / T^2) dV_i(t + T) / du_j

with ``V_i(t + T)`` from a rollout of the coupled dynamics holding every input at ``u_hold``
(the previous inputs) and the interaction graph fixed, differentiated by autograd.  For small
``T`` this tends to the one-step term (``V(t+T) = V + T V' + T^2 V''/2 + ...``); the test
checks that limit.
"""
from __future__ import annotations

import torch

from .network import Network
from .terms import LieTerms

__all__ = ["horizon_cross_g", "with_horizon", "LineFollowing"]


class LineFollowing:
    """Rollout policy for a single-file line: every agent with an agent ahead holds its gap.

    In the rollout agent ``k`` applies ``u_hold_k + a_k / g_k(x)``, clipped to ``[lower, upper]``
    (its input limits: an agent at its limit cannot follow), with the acceleration
    ``a_k = kp (D_k - D_k(t)) + kd ((v_a - v_k) - (v_a - v_k)(t))``, ``D_k = s_a - s_k`` its
    distance to the nearest agent ``a`` ahead at the start of the rollout (within ``reach``);
    the front agent keeps ``u_hold``.  So an input held by the front agent moves the whole line,
    and an input held by an agent in the line is taken back by its own gap keeping (it runs into
    the wheel ahead): the line goes as fast as its front.  For agents with state ``(s, v)`` and
    one input acting on ``v`` (``g[..., 1, 0] != 0``), e.g. :class:`~netalt.Rider`.

    Parameters
    ----------
    kp : float > 0, gap stiffness [1/s^2]
    kd : float >= 0, speed-difference gain [1/s]
    reach : float > 0, largest distance to the agent ahead that is followed [m]
    lower, upper : float or (n, m) array, optional, the input limits in the rollout (None: none)
    """

    def __init__(self, *, kp: float = 1.0, kd: float = 2.0, reach: float = 12.0, lower=None, upper=None):
        for name, val, positive in (("kp", kp, True), ("kd", kd, False), ("reach", reach, True)):
            ok = not isinstance(val, bool) and isinstance(val, (int, float)) and 0 <= val < float("inf")
            if not ok or (positive and val == 0):
                raise ValueError(f"LineFollowing: {name} must be a finite number {'> 0' if positive else '>= 0'}, got {val!r}")
        self.kp, self.kd, self.reach = float(kp), float(kd), float(reach)
        self.lower = None if lower is None else torch.as_tensor(lower, dtype=torch.float64)
        self.upper = None if upper is None else torch.as_tensor(upper, dtype=torch.float64)
        if self.lower is not None and self.upper is not None and bool((self.lower > self.upper).any()):
            raise ValueError(f"LineFollowing: lower must be <= upper, got {lower!r} and {upper!r}")

    def ahead(self, x0: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Index of the nearest agent ahead ``(B, n)`` and whether there is one in reach ``(B, n)``."""
        s = x0[..., 0]
        d = s.unsqueeze(-2) - s.unsqueeze(-1)  # d[b, k, j] = s_j - s_k
        d = torch.where((d > 0) & (d <= self.reach), d, torch.full_like(d, float("inf")))
        dmin, idx = d.min(-1)
        return idx, torch.isfinite(dmin)

    def __call__(self, net: Network, z: torch.Tensor, x0: torch.Tensor, u_hold: torch.Tensor) -> torch.Tensor:
        """The inputs ``(B, n, m)`` at the rollout state ``z: (B, n, d)`` (start ``x0``, held ``u_hold``)."""
        idx, has = self.ahead(x0)
        D, dv = _to_the_one_ahead(z, idx)
        D0, dv0 = _to_the_one_ahead(x0, idx)
        acc = self.kp * (D - D0) + self.kd * (dv - dv0)
        gv = net.g(z)[..., 1, 0]
        extra = torch.where(has, acc / gv, torch.zeros_like(acc))
        u = u_hold + extra.unsqueeze(-1) * (torch.arange(net.m, device=z.device) == 0).to(z.dtype)
        lo = None if self.lower is None else self.lower.to(z.dtype).expand_as(u)
        hi = None if self.upper is None else self.upper.to(z.dtype).expand_as(u)
        return u if lo is None and hi is None else torch.clamp(u, lo, hi)

    def __repr__(self) -> str:
        lim = "" if self.lower is None and self.upper is None else f", lower={self.lower}, upper={self.upper}"
        return f"LineFollowing(kp={self.kp}, kd={self.kd}, reach={self.reach}{lim})"


def _to_the_one_ahead(x: torch.Tensor, idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Distance and speed difference to agent ``idx[b, k]``: ``x: (B, n, d) -> 2 x (B, n)``."""
    xa = torch.gather(x, 1, idx.unsqueeze(-1).expand(-1, -1, x.shape[-1]))
    return xa[..., 0] - x[..., 0], xa[..., 1] - x[..., 1]


def horizon_cross_g(net: Network, x: torch.Tensor, u_hold: torch.Tensor, edges, terms: LieTerms, *,
                    horizon: float, substeps: int = 4, policy=None) -> torch.Tensor:
    """``(2 / T^2) dV_dst(t + T) / du_src`` for every edge of ``terms.edges``: ``(E, m)``.

    ``x: (B, n, d)``, ``u_hold: (B, n, m)``; RK4 with ``substeps`` steps over ``horizon`` seconds.
    ``policy``: None (every input held at ``u_hold``) or a callable ``policy(net, z, x, U) -> (B, n, m)``,
    the inputs at every rollout state ``z`` given the held ones ``U`` (e.g. :class:`LineFollowing`),
    ``U`` at ``z = x``.  Without a policy ``T -> 0`` gives the one-step terms; a policy that feeds back
    speeds changes ``V''`` already (its ``T -> 0`` limit is the one-step term of the dynamics
    closed by the policy).
    """
    e = terms.edges
    E, m = terms.cross_g.shape
    if E == 0:
        return terms.cross_g
    h = horizon / substeps
    with torch.enable_grad():
        U = u_hold.detach().clone().requires_grad_(True)
        z = x.detach()
        x0 = z

        def rate(y):
            return net.xdot(y, U if policy is None else policy(net, y, x0, U), edges)

        for _ in range(substeps):
            k1 = rate(z)
            k2 = rate(z + 0.5 * h * k1)
            k3 = rate(z + 0.5 * h * k2)
            k4 = rate(z + h * k3)
            z = z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
        VT = net.V(z)  # (B, n)
        dsts = torch.unique(e.dst)
        # One batched backward pass for all destinations (grad_outputs selects V_i, i in dsts).
        sel_out = torch.zeros(dsts.numel(), *VT.shape, dtype=VT.dtype, device=VT.device)
        sel_out[torch.arange(dsts.numel()), :, dsts] = 1.0
        (gU,) = torch.autograd.grad(VT, U, sel_out, is_grads_batched=True, allow_unused=True)
    out = terms.cross_g.new_zeros(E, m)
    if gU is None:
        return out
    pos = torch.searchsorted(dsts, e.dst)
    out = gU[pos, e.batch, e.src]
    return out * (2.0 / horizon**2)


def with_horizon(terms: LieTerms, cross_g: torch.Tensor) -> LieTerms:
    """A copy of ``terms`` with the edges' input coefficients replaced (see :func:`horizon_cross_g`)."""
    vals = dict(terms.__dict__)
    vals["cross_g"] = cross_g
    return LieTerms(**vals)
