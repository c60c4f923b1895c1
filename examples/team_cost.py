"""Cost of the team rule's pieces: the capability of non-scalar rules (unicycles) and a step.

Prints ms per call of ``netalt.team.capability`` on the rule rows of 6 scenes x 6 crossing
unicycles (what the monitor evaluates on every step), and ms per step of ``swap8-weighted`` with
the paper's filter and with the team rule (``--steps`` steps each, one process, one thread).
To compare with another version of netalt, run it again with that version first on
``PYTHONPATH`` (the capability part only needs ``netalt.team.capability``).

    python examples/team_cost.py [--steps 1000] [--no-swap]
"""
from __future__ import annotations

import argparse
import math
import os
import time

import torch

import netalt
from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, Unicycle
from netalt.team import capability


def capability_ms(repeats: int = 10) -> tuple[float, float]:
    g = torch.Generator().manual_seed(0)
    B, n = 6, 6
    ang = torch.rand(B, n, generator=g, dtype=torch.float64) * 2 * math.pi
    rad = 0.6 + 0.6 * torch.rand(B, n, generator=g, dtype=torch.float64)
    x0 = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang), ang + math.pi], -1)
    net = Network(Unicycle(), n=n, couplings=[Repulsion(0.1, 0.5)], certificate=QuadraticGoal(-x0[..., :2]))
    f = HamiltonFilter(net, weights=torch.ones(B, n, dtype=torch.float64), dt=0.01, bounds=InputBounds("norm", radius=1.0))
    out = f(x0, 0.3 * torch.randn(B, n, 2, generator=g, dtype=torch.float64))
    capability(out.rows, out.u, bounds=f.bounds)  # warm-up
    t0 = time.perf_counter()
    for _ in range(repeats):
        m, _ = capability(out.rows, out.u, bounds=f.bounds)
    return 1e3 * (time.perf_counter() - t0) / repeats, float(m.sum())


def step_ms(team: str, steps: int) -> float:
    from netalt import simulate
    from netalt.scenarios import build, get_builtin

    spec = get_builtin("swap8-weighted")
    spec["rule"] = dict(spec.get("rule", {}), team=team)
    spec["steps"] = steps
    b = build(spec)
    t0 = time.perf_counter()
    simulate(b.filter, b.x0, steps=steps, integrator=b.integrator, record_edges=False)
    return 1e3 * (time.perf_counter() - t0) / steps


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--no-swap", action="store_true", help="only the capability timing")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    print(f"netalt from {os.path.dirname(netalt.__file__)}; load average {os.getloadavg()[0]:.1f}")
    ms, total = capability_ms()
    print(f"capability, 36 unicycle rows: {ms:.1f} ms per call (sum of m_i = {total:.6g})")
    if not args.no_swap:
        for team in ("off", "global"):
            print(f"swap8-weighted, rule.team={team!r}: {step_ms(team, args.steps):.1f} ms per step")


if __name__ == "__main__":
    main()
