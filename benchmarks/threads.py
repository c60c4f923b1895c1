"""What torch's thread count does to each path: the exact QP solver, the qpth solver, the Lie terms, the whole step.

Run:  .venv/bin/python benchmarks/threads.py [--threads 1 2] [--sizes 8 64 512 4096 32768 100000]
      [--qpth-max 512] [--general-max 100000] [--repeat 3]

Single integrators spread uniformly at about 3 neighbours each, ``Repulsion(0.1, 0.5)``, the
paper's rule, norm bound 1. For each team size ``n`` and each thread count (set with
``torch.set_num_threads`` in the same process, interleaved, so one run compares them):
milliseconds per call (median of ``--repeat``) of ``qp.solve(..., solver="exact")`` and
``solver="qpth"`` on the step's rule rows (``H = I``: the exact solver's closed form), of
``qp.solve`` on the rows of the same team made of the README's state-dependent agent
``SlowInTheMud`` (``general``: a non-scalar ``H``, the exact solver's interior point), of
``lie_terms`` alone (``terms``, single integrators) and of one whole step (filter + Euler).
Prints a markdown table, with the commit and the load average.
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, SingleIntegrator
from netalt.integrators import INTEGRATORS
from netalt.qp import solve
from netalt.terms import lie_terms

from general import SlowInTheMud, commit, load_average  # benchmarks/general.py

PATHS = ("exact", "general", "qpth", "terms", "step")


def team(n: int, seed: int = 0, agent=None):
    g = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 3.0)  # ~3 neighbours within 0.5 on average
    x0 = torch.rand(n, 2, generator=g, dtype=torch.float64) * side
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * side
    net = Network(agent or SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(goals))
    filt = HamiltonFilter(net, weights=torch.ones(n, dtype=torch.float64), dt=0.01, bounds=InputBounds("norm", radius=1.0))
    return filt, x0.unsqueeze(0)


def median_ms(fn, repeat: int) -> float:
    fn()  # warm-up
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(ts)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, nargs="*", default=[1, 2])
    ap.add_argument("--sizes", type=int, nargs="*", default=[8, 64, 512, 4096, 32768, 100000])
    ap.add_argument("--qpth-max", type=int, default=512, help="largest n for the qpth path (it is slow)")
    ap.add_argument("--general-max", type=int, default=100000, help="largest n for the general path")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    before = torch.get_num_threads()
    print(f"netalt {commit()}, torch {torch.__version__}, default threads {before}, load average {load_average()}; "
          f"median of {a.repeat} calls, ms")
    cols = [f"{path} t={k}" for path in PATHS for k in a.threads]
    print("| n | " + " | ".join(cols) + " | best threads (" + " / ".join(PATHS) + ") |")
    print("|---" * (len(cols) + 2) + "|")
    for n in a.sizes:
        res = measure(n, a)
        torch.set_num_threads(before)
        best = [min(a.threads, key=lambda k: res[path, k]) if not math.isnan(res[path, a.threads[0]]) else "-"
                for path in PATHS]
        cells = " | ".join("-" if math.isnan(res[path, k]) else f"{res[path, k]:.1f}" for path in PATHS for k in a.threads)
        print(f"| {n} | {cells} | {' / '.join(map(str, best))} |", flush=True)
    print(f"load average at the end: {load_average()}")


def _rows(filt, x):
    n = x.shape[1]
    out = filt(x, torch.zeros(1, n, 2, dtype=torch.float64))
    r = out.rows
    return (r.H.reshape(n, 2, 2), r.p.reshape(n, 2), r.s.reshape(n), out.u_nom.reshape(n, 2))


def measure(n: int, a) -> dict:
    """``{(path, threads): ms}`` for one team size, the thread counts interleaved path by path."""
    filt, x = team(n)
    mud = team(n, agent=SlowInTheMud())[0] if n <= a.general_max else None
    u_prev = torch.zeros(1, n, 2, dtype=torch.float64)
    args, margs = _rows(filt, x), (_rows(mud, x) if mud is not None else None)
    edges = filt.net.edges(x)
    euler = INTEGRATORS["euler"]
    calls = {
        "exact": lambda: solve(*args, bounds=filt.bounds, solver="exact"),
        "general": lambda: solve(*margs, bounds=mud.bounds, solver="exact"),
        "qpth": lambda: solve(*args, bounds=filt.bounds, solver="qpth"),
        "terms": lambda: lie_terms(filt.net, x, edges=edges),
        "step": lambda: euler(filt.net, x, filt(x, u_prev).u, filt.dt),
    }
    res = {}
    for path in PATHS:
        for k in a.threads:
            torch.set_num_threads(k)
            skip = (path == "qpth" and n > a.qpth_max) or (path == "general" and n > a.general_max)
            res[path, k] = math.nan if skip else median_ms(calls[path], a.repeat)
    return res


if __name__ == "__main__":
    main()
