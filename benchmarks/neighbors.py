"""Benchmark radius_edges: grid vs dense vs scipy cKDTree (prints a table; not a test).

Uniform random agents in a 2-D box of side ``L = sqrt(n * pi * r**2 / 6)``, i.e. about
6 neighbours per agent within ``r = 1``.  Times are the median of a few runs, in ms.
``radius_edges`` returns both directions, sorted by (batch, dst, src); cKDTree's
``query_pairs`` returns each unordered pair once, unsorted (reported as ``2 * pairs``).

Run: ``python benchmarks/neighbors.py [--repeat 3] [--threads 1] [--sizes 100 1000 ...]``.
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch
from scipy.spatial import cKDTree

from netalt.neighbors import radius_edges


def timed(fn, repeat):
    out, times = None, []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return out, 1e3 * statistics.median(times)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0: torch default)")
    ap.add_argument("--sizes", type=int, nargs="*", default=[100, 1_000, 10_000, 100_000])
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    r = 1.0
    g = torch.Generator().manual_seed(0)
    print(f"torch {torch.__version__}, threads={torch.get_num_threads()}, r={r}, 2-D uniform, median of {args.repeat}")
    head = f"{'n':>8} {'edges':>9} {'nbrs/agent':>10} {'grid ms':>10} {'dense ms':>10} {'cKDTree ms':>11}"
    print(head)
    print("-" * len(head))
    for n in args.sizes:
        side = math.sqrt(n * math.pi * r * r / 6)
        y = torch.rand(1, n, 2, generator=g, dtype=torch.float64) * side
        grid, t_grid = timed(lambda: radius_edges(y, r, method="grid"), args.repeat)
        if n <= 10_000:
            dense, t_dense = timed(lambda: radius_edges(y, r, method="dense"), args.repeat)
            assert torch.equal(dense.src, grid.src) and torch.equal(dense.dst, grid.dst)
            s_dense = f"{t_dense:10.1f}"
        else:
            s_dense = f"{'-':>10}"
        yn = y[0].numpy()
        pairs, t_kd = timed(lambda: cKDTree(yn).query_pairs(r, output_type="ndarray"), args.repeat)
        assert 2 * len(pairs) == grid.num_edges, (2 * len(pairs), grid.num_edges)
        print(f"{n:>8} {grid.num_edges:>9} {grid.num_edges / n:>10.2f} {t_grid:10.1f} {s_dense} {t_kd:11.1f}")


if __name__ == "__main__":
    main()
