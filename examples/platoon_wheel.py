"""Platoon with a wheel-holding barrier and a reachable, draft-aware goal for the leader.

The built-in ``platoon`` scenario, recalibrated (``r_max = 0.30``: two riders 28.5 % at a 0.15 m
wheel gap, the fourth rider of a line 37 % at 0.5 m gaps; see docs/platoon.md), with

- the leader's target speed the one it can hold in the draft of one wheel at 0.5 m at its
  3 W/kg limit (``Rider.draft_speed``, 11.16 m/s) instead of the unreachable 14 m/s;
- a :class:`~netalt.barriers.WheelGap` barrier: the leader's wheel gap to the rider directly
  ahead never exceeds ``max_gap`` (shared by importance: the rider ahead waits);
- optionally the look-ahead benefit terms (``horizon`` seconds, :mod:`netalt.lookahead`).

For each configuration it prints the leader's arrival time, its wheel gap at the finish, the
helpers' arrivals and how often the barrier changed an input or relaxed the rule.

    python examples/platoon_wheel.py --quick          # 300 m course, four runs
    python examples/platoon_wheel.py                  # 1000 m, the same four runs
    python examples/platoon_wheel.py --study --out results/platoon_wheel   # w_L/w_h sweep, figure
    python examples/platoon_wheel.py --ratios 1e3 1e4 --brake 20   # baseline + rule at these ratios
    python examples/platoon_wheel.py --study --rule cross_drift=receiver   # the sweep with a rule option
    python examples/platoon_wheel.py --headline --out results/platoon_headline  # the pacing design, docs/platoon.md
    python examples/platoon_wheel.py --headline --rule cross_drift=source       # ... with the paper's accounting
"""
from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from netalt import Drafting, Rider, simulate
from netalt.scenarios import build, get_builtin

R_MAX = 0.30
BIKE, SPACING = 1.8, 2.3


def arrival(t: np.ndarray, s: np.ndarray, finish: float) -> float:
    """Interpolated first crossing of ``finish`` by the positions ``s: (T+1,)`` (nan if never)."""
    k = np.nonzero(s >= finish)[0]
    if k.size == 0:
        return float("nan")
    k = int(k[0])
    return float(t[0]) if k == 0 else float(t[k - 1] + (finish - s[k - 1]) / (s[k] - s[k - 1]) * (t[k] - t[k - 1]))


def leader_goal() -> float:
    """The speed the leader holds at 3 W/kg in the draft of one wheel at a 0.5 m gap [m/s]."""
    R = float(Drafting(R_MAX, 3.0, range=10.0).reduction(torch.tensor([SPACING])))
    return Rider().draft_speed(3.0, R)


def spec_for(ratio: float, *, rule: bool, max_gap: float | None, horizon: float | None, finish: float, steps: int,
             brake: float = 0.0, leader_speed: float | None = None, rule_opts: dict | None = None,
             objective: str = "track", helper_speed: float = 10.5) -> dict:
    """The platoon scenario of this study; ``brake > 0`` [W/kg] lets every rider brake down to
    ``u = -brake`` (docs/platoon.md, "Riders that can brake"); ``leader_speed`` replaces the
    leader's target (default :func:`leader_goal`); ``rule_opts`` are further ``[rule]`` keys
    (e.g. ``{"cross_drift": "receiver"}``, docs/platoon.md), applied with the rule only;
    ``helper_speed`` is the domestiques' certificate target (their own goal)."""
    spec = get_builtin("platoon")
    n = len(spec["agents"]["initial"])
    spec["agents"]["goals"] = [[finish]] * n
    spec["steps"] = steps
    spec["couplings"][0]["r_max"] = R_MAX
    spec["certificate"]["speeds"] = [leader_speed or leader_goal()] + [float(helper_speed)] * (n - 1)
    spec["agents"]["weights"] = [float(ratio)] + [1.0] * (n - 1)
    spec["rule"] = {"enabled": rule, **((rule_opts or {}) if rule else {})}
    spec["objective"] = objective
    if max_gap:
        spec["barriers"] = [{"type": "wheel_gap", "agents": 0, "max_gap": max_gap, "alpha1": 0.5, "alpha2": 0.5}]
    if horizon:
        spec["horizon"] = horizon
    if brake:
        spec["bounds"]["lower"] = -float(brake)
    return spec


def run_one(ratio, *, rule=True, max_gap=1.0, horizon=None, finish=1000.0, steps=1100, brake=0.0, leader_speed=None,
            rule_opts=None, objective="track", horizon_policy=None, horizon_substeps=4, recorders=(),
            helper_speed=10.5, pace=None) -> dict:
    """One run: the leader's arrival and final wheel gap, the helpers' arrivals, the barrier's
    counts; ``_traj`` (t, x, u) for the figures and ``_trajectory`` the whole run.  ``pace``
    [m/s]: the domestiques' *nominal* rides at this speed (:class:`~netalt.nominal.OwnGoalCLF`)
    while their certificate keeps ``helper_speed`` (docs/platoon.md, "A nominal that pulls")."""
    b = build(spec_for(ratio, rule=rule, max_gap=max_gap, horizon=horizon, finish=finish, steps=steps, brake=brake,
                       leader_speed=leader_speed, rule_opts=rule_opts, objective=objective, helper_speed=helper_speed))
    b.filter.horizon_policy, b.filter.horizon_substeps = horizon_policy, horizon_substeps  # Python-only options
    if pace is not None:
        b.filter.nominal = pace_nominal(b.filter.net.certificate, pace)
    tr = simulate(b.filter, b.x0, steps=b.steps, integrator=b.integrator, recorders=recorders)
    t, x = tr.t, tr.x[:, 0]
    k = np.nonzero(x[:, 0, 0] >= finish)[0]
    k = int(k[0]) if k.size else len(t) - 1
    ahead = x[k, 1:, 0] - x[k, 0, 0]
    st = tr.steps
    return {
        "ratio": ratio, "rule": rule, "max_gap": max_gap, "horizon": horizon,
        "leader_arrival_s": arrival(t, x[:, 0, 0], finish),
        "gap_at_finish_m": float(ahead[ahead > 0].min() - BIKE) if (ahead > 0).any() else float("nan"),
        "helper_arrival_s": [arrival(t, x[:, i, 0], finish) for i in range(1, x.shape[1])],
        "resolved_frac": float(st["barrier_resolved"].mean()) if "barrier_resolved" in st else 0.0,
        "rule_relaxed_frac": float(st["rule_relaxed"].mean()) if "rule_relaxed" in st else 0.0,
        "barrier_violated_steps": int(st["barrier_violated"].any(-1).sum()) if "barrier_violated" in st else 0,
        "_traj": (t, x, st["u"][:, 0, :, 0]),
        "_trajectory": tr,
    }


def pace_nominal(cert, pace: float):
    """The domestiques' nominal paces the leader at ``pace`` [m/s]; the leader's nominal is unchanged."""
    from netalt import CruiseGoal
    from netalt.nominal import OwnGoalCLF

    speeds = cert.speeds.clone()
    speeds[1:] = float(pace)
    return OwnGoalCLF(CruiseGoal(speeds, finish=cert.finish, sigma1=cert.sigma1, sigma2=cert.sigma2))


CONFIGS = [  # (ratio, rule, max_gap, horizon)
    (1.0, False, 1.0, None), (1.0, True, 1.0, None), (1e3, True, 1.0, None), (1e3, True, None, None),
]


RATIOS = (1.0, 10.0, 100.0, 1e3, 1e6)


def study(out: str, *, finish: float, steps: int, rule_opts: dict | None = None, ratios=RATIOS,
          rule_kw: dict | None = None, model_kw: dict | None = None) -> list[dict]:
    """w_L/w_h in ``ratios`` with and without the rule (same model, nominal and barrier: the
    :func:`run_one` keywords ``model_kw`` in both arms, e.g. ``helper_speed``, ``max_gap``; the
    rule built with ``rule_opts`` and run with ``rule_kw``, further keywords such as ``objective``
    or ``horizon``); a table and a figure of the leader's speed, the helpers' power, the leader's
    gap and the time gained."""
    import os

    os.makedirs(out, exist_ok=True)
    mk = dict(finish=finish, steps=steps, **(model_kw or {}))
    rows = []
    for r in ratios:  # without the rule the weights only split the barrier
        rows += [run_one(r, rule=False, **mk), run_one(r, rule=True, rule_opts=rule_opts, **mk, **(rule_kw or {}))]
    lines = ["| w_L/w_h | rule | leader arrival [s] | gain vs same w without rule [%] | gap at finish [m] | re-solved | rule relaxed |",
             "|---|---|---|---|---|---|---|"]
    for i in range(0, len(rows), 2):
        off, on = rows[i], rows[i + 1]
        for r in (off, on):
            gain = 100.0 * (off["leader_arrival_s"] - r["leader_arrival_s"]) / off["leader_arrival_s"]
            lines.append(f"| {r['ratio']:g} | {r['rule']} | {r['leader_arrival_s']:.2f} | {gain:.2f} | "
                         f"{r['gap_at_finish_m']:.2f} | {r['resolved_frac']:.3f} | {r['rule_relaxed_frac']:.3f} |")
    table = "\n".join(lines)
    print(table)
    with open(os.path.join(out, "platoon_wheel_table.md"), "w") as fh:
        fh.write(table + "\n")
    figure(rows, os.path.join(out, "platoon_wheel.png"))
    return rows


#: The pacing design (docs/platoon.md, "A goal that pulls the leader"): the domestiques' own goal is
#: the leader's draft speed, and the leader holds the wheel within 0.5 m.
PACING = dict(helper_speed=None, max_gap=0.5)
#: The headline's rule options: the receiver's accounting of the drift-only cross terms, whose
#: rules do not depend on the frame the road is written in (docs/platoon.md, "Why the receiver's
#: accounting"); ``--rule cross_drift=source`` gives the paper's accounting.
HEADLINE_RULE = {"cross_drift": "receiver"}
#: The same pace in the domestiques' *nominal* only (their certificate keeps 10.5 m/s).
PACE_NOMINAL = dict(pace=None, max_gap=0.5)
DESIGNS = {"pacing": PACING, "pace-nominal": PACE_NOMINAL}


def largest_gap(r: dict) -> float:
    """The leader's largest wheel gap before its finish [m] (a run of :func:`run_one`)."""
    t, x, _ = r["_traj"]
    k = max(int(np.searchsorted(t, r["leader_arrival_s"])), 1)
    return float((np.where(x[:k, 1:, 0] > x[:k, :1, 0], x[:k, 1:, 0] - x[:k, :1, 0], np.inf).min(1) - BIKE).max())


def headline(out: str | None, *, finish: float, steps: int, ratios=RATIOS, model_kw: dict | None = None,
             rule_kw: dict | None = None) -> tuple[dict, list[dict]]:
    """The paper's no-rule baseline (default model and nominal), then ``w_L/w_h`` in ``ratios``
    with and without the rule for the design ``model_kw`` (default :data:`PACING`, the
    domestiques' target the leader's draft speed), the rule run with ``rule_kw`` (its
    ``rule_opts`` default :data:`HEADLINE_RULE`); prints the table (and writes it and the figure
    to ``out``)."""
    mk = dict(PACING if model_kw is None else model_kw)
    for key in ("helper_speed", "pace"):
        if key in mk and mk[key] is None:
            mk[key] = leader_goal()
    rk = dict(rule_kw or {})
    if rk.get("rule_opts") is None:
        rk["rule_opts"] = HEADLINE_RULE
    base = dict(run_one(1.0, rule=False, finish=finish, steps=steps), label="baseline (10.5 m/s domestiques, no rule)")
    rows = []
    for r in ratios:
        rows += [run_one(r, rule=False, finish=finish, steps=steps, **mk),
                 run_one(r, rule=True, finish=finish, steps=steps, **mk, **rk)]
    tb = base["leader_arrival_s"]
    lines = [f"design {mk}, rule {rk}, {finish:g} m; no-rule baseline (paper's nominal, 10.5 m/s domestiques, 1 m barrier): "
             f"{tb:.2f} s, gap {base['gap_at_finish_m']:.2f} m",
             "| w_L/w_h | rule | leader arrival [s] | gain vs baseline [%] | vs same w without rule [%] | "
             "gap at finish [m] | largest gap [m] | barrier violated steps | helpers [s] |", "|---|---|---|---|---|---|---|---|---|"]
    for i in range(0, len(rows), 2):
        off = rows[i]["leader_arrival_s"]
        for r in rows[i:i + 2]:
            a = r["leader_arrival_s"]
            lines.append(f"| {r['ratio']:g} | {'yes' if r['rule'] else 'no'} | {a:.2f} | {100 * (tb - a) / tb:.2f} | "
                         f"{100 * (off - a) / off:.2f} | {r['gap_at_finish_m']:.2f} | {largest_gap(r):.2f} | "
                         f"{r['barrier_violated_steps']} | {', '.join(f'{h:.2f}' for h in r['helper_arrival_s'])} |")
    table = "\n".join(lines)
    print(table, flush=True)
    if out:
        import os

        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "platoon_headline_table.md"), "w") as fh:
            fh.write(table + "\n")
        figure([base] + rows, os.path.join(out, "platoon_headline.png"))
    return base, rows


def figure(rows, path):
    """Leader speed, mean helper power, leader wheel gap over time, and the time gained per ratio."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(19, 4.2))
    for r in rows:
        t, x, u = r["_traj"]
        lab = r.get("label", f"w={r['ratio']:g}, {'rule' if r['rule'] else 'no rule'}")
        ls = "-" if r["rule"] else ":"
        ax[0].plot(t, x[:, 0, 1], ls, label=lab)
        ax[1].plot(t[:-1], u[:, 1:].mean(1), ls, label=lab)
        ahead = np.where(x[:, 1:, 0] > x[:, :1, 0], x[:, 1:, 0] - x[:, :1, 0], np.inf).min(1) - BIKE
        ax[2].plot(t, ahead, ls, label=lab)
    on = [r for r in rows if r["rule"]]
    off = {r["ratio"]: r for r in rows if not r["rule"] and "label" not in r}
    first = next(iter(off.values()))  # the no-rule run of the same ratio, else the first one
    ax[3].semilogx([r["ratio"] for r in on], [off.get(r["ratio"], first)["leader_arrival_s"] - r["leader_arrival_s"] for r in on], "o-")
    ax[0].set(xlabel="t [s]", ylabel="leader speed [m/s]")
    ax[1].set(xlabel="t [s]", ylabel="mean helper power [W/kg]")
    ax[2].set(xlabel="t [s]", ylabel="leader's wheel gap [m]")
    ax[3].set(xlabel="w_leader / w_helper", ylabel="time gained by the rule [s]")
    ax[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


HEADER = ("| w_L/w_h | rule | max_gap | horizon | brake | leader arrival [s] | gap at finish [m] | largest gap [m] | helpers [s] | "
          "re-solved | rule relaxed | barrier violated steps |\n|---|---|---|---|---|---|---|---|---|---|---|---|")


def row(ratio, rule, gap, hz, **kw) -> str:
    """One run of :func:`run_one` as a row of :data:`HEADER`."""
    t0 = time.time()
    r = run_one(ratio, rule=rule, max_gap=gap, horizon=hz, **kw)
    t, x, _ = r["_traj"]
    k = int(np.searchsorted(t, r["leader_arrival_s"]))  # up to the leader's finish
    ahead = np.where(x[:k, 1:, 0] > x[:k, :1, 0], x[:k, 1:, 0] - x[:k, :1, 0], np.inf).min(1) - BIKE
    return (f"| {ratio:g} | {rule} | {gap} | {hz} | {kw.get('brake', 0.0):g} | {r['leader_arrival_s']:.2f} | "
            f"{r['gap_at_finish_m']:.2f} | {ahead.max():.2f} | {', '.join(f'{v:.1f}' for v in r['helper_arrival_s'])} | "
            f"{r['resolved_frac']:.3f} | {r['rule_relaxed_frac']:.3f} | {r['barrier_violated_steps']} |  ({time.time() - t0:.0f} s)")


def line_policy(brake: float = 0.0):
    """The look-ahead rollout's riders keep their gaps within their power limits (0 or ``-brake`` to
    3 W/kg for the leader, 4.5 for the domestiques)."""
    from netalt.lookahead import LineFollowing

    return LineFollowing(kp=1.0, kd=2.0, lower=-float(brake), upper=[[3.0], [4.5], [4.5], [4.5]])


def _rule_opt(kv: str) -> tuple[str, object]:
    """``"KEY=VALUE"`` -> ``(KEY, VALUE)``, the value a float where it reads as one."""
    if "=" not in kv:
        raise SystemExit(f"--rule expects KEY=VALUE, got {kv!r}")
    key, val = kv.split("=", 1)
    try:
        return key, float(val)
    except ValueError:
        return key, val


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="300 m course")
    ap.add_argument("--finish", type=float, default=None,
                    help="course length [m] (steps: 1.08 per metre, e.g. 540 for the 500 m of tests/test_platoon_pacing.py)")
    ap.add_argument("--horizon", type=float, default=None, help="look-ahead benefit terms [s] (default: one-step)")
    ap.add_argument("--study", action="store_true", help="the w_L/w_h sweep with and without the rule")
    ap.add_argument("--design", default="pacing", choices=sorted(DESIGNS), help="with --headline: the design")
    ap.add_argument("--headline", action="store_true",
                    help="the pacing design (domestiques at the leader's draft speed, 0.5 m barrier) over --ratios, against the "
                         "baseline; the rule with HEADLINE_RULE (receiver's accounting) updated by --rule")
    ap.add_argument("--out", default="results/platoon_wheel")
    ap.add_argument("--ratios", type=float, nargs="+", default=None,
                    help="run the no-rule baseline and the rule at these w_L/w_h (with --brake, --max-gap, ...)")
    ap.add_argument("--brake", type=float, default=0.0, help="riders can brake down to u = -BRAKE [W/kg]")
    ap.add_argument("--max-gap", type=float, default=1.0, help="the WheelGap barrier's max_gap [m] (0: no barrier)")
    ap.add_argument("--leader-speed", type=float, default=None, help="the leader's target [m/s] (default: one wheel's draft)")
    ap.add_argument("--rule", action="append", default=[], metavar="KEY=VALUE",
                    help="a [rule] option for the runs with the rule, e.g. cross_drift=receiver, team=global, rate=nominal")
    ap.add_argument("--skip-baseline", action="store_true", help="with --ratios: do not rerun the no-rule baseline")
    ap.add_argument("--objective", default="track", choices=("track", "min_norm", "inclusive"),
                    help="the filter's objective (inclusive: each rider applies the minimiser of its rule)")
    ap.add_argument("--line-following", action="store_true",
                    help="with --horizon: the look-ahead rollout's riders keep their gaps (netalt.lookahead.LineFollowing)")
    args = ap.parse_args(argv)
    rule_opts = dict(_rule_opt(kv) for kv in args.rule) or None
    torch.set_num_threads(1)
    finish, steps = (300.0, 340) if args.quick else (1000.0, 1100)
    if args.finish:
        finish, steps = args.finish, int(round(1.08 * args.finish))
    rule_kw = dict(objective=args.objective)
    if args.line_following:
        if not args.horizon:
            raise SystemExit("--line-following needs --horizon T")
        rule_kw.update(horizon_policy=line_policy(args.brake), horizon_substeps=max(4, round(args.horizon / 0.2)))
    if args.headline:
        return headline(args.out, finish=finish, steps=steps, ratios=tuple(args.ratios) if args.ratios else RATIOS,
                        rule_kw=dict(rule_kw, rule_opts=dict(HEADLINE_RULE, **(rule_opts or {}))),
                        model_kw=DESIGNS[args.design])
    if args.study:
        if args.horizon:
            rule_kw["horizon"] = args.horizon
        return study(args.out, finish=finish, steps=steps, rule_opts=rule_opts,
                     ratios=tuple(args.ratios) if args.ratios else RATIOS, rule_kw=rule_kw)
    kw = dict(finish=finish, steps=steps, brake=args.brake, leader_speed=args.leader_speed, **rule_kw)
    gap = args.max_gap or None
    if args.ratios:
        configs = [] if args.skip_baseline else [(1.0, False, gap, None)]
        configs += [(r, True, gap, args.horizon) for r in args.ratios]
        kw["rule_opts"] = rule_opts
    else:
        configs = CONFIGS + ([(1e3, True, 1.0, args.horizon)] if args.horizon else [])
    print(f"leader goal {args.leader_speed or leader_goal():.2f} m/s, course {finish:g} m")
    print(HEADER)
    for ratio, rule, g, hz in configs:
        print(row(ratio, rule, g, hz, **kw), flush=True)


if __name__ == "__main__":
    main()
