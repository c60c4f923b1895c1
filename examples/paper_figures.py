"""Reproduce the paper's simulation figures and print the table of docs/experiments.md.

    python examples/paper_figures.py --out results/paper [--quick]

Writes ``fig2_swap8.png`` (Fig. 2a/2b), ``fig1_swap2.png`` (Fig. 1a-c), ``fig3_phi2.png``
(Fig. 3), ``variants.png`` and ``table.md`` (also printed).
"""
from __future__ import annotations

import argparse
import json
import os

import numpy as np

from netalt.plots import plot_trajectories, pyplot
from netalt.runner import run_scenario
from netalt.scenarios import apply_overrides, get_builtin


def _row(label, m, agents=None):
    det = np.array(m["detour"])
    arr = [a for a in m["arrival_time"]]
    show = agents if agents is not None else range(len(det))
    return {
        "run": label,
        "all arrived": m["all_arrived"],
        "arrival [s]": ", ".join("-" if arr[i] is None else f"{arr[i]:.2f}" for i in show),
        "detour": ", ".join(f"{det[i]:.3f}" for i in show),
        "min sep": f"{m['min_separation']:.3f}",
        "infeasible steps": m["infeasible_steps"],
        "consistency check: steps / violations": f"{m['consistency_checked_steps']} / {m['consistency_violations']}",
        "max sum w phi2 (those steps)": "-" if m["max_sum_w_phi2_checked"] is None else f"{m['max_sum_w_phi2_checked']:.2e}",
    }


def _table(rows):
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    for r in rows:
        out.append("| " + " | ".join(str(r[k]) for k in keys) + " |")
    return "\n".join(out)


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="results/paper")
    ap.add_argument("--quick", action="store_true", help="fewer steps (CI)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    sets = ["steps=400"] if args.quick else []
    plt = pyplot()
    rows, res = [], {}

    def run(name, label, extra=(), baseline=False):
        spec = apply_overrides(get_builtin(name), list(sets) + list(extra))
        r = run_scenario(spec, None, baseline=baseline, figures=False, progress=False)
        res[label] = r
        rows.append(_row(label, r["rule"]["metrics"]))
        if baseline:
            rows.append(_row(label + " / no rule", r["baseline"]["metrics"]))
        return r

    for name in ("swap8", "swap8-weighted"):
        run(name, name, baseline=True)
    run("swap8", "swap8, exact symmetry (jitter 0)", ["agents.jitter=0"], baseline=True)
    run("swap8-weighted", "swap8-weighted, quadratic=False", ["rule.quadratic=false"])
    run("swap8-weighted", "swap8-weighted, rate=nominal", ["rule.rate=nominal"])
    for name in ("swap2", "swap2-weighted", "swap2-offset"):
        run(name, name, baseline=True)
        run(name, name + ", CCLF rule", ["rule.order=second", "nominal.type=clf"])
    run("swap2", "swap2, collinear (offset 0)", ["agents.initial=[[-1,0],[1,0]]", "agents.goals=[[1,0],[-1,0]]"])

    # Fig. 2: trajectories of the eight-agent swap, equal vs weighted, and the baseline.
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.8))
    for ax, (label, key, which) in zip(axes, [("(a) w_i = 1", "swap8", "rule"), ("(b) w_blue=1e6, w_orange=1e3", "swap8-weighted", "rule"),
                                              ("no rule (deadlock)", "swap8-weighted", "baseline")]):
        tr = res[key][which]["trajectory"]
        plot_trajectories(tr.x[:, 0], tr.goals[0], ax=ax, title=label)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "fig2_swap8.png"), dpi=110)
    # Fig. 1: the two-agent swaps.
    fig, axes = plt.subplots(2, 3, figsize=(14, 6.5))
    for j, name in enumerate(("swap2", "swap2-weighted", "swap2-offset")):
        for i, (lab, key) in enumerate(((name + " (first-order rule)", name), (name + " (CCLF rule)", name + ", CCLF rule"))):
            tr = res[key]["rule"]["trajectory"]
            plot_trajectories(tr.x[:, 0], tr.goals[0], ax=axes[i, j], colors=["tab:blue", "tab:red"], title=lab)
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "fig1_swap2.png"), dpi=110)
    # Fig. 3: phi2 and the weighted sum for the weighted eight-agent swap.
    from netalt.plots import plot_phi2

    tr = res["swap8-weighted"]["rule"]["trajectory"]
    plot_phi2(tr.t[:-1], tr.phi2[:, 0], tr.sum_w_phi2[:, 0], path=os.path.join(args.out, "fig3_phi2.png"),
              title="swap8-weighted: phi2_i (top), sum_i w_i phi2_i (bottom)")
    table = _table(rows)
    with open(os.path.join(args.out, "table.md"), "w") as fh:
        fh.write(table + "\n")
    summary = {k: {"detour": v["rule"]["metrics"]["detour"], "arrival_time": v["rule"]["metrics"]["arrival_time"],
                   "consistency_violations": v["rule"]["metrics"]["consistency_violations"]} for k, v in res.items()}
    with open(os.path.join(args.out, "summary.json"), "w") as fh:
        json.dump(summary, fh, indent=1)
    print(table)
    return res


if __name__ == "__main__":
    main()
