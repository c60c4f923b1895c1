"""Why the rule helps the platoon's leader so little: the rule's terms, rider by rider.

Runs the wheel-holding platoon of ``examples/platoon_wheel.py`` (same model, nominal and
barrier) and records, at every step and for every rider ``i``, the two halves of its rule
``b_i(u_i) + sum_j r_ij a_ji(u_i) <= 0`` at the *nominal* input:

- ``b_i``: the rider's own ``phi2`` part (its cost of deviating from its own goal);
- the benefit term ``sum_j r_ij a_ji``, split into its state part ``sum_j r_ij L_fi L_fj V_j``
  and its input slope ``sum_j r_ij L_gi L_fj V_j`` [per W/kg];

and how often the rule changes the input, how often it is infeasible within the power limits
(its least value over ``U`` is positive) and how often the barrier relaxed it.  Prints one row
per rider (medians over the run; rider 0 is the leader at the back, 3 the front rider)::

    python examples/platoon_rule_terms.py --ratio 1e3            # 1000 m course
    python examples/platoon_rule_terms.py --ratio 1e3 --quick    # 300 m
    python examples/platoon_rule_terms.py --ratio 1 10 100 1e3 1e6 --out DIR  # and the front rider, ratio by ratio
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib

import numpy as np
import torch

from netalt.edges import scatter_nodes
from netalt.recorders import Recorder

_spec = importlib.util.spec_from_file_location("platoon_wheel", pathlib.Path(__file__).with_name("platoon_wheel.py"))
platoon_wheel = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(platoon_wheel)


class PowerBoxRecorder(Recorder):
    """Base of the platoon's rule recorders: keeps each rider's power box ``[lower, upper]``
    [W/kg] and splits the benefit term ``sum_j r_ij a_ji`` into its input slope and state part."""

    def start(self, run):
        lim = run.filt.bounds  # the box [lower, upper] of power limits [W/kg], per rider
        self.lower = torch.as_tensor(lim.lower, dtype=torch.float64).reshape(-1).expand(run.n)
        self.upper = torch.as_tensor(lim.upper, dtype=torch.float64).reshape(-1).expand(run.n)

    @staticmethod
    def benefit(s):
        """``(slope, state, both)``: the benefit's input slope and state part per rider ``(B, n)``,
        and the per-edge ``[r L_gi L_fj V_j, r L_fi L_fj V_j]`` ``(B, E, 2)`` they sum."""
        t, rows = s.out.terms, s.out.rows
        B, n = t.V.shape
        both = torch.cat([t.cross_g * rows.r.unsqueeze(-1), (rows.r * t.cross_f).unsqueeze(-1)], -1)
        agg = scatter_nodes(both, t.edges.src_flat, B, n)
        return agg[..., 0], agg[..., 1], both


class RuleTerms(PowerBoxRecorder):
    """Per rider ``(B, n)``: ``V``; ``own`` = ``b_i(u_nom)``; ``ben_state``, ``ben_slope`` (the
    benefit term's state part and input slope); ``least`` = the rule's least value over the box
    ``[lower, upper]``; ``changed``: the applied input differs from the nominal one."""

    fields = ("V", "own", "ben_state", "ben_slope", "least", "changed")

    def step(self, k, s):
        out, t, rows = s.out, s.out.terms, s.out.rows
        B, n = t.V.shape
        slope, state, _ = self.benefit(s)
        un = out.u_nom[..., 0]
        own = rows.value(out.u_nom) - state - slope * un
        # least value of h u^2 + p u + s on [lower, upper] (scalar input): ends and the vertex
        h, p, c = rows.H[..., 0, 0], rows.p[..., 0], rows.s
        vert = torch.where(h > 0, -p / (2 * h).clamp(min=1e-300), self.lower.expand(B, n))
        cand = torch.stack([self.lower.expand(B, n), self.upper.expand(B, n),
                            torch.minimum(torch.maximum(vert, self.lower), self.upper)], -1)
        least = (h.unsqueeze(-1) * cand**2 + p.unsqueeze(-1) * cand + c.unsqueeze(-1)).amin(-1)
        changed = (out.u - out.u_nom).abs()[..., 0] > 1e-9
        return dict(V=t.V, own=own, ben_state=state, ben_slope=slope, least=least, changed=changed)


def rule_terms(ratio: float, *, finish: float = 1000.0, steps: int = 1100, **run_kw) -> dict:
    """Run the platoon at ``w_L/w_h = ratio`` with the rule (``run_kw`` as
    :func:`platoon_wheel.run_one`); per-rider medians and fractions up to the leader's finish."""
    res = platoon_wheel.run_one(ratio, rule=True, finish=finish, steps=steps, recorders=[RuleTerms()], **run_kw)
    tr = res["_trajectory"]
    x = tr.x[:, 0]
    k = np.nonzero(x[:, 0, 0] >= finish)[0]
    k = int(k[0]) if k.size else len(tr.t) - 1
    st = {name: np.asarray(tr.steps[name])[:k, 0] for name in RuleTerms.fields + ("u", "u_nom", "rule_relaxed")}
    med = {name: np.median(st[name], 0) for name in ("V", "own", "ben_state", "ben_slope")}
    return {
        "ratio": ratio, "leader_arrival_s": res["leader_arrival_s"], **med,
        "changed": st["changed"].mean(0), "infeasible": (st["least"] > 0).mean(0),
        "relaxed": st["rule_relaxed"].mean(0), "u": st["u"][..., 0].mean(0), "u_nom": st["u_nom"][..., 0].mean(0),
        "v": x[: k + 1, :, 1].mean(0), "run": res,
    }


def excess(slope: float, v: float, *, dt: float = 0.1, sigma: float = 1.0, v0: float = 1.0) -> float:
    """The speed above its own target [m/s] at which a rider whose rule is infeasible rides
    steadily: ``|slope| sqrt(v^2 + v0^2) / (1/dt + sigma1 + sigma2)`` (``sigma = sigma1 + sigma2``;
    docs/platoon.md, "Why the gain is small at w = 1e3")."""
    return abs(float(slope)) * float(np.sqrt(v * v + v0 * v0)) / (1.0 / dt + sigma)


def table(res: dict) -> str:
    """The per-rider table of :func:`rule_terms` as markdown."""
    lines = [f"w_L/w_h = {res['ratio']:g}: leader arrival {res['leader_arrival_s']:.2f} s",
             "| rider | V | b_i(u_nom) | benefit state part | benefit slope [1/(W/kg)] | input changed | rule infeasible in U | "
             "relaxed for barrier | mean u [W/kg] | mean u_nom | mean v [m/s] | off own target sqrt(2V) [m/s] | "
             "predicted excess [m/s] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i in range(len(res["V"])):
        name = "leader" if i == 0 else f"helper {i}"
        pred = "-" if i == 0 else f"{excess(res['ben_slope'][i], res['v'][i]):.3f}"
        lines.append(f"| {name} | {res['V'][i]:.3g} | {res['own'][i]:.3g} | {res['ben_state'][i]:.3g} | {res['ben_slope'][i]:.3g} | "
                     f"{res['changed'][i]:.2f} | {res['infeasible'][i]:.2f} | {res['relaxed'][i]:.2f} | {res['u'][i]:.2f} | "
                     f"{res['u_nom'][i]:.2f} | {res['v'][i]:.2f} | {np.sqrt(2 * res['V'][i]):.3f} | {pred} |")
    return "\n".join(lines)


def front_rows(results: list) -> str:
    """One row per ratio: the leader's arrival, the front rider's benefit slope, its speed above
    its own target predicted by :func:`excess` and measured (``sqrt(2 V)``, medians)."""
    lines = ["| w_L/w_h | leader arrival [s] | front rider's slope [1/(W/kg)] | predicted excess [m/s] | measured sqrt(2V) [m/s] | "
             "helpers' rules infeasible |", "|---|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['ratio']:g} | {r['leader_arrival_s']:.2f} | {r['ben_slope'][-1]:.3g} | "
                     f"{excess(r['ben_slope'][-1], r['v'][-1]):.4f} | {np.sqrt(2 * r['V'][-1]):.4f} | "
                     f"{', '.join(f'{100 * f:.0f} %' for f in r['infeasible'][1:])} |")
    return "\n".join(lines)


def figure(results: list, base_s: float, path: str) -> None:
    """Left: the front rider's speed above its own target, predicted (:func:`excess`) and measured,
    against ``w_L/w_h``; right: the leader's time gained over the no-rule arrival ``base_s`` [s]."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    w = [r["ratio"] for r in results]
    pred = [excess(r["ben_slope"][-1], r["v"][-1]) for r in results]
    meas = [float(np.sqrt(2 * r["V"][-1])) for r in results]
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.8))
    ax[0].loglog(w, pred, "o-", label="predicted |slope| sqrt(v^2+v0^2) / (1/dt + s1 + s2)")
    ax[0].loglog(w, meas, "x--", ms=9, label="measured sqrt(2 V) (median)")
    ax[0].set(xlabel="w_leader / w_helper", ylabel="front rider above its own target [m/s]")
    ax[0].legend(fontsize=7)
    ax[1].semilogx(w, [100 * (base_s - r["leader_arrival_s"]) / base_s for r in results], "o-")
    ax[1].axhline(5.0, color="0.5", ls=":", label="5 %")
    ax[1].set(xlabel="w_leader / w_helper", ylabel="leader's time gained vs no rule [%]")
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ratio", type=float, nargs="+", default=[1e3], help="w_leader / w_helper (several: a summary row each)")
    ap.add_argument("--quick", action="store_true", help="300 m course")
    ap.add_argument("--out", default=None, help="also write the figure and the table to this folder")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    finish, steps = (300.0, 340) if args.quick else (1000.0, 1100)
    results = []
    for ratio in args.ratio:
        results.append(rule_terms(ratio, finish=finish, steps=steps))
        print(table(results[-1]), flush=True)
    if len(results) > 1:
        print(front_rows(results))
    if args.out:
        import os

        os.makedirs(args.out, exist_ok=True)
        with open(os.path.join(args.out, "platoon_rule_terms.md"), "w") as fh:
            fh.write("\n\n".join([table(r) for r in results] + [front_rows(results)]) + "\n")
        base = platoon_wheel.run_one(1.0, rule=False, finish=finish, steps=steps)["leader_arrival_s"]
        print(f"no-rule baseline: leader arrival {base:.2f} s")
        figure(results, base, os.path.join(args.out, "platoon_rule_terms.png"))


if __name__ == "__main__":
    main()
