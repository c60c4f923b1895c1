"""Per-step cost of the second-order CCLF terms: autograd (``lie_terms``) vs hand-derived.

For ``n`` single integrators with the paper's repulsion, uniformly random in a square box of
side ``L = sqrt(n pi delta^2 / 6)`` (about 6 neighbours per agent on average), time:

* ``edges``    -- the neighbour search ``net.edges(x)`` alone;
* ``autograd`` -- ``net.edges(x)`` + ``lie_terms(net, x, edges=...)`` (Repulsion's closed-form
  per-edge derivatives, ``Repulsion.pair_vjp``, the default);
* ``analytic`` -- ``net.edges(x)`` + ``analytic.repulsion_terms`` on the same edges;
* ``an_fast``  -- the same formulas hand-vectorized for speed (``benchmarks/_ref.py``: flat
  ``index_select`` gathers, 2-term dots written out): the honest reference, because
  ``netalt.analytic`` is written for clarity with two slow torch idioms (``x[b, i]`` gathers,
  ``.sum(-1)`` over 2 coordinates).

Both full columns include the edge search, so ``ratio = autograd / analytic`` is the ratio of
the whole per-step term computation.  ``ag_terms`` / ``an_terms`` time the terms alone on a
fixed edge list (``ratio_t``; ``ratio_f`` = ``ag_terms / an_fast``): the search is shared
code, so these are the ratios that measure ``terms.py``.  ``ag_plain`` is ``ag_terms`` with
``Repulsion(closed_form=False)`` (autograd differentiates the field itself: the plain
reference path), ``cf_gain = ag_plain / ag_terms``.  Each entry is the median process CPU
time (``time.process_time``, steadier than the wall clock on a shared machine) of ``--reps``
repetitions after two warm-up calls, with the columns interleaved rep by rep.  ``us/agent`` is ``ag_terms`` per agent (flat =
linear growth); ``rel.diff`` is the largest autograd/analytic difference over the term scale.

    python benchmarks/terms.py --sizes 64 512 4096 16384 --reps 7 [--profile 4096]
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import torch

from netalt import analytic
from netalt.agents import SingleIntegrator
from netalt.certificates import QuadraticGoal
from netalt.couplings import Repulsion
from netalt.network import Network
from netalt.terms import lie_terms

try:
    from _ref import repulsion_terms as fast_repulsion_terms  # benchmarks/_ref.py
except ImportError:  # run from elsewhere
    import os as _os
    import sys as _sys

    _sys.path.insert(0, _os.path.dirname(_os.path.abspath(__file__)))
    from _ref import repulsion_terms as fast_repulsion_terms

GAMMA, DELTA = 0.1, 0.5


def setup(n: int, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    L = math.sqrt(n * math.pi * DELTA**2 / 6)
    x = torch.rand(1, n, 2, generator=gen, dtype=torch.float64) * L
    goals = torch.rand(n, 2, generator=gen, dtype=torch.float64) * L
    net = Network(SingleIntegrator(2), n=n, couplings=[Repulsion(GAMMA, DELTA)], certificate=QuadraticGoal(goals))
    return net, x, goals, L


def plain_network(goals):
    """The same team with the field differentiated by autograd (no closed-form pair_vjp)."""
    return Network(SingleIntegrator(2), n=goals.shape[0], couplings=[Repulsion(GAMMA, DELTA, closed_form=False)],
                   certificate=QuadraticGoal(goals))


def interleaved_medians(fns: dict, reps: int) -> dict:
    """Median process CPU time of each callable; the reps are interleaved (a, b, c, a, b, c, ...)
    so that a load change on a shared machine hits every column alike."""
    for fn in fns.values():  # warm-up
        fn()
        fn()
    ts = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = time.process_time()
            fn()
            ts[k].append(time.process_time() - t0)
    return {k: statistics.median(v) for k, v in ts.items()}


def bench(n: int, reps: int) -> dict:
    net, x, goals, L = setup(n)
    plain = plain_network(goals)
    edges = net.edges(x)
    E = edges[0].num_edges
    fns = {
        "edges": lambda: net.edges(x),
        "ag_terms": lambda: lie_terms(net, x, edges=edges),
        "ag_plain": lambda: lie_terms(plain, x, edges=edges),
        "an_terms": lambda: analytic.repulsion_terms(x, goals, edges[0], GAMMA),
        "an_fast": lambda: fast_repulsion_terms(x, goals, edges[0], GAMMA),
        "autograd": lambda: lie_terms(net, x, edges=net.edges(x)),
        "analytic": lambda: analytic.repulsion_terms(x, goals, net.edges(x)[0], GAMMA),
    }
    # sanity: the two agree on this configuration (relative to the term magnitude)
    a, b, c, p = fns["ag_terms"](), fns["an_terms"](), fns["an_fast"](), fns["ag_plain"]()
    err = max(
        float((getattr(a, k) - getattr(r, k)).abs().max()) / max(1.0, float(getattr(r, k).abs().max()))
        for k in ("V", "LfV", "LgV", "Lf2V", "LgLfV", "LfLgV", "Lg2V", "cross_f", "cross_g") for r in (b, c, p)
    )
    out = interleaved_medians(fns, reps)
    out.update(n=n, L=L, nbrs=E / n, err=err)
    return out


def profile(n: int) -> None:
    from torch.profiler import ProfilerActivity, profile as tprofile

    net, x, _, _ = setup(n)
    edges = net.edges(x)
    for _ in range(2):
        lie_terms(net, x, edges=edges)
    with tprofile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(5):
            lie_terms(net, x, edges=edges)
    print(f"torch.profiler, 5 x lie_terms at n = {n} (edges fixed, search excluded):")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=20))


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="+", default=[64, 512, 4096, 16384])
    ap.add_argument("--reps", type=int, default=7)
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--profile", type=int, default=None, metavar="N", help="also print a torch.profiler table at n = N")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, float64 CPU; gamma={GAMMA}, delta={DELTA}")
    print("ms per step, median of interleaved reps. edges = neighbour search alone;")
    print("autograd / analytic = search + terms; *_terms = terms alone on the same fixed edges")
    cols = ["n", "nbrs", "edges", "autograd", "analytic", "ratio", "ag_terms", "an_terms", "ratio_t",
            "an_fast", "ratio_f", "ag_plain", "cf_gain", "us/agent", "rel.diff"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "|".join("---:" for _ in cols) + "|")
    for n in args.sizes:
        r = bench(n, args.reps)
        ms = {k: 1e3 * r[k] for k in ("edges", "autograd", "analytic", "ag_terms", "an_terms", "an_fast", "ag_plain")}
        vals = [f"{n}", f"{r['nbrs']:.2f}", f"{ms['edges']:.2f}", f"{ms['autograd']:.2f}", f"{ms['analytic']:.2f}",
                f"{r['autograd'] / r['analytic']:.2f}", f"{ms['ag_terms']:.2f}", f"{ms['an_terms']:.2f}",
                f"{r['ag_terms'] / r['an_terms']:.2f}", f"{ms['an_fast']:.2f}", f"{r['ag_terms'] / r['an_fast']:.2f}",
                f"{ms['ag_plain']:.2f}", f"{r['ag_plain'] / r['ag_terms']:.2f}",
                f"{1e3 * ms['ag_terms'] / n:.2f}", f"{r['err']:.1e}"]
        print("| " + " | ".join(vals) + " |")
    if args.profile:
        profile(args.profile)


if __name__ == "__main__":
    main()
