# ---
# jupyter:
#   jupytext:
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # The team rule: a guarantee on the steps where Theorem 1 says nothing
#
# Theorem 1 needs every agent's rule to hold.  On the weighted eight-agent swap (the paper's
# Fig. 2b / Fig. 3) some agent's rule is infeasible within `|u| <= 1` on 177 of 1000 steps, and
# there the paper's filter lets `sum_i w_i phi2_i` rise to thousands.  The team rule
# (`RuleOptions(team="global")`, beyond the paper, docs/rule.md) lets the other agents pay for
# the deficit through one shared budget, so that on every step
#
#     sum_i w_i phi2_i <= max(0, sum_i w_i m_i),     m_i = min_{u in U_i} l_i(u)
#
# the least value any input can guarantee.  Where every rule is feasible it is the paper's
# filter, bit for bit.

# %%
import numpy as np
import torch

from netalt import simulate
from netalt.metrics import compute_metrics
from netalt.plots import plot_phi2
from netalt.scenarios import build, get_builtin

torch.set_num_threads(1)
runs = {}
for team in ("off", "global"):
    spec = get_builtin("swap8-weighted")
    spec["rule"] = {"team": team}
    b = build(spec)
    runs[team] = simulate(b.filter, b.x0, steps=b.spec["steps"], record_edges=False)

# %% [markdown]
# ## What the monitor recorded
#
# `bound_holds` compares `sum_i w_i phi2_i` with the team bound on every step; `deficit_agents`
# counts infeasible rules; `budget_feasible` is False where even the whole team cannot reach
# `sum_i w_i phi2_i <= 0` (then the team rule applies every agent's `argmin l_i`, which meets
# the bound with equality); `residual_alarm` would flag an agent reported feasible whose rule
# does not hold.

# %%
for team, tr in runs.items():
    m = compute_metrics(tr)
    print(f"team={team!r}: sum w phi2 > 0 on {m['positive_sum_steps']} steps (max {m['max_sum_w_phi2']:.3g}), "
          f"bound holds on {m['bound_holds_steps']} / {m['steps']}, some rule infeasible on {m['deficit_steps']}, "
          f"budget infeasible on {m['budget_infeasible_steps']}, residual alarms {m['residual_alarm_steps']}")
assert runs["global"].bound_holds.all() and not runs["off"].bound_holds.all()

# %% [markdown]
# ## The important agent is not disturbed
#
# Blue (`w = 1e6`) takes part in the budget with its weight, so the price it pays is small.
# Its path with the team rule stays within 1 % of its path length of the paper filter's.

# %%
xa, xb = runs["off"].x[:, 0, 0, :2], runs["global"].x[:, 0, 0, :2]
length = np.linalg.norm(np.diff(xa, axis=0), axis=-1).sum()
dev = np.linalg.norm(xa - xb, axis=-1).max()
print(f"blue: path length {length:.3f}, largest distance between the two paths {dev:.2e} ({100 * dev / length:.3f} %)")
assert dev <= 0.01 * length

# %% [markdown]
# ## Fig. 3 with the team bound
#
# Shaded: steps with an infeasible rule.  Dash-dot: the team bound.  Crosses: steps where the
# sum is above the bound (the paper's filter only).

# %%
for team, tr in runs.items():
    plot_phi2(tr, title=f"swap8-weighted, rule.team = {team!r}")
