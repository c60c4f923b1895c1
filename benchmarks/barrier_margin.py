#!/usr/bin/env python
"""Cost of the barrier rows' sampled-data margin (netalt/barriers/sampled.py): eight agents
swapping through the centre with ``PairwiseDistance(0.3, alpha1=5)``, 60 steps of 0.02 s.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/barrier_margin.py --repeat 2

Prints wall and CPU time (``time.process_time``) per team; run it in a worktree of the commit
before the margin and in one after, interleaved, on the same machine, to compare.
"""
from __future__ import annotations

import argparse
import math
import time

import torch

from netalt import HamiltonFilter, Network, QuadraticGoal, SingleIntegrator, Unicycle, simulate
from netalt.barriers import PairwiseDistance


def scene(agent, n: int = 8):
    """(filter, x0): ``n`` agents on the unit circle, each heading for the opposite point."""
    ang = torch.arange(n, dtype=torch.float64) * 2 * math.pi / n
    pos = torch.stack([ang.cos(), ang.sin()], -1)
    net = Network(agent, n=n, certificate=QuadraticGoal(-pos))
    filt = HamiltonFilter(net, weights=[1.0] * n, dt=0.02, barriers=[PairwiseDistance(0.3, alpha1=5.0)])
    if agent.state_dim == 2:
        return filt, pos
    head = ang + math.pi  # facing the centre, the look-ahead point where the circle is
    back = 0.1 * torch.stack([head.cos(), head.sin()], -1)
    return filt, torch.cat([pos - back, head.unsqueeze(-1)], -1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("| team | wall s | CPU s |")
    print("|---|---|---|")
    for _ in range(args.repeat):
        for name, agent in (("single integrators", SingleIntegrator()), ("unicycles", Unicycle(0.1))):
            filt, x0 = scene(agent)
            t0, c0 = time.perf_counter(), time.process_time()
            simulate(filt, x0, steps=60, progress=False)
            print(f"| {name} | {time.perf_counter() - t0:.2f} | {time.process_time() - c0:.2f} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
