"""Any dynamics at the single integrators' speed? One step for four agent types at three team sizes.

Run:  .venv/bin/python benchmarks/general.py [--sizes 8 512 4096] [--threads 1] [--steps 5]
      [--readme]

Teams of ``n`` agents spread uniformly at about three neighbours each (``Repulsion(0.1, 0.5)``),
random goals, the paper's rule (default ``RuleOptions``), the default solver ``auto``, no
bounds, RK4, ``dt = 0.01``: single integrators, unicycles (``QuadraticGoal`` on the look-ahead
point), double integrators (``LookaheadGoal``) and the README's state-dependent agent
``SlowInTheMud`` (``x' = (1 + 0.5 sin x_0) u``). For each: milliseconds per ``simulate`` step
(median over ``--steps`` steps of one run, after one warm-up step; every recorder on), the solver that answered (agent-step
counts), batched qpth calls and most interior-point iterations per step, and the ratio to the
single-integrator step at the same ``n`` (all with ``--threads`` torch threads, in one process).
``--readme`` also times the README's "Your own dynamics" block as written (default threads, a
fresh interpreter).
"""
from __future__ import annotations

import argparse
import math
import re
import statistics
import subprocess
import sys
import time
from pathlib import Path

import torch

from netalt import (Agent, DoubleIntegrator, HamiltonFilter, LookaheadGoal, Network, QuadraticGoal, Repulsion,
                    SingleIntegrator, Unicycle, simulate)
from netalt.qp.types import SOLVER_NAMES
from netalt.recorders import Recorder

ROOT = Path(__file__).resolve().parent.parent


class SlowInTheMud(Agent):
    """The README's agent: ``x' = (1 + 0.5 sin x_0) u``, a planar integrator whose gain depends on the state."""

    state_dim = input_dim = output_dim = 2

    def f(self, x):
        return torch.zeros_like(x)

    def g(self, x):
        gain = 1.0 + 0.5 * torch.sin(x[:, 0])
        return gain[:, None, None] * torch.eye(2, dtype=x.dtype).expand(x.shape[0], 2, 2)


def team(kind: str, n: int, seed: int = 0):
    """``(filter, x0)`` for ``n`` agents of ``kind`` at about three neighbours each."""
    g = torch.Generator().manual_seed(seed)
    side = math.sqrt(n * math.pi * 0.5**2 / 3.0)
    pos = torch.rand(n, 2, generator=g, dtype=torch.float64) * side
    goals = torch.rand(n, 2, generator=g, dtype=torch.float64) * side
    if kind == "unicycle":
        agent, cert = Unicycle(0.1), QuadraticGoal(goals)
        x0 = torch.cat([pos, 2 * math.pi * torch.rand(n, 1, generator=g, dtype=torch.float64)], -1)
    elif kind == "double_integrator":
        agent, cert = DoubleIntegrator(), LookaheadGoal(goals, tau=0.5)
        x0 = torch.cat([pos, torch.zeros(n, 2, dtype=torch.float64)], -1)
    else:
        agent = SingleIntegrator() if kind == "single_integrator" else SlowInTheMud()
        cert, x0 = QuadraticGoal(goals), pos
    net = Network(agent, n=n, couplings=[Repulsion(0.1, 0.5)], certificate=cert)
    return HamiltonFilter(net, weights=torch.ones(n, dtype=torch.float64), dt=0.01), x0


class StepClock(Recorder):
    """Wall time of every step (between consecutive recorder calls) and the QP statistics."""

    def __init__(self):
        self.t, self.calls, self.iters = [], [], []

    def start(self, run):
        self.t.append(time.perf_counter())

    def step(self, k, s):
        self.t.append(time.perf_counter())
        self.calls.append(s.out.qp.qpth_calls)
        self.iters.append(s.out.qp.iterations)


def measure(kind: str, n: int, steps: int) -> dict:
    filt, x0 = team(kind, n)
    clock = StepClock()
    traj = simulate(filt, x0, steps=steps + 1, record_edges=False, progress=False, recorders=[clock])
    dts = [b - a for a, b in zip(clock.t[:-1], clock.t[1:])][1:]  # the first step warms caches up
    solver = {name: int((traj.steps["solver"][1:] == code).sum()) for code, name in SOLVER_NAMES.items()}
    return {"ms": 1e3 * statistics.median(dts), "solver": solver, "qpth_calls": max(clock.calls[1:]),
            "iters": max(clock.iters[1:]), "cut": bool(traj.cut)}


def readme_block_seconds() -> float:
    """Wall time of the README's "Your own dynamics" block in a fresh interpreter, default threads."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    section = text[text.index("## Your own dynamics"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    wrapped = "import time\n_t0 = time.perf_counter()\n" + code + "\nprint('SECONDS', time.perf_counter() - _t0)\n"
    r = subprocess.run([sys.executable, "-c", wrapped], capture_output=True, text=True, cwd=ROOT, check=True)
    return float(r.stdout.split("SECONDS")[-1])


KINDS = ("single_integrator", "unicycle", "double_integrator", "slow_in_the_mud")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", type=int, nargs="*", default=[8, 512, 4096])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, default=5)
    ap.add_argument("--readme", action="store_true", help="also time the README's custom-dynamics block")
    a = ap.parse_args(argv)
    default_threads = torch.get_num_threads()
    torch.set_num_threads(a.threads)
    print(f"torch {torch.__version__}, {a.threads} thread(s); median ms per simulate step over {a.steps} steps (RK4, dt 0.01)")
    print("| agents | n | ms / step | solver (agent-steps) | qpth calls / step | IP iterations (max) | ratio to single integrators |")
    print("|---|---|---|---|---|---|---|")
    for n in a.sizes:
        base = None
        for kind in KINDS:
            r = measure(kind, n, a.steps)
            base = r["ms"] if kind == "single_integrator" else base
            used = ", ".join(f"{k} {v}" for k, v in r["solver"].items() if v)
            print(f"| {kind} | {n} | {r['ms']:.1f} | {used} | {r['qpth_calls']} | {r['iters']} | {r['ms'] / base:.2f} |"
                  + (" (run cut)" if r["cut"] else ""), flush=True)
    torch.set_num_threads(default_threads)
    if a.readme:
        print(f"README custom block: {readme_block_seconds():.2f} s (fresh interpreter, torch's default threads)")


if __name__ == "__main__":
    main()
