"""Fixed-step integrators (zero-order hold on the input), in a registry.

``rk4`` guards its step against singular fields: where an agent's four stage slopes disagree
by more than half their size *and* that disagreement moves it, over the step, by more than a
tenth of its distance to the nearest agent it interacts with (two agents 1e-9 apart in the
``1/r`` repelling field), the step is redone by :func:`dopri5`, which subdivides it with error
control. Bounded jumps of the field (the hard cutoff of ``Repulsion`` at ``Delta``) do not
trigger it. Elsewhere it is the classical Runge-Kutta step, bit for bit.
"""
from __future__ import annotations

import torch

from .network import Network

__all__ = ["euler", "rk4", "dopri5", "INTEGRATORS", "RK4_AGREEMENT"]

#: ``rk4`` trusts a step where, for every agent, ``max_{s,s'} |k_s - k_s'| <= RK4_AGREEMENT *
#: max_s |k_s|`` (stage slopes ``k_s``, largest entry), or ``dt`` times that spread is below
#: ``1e-9 (1 + |x|)`` or below a tenth of the distance to the nearest interacting agent.
RK4_AGREEMENT = 0.5


def euler(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One explicit Euler step. ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``."""
    return x + dt * net.xdot(x, u)


def rk4(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One classical Runge-Kutta step, ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``; the
    interaction graph is re-evaluated at every stage. A step whose stage slopes disagree
    (see :data:`RK4_AGREEMENT`) is redone by :func:`dopri5`."""
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    if not _stages_agree(net, (k1, k2, k3, k4), x, dt):
        return dopri5(net, x, u, dt)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def _stages_agree(net: Network, ks, x: torch.Tensor, dt: float) -> bool:
    k = torch.stack([kk.detach() for kk in ks])  # (4, B, n, d)
    spread = (k.amax(0) - k.amin(0)).abs().amax(-1)  # (B, n)
    size = k.abs().amax(0).amax(-1)
    ok = (spread <= RK4_AGREEMENT * size) | (dt * spread <= 1e-9 * (1 + x.detach().abs().amax(-1)))
    if bool(ok.all()):
        return True
    # Only now (rare): is the disagreement large against the distance to the nearest neighbour?
    near = _nearest_neighbour(net, x.detach())
    return bool((ok | (dt * spread <= 0.1 * near)).all())


def _nearest_neighbour(net: Network, x: torch.Tensor) -> torch.Tensor:
    """(B, n): output distance from each agent to the nearest agent it interacts with (inf if none)."""
    B, n, _ = x.shape
    y = net.output(x)
    near = torch.full((B * n,), float("inf"), dtype=x.dtype)
    for e in net.edges(x):
        if e.num_edges:
            d = (y[e.batch, e.src] - y[e.batch, e.dst]).norm(dim=-1)
            near = near.scatter_reduce(0, e.batch * n + e.dst, d, reduce="amin")
    return near.reshape(B, n)


# Dormand-Prince 5(4) coefficients (the fifth-order solution is propagated).
_A = (
    (),
    (1 / 5,),
    (3 / 40, 9 / 40),
    (44 / 45, -56 / 15, 32 / 9),
    (19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729),
    (9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656),
    (35 / 384, 0.0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84),
)
_B5 = _A[6] + (0.0,)
_B4 = (5179 / 57600, 0.0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40)


def dopri5(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float, *, rtol: float = 1e-9,
           atol: float = 1e-12, max_substeps: int = 20_000) -> torch.Tensor:
    """One step of ``dt`` by adaptive Dormand-Prince 5(4) substeps (input held), ``x: (B, n, d)``.

    Each substep is accepted when its embedded error is at most ``atol + rtol * max(|x|, |x'|)``
    in every entry (one substep size for the whole batch); ``RuntimeError`` if ``max_substeps``
    do not reach ``dt``. For fields that are singular somewhere (``1/r``), where a fixed step
    jumps across the singularity.
    """
    t, h, n_sub = 0.0, dt, 0
    while dt - t > 1e-12 * dt:
        h = min(h, dt - t)
        ks = []
        for a in _A[:6]:
            xs = x + h * sum(c * kk for c, kk in zip(a, ks)) if a else x
            ks.append(net.xdot(xs, u))
        x5 = x + h * sum(c * kk for c, kk in zip(_B5, ks))
        ks.append(net.xdot(x5, u))
        err = h * sum((b5 - b4) * kk for b5, b4, kk in zip(_B5, _B4, ks))
        tol = atol + rtol * torch.maximum(x.detach().abs(), x5.detach().abs())
        ratio = float((err.detach().abs() / tol).amax()) if err.numel() else 0.0
        n_sub += 1
        if n_sub > max_substeps:
            raise RuntimeError(f"dopri5: {max_substeps} substeps did not cover dt = {dt} (reached {t:.3g})")
        if ratio <= 1.0 and ratio == ratio:
            t, x = t + h, x5
        # The usual controller: safety 0.9, order 5, growth between 0.2 and 5.
        h = h * (5.0 if ratio == 0.0 else min(5.0, max(0.2, 0.9 * ratio ** -0.2))) if ratio == ratio else h * 0.2
    return x


INTEGRATORS = {"euler": euler, "rk4": rk4, "dopri5": dopri5}
