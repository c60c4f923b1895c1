"""Platoon study: does Hamilton's rule make domestiques shelter their leader, and does it pay?

Runs the built-in ``platoon`` scenario (leader index 0 at the back, 3 W/kg, wants 14 m/s; three
domestiques ahead, 4.5 W/kg, want 10.5 m/s; drafting, single file, finish at 1000 m) for a sweep
of the importance ratio w_leader / w_helper, plus the no-rule baseline, and records the leader's
arrival time, the helpers' deviation from their own goal and their power.

    python examples/platoon_study.py --out results/platoon           # ~1.5 min
    python examples/platoon_study.py --out /tmp/platoon --quick      # < 30 s
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import time

import numpy as np
import torch

from netalt import simulate
from netalt.scenarios import build
from netalt.scenarios.builtin import BUILTIN

RATIOS = (1.0, 10.0, 100.0, 1e3, 1e6)


def arrival(t: np.ndarray, s: np.ndarray, finish: float) -> float:
    """Interpolated first crossing of ``finish`` by the positions ``s: (T+1,)`` (nan if never)."""
    k = np.nonzero(s >= finish)[0]
    if k.size == 0:
        return float("nan")
    k = int(k[0])
    if k == 0:
        return float(t[0])
    return float(t[k - 1] + (finish - s[k - 1]) / (s[k] - s[k - 1]) * (t[k] - t[k - 1]))


def run_one(ratio: float | None, *, finish: float, steps: int) -> dict:
    spec = copy.deepcopy(BUILTIN["platoon"])
    n = len(spec["agents"]["initial"])
    spec["agents"]["goals"] = [[finish]] * n
    spec["steps"] = steps
    if ratio is None:
        spec["rule"] = {"enabled": False}
        spec["agents"]["weights"] = [1.0] * n
    else:
        spec["agents"]["weights"] = [float(ratio)] + [1.0] * (n - 1)
    b = build(spec)
    traj = simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator)
    t, x = traj.t, traj.x[:, 0]  # (T+1, n, 2)
    u = traj.u[:, 0, :, 0]
    speeds = np.asarray(spec["certificate"]["speeds"])
    helper_dev = np.abs(x[1:, 1:, 1] - speeds[1:]).mean()  # mean |v - v*| of the helpers [m/s]
    return {
        "ratio": "baseline" if ratio is None else ratio,
        "leader_arrival_s": arrival(t, x[:, 0, 0], finish),
        "helper_arrival_s": [arrival(t, x[:, i, 0], finish) for i in range(1, n)],
        "leader_mean_speed": float(x[:, 0, 1].mean()),
        "helper_mean_power_Wkg": float(u[:, 1:].mean()),
        "helper_max_power_frac": float((u[:, 1:] >= 4.5 - 1e-6).mean()),
        "helper_mean_speed_dev": float(helper_dev),
        "leader_final_gap_m": float(x[-1, 1:, 0].min() - x[-1, 0, 0]),
        "fallback_frac": float((traj.steps["fallback"] > 0).mean()),
        "_traj": (t, x, u),
    }


def run_study(*, quick: bool = False) -> list[dict]:
    finish, steps = (300.0, 330) if quick else (1000.0, 1100)
    ratios = (1.0, 1e3) if quick else RATIOS
    rows = [run_one(None, finish=finish, steps=steps)] + [run_one(r, finish=finish, steps=steps) for r in ratios]
    base = rows[0]["leader_arrival_s"]
    eq = next(r["leader_arrival_s"] for r in rows if r["ratio"] == 1.0)
    for r in rows:
        r["gain_vs_baseline_pct"] = 100.0 * (base - r["leader_arrival_s"]) / base
        r["gain_vs_equal_pct"] = 100.0 * (eq - r["leader_arrival_s"]) / eq
    return rows


def format_table(rows) -> str:
    cols = ["ratio", "leader_arrival_s", "gain_vs_baseline_pct", "gain_vs_equal_pct", "leader_mean_speed",
            "helper_mean_power_Wkg", "helper_max_power_frac", "helper_mean_speed_dev", "leader_final_gap_m", "fallback_frac"]
    out = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        out.append("| " + " | ".join(f"{r[c]:.4g}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")
    return "\n".join(out)


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for r in rows:
        t, x, u = r["_traj"]
        lab = f"w_L/w_h = {r['ratio']:g}" if r["ratio"] != "baseline" else "no rule"
        axes[0].plot(t, x[:, 1:, 0].min(1) - x[:, 0, 0] - 1.8, label=lab)
        axes[1].plot(t[:-1], u[:, 1:].mean(1), label=lab)
    axes[0].set(xlabel="t [s]", ylabel="leader's wheel gap to the nearest rider ahead [m]", title="is the leader sheltered?", ylim=(-0.5, 30))
    axes[1].set(xlabel="t [s]", ylabel="mean helper power [W/kg]", title="domestiques' effort")
    axes[0].legend(fontsize=8)
    rs = [r for r in rows if r["ratio"] != "baseline"]
    axes[2].semilogx([r["ratio"] for r in rs], [r["leader_arrival_s"] for r in rs], "o-", label="Hamilton's rule")
    axes[2].axhline(rows[0]["leader_arrival_s"], color="k", ls="--", label="no rule")
    axes[2].set(xlabel="w_leader / w_helper", ylabel="leader arrival time [s]", title="leader's arrival")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="results/platoon")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(min(2, torch.get_num_threads()))
    os.makedirs(args.out, exist_ok=True)
    t0 = time.time()
    rows = run_study(quick=args.quick)
    table = format_table(rows)
    print(table)
    with open(os.path.join(args.out, "platoon_table.md"), "w") as fh:
        fh.write(table + "\n")
    with open(os.path.join(args.out, "platoon.json"), "w") as fh:
        json.dump([{k: v for k, v in r.items() if not k.startswith("_")} for r in rows], fh, indent=1)
    plot(rows, os.path.join(args.out, "platoon.png"))
    print(f"done in {time.time() - t0:.1f} s -> {args.out}")
    return rows


if __name__ == "__main__":
    main()
