"""The paper's filter against the team rule (and variants) on the scenes where rules go infeasible.

For every case and variant it runs the same start and reports, over all steps and scenes: the
fraction of steps with ``sum_i w_i phi2_i > 0`` (above round-off), its maximum, the steps where
the team bound ``max(0, sum_i w_i m_i)`` holds, the steps with some infeasible rule and with an
infeasible team budget, arrivals, the most important agent's arrival time and detour, and the
cost per step (wall clock; the machine is shared, so compare within one run only).

Cases: ``swap8-weighted`` (the paper's Fig. 2b / Fig. 3), 20 random 12-agent crossing scenes,
directed formations (chain, cycle, random digraph, from examples/directed_study.py), the
drafting platoon (built-in ``platoon``) and 6 scenes of 6 unicycles (non-scalar ``L_g^2 V``).
Variants: ``VARIANTS`` (the swap8 cases run all of them; the others ``CORE``, the random scenes
also adaptive sigma2).

    python examples/team_study.py --out results/team            # ~10 min on 2 loaded cores
    python examples/team_study.py --out /tmp/team --quick       # CI, ~1 min
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np
import torch

from netalt import (HamiltonFilter, InputBounds, Network, QuadraticGoal, Repulsion, RuleOptions, SingleIntegrator,
                    Unicycle, simulate)
from netalt.metrics import compute_metrics
from netalt.scenarios import build, get_builtin

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from directed_study import formation_run, structures  # noqa: E402

SIGMA2_RANGE = (0.1, 10.0)
VARIANTS = {
    "paper": {},
    "team": {"team": "global"},
    "team (connected)": {"team": "connected"},
    "paper, damping 1": {"damping": 1.0},
    "team, damping 1": {"team": "global", "damping": 1.0},
    "paper, adaptive sigma2": {"sigma2_range": SIGMA2_RANGE},
    "team, adaptive sigma2": {"team": "global", "sigma2_range": SIGMA2_RANGE},
}
#: Variants run on every case; the swap8 cases run all of VARIANTS, the random scenes these plus
#: the team rule with adaptive sigma2 (CPU: the study shares two cores with other jobs).
CORE = ("paper", "team", "team (connected)")
RANDOM = CORE + ("paper, adaptive sigma2", "team, adaptive sigma2")


def spec_run(name: str, rule: dict, *, steps: int | None, smooth: bool = False):
    spec = get_builtin(name)
    spec["rule"] = dict(spec.get("rule", {}), **rule)
    if smooth:
        spec["couplings"] = [dict(c, cutoff="smooth") for c in spec["couplings"]]
    if steps is not None:
        spec["steps"] = steps
    b = build(spec)
    return simulate(b.filter, b.x0, steps=b.spec["steps"], integrator=b.integrator, record_edges=False), b.spec["arrive_tol"]


def _crossing_run(rule: dict, *, B: int, steps: int, seed: int = 0, n: int = 12, agent=None):
    """``B`` random scenes of ``n`` agents (explicit Euler steps) on a disk of radius 1.2 heading to roughly antipodal
    goals (so that they cross in the middle), weights log-uniform in [1, 1e3], ``|u| <= 1``."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(B, n, generator=g, dtype=torch.float64) * 2 * math.pi
    rad = 0.6 + 0.6 * torch.rand(B, n, generator=g, dtype=torch.float64)
    x0 = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1)
    goals = -x0 + 0.2 * torch.randn(B, n, 2, generator=g, dtype=torch.float64)
    w = torch.exp(torch.rand(B, n, generator=g, dtype=torch.float64) * math.log(1e3))
    if agent is not None:  # unicycles: heading towards the centre
        x0 = torch.cat([x0, (ang + math.pi).unsqueeze(-1)], -1)
    net = Network(agent or SingleIntegrator(), n=n, couplings=[Repulsion(0.1, 0.5)],
                  certificate=QuadraticGoal(goals, sigma1=1.0, sigma2=1.0))
    filt = HamiltonFilter(net, weights=w, dt=0.01, rule=RuleOptions(**rule), bounds=InputBounds("norm", radius=1.0))
    # Euler: rk4's singular-field guard redoes steps at the repulsion's hard cutoff by dopri5,
    # which did not converge there (20000 substeps at step 0 of these scenes).
    return simulate(filt, x0, steps=steps, integrator="euler", record_edges=False), 0.05


def _directed_run(rule: dict, *, B: int, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    graphs = structures(6, rng, (0.0,))
    runs = [formation_run(G, RuleOptions(**rule), n=6, B=B, steps=steps, seed=seed) for G in
            (graphs["chain"], graphs["cycle"], graphs["random rho=0"])]
    return runs, 0.05


def summarise(trajs, arrive_tol: float, seconds: float) -> dict:
    """One table row from one or more (batched) runs."""
    trajs = trajs if isinstance(trajs, list) else [trajs]
    pos, holds, deficit, nobudget, steps, arrived, agents = 0, 0, 0, 0, 0, 0, 0
    smax, vip_t, vip_detour, alarms = -np.inf, [], [], 0
    for tr in trajs:
        s = tr.steps
        steps += s["sum_w_phi2"].size
        pos += int(s["sum_w_phi2_positive"].sum())
        holds += int(s["bound_holds"].sum())
        deficit += int((s["deficit_agents"] > 0).sum())
        nobudget += int((~s["budget_feasible"]).sum())
        alarms += int(s["residual_alarm"].sum())
        smax = max(smax, float(s["sum_w_phi2"].max()))
        for b in range(tr.x.shape[1]):
            m = compute_metrics(tr, scenario=b, arrive_tol=arrive_tol)
            arrived += sum(a is not None for a in m["arrival_time"])
            agents += len(m["arrival_time"])
            vip = int(np.argmax(s["weights"][0, b]))
            if m["arrival_time"][vip] is not None:
                vip_t.append(m["arrival_time"][vip])
            vip_detour.append(m["detour"][vip])
    T = sum(tr.T for tr in trajs)
    return {
        "steps": steps, "positive_frac": pos / steps, "max_sum_w_phi2": smax, "bound_holds": holds,
        "deficit_steps": deficit, "budget_infeasible_steps": nobudget, "residual_alarms": alarms,
        "arrived": f"{arrived}/{agents}", "vip_arrival_s": float(np.mean(vip_t)) if vip_t else None,
        "vip_arrived": f"{len(vip_t)}/{len(vip_detour)}", "vip_detour": float(np.mean(vip_detour)),
        "ms_per_step": 1e3 * seconds / max(T, 1),
    }


def _variants(case: str, chosen: tuple) -> list[str]:
    """The variants named on the command line, else the case's own list."""
    if chosen:
        return list(chosen)
    return list(VARIANTS) if case.startswith("swap8-weighted") else list(RANDOM if "random" in case.split(" (")[0] else CORE)


def run_study(*, quick: bool = False, only: str = "", variants: tuple = ()) -> list[dict]:
    torch.set_num_threads(1)
    B, steps = (4, 300) if quick else (20, 400)
    cases = {
        "swap8-weighted": lambda r: spec_run("swap8-weighted", r, steps=400 if quick else None),
        "swap8-weighted, smooth cutoff": lambda r: spec_run("swap8-weighted", r, steps=400 if quick else None, smooth=True),
        f"{B} random 12-agent scenes": lambda r: _crossing_run(r, B=B, steps=steps),
        "directed formations (chain, cycle, random)": lambda r: _directed_run(r, B=2 if quick else 8, steps=60 if quick else 250),
        "platoon (drafting, w_L = 1e3)": lambda r: spec_run("platoon", r, steps=200 if quick else None),
        "unicycles (6 agents)": lambda r: _crossing_run(r, B=2 if quick else 6, steps=150 if quick else 400, n=6,
                                                        agent=Unicycle()),
    }
    rows = []
    for case, fn in cases.items():
        if only and only not in case.split(" (")[0]:  # the name before its parenthesis
            continue
        for vname in _variants(case, variants):
            rule = VARIANTS[vname]
            t0 = time.perf_counter()
            trajs, tol = fn(rule)
            rows.append({"case": case, "variant": vname, **summarise(trajs, tol, time.perf_counter() - t0)})
            print(_fmt_row(rows[-1]), flush=True)
    return rows


COLS = ["case", "variant", "steps", "positive_frac", "max_sum_w_phi2", "bound_holds", "deficit_steps",
        "budget_infeasible_steps", "residual_alarms", "arrived", "vip_arrived", "vip_arrival_s", "vip_detour",
        "ms_per_step"]


def _cell(v):
    if isinstance(v, float):
        return f"{v:.3g}"
    return "-" if v is None else str(v)


def _fmt_row(r) -> str:
    return "| " + " | ".join(_cell(r[c]) for c in COLS) + " |"


def format_table(rows) -> str:
    head = "| " + " | ".join(COLS) + " |\n|" + "---|" * len(COLS)
    return "\n".join([head] + [_fmt_row(r) for r in rows])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="results/team")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", default="", help="run only the cases whose name contains this text")
    ap.add_argument("--variant", action="append", default=[],
                    help="a variant name (repeatable), run on every chosen case (default: each case's own list)")
    args = ap.parse_args(argv)
    chosen = tuple(args.variant)
    unknown = [v for v in chosen if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {unknown}; expected names from {list(VARIANTS)}")
    os.makedirs(args.out, exist_ok=True)
    rows = run_study(quick=args.quick, only=args.only, variants=chosen)
    table = format_table(rows)
    with open(os.path.join(args.out, "team_table.md"), "w") as fh:
        fh.write(table + "\n")
    with open(os.path.join(args.out, "team_rows.json"), "w") as fh:
        json.dump(rows, fh, indent=1)
    print(table)
    return rows


if __name__ == "__main__":
    main()
