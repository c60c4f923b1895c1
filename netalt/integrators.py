"""Fixed-step integrators (zero-order hold on the input), in a registry.

``rk4`` guards its step against singular fields: where an agent's four stage slopes disagree
by more than half their size *and* that disagreement moves it, over the step, by more than a
tenth of its distance to the nearest agent it interacts with (two agents 1e-9 apart in the
``1/r`` repelling field), the step of that scenario is redone by error-controlled
Dormand-Prince 5(4) substeps (:func:`dopri5`). Where those cannot cover the step within
:data:`GUARD_SUBSTEPS` (a stiff step: bounds on the command ``u + u_N`` hold the input
``u = v - u_N(x_k)`` that cancels the field at ``x_k``, so the pair sits in an equilibrium
with eigenvalue ``-2 gamma / r^2``), the rest of the step is taken by error-controlled
linearly implicit Euler substeps (:func:`implicit_euler`). Bounded jumps of the field (the
hard cutoff of ``Repulsion`` at ``Delta``) do not trigger the guard. Elsewhere, and for every
scenario of a batch that is not in trouble, it is the classical Runge-Kutta step, bit for bit.
"""
from __future__ import annotations

import torch

from .network import Network

__all__ = ["euler", "rk4", "dopri5", "implicit_euler", "INTEGRATORS", "RK4_AGREEMENT", "GUARD_SUBSTEPS",
           "IMPLICIT_RTOL"]

#: ``rk4`` trusts a step where, for every agent, ``max_{s,s'} |k_s - k_s'| <= RK4_AGREEMENT *
#: max_s |k_s|`` (stage slopes ``k_s``, largest entry), or ``dt`` times that spread is below
#: ``1e-9 (1 + |x|)`` or below a tenth of the distance to the nearest interacting agent.
RK4_AGREEMENT = 0.5
#: Dormand-Prince substeps the guard tries before it treats the step as stiff; it also stops
#: early where 50 substeps did not triple the time covered (a stiff step advances linearly at
#: the stability limit, a singular but non-stiff one geometrically).
GUARD_SUBSTEPS = 400
#: Local error of an implicit substep, relative to ``min(1 + |x|, distance to the nearest agent)``.
IMPLICIT_RTOL = 1e-3


def euler(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One explicit Euler step. ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``."""
    return x + dt * net.xdot(x, u)


def rk4(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One classical Runge-Kutta step, ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``; the
    interaction graph is re-evaluated at every stage. The scenarios whose stage slopes
    disagree (see :data:`RK4_AGREEMENT`) are redone by :func:`dopri5` substeps, then, if
    the step is stiff, :func:`implicit_euler` substeps."""
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    x_new = x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    bad = _troubled(net, (k1, k2, k3, k4), x, dt)
    if bad is None:
        return x_new
    # Only the scenarios in trouble are redone (a scenario's result never depends on its batch).
    idx = torch.nonzero(bad).reshape(-1)
    return x_new.index_copy(0, idx, _guarded_step(net, x[idx], u[idx], dt))


def _troubled(net: Network, ks, x: torch.Tensor, dt: float) -> torch.Tensor | None:
    """(B,) bool of the scenarios whose step is not trusted, or None if every one is."""
    k = torch.stack([kk.detach() for kk in ks])  # (4, B, n, d)
    spread = (k.amax(0) - k.amin(0)).abs().amax(-1)  # (B, n)
    size = k.abs().amax(0).amax(-1)
    ok = (spread <= RK4_AGREEMENT * size) | (dt * spread <= 1e-9 * (1 + x.detach().abs().amax(-1)))
    if bool(ok.all()):
        return None
    # Only now (rare): is the disagreement large against the distance to the nearest neighbour?
    near = _nearest_neighbour(net, x.detach())
    bad = ~(ok | (dt * spread <= 0.1 * near)).all(-1)
    return bad if bool(bad.any()) else None


def _guarded_step(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    x, t = _dopri5_advance(net, x, u, dt, max_substeps=GUARD_SUBSTEPS, stall=True)
    if dt - t > 1e-12 * dt:  # stiff: the explicit substeps stalled
        x = implicit_euler(net, x, u, dt - t)
    return x


def _nearest_neighbour(net: Network, x: torch.Tensor) -> torch.Tensor:
    """(B, n): output distance from each agent to the nearest agent it interacts with (inf if none)."""
    B, n, _ = x.shape
    y = net.output(x)
    near = torch.full((B * n,), float("inf"), dtype=x.dtype, device=x.device)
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
    do not reach ``dt`` (a stiff step; :func:`implicit_euler` takes those). For fields that are
    singular somewhere (``1/r``), where a fixed step jumps across the singularity.
    """
    x, t = _dopri5_advance(net, x, u, dt, rtol=rtol, atol=atol, max_substeps=max_substeps)
    if dt - t > 1e-12 * dt:
        raise RuntimeError(f"dopri5: {max_substeps} substeps did not cover dt = {dt} (reached {t:.3g})")
    return x


def _dopri5_advance(net, x, u, dt, *, rtol=1e-9, atol=1e-12, max_substeps, stall=False):
    """``(x(t), t)``: as far as ``max_substeps`` error-controlled substeps get towards ``dt``
    (with ``stall``: stop where 50 substeps did not triple ``t``)."""
    t, h, t_mark = 0.0, dt, 0.0
    for i in range(max_substeps):
        if dt - t <= 1e-12 * dt:
            break
        if stall and i and i % 50 == 0:
            if t < 3 * t_mark:
                break
            t_mark = t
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
        if ratio <= 1.0:  # False for NaN
            t, x = t + h, x5
        # The usual controller: safety 0.9, order 5, growth between 0.2 and 5.
        h = h * (5.0 if ratio == 0.0 else min(5.0, max(0.2, 0.9 * ratio ** -0.2))) if ratio == ratio else h * 0.2
    return x, t


def implicit_euler(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float, *,
                   rtol: float = IMPLICIT_RTOL, max_substeps: int = 2_000) -> torch.Tensor:
    """One step of ``dt`` by linearly implicit (Rosenbrock) Euler substeps, ``x: (B, n, d)``.

    A substep of ``h`` is ``x + h (I - h J)^{-1} xdot(x)`` with ``J = d xdot / dx`` (per
    scenario, by autograd, no gradient through ``J``): L-stable, so a stiff equilibrium
    (eigenvalues ``-1e17``) is held at any ``h``. Error by step doubling, accepted when every
    entry is within ``1e-15 + rtol * min(1 + |x|, distance to the nearest agent)``;
    ``RuntimeError`` if ``max_substeps`` do not reach ``dt``.
    """
    t, h = 0.0, dt
    for _ in range(max_substeps):
        if dt - t <= 1e-12 * dt:
            return x
        h = min(h, dt - t)
        full = _rosenbrock(net, x, u, h)
        half = _rosenbrock(net, _rosenbrock(net, x, u, 0.5 * h), u, 0.5 * h)
        scale = torch.minimum(1 + x.detach().abs(), _nearest_neighbour(net, x.detach()).unsqueeze(-1))
        ratio = float(((full - half).detach().abs() / (1e-15 + rtol * scale)).amax())
        if ratio <= 1.0:
            t, x = t + h, half
        # First-order error estimate: the local error scales as h^2.
        h = h * (4.0 if ratio == 0.0 else min(4.0, max(0.1, 0.9 * ratio ** -0.5))) if ratio == ratio else h * 0.1
    raise RuntimeError(f"implicit_euler: {max_substeps} substeps did not cover dt = {dt} (reached {t:.3g})")


def _rosenbrock(net: Network, x: torch.Tensor, u: torch.Tensor, h: float) -> torch.Tensor:
    B, n, d = x.shape
    f = net.xdot(x, u)
    J = _jacobian(net, x, u)  # (B, N, N), N = n d
    eye = torch.eye(n * d, dtype=x.dtype, device=x.device)
    dx = torch.linalg.solve(eye - h * J, f.reshape(B, n * d, 1))
    return x + h * dx.reshape(B, n, d)


def _jacobian(net: Network, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``d xdot / dx`` per scenario, ``(B, n d, n d)`` (scenarios do not interact: one
    backward pass per state entry gives that row for every scenario at once)."""
    B, n, d = x.shape
    with torch.enable_grad():
        xl = x.detach().requires_grad_(True)
        f = net.xdot(xl, u.detach()).reshape(B, n * d)
        rows = [torch.autograd.grad(f[:, k].sum(), xl, retain_graph=k + 1 < n * d, allow_unused=True)[0]
                for k in range(n * d)]
    rows = [torch.zeros_like(x) if r is None else r for r in rows]
    return torch.stack([r.reshape(B, n * d) for r in rows], 1).detach()


INTEGRATORS = {"euler": euler, "rk4": rk4, "dopri5": dopri5}
