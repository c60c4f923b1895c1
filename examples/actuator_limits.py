"""Actuator limits on what the robot receives: ``bounds_on="command"`` vs ``"input"``.

A ring of unicycles swaps to antipodal goals through a repulsion coupling (induced: its
velocity is turned into a command ``u_N`` by ``Unicycle.velocity_to_input``), under the box
``|v| <= 0.5, |omega| <= 2``.  With ``bounds_on="input"`` (the paper's ``u_i in U_i``) the box
holds for the filtered ``u`` only and the robot receives ``u + u_N``, which leaves it; with
``bounds_on="command"`` (the default) the box holds for ``u + u_N``.  Writes
``actuator_limits.png`` (the total commands of every agent over time, both modes, and the
paths) and prints the table of docs/rule.md, "Actuator limits".

    python examples/actuator_limits.py --out docs/figures             # 12 unicycles, 300 steps
    python examples/actuator_limits.py --out /tmp/limits --quick      # CI: 4 unicycles, 12 steps
"""
from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np
import torch

from netalt import HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, Unicycle, simulate

LOWER, UPPER = [-0.5, -2.0], [0.5, 2.0]


def ring(n: int, radius: float, turn: float):
    """``n`` unicycles on a circle, headed ``turn`` rad off the centre, goals antipodal."""
    ang = torch.arange(n, dtype=torch.float64) * 2 * math.pi / n
    x0 = torch.stack([radius * torch.cos(ang), radius * torch.sin(ang), ang + math.pi + turn], -1)
    net = Network(Unicycle(0.1), n=n, couplings=[Repulsion(0.1, 0.5)],
                  certificate=QuadraticGoal(-x0[:, :2], sigma1=0.3, sigma2=0.3))
    return net, x0


def box_excess(a: np.ndarray) -> np.ndarray:
    """How far each command ``a: (..., 2)`` is outside the box (0 inside), ``(...)``."""
    lo, hi = np.asarray(LOWER), np.asarray(UPPER)
    return np.clip(np.maximum(lo - a, a - hi), 0.0, None).max(-1)


def run(n: int, radius: float, turn: float, steps: int) -> dict:
    net, x0 = ring(n, radius, turn)
    out = {}
    for on in ("input", "command"):
        filt = HamiltonFilter(net, weights=[1.0 + k for k in range(n)], dt=0.01,
                              bounds=InputBounds("box", lower=LOWER, upper=UPPER), bounds_on=on)
        t0 = time.perf_counter()
        traj = simulate(filt, x0, steps=steps)
        out[on] = (traj, time.perf_counter() - t0)
    return out


def table(runs: dict) -> str:
    lines = ["| bounds_on | u outside the box | u + u_N outside the box | max abs(v + v_N) | max abs(omega + omega_N) | seconds |",
             "| --- | --- | --- | --- | --- | --- |"]
    for on, (traj, sec) in runs.items():
        u, cmd = traj.u[:, 0], traj.command[:, 0]
        lines.append(f"| `{on}` | {100 * (box_excess(u) > 1e-9).mean():.1f} % | {100 * (box_excess(cmd) > 1e-9).mean():.1f} % "
                     f"| {np.abs(cmd[..., 0]).max():.3f} | {np.abs(cmd[..., 1]).max():.3f} | {sec:.1f} |")
    return "\n".join(lines)


def figure(runs: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(13, 6.5), gridspec_kw={"width_ratios": [1.4, 1.4, 1]})
    for row, (on, (traj, _)) in enumerate(runs.items()):
        t, cmd = traj.t[:-1], traj.command[:, 0]
        for k, (name, lim) in enumerate((("v + v_N", UPPER[0]), ("omega + omega_N", UPPER[1]))):
            a = ax[row, k]
            a.plot(t, cmd[..., k], lw=0.8)
            a.axhline(lim, color="k", ls="--", lw=1)
            a.axhline(-lim, color="k", ls="--", lw=1)
            a.set_title(f'bounds_on="{on}": {name}', fontsize=10)
            a.set_xlabel("t [s]")
        x = traj.x[:, 0]  # the look-ahead points, where the goals are
        y = np.stack([x[..., 0] + 0.1 * np.cos(x[..., 2]), x[..., 1] + 0.1 * np.sin(x[..., 2])], -1)
        a = ax[row, 2]
        a.plot(y[..., 0], y[..., 1], lw=0.8)
        a.plot(traj.goals[0, :, 0], traj.goals[0, :, 1], "k*", ms=5)
        a.set_aspect("equal")
        a.set_title(f'paths ("{on}")', fontsize=10)
    fig.suptitle("Total command u + u_N of every unicycle; dashed: the box |v| <= 0.5, |omega| <= 2")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=".", help="folder for actuator_limits.png")
    ap.add_argument("--quick", action="store_true", help="4 unicycles, 12 steps (CI)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    runs = run(4, 0.3, 0.6, 12) if args.quick else run(12, 1.0, 0.0, 300)
    print(table(runs))
    path = os.path.join(args.out, "actuator_limits.png")
    figure(runs, path)
    print("wrote", path)


if __name__ == "__main__":
    main()
