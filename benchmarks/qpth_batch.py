"""The qpth layer's batch on unicycles (indefinite H): qpth calls per step and SQP batch size.

Run:  OMP_NUM_THREADS=1 .venv/bin/python benchmarks/qpth_batch.py [--sizes 8 32] [--steps 10]

``n`` unicycles from random starts (a fixed generator per ``n``) towards the mirror of their
starts, ``Repulsion(0.1, 0.8)``, weights 1..3, ``|u| <= 1``, ``solver="qpth"``, Euler steps of
``dt = 0.05`` on the filter's command. Per step: ``QPResult.qpth_calls``, the agents in the
SQP's batch (``info["qpth_batch"]``; every agent on trees before it existed), the agents the
exact indefinite solve answers (``solver == 0``), the certified qpth answers, and the run's
process CPU time (``time.process_time``; the wall clock is unreliable on a shared machine). To
compare two trees, run it with ``PYTHONPATH`` pointing at each, interleaved; the header names
the tree and the 1-minute load average.
"""
from __future__ import annotations

import argparse
import os
import time

import torch

import netalt
from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, Unicycle

F64 = torch.float64


def run(n: int, steps: int) -> dict:
    """One run of ``steps`` filter steps of ``n`` unicycles; the per-step averages."""
    g = torch.Generator().manual_seed(n)
    x = torch.cat([torch.rand(1, n, 2, generator=g, dtype=F64) * 4 - 2, torch.rand(1, n, 1, generator=g, dtype=F64) * 6], -1)
    net = Network(Unicycle(), n=n, couplings=[Repulsion(gamma=0.1, delta=0.8)], certificate=QuadraticGoal(-x[0, :, :2]))
    filt = HamiltonFilter(net, weights=torch.linspace(1, 3, n, dtype=F64), dt=0.05, solver="qpth",
                          bounds=InputBounds("norm", radius=1.0))
    u = torch.zeros(1, n, 2, dtype=F64)
    tot = dict(calls=0, batch=0, exact=0, own=0)
    c0 = time.process_time()
    for _ in range(steps):
        out = filt(x, u)
        q = out.qp
        tot["calls"] += q.qpth_calls
        tot["batch"] += q.info.get("qpth_batch", q.u.shape[0])
        tot["exact"] += int((q.solver == 0).sum())
        tot["own"] += int(((q.solver == 1) & (q.fallback == 0)).sum())
        u = out.u
        x = x + 0.05 * net.xdot(x, out.command)
    res = {k: v / steps for k, v in tot.items()}
    res["cpu_s"] = time.process_time() - c0
    return res


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[8, 32])
    ap.add_argument("--steps", type=int, default=10)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"netalt from {os.path.dirname(netalt.__file__)}, load {os.getloadavg()[0]:.1f}")
    print("| n | qpth calls / step | SQP batch / step | exact indefinite / step | certified qpth / step | CPU s |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in args.sizes:
        r = run(n, args.steps)
        print(f"| {n} | {r['calls']:.2f} | {r['batch']:.1f} | {r['exact']:.1f} | {r['own']:.1f} | {r['cpu_s']:.2f} |")


if __name__ == "__main__":
    main()
