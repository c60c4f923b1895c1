"""Three measurements behind statements in docs/experiments.md (the two-agent and rate claims).

1. Does blue reverse under an argmax-productivity controller?  The paper's two-agent agents
   maximise ``P_i = (x_i* - x_i)^T u_i`` under the first-order rule; netalt's filter tracks a
   nominal input instead.  Here each agent solves the LP ``max P_i`` s.t. its rule and
   ``|u| <= 1`` (closed form on the disk) on ``swap2-weighted`` with ``w_red / w_blue`` = 10 and
   1000, and we print blue's smallest ``u_x`` (negative = reversing).
2. Why the two-agent CCLF runs are slow: the min-norm CLF nominal alone (no rule) arrives at
   ``2 ln(d0 / tol) / sigma1`` (``V`` decays as ``exp(-sigma1 t)``, the distance as its square root).
3. ``rate="nominal"``: the rule uses ``u'`` = ``(u_nom - u) / dt``, a rate the agents do not
   realise.  We recompute ``sum_i w_i phi2_i`` with the realised input change, as a backward
   ``(u_k - u_{k-1}) / dt`` and as a forward ``(u_{k+1} - u_k) / dt`` difference, on
   ``swap8-weighted`` and count the steps (with every rule feasible) where it is positive.

    python examples/fidelity_checks.py          # ~1-2 min on 2 cores
"""
from __future__ import annotations

import math

import numpy as np
import torch

from netalt import lie_terms, simulate
from netalt.integrators import INTEGRATORS
from netalt.metrics import compute_metrics
from netalt.monitor import theorem1_scale
from netalt.scenarios import apply_overrides, build, get_builtin


def _argmax_productivity(e: np.ndarray, p: np.ndarray, s: float, r: float = 1.0):
    """``argmax e.u`` s.t. ``p.u + s <= 0``, ``|u| <= r`` (2-D) and True; the least violation
    and False if the rule misses the disk."""
    pn = np.linalg.norm(p)
    en = np.linalg.norm(e)
    best = r * e / en if en > 0 else np.zeros(2)
    if pn == 0 or p @ best + s <= 0:
        return best, pn > 0 or s <= 0
    u0 = -s * p / pn ** 2  # closest point of the line p.u = -s
    if np.linalg.norm(u0) > r:  # the half-space misses the disk: least violation
        return -r * p / pn, False
    tau = np.array([-p[1], p[0]]) / pn
    half = math.sqrt(max(r * r - u0 @ u0, 0.0))
    return u0 + half * tau * (1.0 if e @ tau >= 0 else -1.0), True


def argmax_swap(ratio: float, steps: int = 800) -> tuple[float, float, int]:
    """Blue's smallest ``u_x`` on ``swap2-weighted`` with ``w_red / w_blue = ratio``: over all
    steps, over the steps where its rule was feasible, and the number of infeasible steps."""
    spec = apply_overrides(get_builtin("swap2-weighted"), [f"agents.weights=[1.0, {ratio}]"])
    b = build(spec)
    net, filt = b.filter.net, b.filter
    x = net.check_state(b.x0, "x0")
    goals = net.certificate.goal_output().expand(1, 2, 2)
    u_prev = torch.zeros(1, 2, 2, dtype=torch.float64)
    step = INTEGRATORS[b.integrator]
    min_ux = min_feas = math.inf
    infeasible = 0
    for k in range(steps):
        rows = filt(x, u_prev, k * filt.dt).rows
        u = torch.zeros_like(u_prev)
        for i in range(2):
            e = (goals[0, i] - x[0, i, :2]).numpy()
            ui, ok = _argmax_productivity(e, rows.p[0, i].numpy(), float(rows.s[0, i]))
            u[0, i] = torch.as_tensor(ui)
            if i == 0:
                infeasible += not ok
                min_feas = min(min_feas, float(ui[0])) if ok else min_feas
        min_ux = min(min_ux, float(u[0, 0, 0]))
        x, u_prev = step(net, x, u, filt.dt), u
    return min_ux, min_feas, infeasible


def clf_alone() -> tuple[float, float]:
    """Arrival of the min-norm CLF nominal with no rule on ``swap2``, and ``2 ln(d0/tol) / sigma1``."""
    spec = apply_overrides(get_builtin("swap2"), ["rule.enabled=false", "rule.order=second"])
    spec["nominal"] = {"type": "clf"}
    b = build(spec)
    tr = simulate(b.filter, b.x0, steps=b.spec["steps"], record_edges=False)
    m = compute_metrics(tr, arrive_tol=b.spec["arrive_tol"])
    d0 = m["goal_distance_start"][0]
    return max(m["arrival_time"]), 2 * math.log(d0 / b.spec["arrive_tol"]) / b.spec["certificate"]["sigma1"]


def realised_rate(tol: float = 1e-9) -> dict:
    """``swap8-weighted`` with ``rate=nominal``: team sum with the rule's rate and with the realised one."""
    b = build(apply_overrides(get_builtin("swap8-weighted"), ["rule.rate=nominal"]))
    tr = simulate(b.filter, b.x0, steps=b.spec["steps"], record_edges=False)
    net, s = b.filter.net, tr.steps
    u = torch.as_tensor(s["u"])  # (T, 1, n, m)
    u_prev = torch.cat([torch.zeros_like(u[:1]), u[:-1]])
    u_next = torch.cat([u[1:], u[-1:]])
    w = torch.as_tensor(s["weights"])
    pos_rule = pos_real = pos_fwd = 0
    feasible = s["feasible"].all(-1)[:, 0]
    for k in range(tr.T):
        terms = lie_terms(net, torch.as_tensor(tr.x[k]))
        real = (u[k] - u_prev[k]) / b.filter.dt
        est = torch.as_tensor(s["udot"][k])
        sum_rule = float(s["sum_w_phi2"][k, 0])
        sum_real = sum_rule + float((w[k] * (terms.LgV * (real - est)).sum(-1)).sum())
        fwd = (u_next[k] - u[k]) / b.filter.dt
        sum_fwd = sum_rule + float((w[k] * (terms.LgV * (fwd - est)).sum(-1)).sum())
        scale = float((w[k] * (torch.as_tensor(np.abs(s["phi2"][k])) + (terms.LgV.abs() * real.abs()).sum(-1))).sum()) + 1
        if feasible[k]:
            pos_rule += sum_rule > tol * scale
            pos_real += sum_real > tol * scale
            pos_fwd += sum_fwd > tol * scale
    return {"feasible_steps": int(feasible.sum()), "positive_with_rule_rate": int(pos_rule),
            "positive_with_backward_difference": int(pos_real), "positive_with_forward_difference": int(pos_fwd)}


def main():
    torch.set_num_threads(1)
    for ratio in (10.0, 1000.0):
        lo, lo_feas, nin = argmax_swap(ratio)
        print(f"argmax-P_i LP, swap2-weighted, w_red/w_blue = {ratio:g}: blue's min u_x = {lo:+.3f} "
              f"(on steps where its rule was feasible {lo_feas:+.3f}; {nin} infeasible steps)")
    t_clf, t_formula = clf_alone()
    print(f"min-norm CLF nominal alone (swap2, no rule): arrival {t_clf:.2f} s; 2 ln(d0/tol)/sigma1 = {t_formula:.2f} s")
    print("swap8-weighted, rate=nominal, steps with every rule feasible:", realised_rate())


if __name__ == "__main__":
    main()
