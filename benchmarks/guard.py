"""What the rk4 guard costs: guarded and plain classical RK4 steps from random starts.

Run:  .venv/bin/python benchmarks/guard.py [--kinds single_integrator double_integrator unicycle]
      [--sizes 512] [--steps 5] [--seed 0] [--threads 1] [--reference 2000]

The teams of ``benchmarks/general.py`` (``n`` agents spread uniformly at about three neighbours
each, ``Repulsion(0.1, 0.5)``, random goals, the paper's rule, no bounds, ``dt = 0.01``): uniform
starts put a few pairs very close, where the classical step's four stage slopes disagree and
``netalt.integrators.rk4`` redoes those agents and their neighbours by error-controlled
substeps. Along one trajectory (the filter's input at each state, then the guarded step), each
step is timed twice on the same state and input: ``rk4`` as the library takes it (``guarded``)
and the classical step alone (four ``xdot`` evaluations, ``classical``), in process CPU time
(``time.process_time``; the wall clock is unreliable on a shared machine). ``redone`` is the
number of agents the guard redid, ``field calls`` the evaluations of its field (Dormand-Prince
stages, the first trial's probe, implicit substeps' slopes and Jacobians), ``max |dx|`` the
largest difference between the guarded and the classical result. With ``--reference N``, each
guarded step is also compared with ``N`` classical RK4 substeps of the same problem (the redone
agents follow the field, the others their classical step's velocity; no Dormand-Prince code):
``ref err / tol`` is the largest difference over the redone agents' entries in units of the
guard's tolerance ``GUARD_RTOL * min(1 + |x|, gap / |dy/dx|)`` at the step's start. The header names the commit and the 1-minute load average.
To compare two trees, run this script with ``PYTHONPATH`` pointing at each (it reads
``netalt`` from there and the teams from ``benchmarks/general.py`` beside it).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))  # benchmarks/general.py

import netalt  # noqa: E402
from netalt import integrators  # noqa: E402
from netalt.integrators import rk4  # noqa: E402

from general import team  # noqa: E402


class _Count:
    """Counts the guard's field evaluations and the agents it redoes (wraps ``_Field``)."""

    def __init__(self):
        self.calls, self.redone = 0, 0
        self._call, self._init = integrators._Field.__call__, integrators._Field.__init__
        counter = self

        def call(field, x):
            counter.calls += 1
            return counter._call(field, x)

        def init(field, net, u, active=None, *args, **kwargs):
            counter.redone += 0 if active is None else int(active.sum())
            counter._init(field, net, u, active, *args, **kwargs)

        integrators._Field.__call__, integrators._Field.__init__ = call, init

    def reset(self):
        self.calls, self.redone = 0, 0


def classical(net, x, u, dt):
    """The plain classical RK4 step (no guard)."""
    k1 = net.xdot(x, u)
    k2 = net.xdot(x + 0.5 * dt * k1, u)
    k3 = net.xdot(x + 0.5 * dt * k2, u)
    k4 = net.xdot(x + dt * k3, u)
    return x + (dt / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)


def reference_error(net, x, u, dt, xg, substeps: int) -> float:
    """Largest difference of the guarded step ``xg`` from ``substeps`` classical RK4 substeps of
    the guard's problem, over the redone agents' entries, in units of the guard's tolerance
    (NaN when the guard did not act)."""
    edges = net.edges(x)
    ks = [net.xdot(x, u, edges)]
    for c in (0.5, 0.5, 1.0):
        ks.append(net.xdot(x + c * dt * ks[-1], u))
    bad = integrators._troubled(net, ks, x, dt, edges)
    if bad is None:
        return float("nan")
    active = integrators._with_neighbours(net, bad, edges)
    vel = (classical(net, x, u, dt) - x) / dt

    def field(z):
        return torch.where(active.unsqueeze(-1), net.xdot(z, u), vel)

    h, z = dt / substeps, x
    for _ in range(substeps):
        k1 = field(z)
        k2 = field(z + 0.5 * h * k1)
        k3 = field(z + 0.5 * h * k2)
        k4 = field(z + h * k3)
        z = z + (h / 6.0) * (k1 + 2 * k2 + 2 * k3 + k4)
    tol = integrators.GUARD_RTOL * integrators._Field(net, u, active, vel, None).scale(x)
    return float(((xg - z).abs() / tol)[active].amax())


def run(kind: str, n: int, steps: int, seed: int, count: _Count, reference: int = 0) -> list[dict]:
    filt, x0 = team(kind, n, seed=seed)
    net, dt = filt.net, filt.dt
    x = x0.unsqueeze(0).clone()
    u = torch.zeros(1, n, net.m, dtype=x.dtype)
    rows = []
    for k in range(steps):
        u = filt(x, u).u
        c0 = time.process_time()
        xc = classical(net, x, u, dt)
        t_classical = time.process_time() - c0
        count.reset()
        c0 = time.process_time()
        xg = rk4(net, x, u, dt)
        t_guarded = time.process_time() - c0
        rows.append(dict(step=k, guarded=1e3 * t_guarded, classical=1e3 * t_classical, redone=count.redone,
                         calls=count.calls, dx=float((xg - xc).abs().max()),
                         ref=reference_error(net, x, u, dt, xg, reference) if reference else float("nan")))
        x = xg
    return rows


def _commit() -> str:
    root = os.path.dirname(os.path.dirname(os.path.abspath(netalt.__file__)))
    try:
        return subprocess.run(["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--kinds", nargs="+", default=["single_integrator", "double_integrator", "unicycle"])
    ap.add_argument("--sizes", nargs="+", type=int, default=[512])
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--reference", type=int, default=0, metavar="N",
                    help="compare each guarded step with N classical RK4 substeps (0: off)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    count = _Count()
    print(f"netalt at {_commit()}, torch {torch.__version__}, {args.threads} threads, "
          f"load average {os.getloadavg()[0]:.1f}; CPU ms per rk4 step")
    print()
    print("| kind | n | step | guarded CPU ms | classical CPU ms | redone | field calls | max abs(dx) | ref err / tol |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for kind in args.kinds:
        for n in args.sizes:
            rows = run(kind, n, args.steps, args.seed, count, args.reference)
            for r in rows:
                print(f"| {kind} | {n} | {r['step']} | {r['guarded']:.1f} | {r['classical']:.1f} | {r['redone']} "
                      f"| {r['calls']} | {r['dx']:.1e} | {r['ref']:.3g} |")
            tg, tc = sum(r["guarded"] for r in rows), sum(r["classical"] for r in rows)
            refs = [r["ref"] for r in rows if r["ref"] == r["ref"]]
            print(f"| {kind} | {n} | all {len(rows)} | **{tg:.0f}** | {tc:.0f} | | "
                  f"{sum(r['calls'] for r in rows)} | | {max(refs) if refs else float('nan'):.3g} |")
    print()
    print(f"load average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
