"""Draw the screenshots of docs/figures.md into docs/figures/ (one per figure type).

    .venv/bin/python scripts/make_figures.py              # about a minute on two cores
    .venv/bin/python scripts/make_figures.py --out DIR    # somewhere else

Runs the built-in scenarios swap8-weighted (with its no-rule baseline), formation-chain and
platoon in full, a small sweep of swap2-weighted, and writes every figure netalt draws, at a
low resolution so the files stay small.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile

import torch


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "..", "docs", "figures"))
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    os.environ.setdefault("MPLBACKEND", "Agg")
    from netalt.plots import animate_run, plot_comparison, plot_graph, plot_phi2, plot_road, plot_sweep, plot_trajectories
    from netalt.runner import run_scenario
    from netalt.scenarios import apply_overrides, get_builtin
    from netalt.sweep import sweep, write_rows

    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix="netalt-figures-")
    try:
        s8 = os.path.join(tmp, "s8w")
        run_scenario(get_builtin("swap8-weighted"), s8, baseline=True, figures=False, progress=False)
        plot_trajectories(s8, path=os.path.join(out, "trajectories.png"), title="swap8-weighted")
        plot_graph(s8, path=os.path.join(out, "graph.png"), title="swap8-weighted: interaction graph")
        plot_phi2(s8, path=os.path.join(out, "phi2.png"), title="swap8-weighted")
        plot_comparison({"Hamilton's rule": s8, "no rule (baseline)": os.path.join(s8, "baseline")},
                        path=os.path.join(out, "comparison.png"))
        animate_run(s8, os.path.join(out, "animation.gif"), max_frames=60, dpi=60)
        fc = os.path.join(tmp, "fc")
        run_scenario(get_builtin("formation-chain"), fc, figures=False, progress=False)
        plot_graph(fc, path=os.path.join(out, "formation_graph.png"), count=3,
                   title="formation-chain: the directed chain 0 -> 1 -> 2 -> 3 -> 4")
        pl = os.path.join(tmp, "pl")
        run_scenario(get_builtin("platoon"), pl, figures=False, progress=False)
        plot_road(pl, path=os.path.join(out, "platoon.png"), title="platoon")
        base = apply_overrides(get_builtin("swap2-weighted"), ["steps=300"])
        rows = sweep(base, {"agents.weights.1": [0.1, 1.0, 10.0], "agents.initial.1.1,agents.goals.1.1": [0.0, 0.05, 0.2]},
                     seeds=[0], progress=False)
        write_rows(rows, os.path.join(tmp, "results.csv"))
        plot_sweep(tmp, x="agents.weights.1", y="agents.initial.1.1,agents.goals.1.1", metric="detour_0",
                   kind="heatmap", path=os.path.join(out, "sweep_heatmap.png"))
        plot_sweep(tmp, x="agents.weights.1", y="agents.initial.1.1,agents.goals.1.1", metric="detour_0",
                   kind="lines", path=os.path.join(out, "sweep_lines.png"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for name in sorted(os.listdir(out)):
        print(f"{name:24s} {os.path.getsize(os.path.join(out, name)) / 1024:7.0f} kB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
