"""Per-step cost of the WHOLE pipeline with three QP back-ends (prints a table; not a test).

One step is a :class:`~netalt.HamiltonFilter` call (edges -> Lie terms -> nominal -> rule rows
-> QP) followed by one RK4 step, for ``n`` single integrators with the paper's
``Repulsion(gamma=0.1, delta=0.5)`` (hard cut-off), uniformly random in a square box of side
``L = sqrt(n pi delta^2 / 6)`` (about 6 neighbours per agent), goals uniform in the same box,
weights log-uniform in ``[1, 1e3]``, ``|u| <= 1``, ``dt = 0.01``, fixed seed.  The state is
"warm": ``--warm`` exact steps are run from ``u = 0`` first, so that ``u_prev`` (and the
backward rate term of the rule) looks like the middle of a run; every back-end is then timed
on that same ``(x, u_prev)``.

Back-ends:

* ``exact``  -- ``HamiltonFilter(solver="exact")``: the exact solver (here ``H = I``: its
  closed form, KKT-certified);
* ``qpth``   -- ``HamiltonFilter(solver="qpth")``: the qpth layer, one batched qpth call per SQP
  iteration for all agents, verified answers, fallbacks;

Both with ``bounds_on="input"`` (``|u| <= 1`` on the filtered input, as the cvxpy loop poses it).
* ``cvxpy``  -- the rows built exactly as ``HamiltonFilter.__call__`` builds them, then a Python
  loop over the agents re-solving ONE parameterised (DPP) cvxpy problem::

      min |u - u_nom_i|^2   s.t.   |F_i u|^2 + p_i.u + s_i <= 0,   |u| <= 1

  with ``F_i = H_i^{1/2}`` (PSD part of ``H_i``; ``F_i u`` keeps the problem DPP, where
  ``quad_form(u, H)`` with a parameter ``H`` would not be).  Where the solver reports the rule
  infeasible the agent gets, as the library's fallback 1, the minimiser of the rule over the
  ball (a second DPP problem).  Solver CLARABEL (else ECOS, else cvxpy's default).

Columns: ``step`` is the median wall time of a whole step, ``step CPU`` its CPU time (this
process; less sensitive to a loaded machine, ``-`` when estimated); ``rest`` the same step without the
QP (edges, terms, nominal, rows and the RK4 step, timed on their own); ``QP`` the back-end alone
on the step's rows (timed separately, so ``step ~ rest + QP`` up to noise).
``max|du|`` is ``max_i |u_i - u_i^exact|`` at the same state.  ``fallbacks`` counts
``QPResult.fallback`` codes: 1 = rule infeasible within ``|u| <= 1`` (violation minimiser),
2 = qpth's answer failed its check and the exact answer replaced it, 3 = failed, safe input.

A step that would take longer than ``--budget`` seconds is not run: its QP time is estimated
from two random subsets of ``n/16`` and ``n/8`` agents (an affine fit in the number of agents,
extrapolated to ``n``; proportional to the larger subset if noise makes the fit's intercept
negative), and the row is marked ``est.``; ``max|du|`` and the fallbacks then refer
to the larger subset.  The prediction that triggers this is the previous size's step time
scaled linearly in ``n``.  A step longer than 10 s is timed once (``reps 1`` in the note).

    python benchmarks/pipeline.py [--sizes 8 64 512 4096] [--reps 3] [--threads 1] [--quick]

torch's default of 2 threads makes qpth's many tiny batched operations ~50x slower on a
2-core machine (thread contention), hence ``--threads 1`` by default (0: torch's default).
"""
from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import numpy as np
import torch

from netalt import HamiltonFilter, InputBounds
from netalt.agents import SingleIntegrator
from netalt.certificates import QuadraticGoal
from netalt.couplings import Repulsion
from netalt.integrators import rk4
from netalt.network import Network
from netalt.qp import solve
from netalt.rule import rule_rows
from netalt.terms import lie_terms

GAMMA, DELTA = 0.1, 0.5
DT = 0.01
RADIUS = 1.0
SLOW = 10.0  # a step longer than this is timed once


# ----------------------------------------------------------------------------------- setup
def setup(n: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    L = math.sqrt(n * math.pi * DELTA**2 / 6)
    x = torch.rand(1, n, 2, generator=gen, dtype=torch.float64) * L
    goals = torch.rand(n, 2, generator=gen, dtype=torch.float64) * L
    w = 10.0 ** (3.0 * torch.rand(n, generator=gen, dtype=torch.float64))  # log-uniform [1, 1e3]
    net = Network(SingleIntegrator(2), n=n, couplings=[Repulsion(GAMMA, DELTA)],
                  certificate=QuadraticGoal(goals))
    bounds = InputBounds("norm", radius=RADIUS)
    # bounds_on="input": |u| <= 1 on the filtered input, the problem the cvxpy loop poses (the
    # default, "command", bounds u + u_N and poses the QP in the command: another problem)
    filters = {s: HamiltonFilter(net, weights=w, dt=DT, bounds=bounds, solver=s, bounds_on="input")
               for s in ("exact", "qpth")}
    return net, x, filters, L


def warm_state(net, filt, x, steps: int):
    """Run ``steps`` exact pipeline steps from ``u = 0``; return ``(x, u_prev)``."""
    u = torch.zeros(*x.shape[:2], net.m, dtype=x.dtype)
    for _ in range(steps):
        u = filt(x, u).u
        x = rk4(net, x, u, DT)
    return x, u


def build_rows(filt: HamiltonFilter, x, u_prev, t: float = 0.0):
    """Exactly the first part of ``HamiltonFilter.__call__``: everything up to the QP.

    Returns flat ``H (N, m, m), p (N, m), s (N,), target (N, m)``, the mask and the rows."""
    net = filt.net
    B, n, _ = x.shape
    edges = net.edges(x)
    terms = lie_terms(net, x, edges=edges)
    u_nom = filt.nominal(net, x, terms, t)
    mask = net.input_mask().to(u_nom.dtype)
    u_nom = u_nom * mask
    w = filt.weights(t, B, n, dtype=x.dtype, device=x.device)
    s1, s2 = net.certificate.gains(B, n, dtype=x.dtype, device=x.device)
    rows = rule_rows(terms, w, s1, s2, u_prev=u_prev, u_nom=u_nom, dt=filt.dt, options=filt.rule)
    m = net.m
    target = u_nom if filt.objective == "track" else torch.zeros_like(u_nom)
    return (rows.H.reshape(B * n, m, m), rows.p.reshape(B * n, m), rows.s.reshape(B * n),
            target.reshape(B * n, m), mask, rows)


# ----------------------------------------------------------------------------------- cvxpy
class CvxpyLoop:
    """One parameterised (DPP) problem per role, built once, re-solved agent by agent."""

    def __init__(self, m: int = 2, radius: float = RADIUS):
        import cvxpy as cp

        self.cp = cp
        self.u = cp.Variable(m)
        self.u_nom = cp.Parameter(m)
        self.F = cp.Parameter((m, m))
        self.p = cp.Parameter(m)
        self.s = cp.Parameter()
        rule = cp.sum_squares(self.F @ self.u) + self.p @ self.u + self.s
        ball = cp.norm(self.u, 2) <= radius
        self.main = cp.Problem(cp.Minimize(cp.sum_squares(self.u - self.u_nom)), [rule <= 0, ball])
        # fallback 1: the rule's minimiser over the ball (unique here: H = I)
        self.viol = cp.Problem(cp.Minimize(cp.sum_squares(self.F @ self.u) + self.p @ self.u), [ball])
        assert self.main.is_dcp(dpp=True) and self.viol.is_dcp(dpp=True)
        inst = cp.installed_solvers()
        self.solver = next((s for s in ("CLARABEL", "ECOS") if s in inst), None)

    def __call__(self, H, p, s, target):
        """Solve agent by agent; returns ``u (N, m)`` and counts of infeasible / failed agents."""
        cp = self.cp
        # PSD square root of every H (the library convexifies the same way: clip eigenvalues at 0)
        lam, Q = torch.linalg.eigh(H)
        F = (Q * lam.clamp(min=0).sqrt().unsqueeze(-2)) @ Q.transpose(-1, -2)
        Fn, pn, sn, tn = F.numpy(), p.numpy(), s.numpy(), target.numpy()
        N, m = pn.shape
        out = np.full((N, m), np.nan)
        infeasible = failed = 0
        kw = {"solver": self.solver} if self.solver else {}
        ok = ("optimal", "optimal_inaccurate")
        for i in range(N):
            self.F.value, self.p.value, self.s.value, self.u_nom.value = Fn[i], pn[i], float(sn[i]), tn[i]
            try:
                self.main.solve(**kw)
                status = self.main.status
            except cp.SolverError:
                status = "solver_error"
            if status in ok:
                out[i] = self.u.value
                continue
            if status in ("infeasible", "infeasible_inaccurate"):
                infeasible += 1
                try:
                    self.viol.solve(**kw)
                    if self.viol.status in ok:
                        out[i] = self.u.value
                        continue
                except cp.SolverError:
                    pass
            failed += 1
        return torch.from_numpy(out), infeasible, failed


# ----------------------------------------------------------------------------------- timing
def timed(fn, reps: int):
    """``((median wall s, median CPU s), last result, slow)``; one untimed warm-up call unless
    the first call already takes longer than SLOW (then that call is the measurement and
    ``slow`` is True).  CPU time is this process's (``time.process_time``)."""
    c0, t0 = time.process_time(), time.perf_counter()
    out = fn()
    t1, c1 = time.perf_counter() - t0, time.process_time() - c0
    if t1 > SLOW:
        return (t1, c1), out, True
    ts, cs = [], []
    for _ in range(reps):
        c0, t0 = time.process_time(), time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    return (statistics.median(ts), statistics.median(cs)), out, False


def fb_counts(fallback: torch.Tensor) -> str:
    c = [int((fallback == k).sum()) for k in (1, 2, 3)]
    return f"1:{c[0]} 2:{c[1]} 3:{c[2]}"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[8, 64, 512, 4096])
    ap.add_argument("--reps", type=int, default=3, help="timed repetitions (median), after a warm-up")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch's default)")
    ap.add_argument("--budget", type=float, default=60.0, help="estimate instead of running a step predicted longer [s]")
    ap.add_argument("--warm", type=int, default=3, help="exact steps run before timing (the state's history)")
    ap.add_argument("--backends", nargs="*", default=["exact", "qpth", "cvxpy"])
    ap.add_argument("--quick", action="store_true", help="sizes 8 64, reps 1, budget 10 s")
    args = ap.parse_args()
    if args.quick:
        args.sizes, args.reps, args.budget = [8, 64], 1, 10.0
    if args.threads:
        torch.set_num_threads(args.threads)
    cvx = CvxpyLoop() if "cvxpy" in args.backends else None
    import cvxpy

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, cvxpy {cvxpy.__version__} "
          f"({cvx.solver if cvx else '-'}), {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus, load {load:.2f}; m=2, |u|<=1, dt={DT}, "
          f"median of {args.reps} after a warm-up, {args.warm} warm steps")
    print()
    print("| n | edges/agent | back-end | step [s] | step CPU [s] | rest [s] | QP alone [s] | max abs du | fallbacks (code:count) | note |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    last = {}  # back-end -> (n, step seconds) of the last size run, for the prediction
    for n in args.sizes:
        net, x0, filters, L = setup(n)
        x, u_prev = warm_state(net, filters["exact"], x0, args.warm)
        H, p, s, target, mask, rows = build_rows(filters["exact"], x, u_prev)
        ref = filters["exact"](x, u_prev)
        assert torch.equal(ref.rows.p, rows.p) and torch.equal(ref.rows.s, rows.s)
        u_ex = ref.u.reshape(n, -1)
        E = ref.edges[0].num_edges

        def rest():
            r = build_rows(filters["exact"], x, u_prev)
            return rk4(net, x, (r[3] * 0).reshape(1, n, -1), DT)

        (t_rest, _), _, _ = timed(rest, args.reps)

        def full_step(backend):
            if backend in filters:
                out = filters[backend](x, u_prev)
                rk4(net, x, out.u, DT)
                return out.u.reshape(n, -1), out.qp.fallback, ""
            H_, p_, s_, t_, mask_, _ = build_rows(filters["exact"], x, u_prev)
            u, inf, fail = cvx(H_, p_, s_, t_)
            u = u * mask_
            rk4(net, x, u.reshape(1, n, -1), DT)
            return u, None, (inf, fail)

        def sub_qp(backend, idx):
            if backend in filters:
                res = solve(H[idx], p[idx], s[idx], target[idx], bounds=filters[backend].bounds, solver=backend)
                return res.u, res.fallback, ""
            u, inf, fail = cvx(H[idx], p[idx], s[idx], target[idx])
            return u, None, (inf, fail)

        for backend in args.backends:
            pred = None
            if backend in last:
                n0, t0 = last[backend]
                pred = t0 * n / n0
            note = ""
            if pred is not None and pred > args.budget and n >= 128:
                gen = torch.Generator().manual_seed(1)
                perm = torch.randperm(n, generator=gen)
                ks = [n // 16, n // 8]
                tq = []
                for k in ks:
                    idx = perm[:k].sort().values
                    (tk, _), (u, fb, extra), _ = timed(lambda: sub_qp(backend, idx), args.reps)
                    tq.append(tk)
                b = (tq[1] - tq[0]) / (ks[1] - ks[0])
                a = tq[0] - b * ks[0]
                if a >= 0 and b > 0:  # fixed cost + per-agent cost
                    t_qp, how = a + b * n, "affine"
                else:  # noise made the fit meaningless: proportional to the larger subset
                    t_qp, how = tq[1] * n / ks[1], "proportional"
                t_step = t_rest + t_qp
                c_step = None
                du = float((u - u_ex[idx]).norm(dim=-1).max())
                note = (f"est. ({how}) from {ks[0]}/{ks[1]} agents: QP {tq[0]:.3g}/{tq[1]:.3g} s; "
                        f"predicted {pred:.0f} s")
                k_used = ks[1]
            else:
                (t_step, c_step), (u, fb, extra), slow = timed(lambda: full_step(backend), args.reps)
                everyone = torch.arange(n)
                (t_qp, _), _, slow_qp = timed(lambda: sub_qp(backend, everyone), args.reps)
                slow = slow or slow_qp
                du = float((u - u_ex).norm(dim=-1).max())
                if slow:
                    note = "reps 1 (one step > 10 s)"
                k_used = n
                last[backend] = (n, t_step)
            if fb is not None:
                fbs = fb_counts(fb)
                if backend == "qpth":
                    frac = int(((fb == 2) | (fb == 3)).sum()) / k_used
                    fbs += f" (qpth answer replaced: {100 * frac:.1f} %)"
            else:
                inf, fail = extra
                fbs = f"1:{inf} failed:{fail}"
            cpu = "-" if c_step is None else f"{c_step:.3g}"
            print(f"| {n} | {E / n:.2f} | {backend} | {t_step:.3g} | {cpu} | {t_rest:.3g} | {t_qp:.3g} | "
                  f"{du:.1e} | {fbs} | {note} |", flush=True)


if __name__ == "__main__":
    main()
