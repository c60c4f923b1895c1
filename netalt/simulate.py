"""The simulator: filter, integrate, record; one fixed step at a time, batch first."""
from __future__ import annotations

import math
import sys
import time
from typing import Callable

import numpy as np
import torch

from .cclf import phi as phi_fn, q_c, scatter_nodes
from .edges import EdgeIndex
from .filter import FilterOutput, HamiltonFilter
from .integrators import INTEGRATORS
from .qp.types import FALLBACK_NONE, SOLVER_EXACT
from .trajectory import Trajectory

__all__ = ["simulate", "SimulationError", "theorem1_scale"]


class SimulationError(RuntimeError):
    """A run failed mid-way; ``.trajectory`` holds every completed step (``cut=True``)."""

    def __init__(self, msg: str, trajectory: Trajectory):
        super().__init__(msg)
        self.trajectory = trajectory


def theorem1_scale(out: FilterOutput, parts, sigma1: torch.Tensor, sigma2: torch.Tensor) -> torch.Tensor:
    """``1 + sum_i w_i (sum of |each term of b_i| + sum_j |a_ij|)`` per scenario, ``(B,)``.

    ``sum_i w_i phi2_i <= 0`` is a cancellation of these terms, so round-off in it scales
    with their size, not with ``|b_i|`` (which is 0 for an active rule).
    """
    B, n = out.weights.shape
    t, u, udot = out.terms, out.u, out.udot
    q, c = q_c(t, sigma1, sigma2)
    size = (
        torch.einsum("bnk,bnkl,bnl->bn", u.abs(), t.Lg2V.abs(), u.abs())
        + (q.abs() * u.abs()).sum(-1) + (t.LgV.abs() * udot.abs()).sum(-1) + c.abs()
        + t.Lf2V.abs() + (sigma1 + sigma2) * t.LfV.abs() + sigma1 * sigma2 * t.V.abs()
    )
    e = t.edges
    a_size = t.cross_f.abs() + (t.cross_g.abs() * u[e.batch, e.src].abs()).sum(-1)
    size = size + scatter_nodes(a_size, e.dst_flat, B, n)
    return 1.0 + (out.weights * size).sum(-1)


def _events(out: FilterOutput, y: torch.Tensor):
    """Per-step counts of degenerate situations, each ``(B,)``: coincident interacting pairs,
    rules whose normal vanishes (``p = 0`` and ``H = 0``), agents exactly on their goals."""
    e = out.terms.edges
    B = y.shape[0]
    gap = (y[e.batch, e.src] - y[e.batch, e.dst]).norm(dim=-1)
    coincident = torch.zeros(B, dtype=torch.int64).index_add(0, e.batch, (gap <= 1e-12).to(torch.int64))
    rows = out.rows
    flat = (rows.p.norm(dim=-1) <= 1e-12 * (1 + rows.s.abs())) & (rows.H.flatten(2).abs().amax(-1) <= 1e-12)
    at_goal = out.terms.V <= 1e-24
    return (("coincident_pairs", coincident), ("vanishing_normal", flat.sum(-1)), ("at_goal", at_goal.sum(-1)))


def _undirected(edges: EdgeIndex) -> torch.Tensor:
    """(B,) bool: every edge (j, i) of scenario b has its reverse (i, j)."""
    B, n = edges.num_batch, edges.num_agents
    if edges.num_edges == 0:
        return torch.ones(B, dtype=torch.bool)
    fwd = (edges.batch * n + edges.src) * n + edges.dst
    rev = (edges.batch * n + edges.dst) * n + edges.src
    fs = torch.sort(fwd).values
    pos = torch.searchsorted(fs, rev).clamp(max=fs.numel() - 1)
    has_rev = fs[pos] == rev
    bad = torch.zeros(B, dtype=torch.bool).index_put((edges.batch[~has_rev],), torch.tensor(True))
    return ~bad


def _min_separation(y: torch.Tensor, edges: EdgeIndex) -> torch.Tensor:
    B, n, p = y.shape
    if n < 2:
        return torch.full((B,), math.inf, dtype=y.dtype)
    if n <= 1024:
        dist = torch.cdist(y, y)
        dist = dist + torch.diag(torch.full((n,), math.inf, dtype=y.dtype))
        return dist.amin(dim=(-1, -2))
    # Large teams: the closest pair is within the interaction radius whenever it matters.
    if edges.num_edges == 0:
        return torch.full((B,), math.inf, dtype=y.dtype)
    d = (y[edges.batch, edges.src] - y[edges.batch, edges.dst]).norm(dim=-1)
    out = torch.full((B,), math.inf, dtype=y.dtype)
    return out.scatter_reduce(0, edges.batch, d, reduce="amin")


def simulate(
    filt: HamiltonFilter,
    x0,
    *,
    steps: int,
    integrator: str = "rk4",
    u_init=None,
    t0: float = 0.0,
    resume: Trajectory | None = None,
    theorem_tol: float = 1e-9,
    record_edges: bool = True,
    progress: bool | None = None,
    meta: dict | None = None,
    checkpoint: Callable[[Trajectory], None] | None = None,
    checkpoint_every: int = 0,
    stop: Callable[[int, torch.Tensor], bool] | None = None,
) -> Trajectory:
    """Run the filtered team for ``steps`` fixed steps of ``filt.dt``.

    Parameters
    ----------
    filt : HamiltonFilter
    x0 : (B, n, d) or (n, d) initial states
    steps : int >= 1
    integrator : {"rk4", "euler"}
        Zero-order hold on the input over each step.
    u_init : (B, n, m), optional
        The input "before the first step" used by the backward rate estimate. Default zeros.
    t0 : float
        Time of the first step (for time-varying weights).
    resume : Trajectory, optional
        A cut run of the same scenario (e.g. ``Trajectory.load(path)``): continue from its last
        completed step up to ``steps`` in all; the result equals an uninterrupted run.
    theorem_tol : float
        A Theorem 1 violation is ``sum_i w_i phi2_i > sum_i w_i max(lhs_i, 0) + theorem_tol * scale``
        (``lhs_i`` the rule's left-hand side at the applied input, i.e. the solver's residual;
        ``scale`` from :func:`theorem1_scale`), checked on steps where the graph is undirected
        and every agent's rule was feasible and solved without fallback.
    record_edges : bool
        Keep every step's interaction graph (memory grows with the number of edges).
    progress : bool, optional
        Show a progress bar; default on for runs over 500 steps on a terminal.
    meta : dict, optional
        Merged into the trajectory's ``meta``.
    checkpoint : callable, optional
        Called with the partial trajectory every ``checkpoint_every`` steps and when the run
        is cut, so that an interrupted run loses nothing.
    stop : callable ``(step, x) -> bool``, optional
        End the run early (not a cut) when it returns True, e.g. once every agent arrived.

    Returns
    -------
    Trajectory
        ``cut=True`` if interrupted (Ctrl-C) or if a state became non-finite; errors raise
        :class:`SimulationError` carrying the partial trajectory.
    """
    net = filt.net
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    if integrator not in INTEGRATORS:
        raise ValueError(f"integrator must be one of {sorted(INTEGRATORS)}, got {integrator!r}")
    step_fn = INTEGRATORS[integrator]
    first = 0
    if resume is not None:
        if resume.T >= steps:
            return resume
        first = resume.T
        t0 = float(resume.meta.get("t0", resume.t[0]))
        x0 = torch.as_tensor(resume.x[-1])
        if resume.T > 0:
            u_init = torch.as_tensor(resume.steps["u"][-1])
        elif "u_init" in resume.meta:
            u_init = torch.as_tensor(resume.meta["u_init"])
    x = net.check_state(x0, "x0")
    B, n, d = x.shape
    m = net.m
    u_prev = torch.zeros(B, n, m, dtype=x.dtype) if u_init is None else torch.as_tensor(u_init, dtype=x.dtype).expand(B, n, m).clone()
    if not torch.isfinite(u_prev).all():
        raise ValueError("u_init must be finite")
    dt = filt.dt
    s1, s2 = net.certificate.gains(B, n, dtype=x.dtype)
    rule = filt.rule
    monitor = rule.enabled and rule.order == "second" and rule.quadratic and rule.accounting == "out"

    xs = [x.clone()]
    rec: dict[str, list] = {k: [] for k in (
        "u", "u_nom", "udot", "phi0", "phi1", "phi2", "rule_lhs", "weights", "feasible", "active",
        "solver", "fallback", "sum_w_phi2", "theorem1_checked", "theorem1_violation", "num_edges",
        "min_separation", "undirected", "coincident_pairs", "vanishing_normal", "at_goal",
    )}
    edge_log: list = []
    cut, reason = False, ""
    goals = net.certificate.goal_output()
    goals_np = None if goals is None else goals.expand(B, n, net.p).numpy().copy()
    base_meta = dict(
        dt=dt, steps=steps, integrator=integrator, t0=t0, B=B, n=n, d=d, m=m,
        rule=rule.to_dict(), solver=filt.solver, objective=filt.objective,
        bounds=dict(kind=filt.bounds.kind, lower=_tolist(filt.bounds.lower), upper=_tolist(filt.bounds.upper), radius=_tolist(filt.bounds.radius)),
        sigma1=s1[0].tolist(), sigma2=s2[0].tolist(), theorem_tol=theorem_tol,
        nominal=filt.nominal.to_dict() if hasattr(filt.nominal, "to_dict") else repr(filt.nominal),
        couplings=[repr(c) for c in net.couplings], agents=[repr(a) for a in net.agent_types],
        weights=filt.weights.describe(), u_init=u_prev[0].tolist(),
    )
    base_meta.update(meta or {})

    if resume is not None:
        base_meta["u_init"] = resume.meta.get("u_init", base_meta["u_init"])
        xs = [torch.as_tensor(v) for v in resume.x]
        for k_, v in rec.items():
            if k_ in resume.steps:
                v.extend(list(resume.steps[k_]))
        edge_log.extend(resume.edges)
        x = xs[-1].clone()

    def build() -> Trajectory:
        T = len(rec["u"])
        t = t0 + dt * np.arange(T + 1)
        st = {k: np.stack(v) if v else np.zeros((0, B)) for k, v in rec.items()}
        return Trajectory(t=t, x=torch.stack(xs).numpy(), steps=st, goals=goals_np,
                          meta=dict(base_meta, steps_done=T), edges=edge_log, cut=cut, cut_reason=reason)

    show = progress if progress is not None else (steps > 500 and sys.stderr.isatty())
    bar = None
    if show:
        from tqdm.auto import tqdm

        bar = tqdm(total=steps, initial=first, desc="netalt", unit="step")
    try:
        for k in range(first, steps):
            t = t0 + k * dt
            out = filt(x, u_prev, t)
            parts = phi_fn(out.terms, out.u, out.udot, s1, s2, quadratic=True)
            lhs = out.rows.value(out.u)
            w = out.weights
            sum_w = (w * parts.phi2).sum(-1)
            if out.qp is not None:
                feas = out.qp.feasible.reshape(B, n)
                solver = out.qp.solver.reshape(B, n).to(torch.int8)
                fb = out.qp.fallback.reshape(B, n).to(torch.int8)
            else:
                feas = torch.ones(B, n, dtype=torch.bool)
                solver = torch.full((B, n), -1, dtype=torch.int8)
                fb = torch.zeros(B, n, dtype=torch.int8)
            und = _undirected(out.terms.edges)
            obeyed = feas.all(-1) & (fb == FALLBACK_NONE).all(-1)
            checked = und & obeyed & monitor
            # The solver meets each rule to its tolerance, not exactly: Theorem 1 then bounds the
            # sum by the weighted residuals, which are tiny but can be multiplied by w = 1e6.
            slack = (w * torch.clamp(lhs, min=0.0)).sum(-1)
            viol = checked & (sum_w > slack + theorem_tol * theorem1_scale(out, parts, s1, s2))
            y = net.output(x)
            x_new = step_fn(net, x, out.u, dt)
            bad_u = not bool(torch.isfinite(out.u).all())
            if bad_u or not bool(torch.isfinite(x_new).all()):
                what, arr = ("input", out.u) if bad_u else ("state", x_new)
                b, i = torch.nonzero(~torch.isfinite(arr).all(-1))[0].tolist()
                # The non-finite step is not recorded: every kept step is finite.
                cut, reason = True, f"non-finite {what} at step {k} (t={t:.6g}), scenario {b}, agent {i}"
                break
            for key, val in (
                ("u", out.u), ("u_nom", out.u_nom), ("udot", out.udot), ("phi0", parts.phi0),
                ("phi1", parts.phi1), ("phi2", parts.phi2), ("rule_lhs", lhs), ("weights", w),
                ("feasible", feas), ("active", (out.u - out.u_nom).norm(dim=-1) > 1e-9 * (1 + out.u_nom.norm(dim=-1))),
                ("solver", solver), ("fallback", fb), ("sum_w_phi2", sum_w), ("theorem1_checked", checked),
                ("theorem1_violation", viol), ("num_edges", torch.bincount(out.terms.edges.batch, minlength=B)),
                ("min_separation", _min_separation(y, out.terms.edges)), ("undirected", und),
                *_events(out, y),
            ):
                rec[key].append(val.detach().numpy().copy())
            if record_edges:
                e = out.terms.edges
                edge_log.append((e.batch.numpy().copy(), e.src.numpy().copy(), e.dst.numpy().copy()))
            xs.append(x_new.detach().clone())
            x, u_prev = x_new.detach(), out.u.detach()
            if bar is not None:
                bar.update(1)
            if checkpoint is not None and checkpoint_every and (k + 1) % checkpoint_every == 0:
                checkpoint(build())
            if stop is not None and stop(k, x):
                break
    except KeyboardInterrupt:
        cut, reason = True, f"interrupted at step {len(rec['u'])}"
    except Exception as exc:
        cut, reason = True, f"error at step {len(rec['u'])}: {type(exc).__name__}: {exc}"
        traj = build()
        if checkpoint is not None:
            checkpoint(traj)
        raise SimulationError(reason, traj) from exc
    finally:
        if bar is not None:
            bar.close()
    traj = build()
    if checkpoint is not None and cut:
        checkpoint(traj)
    return traj


def _tolist(v):
    if v is None:
        return None
    return np.asarray(v).tolist() if not isinstance(v, torch.Tensor) else v.tolist()
