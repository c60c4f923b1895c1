"""Directed graphs beyond Theorem 1: how far and how often sum_i w_i phi2_i goes above zero.

Sweeps graph structures (chain, out-tree, cycle, random digraphs of growing reciprocity, and the
state-dependent drafting platoon) x rule variants (exact out-neighbour accounting, an agent that
only knows its in-neighbours, in_out, the paper's linear rule) with random weights, initial
states and goals, and records the *excess*

    excess = sum_i w_i phi2_i - sum_i w_i max(lhs_i, 0)

(the bound docs/theory.md derives for exact out-neighbour accounting on ANY digraph, lhs_i the
rule's left-hand side at the applied input).  A step *violates* when excess > tol * scale with
scale = 1 + sum_i w_i (|phi2_i| + |lhs_i|).  "feasible" steps are those where every agent's rule
was feasible and solved without fallback.

    python examples/directed_study.py --out results/directed          # ~1-2 min on 2 cores
    python examples/directed_study.py --out /tmp/directed --quick     # CI, < 30 s
"""
from __future__ import annotations

import argparse
import json
import math
import os
import time

import networkx as nx
import numpy as np
import torch

import netalt
from netalt import (CruiseGoal, Drafting, Formation, HamiltonFilter, InputBounds, Network, QuadraticGoal, Rider,
                    RuleOptions, SingleIntegrator, simulate)
from netalt.qp.types import FALLBACK_NONE

VARIANTS = {
    "out (exact)": RuleOptions(),
    "in (knows N_i^+ only)": RuleOptions(accounting="in"),
    "in_out": RuleOptions(accounting="in_out"),
    "linear (quadratic=False)": RuleOptions(quadratic=False),
}
TOL = 1e-8


def random_digraph(n: int, reciprocity: float, rng: np.random.Generator, p: float = 0.4) -> nx.DiGraph:
    """Each unordered pair is linked with probability p, in a random direction; with probability
    ``reciprocity`` the reverse edge is added too (reciprocity 1: undirected)."""
    G = nx.DiGraph()
    G.add_nodes_from(range(n))
    for i in range(n):
        for j in range(i + 1, n):
            if rng.random() < p:
                a, b = (i, j) if rng.random() < 0.5 else (j, i)
                G.add_edge(a, b)
                if rng.random() < reciprocity:
                    G.add_edge(b, a)
    return G


def structures(n: int, rng: np.random.Generator, reciprocities) -> dict:
    out = {}
    out["chain"] = nx.DiGraph([(k, k + 1) for k in range(n - 1)])
    out["out-tree"] = nx.DiGraph([((k - 1) // 2, k) for k in range(1, n)])
    out["cycle"] = nx.DiGraph([(k, (k + 1) % n) for k in range(n)])
    for rho in reciprocities:
        out[f"random rho={rho:g}"] = random_digraph(n, rho, rng)
    for G in out.values():
        G.add_nodes_from(range(n))
    return out


def formation_run(G, opts: RuleOptions, *, n: int, B: int, steps: int, seed: int):
    gen = torch.Generator().manual_seed(seed)
    x0 = torch.rand(B, n, 2, generator=gen, dtype=torch.float64) * 2 - 1
    goals = torch.rand(B, n, 2, generator=gen, dtype=torch.float64) * 2 - 1
    offsets = torch.rand(n, 2, generator=gen, dtype=torch.float64) - 0.5
    w = torch.exp(torch.rand(B, n, generator=gen, dtype=torch.float64) * math.log(1e3))
    net = Network(SingleIntegrator(), n=n, couplings=[Formation(G, offsets, nodelist=list(range(n)), gain=1.0)],
                  certificate=QuadraticGoal(goals))
    filt = HamiltonFilter(net, weights=w, dt=0.01, rule=opts, bounds=InputBounds("norm", radius=2.0))
    return simulate(filt, x0, steps=steps, record_edges=False)


def platoon_run(opts: RuleOptions, *, n: int, B: int, steps: int, seed: int):
    """State-dependent directed coupling: riders in random single-file order, random weights/targets."""
    gen = torch.Generator().manual_seed(seed)
    s0 = torch.cumsum(1.9 + 3.0 * torch.rand(B, n, generator=gen, dtype=torch.float64), -1)
    v0 = 10.0 + torch.rand(B, n, generator=gen, dtype=torch.float64)
    x0 = torch.stack([s0, v0], -1)
    speeds = 10.0 + 3.0 * torch.rand(n, generator=gen, dtype=torch.float64)
    w = torch.exp(torch.rand(B, n, generator=gen, dtype=torch.float64) * math.log(1e3))
    net = Network(Rider(), n=n, couplings=[Drafting(mode="all")], certificate=CruiseGoal(speeds, finish=1e4, sigma1=0.5, sigma2=0.5))
    filt = HamiltonFilter(net, weights=w, dt=0.1, rule=opts, bounds=InputBounds("box", lower=-5.0, upper=8.0))
    return simulate(filt, x0, steps=steps, record_edges=False)


def excess_stats(traj) -> dict:
    """Violation statistics of one (batched) run."""
    st = traj.steps
    w, phi2, lhs = st["weights"], st["phi2"], st["rule_lhs"]  # (T, B, n)
    excess = st["sum_w_phi2"] - (w * np.clip(lhs, 0, None)).sum(-1)  # (T, B)
    scale = 1.0 + (w * (np.abs(phi2) + np.abs(lhs))).sum(-1)
    rel = excess / scale
    obeyed = st["feasible"].all(-1) & (st["fallback"] == FALLBACK_NONE).all(-1)
    viol = rel > TOL
    directed = ~st["undirected"]
    return {
        "steps": int(rel.size),
        "feasible_frac": float(obeyed.mean()),
        "directed_frac": float(directed.mean()),
        "viol_frac": float(viol.mean()),
        "viol_frac_feasible": float(viol[obeyed].mean()) if obeyed.any() else float("nan"),
        "viol_feasible": int(viol[obeyed].sum()),
        "max_rel_excess": float(rel.max()),
        "max_rel_excess_feasible": float(rel[obeyed].max()) if obeyed.any() else float("nan"),
        "mean_pos_rel_excess": float(np.clip(rel, 0, None).mean()),
    }


def run_study(*, quick: bool = False, seed: int = 0, n: int = 6) -> list[dict]:
    B, steps = (4, 60) if quick else (8, 250)
    recips = (0.0, 0.5, 1.0) if quick else (0.0, 0.25, 0.5, 0.75, 1.0)
    rng = np.random.default_rng(seed)
    graphs = structures(n, rng, recips)
    rows = []
    for vname, opts in VARIANTS.items():
        for gname, G in graphs.items():
            tr = formation_run(G, opts, n=n, B=B, steps=steps, seed=seed)
            rec = G.number_of_edges() and sum(1 for a, b in G.edges if G.has_edge(b, a)) / G.number_of_edges()
            rows.append({"variant": vname, "structure": gname, "coupling": "formation", "edges": G.number_of_edges(),
                         "reciprocity": float(rec), **excess_stats(tr)})
        tr = platoon_run(opts, n=n, B=B, steps=steps // 2 if quick else steps, seed=seed)
        rows.append({"variant": vname, "structure": "platoon (drafting)", "coupling": "drafting", "edges": -1,
                     "reciprocity": 0.0, **excess_stats(tr)})
    return rows


def headline(rows: list[dict]) -> dict:
    """The numbers the docs quote: exact accounting never violates on feasible steps."""
    exact = [r for r in rows if r["variant"] == "out (exact)"]
    other = {v: [r for r in rows if r["variant"] == v] for v in VARIANTS if v != "out (exact)"}
    return {
        "exact_viol_feasible": int(sum(r["viol_feasible"] for r in exact)),
        "exact_max_rel_excess_feasible": float(np.nanmax([r["max_rel_excess_feasible"] for r in exact])),
        **{f"{v}: viol_frac": float(np.mean([r["viol_frac"] for r in rs])) for v, rs in other.items()},
    }


def format_table(rows: list[dict]) -> str:
    cols = ["variant", "structure", "reciprocity", "feasible_frac", "viol_frac", "viol_frac_feasible", "max_rel_excess"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r[c]
            cells.append(f"{v:.3g}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def plot(rows: list[dict], path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for v in VARIANTS:
        rs = [r for r in rows if r["variant"] == v and r["structure"].startswith("random")]
        rho = [float(r["structure"].split("=")[1]) for r in rs]
        axes[0].plot(rho, [r["viol_frac"] for r in rs], "o-", label=v)
        axes[1].plot(rho, [max(r["max_rel_excess"], 1e-17) for r in rs], "o-", label=v)
    axes[0].set(xlabel="reciprocity of the random digraph", ylabel="fraction of steps with excess > 0", title="violation frequency")
    axes[1].set(xlabel="reciprocity of the random digraph", ylabel="max excess / scale", yscale="log", title="violation magnitude")
    axes[0].legend(fontsize=8)
    names = [r["structure"] for r in rows if r["variant"] == "out (exact)"]
    xs = np.arange(len(names))
    width = 0.8 / len(VARIANTS)
    for k, v in enumerate(VARIANTS):
        vals = [next(r["viol_frac"] for r in rows if r["variant"] == v and r["structure"] == s) for s in names]
        axes[2].bar(xs + k * width, vals, width, label=v)
    axes[2].set_xticks(xs + 0.4 - width / 2, names, rotation=45, ha="right", fontsize=8)
    axes[2].set(ylabel="fraction of steps with excess > 0", title="by structure")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/directed")
    ap.add_argument("--quick", action="store_true", help="small sweep for CI (< 30 s)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    torch.set_num_threads(min(2, torch.get_num_threads()))
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    rows = run_study(quick=args.quick, seed=args.seed)
    head = headline(rows)
    table = format_table(rows)
    print(table)
    print(json.dumps(head, indent=1))
    with open(os.path.join(args.out, "directed_table.md"), "w") as fh:
        fh.write(table + "\n")
    with open(os.path.join(args.out, "directed.json"), "w") as fh:
        json.dump({"rows": rows, "headline": head, "quick": args.quick, "seed": args.seed}, fh, indent=1)
    plot(rows, os.path.join(args.out, "directed.png"))
    print(f"done in {time.time() - t0:.1f} s -> {args.out}")
    return {"rows": rows, "headline": head}


if __name__ == "__main__":
    main()
