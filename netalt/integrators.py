"""Fixed-step integrators (zero-order hold on the input), in a registry.

``rk4`` guards its step against singular fields: where the four places an agent's stage slopes
would move its output to over the step (``y(x + dt k_s)``) disagree by more than half the
largest move *and* by more than a tenth of its distance to the nearest agent it interacts with
(two agents 1e-9 apart in the ``1/r`` repelling field), the step of those agents and of every agent they interact with is
redone by error-controlled Dormand-Prince 5(4) substeps while the rest of the team moves along
its own classical step at constant velocity (so a close pair in a team of thousands costs the
substeps of that pair, and the others keep the classical result bit for bit). Where the
substeps cannot cover the step (a stiff step: bounds on the command ``u + u_N`` hold the input
``u = v - u_N(x_k)`` that cancels the field at ``x_k``, so the pair sits in an equilibrium with
eigenvalue ``-2 gamma / r^2``; detected when 50 substeps do not triple the time covered, or
after :data:`GUARD_SUBSTEPS`), the rest of the step is taken by error-controlled linearly
implicit Euler substeps on the same agents (:func:`implicit_euler`). Bounded jumps of the
field (the hard cutoff of ``Repulsion`` at ``Delta``) do not trigger the guard.

What the guard costs: its substeps hold their error below :data:`GUARD_RTOL` of the gap to the
nearest agent, for each state entry measured by how far it moves the output (a unicycle's
heading by ``l`` per radian; not below ``1e-9 |x|``, which the integrator :func:`dopri5` keeps); their field
sums the couplings over the edges into the redone agents only; the Dormand-Prince stages reuse
the last slope of the previous substep, the first trial substep is sized by one probe of the
field (:func:`netalt.dormand_prince.first_substep`; the trial of the whole step was rejected in
every guarded step measured) and a substep accepted after a rejection does not lengthen the
next; the implicit substeps take their Jacobian in one batched
backward pass and share it between the full and the first half step.
"""
from __future__ import annotations

import warnings

import torch

from .edges import EdgeIndex
from .network import Network
from .dormand_prince import advance, first_substep
from .local_edges import LocalEdges, edges_into
from .ops import gather_rows

__all__ = ["euler", "rk4", "dopri5", "implicit_euler", "held_command_step", "INTEGRATORS", "HOLDS_COMMAND",
           "RK4_AGREEMENT", "GUARD_SUBSTEPS", "GUARD_RTOL", "IMPLICIT_RTOL"]

#: ``rk4`` trusts a step where, for every agent, ``max_{s,s'} |D_s - D_s'| <= RK4_AGREEMENT *
#: max_s |D_s|`` (``D_s = y(x + dt k_s) - y(x)``: the output moved along the stage slope
#: ``k_s``, largest entry), or that spread is below ``1e-9 (1 + |y|)`` or below a tenth of the
#: distance to the nearest interacting agent (outputs, the units that distance is measured in).
RK4_AGREEMENT = 0.5
#: Dormand-Prince substeps the guard tries before it treats the step as stiff; it also stops
#: early where 50 substeps did not triple the time covered (a stiff step advances linearly at
#: the stability limit, a singular but non-stiff one geometrically).
GUARD_SUBSTEPS = 400
#: Local error of a guard's Dormand-Prince substep, relative to ``min(1 + |x|, distance to the
#: nearest agent)``: the guard keeps a pair from jumping over each other, to well within the
#: accuracy of the classical step it trusts elsewhere (a tenth of that distance per step).
GUARD_RTOL = 1e-4
#: Local error of an implicit substep, relative to ``min(1 + |x|, distance to the nearest agent)``.
IMPLICIT_RTOL = 1e-3


def euler(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float) -> torch.Tensor:
    """One explicit Euler step. ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``."""
    return x + dt * net.xdot(x, u)


def rk4(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float, *,
        command: torch.Tensor | None = None) -> torch.Tensor:
    """One classical Runge-Kutta step, ``x: (B, n, d), u: (B, n, m) -> (B, n, d)``; the
    interaction graph is re-evaluated at every stage. The agents whose stage slopes disagree
    (see :data:`RK4_AGREEMENT`) and their neighbours are redone by Dormand-Prince substeps,
    then, if the step is stiff, linearly implicit Euler substeps, while the rest of the team
    moves along its classical step at constant velocity.

    ``command: (B, n, m)``, given by a filter whose bounds limit the command ``u + u_N``
    (``bounds_on="command"``): the agents the guard redoes are moved instead under that
    command held over the step (``x' = f + natural couplings + g v``, the induced field sampled
    at ``x`` like the bounds that limit it; :func:`held_command_step`). With ``u`` held and the
    field acting continuously, ``u = v - u_N(x)`` cancels a near-singular field at ``x`` only:
    a pair 1e-3 apart with opposite goal commands across their line was pushed through each
    other by the held ``|u| = 100`` once the field it cancelled had gone (1.97 apart after one
    step of 0.01 under a command bound of 1)."""
    edges = net.edges(x)  # the guard asks who interacts at x again: the first stage's answer
    k1 = net.xdot(x, u, edges)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    x_new = x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    bad = _troubled(net, (k1, k2, k3, k4), x, dt, edges)
    if bad is None:
        return x_new
    active = _with_neighbours(net, bad, edges)
    if command is not None:
        return torch.where(active.unsqueeze(-1), held_command_step(net, x, command, dt), x_new)
    vel = (x_new - x).detach() / dt
    rows = [x_new[b : b + 1] for b in range(x.shape[0])]
    # One scenario at a time: the substep sizes and the stall test are then its own, so a
    # scenario of a batch (a sweep) gets the step it gets alone, whatever its batch mates do.
    for b in torch.nonzero(active.any(-1)).reshape(-1).tolist():
        sl = slice(b, b + 1)
        field = _Field(net, u[sl], active[sl], vel[sl], [edges_into(e, active, b) for e in edges], x0=x[sl])
        field.start = torch.where(active[sl].unsqueeze(-1), k1[sl], vel[sl])  # field(x[sl]), bit for bit
        try:
            guarded = _guarded_step(field, x[sl], dt)
        except RuntimeError as err:
            # The substeps could not cover the step (a hard cutoff inside a stiff pair defeats
            # both error controls): keep the classical step, say so, and leave it to the
            # run-health monitor, which measures the step's jump against the scenario's scales.
            warnings.warn(f"rk4 guard: {err}; the classical step is kept for {int(active[sl].sum())} agents "
                          f"of scenario {b}", RuntimeWarning)
            continue
        rows[b] = torch.where(active[sl].unsqueeze(-1), guarded, x_new[sl])
    return torch.cat(rows, 0)


#: Integrators that take ``command=`` (the held command of a filter bounding ``u + u_N``);
#: :func:`euler` holds it already (``x + dt (f + g (u + u_N(x)))``).
HOLDS_COMMAND = ("rk4",)


def held_command_step(net: Network, x: torch.Tensor, command: torch.Tensor, dt: float) -> torch.Tensor:
    """One classical Runge-Kutta step of ``x' = f(x) + natural couplings + g(x) v`` with the
    command ``v = command: (B, n, m)`` held (the induced couplings' part of it sampled at ``x``),
    ``x: (B, n, d) -> (B, n, d)``. Smooth wherever the agents' own dynamics are: a single
    integrator moves by exactly ``dt v``, within the bounds on ``v``."""

    def xdot(z):
        edges = [_no_edges(e) if c.kind == "induced" else e for c, e in zip(net.couplings, net.edges(z))]
        return net.xdot(z, command, edges)

    k1 = xdot(x)
    k2 = xdot(x + 0.5 * dt * k1)
    k3 = xdot(x + 0.5 * dt * k2)
    k4 = xdot(x + dt * k3)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def _no_edges(e: EdgeIndex) -> EdgeIndex:
    return EdgeIndex(e.batch[:0], e.src[:0], e.dst[:0], e.num_batch, e.num_agents)


class _Field:
    """``xdot`` for the agents in ``active: (B, n)``, a constant velocity ``vel`` for the rest.

    ``pairs`` (one EdgeIndex per coupling, at the start of the step): the pairs into the active
    agents whose distances :meth:`scale` measures; without them it searches afresh."""

    def __init__(self, net: Network, u: torch.Tensor, active: torch.Tensor | None = None, vel=None, pairs=None,
                 x0: torch.Tensor | None = None):
        self.net, self.u, self.active, self.vel, self.pairs = net, u, active, vel, pairs
        self.sens = None
        self.local = None if active is None or x0 is None else LocalEdges(net, x0, active)
        self.start = None  # the field at x0 if the caller has it (rk4: its first stage)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        if self.active is None:
            return self.net.xdot(x, self.u)
        # The couplings summed over the edges into the active agents only (their slopes are the
        # same, bit for bit; the others' are replaced by vel): a close pair in a team of 10^5
        # does not pay for every edge of the team at every substep.
        if self.local is None:
            return torch.where(self.active.unsqueeze(-1), self.net.xdot(
                x, self.u, [edges_into(e, self.active) for e in self.net.edges(x)]), self.vel)
        y = self.net.output(x)  # once, for the neighbour query and the couplings
        return torch.where(self.active.unsqueeze(-1), self.net.xdot(x, self.u, self.local(x, y), y=y), self.vel)

    def scale(self, x: torch.Tensor) -> torch.Tensor:
        """``(B, n, d)``: ``min(1 + |x|, distance to the nearest agent / |dy/dx_e|)`` per entry
        ``e``, what the substeps' errors are measured against: an error that moves the output by
        little against the gap a pair keeps (a unicycle's heading moves its look-ahead point by
        ``l`` per radian). ``|dy/dx_e|`` (the output's sensitivity, 2-norm over the output's
        coordinates) is taken at the first state asked about, and 1 where it is 0 (a velocity
        moves the output only through the position)."""
        if self.sens is None:
            self.sens = _output_sensitivity(self.net, x.detach())
        near = _nearest_neighbour(self.net, x.detach(), self.pairs)
        return torch.minimum(1 + x.detach().abs(), near.unsqueeze(-1) / self.sens)

    def entries(self, x: torch.Tensor) -> torch.Tensor:
        """Flat indices of the state entries that follow ``xdot``."""
        B, n, d = x.shape
        act = torch.ones(B, n, dtype=torch.bool, device=x.device) if self.active is None else self.active
        return torch.nonzero(act.unsqueeze(-1).expand(B, n, d).reshape(-1)).reshape(-1)


def _output_sensitivity(net: Network, x: torch.Tensor) -> torch.Tensor:
    """``(B, n, d)``: ``|d y_i / d x_i[e]|`` (2-norm over the output's coordinates; an agent's
    output depends on its own state only), 1 where it is 0."""
    with torch.enable_grad():
        xl = x.detach().requires_grad_(True)
        y = net.output(xl)
        sq = torch.zeros_like(x)
        for j in range(y.shape[-1]):
            (gj,) = torch.autograd.grad(y[..., j].sum(), xl, retain_graph=True, allow_unused=True)
            if gj is not None:
                sq = sq + gj * gj
    sens = torch.sqrt(sq)
    return torch.where(sens > 0, sens, torch.ones_like(sens))


def _troubled(net: Network, ks, x: torch.Tensor, dt: float, edges) -> torch.Tensor | None:
    """(B, n) bool of the agents whose step is not trusted, or None if every one is (``edges``:
    :meth:`Network.edges` at ``x``).

    The stages are compared by where they would move the agent's output over the step,
    ``D_s = y(x + dt k_s) - y(x)``: the distance to the nearest agent is measured between
    outputs, and a state coordinate that is not a position (a unicycle's heading, in rad/s, whose
    rate ``v / l`` varies fast near a neighbour) moves the output by its own factor (``l``)."""
    x = x.detach()
    y0 = net.output(x)
    D = [net.output(x + dt * kk.detach()) - y0 for kk in ks]  # (B, n, p) each
    hi = torch.maximum(torch.maximum(D[0], D[1]), torch.maximum(D[2], D[3]))  # over the stages
    lo = torch.minimum(torch.minimum(D[0], D[1]), torch.minimum(D[2], D[3]))
    spread = (hi - lo).amax(-1)  # (B, n)
    size = torch.maximum(hi.abs(), lo.abs()).amax(-1)
    ok = (spread <= RK4_AGREEMENT * size) | (spread <= 1e-9 * (1 + y0.abs().amax(-1)))
    if bool(ok.all()):
        return None
    # Is the disagreement large against the distance to the nearest neighbour? Asked of the
    # agents in doubt only (about 100 of 10^5 at the scale benchmark's start), not the team.
    near = _nearest_neighbour(net, x, edges, only=~ok)
    bad = ~(ok | (spread <= 0.1 * near))
    return bad if bool(bad.any()) else None


def _with_neighbours(net: Network, bad: torch.Tensor, edges) -> torch.Tensor:
    """``bad: (B, n)`` grown by every agent that interacts with one of them (either way) along
    ``edges`` (one EdgeIndex per coupling)."""
    B, n = bad.shape
    flat = bad.reshape(-1).clone()
    for e in edges:
        if e.num_edges:
            src, dst = e.src_flat, e.dst_flat
            flat[src[bad.reshape(-1)[dst]]] = True
            flat[dst[bad.reshape(-1)[src]]] = True
    return flat.reshape(B, n)


def _guarded_step(field: "_Field", x: torch.Tensor, dt: float) -> torch.Tensor:
    # The first trial from a probe of the field (the whole step was rejected in every guarded
    # step measured), no growth right after a rejection; what a substep must meet is unchanged.
    f0 = field(x) if getattr(field, "start", None) is None else field.start
    first = first_substep(field, x, dt, f0, 1e-12 + GUARD_RTOL * field.scale(x), GUARD_RTOL)
    x, t = advance(field, x, dt, rtol=GUARD_RTOL, max_substeps=GUARD_SUBSTEPS, stall=True, scale=field.scale,
                   first=first, slope=f0, no_growth_after_reject=True)
    if dt - t > 1e-12 * dt:  # stiff: the explicit substeps stalled
        x = _implicit_advance(field, x, dt - t)
    return x


def _nearest_neighbour(net: Network, x: torch.Tensor, edges=None, only=None) -> torch.Tensor:
    """(B, n): output distance from each agent to the nearest agent it interacts with (inf if
    none); ``edges``: :meth:`Network.edges` at ``x`` if the caller has them; ``only: (B, n)``
    bool: the agents whose distance is needed (inf for the others)."""
    B, n, _ = x.shape
    yf = net.output(x).reshape(B * n, -1)
    near = torch.full((B * n,), float("inf"), dtype=x.dtype, device=x.device)
    for e in net.edges(x) if edges is None else edges:
        src, dst = e.src_flat, e.dst_flat
        if only is not None and e.num_edges:
            keep = only.reshape(-1)[dst].nonzero().squeeze(-1)
            src, dst = src[keep], dst[keep]
        if dst.numel():
            d = torch.linalg.vector_norm(gather_rows(yf, src) - gather_rows(yf, dst), dim=-1)
            near = near.scatter_reduce(0, dst, d, reduce="amin")
    return near.reshape(B, n)


def dopri5(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float, *, rtol: float = 1e-9,
           atol: float = 1e-12, max_substeps: int = 20_000) -> torch.Tensor:
    """One step of ``dt`` by adaptive Dormand-Prince 5(4) substeps (input held), ``x: (B, n, d)``.

    Each substep is accepted when its embedded error is at most ``atol + rtol * max(|x|, |x'|)``
    in every entry (one substep size for the whole batch); ``RuntimeError`` if ``max_substeps``
    do not reach ``dt`` (a stiff step; :func:`implicit_euler` takes those). For fields that are
    singular somewhere (``1/r``), where a fixed step jumps across the singularity.
    """
    x, t = advance(_Field(net, u), x, dt, rtol=rtol, atol=atol, max_substeps=max_substeps)
    if dt - t > 1e-12 * dt:
        raise RuntimeError(f"dopri5: {max_substeps} substeps did not cover dt = {dt} (reached {t:.3g})")
    return x


def implicit_euler(net: Network, x: torch.Tensor, u: torch.Tensor, dt: float, *,
                   rtol: float = IMPLICIT_RTOL, max_substeps: int = 2_000) -> torch.Tensor:
    """One step of ``dt`` by linearly implicit (Rosenbrock) Euler substeps, ``x: (B, n, d)``.

    A substep of ``h`` is ``x + h (I - h J)^{-1} xdot(x)`` with ``J = d xdot / dx`` (by
    autograd, no gradient through ``J``): L-stable, so a stiff equilibrium (eigenvalues
    ``-1e17``) is held at any ``h``. Error by step doubling, accepted when every entry is within
    ``1e-15 + rtol * min(1 + |x|, distance to the nearest agent)``; ``RuntimeError`` if
    ``max_substeps`` do not reach ``dt``.
    """
    return _implicit_advance(_Field(net, u), x, dt, rtol=rtol, max_substeps=max_substeps)


def _implicit_advance(field: "_Field", x, dt, *, rtol=IMPLICIT_RTOL, max_substeps=2_000):
    t, h = 0.0, dt
    idx = field.entries(x)
    fJ = None  # slope and Jacobian at x, shared by the full step and the first half step
    for _ in range(max_substeps):
        if dt - t <= 1e-12 * dt:
            return x
        h = min(h, dt - t)
        fJ = _slope_and_jacobian(field, x, idx) if fJ is None else fJ
        full = _rosenbrock(x, h, idx, fJ)
        mid = _rosenbrock(x, 0.5 * h, idx, fJ)
        half = _rosenbrock(mid, 0.5 * h, idx, _slope_and_jacobian(field, mid, idx))
        ratio = float(((full - half).detach().abs() / (1e-15 + rtol * field.scale(x))).amax())
        if ratio <= 1.0:
            t, x, fJ = t + h, half, None
        # First-order error estimate: the local error scales as h^2.
        h = h * (4.0 if ratio == 0.0 else min(4.0, max(0.1, 0.9 * ratio ** -0.5))) if ratio == ratio else h * 0.1
    raise RuntimeError(f"implicit_euler: {max_substeps} substeps did not cover dt = {dt} (reached {t:.3g})")


def _rosenbrock(x: torch.Tensor, h: float, idx: torch.Tensor, fJ) -> torch.Tensor:
    """``x + h (I - h J)^{-1} f`` on the entries ``idx`` (``J`` their block), ``x + h f``
    elsewhere; ``fJ = (f, J)``: the slope at ``x`` flat ``(B n d,)`` and ``J: (K, K)``."""
    f, J = fJ
    eye = torch.eye(idx.numel(), dtype=x.dtype, device=x.device)
    step = h * f
    step = step.index_copy(0, idx, h * torch.linalg.solve(eye - h * J, f[idx]))
    return x + step.reshape(x.shape)


def _slope_and_jacobian(field: "_Field", x: torch.Tensor, idx: torch.Tensor):
    """``(f, J)``: the field at ``x`` flat ``(B n d,)`` and ``J = d f[idx] / d x[idx]: (K, K)``,
    the ``K`` rows from one batched backward pass (``is_grads_batched``; scenarios do not
    interact, so the block of two scenarios is zero)."""
    K = idx.numel()
    with torch.enable_grad():
        xl = x.detach().requires_grad_(True)
        f = field(xl).reshape(-1)
        if not f.requires_grad:  # the field does not depend on x here (no neighbour in range)
            return f.detach(), torch.zeros(K, K, dtype=x.dtype, device=x.device)
        sel = torch.eye(K, dtype=x.dtype, device=x.device)
        (g,) = torch.autograd.grad(f[idx], xl, sel, is_grads_batched=True, allow_unused=True)
    J = torch.zeros(K, K, dtype=x.dtype, device=x.device) if g is None else g.reshape(K, -1)[:, idx]
    return f.detach(), J.detach()


INTEGRATORS = {"euler": euler, "rk4": rk4, "dopri5": dopri5}
