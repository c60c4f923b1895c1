"""Why benchmarks/general.py's 4096-unicycle run is cut: the convexified rule, not the monitor.

Run:  .venv/bin/python benchmarks/unicycle_cut.py [--n 4096] [--steps 12] [--far 50]

The unicycle team of ``benchmarks/general.py`` (``n`` unicycles, look-ahead 0.1, random
headings, ``QuadraticGoal``, ``Repulsion(0.1, 0.5)``, no bounds, RK4, ``dt = 0.01``) is run
twice from the same start, without the recorders:

* ``filter``: the inputs of ``HamiltonFilter`` as they are (the solver answers the rule with
  an indefinite ``H`` replaced by its PSD part, docs/solvers.md);
* ``original rule``: the same, except that every agent whose filtered input lies more than
  ``--far`` from its nominal input gets instead the minimiser of ``|u - u_nom|^2`` subject to
  the rule *as it is* (indefinite ``H``), found by SciPy's SLSQP from nine starts (an agent is
  kept as it is where no start ends feasible).

Per step: how many agents were far (and replaced), the largest ``|u|`` and ``|u - u_nom|``,
and the largest one-step move of an output, against the health monitor's limit ``L_x`` (one
scenario extent, :class:`netalt.health.RunHealth`).
"""
from __future__ import annotations

import argparse

import numpy as np
import torch
from scipy.optimize import minimize

from general import team  # benchmarks/general.py
from netalt.integrators import rk4

STARTS = [(0, 0), (30, 30), (30, -30), (-30, 30), (-30, -30), (100, 0), (0, 100), (-100, 0), (0, -100)]


def original_rule_minimiser(H, p, s, u_nom):
    """Closest ``u`` to ``u_nom`` with ``u^T H u + p.u + s <= 0`` (``H`` as it is), or None."""
    best = None
    for d in STARTS:
        r = minimize(lambda v: ((v - u_nom) ** 2).sum(), u_nom + np.array(d, float), jac=lambda v: 2 * (v - u_nom),
                     constraints=[{"type": "ineq", "fun": lambda v: -(v @ H @ v + p @ v + s),
                                   "jac": lambda v: -(2 * H @ v + p)}],
                     method="SLSQP", options={"ftol": 1e-14, "maxiter": 500})
        ok = r.x @ H @ r.x + p @ r.x + s <= 1e-7 * max(1.0, abs(s))
        if ok and (best is None or r.fun < best.fun):
            best = r
    return None if best is None else best.x


def run(n: int, steps: int, far: float, replace: bool) -> None:
    filt, x0 = team("unicycle", n)
    net = filt.net
    lx = 1 + max(float(x0.abs().max()), float(net.certificate.goals.abs().max()))
    x, up = x0.unsqueeze(0), torch.zeros(1, n, 2, dtype=torch.float64)
    for k in range(steps):
        out = filt(x, up, filt.dt * k)
        u = out.u.clone()
        is_far = ((u - out.u_nom).norm(dim=-1) > far)[0]
        done = 0
        for i in (is_far.nonzero().flatten().tolist() if replace else []):
            r = out.rows
            v = original_rule_minimiser(r.H[0, i].numpy(), r.p[0, i].numpy(), float(r.s[0, i]), out.u_nom[0, i].numpy())
            if v is not None:
                u[0, i], done = torch.as_tensor(v), done + 1
        x_new = net.wrap_state(rk4(net, x, u, filt.dt))
        dy = float((net.output(x_new) - net.output(x)).abs().max())
        print(f"| {'original rule' if replace else 'filter'} | {k} | {int(is_far.sum())} | {done} | {float(u.abs().max()):.1f} "
              f"| {float((u - out.u_nom).norm(dim=-1).max()):.1f} | {dy:.3f} | {lx:.1f} |", flush=True)
        x, up = x_new, u


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--far", type=float, default=50.0)
    a = ap.parse_args(argv)
    torch.set_num_threads(1)
    print("| inputs | step | far agents | replaced | max abs(u) | max norm(u - u_nom) | one-step output move | limit L_x |")
    print("|---|---|---|---|---|---|---|---|")
    for replace in (False, True):
        run(a.n, a.steps, a.far, replace)


if __name__ == "__main__":
    main()
