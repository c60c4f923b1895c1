"""The altruism map: how importance and geometry decide who yields.

    python examples/altruism_map.py --out results/map [--quick] [--scheduler local]

Two-agent swap: a grid over the importance ratio ``w_red / w_blue`` and the lateral offset,
several jittered seeds per cell, all run as batched sweeps (one tensor program per batch).
Eight-agent swap: a grid over ``w_blue`` and ``w_orange``. Heat maps of detour, arrival time
and deadlock rate are written as PNGs and the tables as CSV.
"""
from __future__ import annotations

import argparse
import math
import os
import time

import numpy as np

from netalt.plots import pyplot
from netalt.scenarios import apply_overrides, get_builtin
from netalt.sweep import sweep, write_rows


def heat(ax, Z, xs, ys, title, xlabel, ylabel, fmt="{:.2f}"):
    im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis")
    ax.set_xticks(range(len(xs)), [f"{x:g}" for x in xs])
    ax.set_yticks(range(len(ys)), [f"{y:g}" for y in ys])
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    for i in range(Z.shape[0]):
        for j in range(Z.shape[1]):
            if np.isfinite(Z[i, j]):
                ax.text(j, i, fmt.format(Z[i, j]), ha="center", va="center", color="w", fontsize=7)
    return im


def grid_mean(rows, xkey, ykey, xs, ys, field):
    Z = np.full((len(ys), len(xs)), np.nan)
    for i, y in enumerate(ys):
        for j, x in enumerate(xs):
            vals = [float(r[field]) for r in rows if r[xkey] == x and r[ykey] == y]
            vals = [v for v in vals if not math.isnan(v)]
            if vals:
                Z[i, j] = np.mean(vals)
    return Z


def two_agent(out, quick, scheduler):
    ratios = [0.1, 1.0, 10.0] if quick else [0.01, 0.1, 1.0, 10.0, 100.0]
    offsets = [0.0, 0.05, 0.2] if quick else [0.0, 0.01, 0.02, 0.05, 0.1, 0.2]
    seeds = [0, 1] if quick else [0, 1, 2, 3]
    base = apply_overrides(get_builtin("swap2-weighted"), ["steps=300" if quick else "steps=600", "agents.jitter=0.002"])
    grid = {"agents.weights.1": ratios, "agents.initial.1.1,agents.goals.1.1": offsets}
    t = time.perf_counter()
    rows = sweep(base, grid, seeds=seeds, scheduler=scheduler, progress=False)
    took = time.perf_counter() - t
    write_rows(rows, os.path.join(out, "swap2_map.csv"))
    xk, yk = "agents.weights.1", "agents.initial.1.1,agents.goals.1.1"
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(19, 4))
    heat(axes[0], grid_mean(rows, xk, yk, ratios, offsets, "detour_0"), ratios, offsets, "blue's detour", "w_red / w_blue", "offset")
    heat(axes[1], grid_mean(rows, xk, yk, ratios, offsets, "detour_1"), ratios, offsets, "red's detour", "w_red / w_blue", "offset")
    heat(axes[2], grid_mean(rows, xk, yk, ratios, offsets, "arrival_max"), ratios, offsets, "arrival of the last [s]", "w_red / w_blue", "offset")
    for r in rows:
        r["deadlock_rate"] = 0.0 if r["all_arrived"] else 1.0
    heat(axes[3], grid_mean(rows, xk, yk, ratios, offsets, "deadlock_rate"), ratios, offsets, "not arrived (rate)", "w_red / w_blue", "offset")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "swap2_map.png"), dpi=110)
    return rows, took


def eight_agent(out, quick, scheduler):
    wb = [1.0, 1e3] if quick else [1.0, 10.0, 1e2, 1e3, 1e6]
    wo = [1.0, 1e3] if quick else [1.0, 10.0, 1e3]
    base = apply_overrides(get_builtin("swap8"), ["steps=300" if quick else "steps=1000"])
    grid = {"agents.weights.0": wb, "agents.weights.1": wo}
    t = time.perf_counter()
    rows = sweep(base, grid, seeds=[1], scheduler=scheduler, progress=False)
    took = time.perf_counter() - t
    write_rows(rows, os.path.join(out, "swap8_map.csv"))
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    heat(axes[0], grid_mean(rows, "agents.weights.0", "agents.weights.1", wb, wo, "detour_0"), wb, wo, "blue's detour", "w_blue", "w_orange", "{:.3f}")
    heat(axes[1], grid_mean(rows, "agents.weights.0", "agents.weights.1", wb, wo, "detour_1"), wb, wo, "orange's detour", "w_blue", "w_orange", "{:.3f}")
    fig.tight_layout()
    fig.savefig(os.path.join(out, "swap8_map.png"), dpi=110)
    return rows, took


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/map")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--scheduler", default=None, help="None (in process), 'local' (Dask LocalCluster) or an address")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    r2, t2 = two_agent(args.out, args.quick, args.scheduler)
    r8, t8 = eight_agent(args.out, args.quick, args.scheduler)
    print(f"two-agent map: {len(r2)} scenarios in {t2:.1f} s; eight-agent map: {len(r8)} scenarios in {t8:.1f} s")
    for r in r8:
        print(f"w_blue={r['agents.weights.0']:>8g} w_orange={r['agents.weights.1']:>6g}  detour blue={r['detour_0']:.3f} "
              f"orange={r['detour_1']:.3f} mean={r['detour_mean']:.3f} all arrived={r['all_arrived']}")
    return r2, r8


if __name__ == "__main__":
    main()
