"""Differentiable runs: gradients of a run's cost through the simulator and the QP layer.

:func:`rollout` is :func:`netalt.simulate` without the bookkeeping: it keeps the autograd
graph from the parameters (importance weights, certificate gains ``sigma1``/``sigma2``, goals,
the initial state, ...) through every filter call (``create_graph=True``), the exact QP
solver (implicit derivative, see ``docs/differentiable.md``) and the integrator, so that any
scalar built from its output can be differentiated with ``backward()``::

    w = torch.tensor([1.0, 5.0], dtype=torch.float64, requires_grad=True)
    filt = HamiltonFilter(net, weights=w, dt=0.05, solver="exact")
    run = rollout(filt, x0, steps=30)
    weighted_goal_cost(run, w, dt=0.05).sum().backward()   # w.grad

Only the exact solver (``H = h I``, no extra rows) is differentiable; agents that go to the
qpth path carry no gradient (a warning says so). Neighbour search returns indices and is
piecewise constant; use ``Repulsion(cutoff="smooth")`` so that the dynamics are ``C^2`` across
neighbour-set changes.
"""
from __future__ import annotations

import torch

from .filter import HamiltonFilter
from .step import Step, check_run, initial_input, take_step

__all__ = ["rollout", "weighted_goal_cost", "weighted_arrival_cost", "soft_time_to_goal"]


def rollout(
    filt: HamiltonFilter,
    x0,
    *,
    steps: int,
    integrator: str = "euler",
    u_init=None,
    t0: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Run the filtered team for ``steps`` steps of ``filt.dt`` keeping the autograd graph.

    Parameters
    ----------
    filt : HamiltonFilter
        Its weights / certificate gains may be tensors with ``requires_grad``.
    x0 : (B, n, d) or (n, d)
        Initial states (may require grad too).
    steps : int >= 1
    integrator : {"euler", "rk4"}
        Zero-order hold on the input over each step, as in :func:`netalt.simulate`.
    u_init : (B, n, m), optional
        The input "before the first step" of the backward rate estimate (default zeros).
    t0 : float
        Time of the first step (for time-varying weights).

    Returns
    -------
    dict of tensors (time first, all on the graph)
        ``t (T+1,)``, ``x (T+1, B, n, d)``, ``V (T+1, B, n)`` (certificates at every state),
        ``u, u_nom, udot (T, B, n, m)``, ``phi0, phi1, phi2, rule_lhs, weights (T, B, n)``,
        ``feasible (T, B, n)`` bool and ``fallback (T, B, n)`` int8 (no graph; all ``True`` /
        ``0`` for the baseline).
    """
    integrate = check_run(steps, integrator)
    net = filt.net
    x = net.check_state(x0, "x0")
    u_prev = initial_input(net, x, u_init)
    dt = filt.dt
    rec: dict[str, list] = {k: [] for k in _FIELDS}
    xs = [x]
    with torch.enable_grad():
        for k in range(steps):
            s = take_step(filt, x, u_prev, k, t0 + k * dt, integrate=integrate, create_graph=True)
            for key, val in _fields(s):
                rec[key].append(val)
            x, u_prev = s.x_new, s.out.u
            xs.append(x)
        xt = torch.stack(xs)
        V = torch.stack([net.V(xk) for xk in xs])
    run = {k: torch.stack(v) for k, v in rec.items()}
    run["x"] = xt
    run["V"] = V
    run["t"] = t0 + dt * torch.arange(steps + 1, dtype=x.dtype, device=x.device)
    return run


_FIELDS = ("u", "u_nom", "udot", "phi0", "phi1", "phi2", "rule_lhs", "weights", "feasible", "fallback")


def _fields(s: Step):
    """The per-step values a rollout keeps, on the graph (statuses carry none)."""
    out, p = s.out, s.parts
    return (("u", out.u), ("u_nom", out.u_nom), ("udot", out.udot), ("phi0", p.phi0), ("phi1", p.phi1),
            ("phi2", p.phi2), ("rule_lhs", s.lhs), ("weights", out.weights), ("feasible", s.feasible),
            ("fallback", s.fallback))


def _weights_like(weights, V: torch.Tensor) -> torch.Tensor:
    if weights is None:
        return torch.ones_like(V)
    w = torch.as_tensor(weights, dtype=V.dtype, device=V.device)
    return w.expand_as(V) if w.ndim <= 2 else w


def weighted_goal_cost(run: dict, weights=None, *, dt: float, include_initial: bool = False) -> torch.Tensor:
    """The time-to-goal surrogate ``dt sum_t sum_i w_i V_i(x_t)``, per scenario ``(B,)``.

    ``weights``: ``(n,)``, ``(B, n)`` or ``(T+1, B, n)`` (default all ones); pass the importance
    tensor itself to weigh agents as the rule does. The sum runs over the states after each step
    (``t = dt .. T dt``), plus ``x_0`` with ``include_initial`` (a constant unless ``x0``
    requires grad).
    """
    V = run["V"] if include_initial else run["V"][1:]
    return dt * (_weights_like(weights, V) * V).sum(dim=(0, 2))


def weighted_arrival_cost(run: dict, weights=None) -> torch.Tensor:
    """``sum_i w_i V_i(x_T)`` at the final state, per scenario ``(B,)``."""
    V = run["V"][-1]
    return (_weights_like(weights, V) * V).sum(-1)


def soft_time_to_goal(run: dict, *, dt: float, radius: float, temperature: float = 0.05) -> torch.Tensor:
    """A smooth count of the time each agent is still away from its goal, ``(B, n)``::

        dt sum_t sigmoid((|y_i(t) - y_i*| - radius) / temperature)

    with ``|y - y*| = sqrt(2 V)`` for :class:`~netalt.QuadraticGoal` (``V = |y* - y|^2 / 2``).
    Tends to the time-to-goal (time outside the ball of ``radius``) as ``temperature -> 0``.
    """
    dist = torch.sqrt(2 * run["V"][1:] + 1e-30)
    return dt * torch.sigmoid((dist - radius) / temperature).sum(0)
