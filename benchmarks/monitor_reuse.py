"""The Theorem-1 monitor with the team rule on: its capability solve, reused from the team rule or done again.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/monitor_reuse.py [--sizes 8 512 2048] [--reps 15]
      [--kinds single_integrator unicycle]

With ``RuleOptions(team="global")`` the team rule computes every agent's capability
``m_i = min_U l_i`` (of the convexified rule); the monitor needs it of the rule as given.  Where
``H`` is PSD the two are the same, and :func:`netalt.monitor.step_capability` takes the team's
(``reuse_team=True``, what :class:`~netalt.monitor.Theorem1Monitor` does); it solves again only the
agents with an indefinite ``H``.  ``reuse_team=False`` is the computation as it was before.

Teams of ``n`` agents (``Repulsion(0.1, 0.5)``, about three neighbours each), random goals,
weights ``exp(U(0, 7))`` (so some rules are infeasible), ``U`` a ball of radius 0.5 on the input,
``dt = 0.01``; single integrators (``H = I``, PSD) and unicycles (``L_g^2 V`` indefinite on
some agents).  After 5 steps, on the step's filter output: ``monitor_step`` with and without
reuse, timed alternately ``--reps`` times each (interleaved, so a change in the machine's load
hits both), and one whole step (``take_step``: filter, phi, RK4) for scale.  Medians of process
CPU time (``time.process_time``) and wall time, in ms; ``saved`` is before - after, and
``% step`` that saving over the whole step plus its monitor (before).  The fields of both
monitor calls are checked equal before timing.  The header names the commit and load average.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import time
from pathlib import Path

import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, RuleOptions, SingleIntegrator, Unicycle
from netalt.integrators import INTEGRATORS
from netalt.monitor import MONITOR_FIELDS, monitor_step, undirected
from netalt.step import take_step

F64 = torch.float64
KINDS = {"single_integrator": SingleIntegrator, "unicycle": Unicycle}


def _filter(kind: str, n: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    side = (n / 3.0 * 3.14159 * 0.5 ** 2) ** 0.5  # about three neighbours within 0.5
    pos = torch.rand(1, n, 2, generator=g, dtype=F64) * side
    x0 = pos if kind == "single_integrator" else torch.cat([pos, torch.rand(1, n, 1, generator=g, dtype=F64) * 6.28], -1)
    goals = torch.rand(n, 2, generator=g, dtype=F64) * side
    w = torch.exp(torch.rand(n, generator=g, dtype=F64) * 7.0)
    net = Network(KINDS[kind](), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(goals))
    filt = HamiltonFilter(net, weights=w, dt=0.01, bounds=InputBounds("norm", radius=0.5), bounds_on="input",
                          rule=RuleOptions(team="global"))
    return filt, x0


def _timed(fn):
    c0, w0 = time.process_time(), time.perf_counter()
    fn()
    return 1e3 * (time.process_time() - c0), 1e3 * (time.perf_counter() - w0)


def bench(kind: str, n: int, reps: int) -> dict:
    filt, x = _filter(kind, n)
    u_prev = torch.zeros(1, n, filt.net.m, dtype=F64)
    rk4 = INTEGRATORS["rk4"]
    for k in range(5):
        s = take_step(filt, x, u_prev, k, k * filt.dt, integrate=rk4)
        x, u_prev = s.x_new, s.out.u
    s = take_step(filt, x, u_prev, 5, 5 * filt.dt, integrate=rk4)
    args = (s.out, s.parts, s.lhs, s.feasible, s.fallback, s.sigma1, s.sigma2, undirected(s.out.terms.edges))
    kw = dict(bounds=filt.bounds, exact=True, on_command=False)
    a, b = monitor_step(*args, reuse_team=True, **kw), monitor_step(*args, reuse_team=False, **kw)
    same = all(torch.equal(a[f], b[f]) for f in MONITOR_FIELDS)
    before, after, step = [], [], []
    for _ in range(reps):
        before.append(_timed(lambda: monitor_step(*args, reuse_team=False, **kw)))
        after.append(_timed(lambda: monitor_step(*args, reuse_team=True, **kw)))
        step.append(_timed(lambda: take_step(filt, x, u_prev, 5, 5 * filt.dt, integrate=rk4)))
    med = {name: [statistics.median(t[i] for t in v) for i in (0, 1)] for name, v in
           (("before", before), ("after", after), ("step", step))}
    return dict(kind=kind, n=n, same=same, indefinite=int(s.out.team.indefinite.sum()),
                deficit=int(a["deficit_agents"].sum()), **med)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 512, 2048])
    ap.add_argument("--kinds", nargs="+", default=list(KINDS), choices=list(KINDS))
    ap.add_argument("--reps", type=int, default=15)
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(f"# commit {head}, torch threads {torch.get_num_threads()}, load {os.getloadavg()[0]:.2f}")
    print("| agents | n | indefinite | deficit | same fields | monitor before CPU (wall) | after CPU (wall) "
          "| saved CPU | step CPU | % step |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for kind in args.kinds:
        for n in args.sizes:
            r = bench(kind, n, args.reps)
            saved = r["before"][0] - r["after"][0]
            pct = 100 * saved / (r["step"][0] + r["before"][0])
            print(f"| {kind} | {n} | {r['indefinite']} | {r['deficit']} | {r['same']} | {r['before'][0]:.2f} ({r['before'][1]:.2f}) "
                  f"| {r['after'][0]:.2f} ({r['after'][1]:.2f}) | {saved:.2f} | {r['step'][0]:.1f} | {pct:.1f} |")
    print(f"# load at the end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
