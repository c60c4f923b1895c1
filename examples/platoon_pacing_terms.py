"""What the rule does to the pacing design's riders: the rule's halves at the applied input.

Runs the pacing design of ``examples/platoon_wheel.py --headline`` (domestiques' own goal the
leader's draft speed, 0.5 m wheel-holding barrier) with and without the rule at one ratio, and
records for every rider ``i`` and step its rule ``b_i(u) + sum_j r_ij a_ji(u) <= 0`` split as in
``examples/platoon_rule_terms.py``: the own part ``b_i`` and the benefit term (state part + input
slope times ``u``; with the receiver's accounting the state part is in the receiver's own part and
the benefit is the slope term), at the nominal and at the *applied* input.  It prints, per rider, how often and
by how much the filter moved the input off its nominal, which half of the rule was positive at the
nominal there, how much of the move each half absorbed, and the leader's wheel gap::

    python examples/platoon_pacing_terms.py --quick --ratio 1e3     # 300 m (docs/platoon.md)
    python examples/platoon_pacing_terms.py --ratio 1e3 --rule cross_drift=source   # the paper's accounting

The rule is the headline's (``platoon_wheel.HEADLINE_RULE``, the receiver's accounting) unless
``--rule KEY=VALUE`` options replace its keys.
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib

import numpy as np
import torch

from netalt.edges import scatter_nodes

_spec = importlib.util.spec_from_file_location("platoon_wheel", pathlib.Path(__file__).with_name("platoon_wheel.py"))
platoon_wheel = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(platoon_wheel)
_spec = importlib.util.spec_from_file_location("platoon_rule_terms",
                                               pathlib.Path(__file__).with_name("platoon_rule_terms.py"))
platoon_rule_terms = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(platoon_rule_terms)


class RuleHalves(platoon_rule_terms.PowerBoxRecorder):
    """Per rider ``(B, n)``: the rule's own part and benefit term at the nominal (``own_nom``,
    ``ben_nom``) and at the applied input (``own_u``, ``ben_u``); ``least`` its least value over
    the power box; the benefit slope ``slope`` [per W/kg] and its part through the leader's
    ``V_0`` (``slope_leader``, the edges into rider 0); ``arg_own`` and ``arg_rule``: the minimisers
    over the box of the own part alone and of the whole rule (the applied input where the rule is
    infeasible), so ``arg_rule - arg_own`` is the move the benefit slope makes."""

    fields = ("own_nom", "ben_nom", "own_u", "ben_u", "least", "slope", "slope_leader", "arg_own", "arg_rule")

    def start(self, run):
        super().start(run)
        # the receiver's accounting moves the benefit's state part into the receiver's own part
        self.receiver = run.filt.rule.cross_drift == "receiver"

    def step(self, k, s):
        out, t, rows = s.out, s.out.terms, s.out.rows
        B, n = t.V.shape
        e = t.edges
        slope, state, both = self.benefit(s)
        if self.receiver:
            state = torch.zeros_like(state)
        to_leader = (e.dst == 0).to(both.dtype).unsqueeze(-1)
        slope_leader = scatter_nodes(both[..., :1] * to_leader, e.src_flat, B, n)[..., 0]
        un, ua = out.u_nom[..., 0], out.u[..., 0]
        ben_nom, ben_u = state + slope * un, state + slope * ua
        h, p, c = rows.H[..., 0, 0], rows.p[..., 0], rows.s
        lo, hi = self.lower.expand(B, n), self.upper.expand(B, n)
        arg_rule, least = _box_min(h, p, c, lo, hi)
        arg_own, _ = _box_min(h, p - slope, c - state, lo, hi)
        return dict(own_nom=rows.value(out.u_nom) - ben_nom, ben_nom=ben_nom, own_u=rows.value(out.u) - ben_u,
                    ben_u=ben_u, least=least, slope=slope, slope_leader=slope_leader, arg_own=arg_own, arg_rule=arg_rule)


def _box_min(h, p, c, lo, hi):
    """Minimiser and least value of ``h u^2 + p u + c`` over ``[lo, hi]`` (scalar input): the ends and the vertex."""
    vert = torch.minimum(torch.maximum(torch.where(h > 0, -p / (2 * h).clamp(min=1e-300), lo), lo), hi)
    cand = torch.stack([lo, hi, vert], -1)
    val = h.unsqueeze(-1) * cand**2 + p.unsqueeze(-1) * cand + c.unsqueeze(-1)
    i = val.argmin(-1, keepdim=True)
    return cand.gather(-1, i)[..., 0], val.gather(-1, i)[..., 0]


#: The Theorem 1 monitor's fields kept per step (netalt.monitor, recorded by every run)
MONITOR = ("sum_w_phi2_positive", "bound_holds", "residual_alarm", "deficit_agents")


def _gap(x: np.ndarray) -> np.ndarray:
    """The leader's wheel gap to the nearest rider ahead, ``x: (T+1, n, 2) -> (T+1,)`` [m]."""
    ahead = np.where(x[:, 1:, 0] > x[:, :1, 0], x[:, 1:, 0] - x[:, :1, 0], np.inf).min(1)
    return ahead - platoon_wheel.BIKE


def measure(ratio: float, *, finish: float, steps: int, rule_opts: dict | None = None) -> dict:
    """The pacing design at ``ratio`` with and without the rule (built with ``rule_opts``, default
    ``platoon_wheel.HEADLINE_RULE``): the two runs' per-step records."""
    mk = dict(platoon_wheel.PACING, helper_speed=platoon_wheel.leader_goal())
    opts = platoon_wheel.HEADLINE_RULE if rule_opts is None else rule_opts
    out = {}
    for rule in (False, True):
        res = platoon_wheel.run_one(ratio, rule=rule, finish=finish, steps=steps, recorders=[RuleHalves()],
                                    rule_opts=opts, **mk)
        tr = res["_trajectory"]
        x = np.asarray(tr.x[:, 0])
        k = int(np.searchsorted(np.asarray(tr.t), res["leader_arrival_s"]))  # steps before the leader's finish
        st = {f: np.asarray(tr.steps[f])[:k, 0] for f in RuleHalves.fields + ("u", "u_nom", "barrier_resolved") + MONITOR}
        st["u"], st["u_nom"] = st["u"][..., 0], st["u_nom"][..., 0]
        out[rule] = dict(res=res, st=st, x=x[: k + 1], t=np.asarray(tr.t)[: k + 1], k=k)
    return out


def report(m: dict, dt: float = 0.1) -> str:
    """Per rider in the rule's run: steps where the input left its nominal, and why."""
    on, off = m[True], m[False]
    st = on["st"]
    n = st["u"].shape[1]
    lines = [f"leader arrival: {off['res']['leader_arrival_s']:.3f} s without the rule, {on['res']['leader_arrival_s']:.3f} s with it; "
             f"helpers {', '.join(f'{a:.2f}' for a in off['res']['helper_arrival_s'])} s -> "
             f"{', '.join(f'{a:.2f}' for a in on['res']['helper_arrival_s'])} s",
             "| rider | steps u > u_nom | steps u < u_nom | sum (u - u_nom) dt [J/kg] | same without rule | "
             "at the raised steps: own part at u_nom (median) | benefit at u_nom | own part at u | benefit at u | "
             "rule infeasible in U | barrier re-solved | raised in t [s] | u - u_nom (median) | own-part minimiser - u_nom | "
             "slope's move (rule minimiser - own-part minimiser) | slope | its part through the leader's V_0 |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for i in range(n):
        d = st["u"][:, i] - st["u_nom"][:, i]
        up, dn = d > 1e-6, d < -1e-6
        d_off = off["st"]["u"][:, i] - off["st"]["u_nom"][:, i]
        med = (lambda a: f"{np.median(a[up, i]):.3g}" if up.any() else "-")
        when = f"{on['t'][np.nonzero(up)[0][0]]:.1f}-{on['t'][np.nonzero(up)[0][-1]]:.1f}" if up.any() else "-"
        lines.append(f"| {'leader' if i == 0 else f'helper {i}'} | {up.sum()} | {dn.sum()} | {d.sum() * dt:.3f} | "
                     f"{d_off.sum() * dt:.3f} | {med(st['own_nom'])} | {med(st['ben_nom'])} | {med(st['own_u'])} | "
                     f"{med(st['ben_u'])} | {(st['least'][up, i] > 0).mean() if up.any() else 0:.2f} | "
                     f"{st['barrier_resolved'][up, i].mean() if up.any() else 0:.2f} | {when} | {med(st['u'] - st['u_nom'])} | "
                     f"{med(st['arg_own'] - st['u_nom'])} | {med(st['arg_rule'] - st['arg_own'])} | {med(st['slope'])} | "
                     f"{med(st['slope_leader'])} |")
    g_on, g_off = _gap(on["x"]), _gap(off["x"])
    lines.append(f"leader's wheel gap [m]: mean {g_off.mean():.3f} without the rule, {g_on.mean():.3f} with it; "
                 f"at the finish {g_off[-1]:.3f} and {g_on[-1]:.3f}; share of steps at >= 0.49 m: "
                 f"{(g_off >= 0.49).mean():.2f} and {(g_on >= 0.49).mean():.2f}")
    red = platoon_wheel.Drafting(platoon_wheel.R_MAX, 3.0, range=10.0).reduction
    for name, run in (("without the rule", off), ("with the rule", on)):
        s_, u_ = run["x"][:, :, 0], run["st"]["u"]
        gaps = s_[:, 1:] - s_[:, :-1] - platoon_wheel.BIKE  # wheel gap of rider i to rider i + 1
        shelter = [float(red(torch.as_tensor(s_[:, j] - s_[:, 0])).mean()) for j in range(1, s_.shape[1])]
        lines.append(f"{name}: mean wheel gaps leader-h1, h1-h2, h2-h3 {', '.join(f'{g:.3f}' for g in gaps.mean(0))} m; "
                     f"leader's shelter from h1, h2, h3 (mean R) {', '.join(f'{r:.4f}' for r in shelter)} (sum {sum(shelter):.4f}); "
                     f"mean power {', '.join(f'{v:.3f}' for v in u_.mean(0))} W/kg")
    hard = st["least"] > 0
    lines.append(f"rule's run, where a rule is infeasible: max |u - rule minimiser over U| = "
                 f"{np.abs(st['u'] - st['arg_rule'])[hard & (st['barrier_resolved'] == 0)].max():.2e} W/kg "
                 f"(the applied input is the minimiser where the barrier did not re-solve)")
    mon = on["st"]
    lines.append(f"Theorem 1 monitor, rule's run ({on['k']} steps to the leader's finish): sum_i w_i phi2_i > 0 on "
                 f"{int(mon['sum_w_phi2_positive'].sum())}, team bound met on {int(mon['bound_holds'].sum())}, "
                 f"residual alarms {int(mon['residual_alarm'].sum())}, infeasible rules per step (mean) "
                 f"{mon['deficit_agents'].mean():.2f}, steps with one or more {int((mon['deficit_agents'] > 0).sum())}")
    lines.append(f"leader's speed [m/s]: mean {off['x'][:, 0, 1].mean():.4f} without, {on['x'][:, 0, 1].mean():.4f} with the rule; "
                 f"leader's mean power {off['st']['u'][:, 0].mean():.4f} and {st['u'][:, 0].mean():.4f} W/kg")
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--ratio", type=float, default=1e3, help="w_leader / w_helper")
    ap.add_argument("--quick", action="store_true", help="300 m course")
    ap.add_argument("--rule", action="append", default=[], metavar="KEY=VALUE",
                    help="replace a key of the headline's rule options, e.g. cross_drift=source (the paper's accounting)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    finish, steps = (300.0, 340) if args.quick else (1000.0, 1100)
    opts = dict(platoon_wheel.HEADLINE_RULE, **dict(platoon_wheel._rule_opt(kv) for kv in args.rule))
    print(report(measure(args.ratio, finish=finish, steps=steps, rule_opts=opts)))


if __name__ == "__main__":
    main()
