# ---
# jupyter:
#   jupytext:
#     formats: py:percent,ipynb
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Two agents swap places (the paper's Fig. 1)
#
# Two single integrators swap along a line, `(-1, 0) -> (1, 0)` and `(1, o) -> (-1, o)` with a
# small lateral offset `o`, under the printed repulsion (`gamma = 0.1`, `Delta = 0.5`), a
# saturated go-to-goal nominal input and `|u| <= 1`.  The built-ins:
#
# | scenario | offset | weights (blue, red) |
# | --- | --- | --- |
# | `swap2` (Fig. 1a) | 0.02 | 1, 1 |
# | `swap2-weighted` (Fig. 1b) | 0.02 | 1, 10 |
# | `swap2-offset` (Fig. 1c) | 0.2 | 1, 10 |
#
# They use Section II's **first-order rule** (`RuleOptions(order="first")`,
# `L_g V_i u_i + sum_j r_ij a_ji(u_i) <= 0`), as the paper's two-agent figures do.  We compare
# it with the **CCLF rule** (`order="second"`, the default of `RuleOptions`), and look at the
# **perfectly collinear** swap (offset 0), which no rule can resolve (docs/theory.md erratum 5).
#
# All scenarios share the network, so each rule variant runs as one batch over the scenarios:
# per-scenario goals `(B, n, p)`, initial states `(B, n, d)` and weights `(B, n)`.

# %%
# %matplotlib inline
import dataclasses
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from netalt import HamiltonFilter, Network, QuadraticGoal, simulate
from netalt.metrics import compute_metrics
from netalt.plots import plot_trajectories
from netalt.scenarios import apply_overrides, build, get_builtin


def show(fig):  # netalt.plots switches to the Agg backend: display figures explicitly
    display(fig)
    plt.close(fig)


# %% [markdown]
# ## The scenarios
#
# The three built-ins plus two equal-weight variants of `swap2`: offset exactly 0 and a tiny
# offset `1e-3`.  Everyone arrives within about 3 s, so 500 steps of `dt = 0.01` are enough
# (the built-ins run 800).

# %%
STEPS = 500


def with_offset(spec, offset, name):
    return apply_overrides(spec, [f"name={name}", f"agents.initial=[[-1, 0], [1, {offset}]]",
                                  f"agents.goals=[[1, 0], [-1, {offset}]]"])


specs = [apply_overrides(get_builtin(name), [f"steps={STEPS}"]) for name in ("swap2", "swap2-weighted", "swap2-offset")]
specs += [with_offset(specs[0], 0.0, "collinear (offset 0)"), with_offset(specs[0], 1e-3, "offset 1e-3")]
names = [s["name"] for s in specs]
for s in specs:
    print(f"{s['name']:>22}: start {s['agents']['initial']}, weights {s['agents']['weights']}, rule {s.get('rule')}")


# %% [markdown]
# ## One batched run per rule variant
#
# `build` validates each spec and makes its network and filter; we keep the shared parts
# (agents, couplings, nominal, bounds) and stack what differs per scenario.

# %%
def run_batch(specs, **rule_changes):
    built = [build(s) for s in specs]
    b0 = built[0]
    cert = b0.net.certificate
    goals = torch.stack([b.net.certificate.goals for b in built])  # (B, n, p)
    net = Network(b0.net.agent_types[0], n=b0.net.n, couplings=b0.net.couplings,
                  certificate=QuadraticGoal(goals, sigma1=cert.sigma1, sigma2=cert.sigma2))
    weights = torch.tensor([s["agents"]["weights"] for s in specs], dtype=torch.float64)  # (B, n)
    f = b0.filter
    filt = HamiltonFilter(net, weights=weights, dt=f.dt, rule=dataclasses.replace(f.rule, **rule_changes),
                          nominal=f.nominal, bounds=f.bounds, solver=f.solver, objective=f.objective,
                          bounds_on=f.bounds_on)
    x0 = torch.cat([b.x0 for b in built])  # (B, n, d)
    t0 = time.perf_counter()
    traj = simulate(filt, x0, steps=STEPS, integrator=b0.integrator, progress=False)
    print(f"{filt.rule}: {time.perf_counter() - t0:.1f} s for B={len(specs)} x {STEPS} steps")
    return traj


runs = {
    "first-order rule": run_batch(specs, order="first"),
    "CCLF rule": run_batch(specs, order="second"),
    "no rule": run_batch(specs, enabled=False),
}
metrics = {k: [compute_metrics(tr, scenario=b) for b in range(len(specs))] for k, tr in runs.items()}

# %% [markdown]
# ## Trajectories
#
# Rows: rule variants; columns: scenarios.  Blue is agent 0, red agent 1; the y-axis is
# stretched (the whole story happens within `|y| < 0.3`).

# %%
colors = specs[0]["colors"]
fig, axes = plt.subplots(len(runs), len(specs), figsize=(3.4 * len(specs), 2.6 * len(runs)), sharex=True, sharey=True)
for r, (label, tr) in enumerate(runs.items()):
    for b, ax in enumerate(axes[r]):
        plot_trajectories(tr.x[:, b], tr.goals[b], colors=colors, ax=ax)
        ax.set_aspect("auto")
        ax.set_title(f"{names[b]}\n{label}", fontsize=9)
        ax.set_xlabel("")
        ax.set_ylabel("")
axes[0, 0].set_ylim(-0.3, 0.45)
fig.tight_layout()
show(fig)


# %% [markdown]
# ## Detours, arrival times, separation
#
# `detour` = path length minus the straight distance from the start to where the agent ended.

# %%
def fmt_arrival(a):
    return "   never" if a is None else f"{a:7.2f}s"


print(f"{'scenario':>22} {'rule':>17} | {'detour blue':>11} {'detour red':>10} | {'arrive blue':>11} {'arrive red':>10} | {'min sep':>7} {'infeasible steps':>16}")
for b, name in enumerate(names):
    for label in runs:
        m = metrics[label][b]
        print(f"{name:>22} {label:>17} | {m['detour'][0]:11.3f} {m['detour'][1]:10.3f} | "
              f"{fmt_arrival(m['arrival_time'][0]):>11} {fmt_arrival(m['arrival_time'][1]):>10} | "
              f"{m['min_separation']:7.3f} {m['infeasible_steps']:16d}")
    print()

# %% [markdown]
# * **Equal weights** (`swap2`): both rules give a symmetric pass, each agent detouring the same.
# * **`w_blue = 1 < w_red = 10`**: with the first-order rule blue yields, detouring about 2.6x
#   as much as red (Fig. 1b); with the CCLF rule the asymmetry is much weaker.
# * **Offset 0.2**: the agents barely interact; little detour either way.
# * The CCLF rule reaches the goals sooner.  It is a condition on each agent's own
#   convergence too (`phi2_i = b_i <= 0` for an agent without neighbours asks for
#   `V'' + 2 V' + V <= 0`, faster than the saturated go-to-goal input near the goal), so it is
#   active mostly when the agents are *apart*.  Its rule ball is empty on some steps of the
#   head-on approach (docs/theory.md erratum 2): the filter then applies the input violating it least,
#   counted as infeasible steps.
# * Without a rule the weights play no part: `swap2-weighted` is then the symmetric `swap2`.

# %%
first, cclf = metrics["first-order rule"], metrics["CCLF rule"]
assert first[1]["detour"][0] > 2 * first[1]["detour"][1]          # blue yields to red
assert all(first[b]["all_arrived"] and cclf[b]["all_arrived"] for b in (0, 1, 2, 4))

# %% [markdown]
# ## The collinear swap cannot be resolved by the rule (docs/theory.md erratum 5)
#
# With offset exactly 0 every vector in the problem (the goals' directions, the repulsion, the
# rule's normal `p`, the nominal input) lies on the x-axis, so the filtered input does too:
# the agents stay on the line, meet, and stop where the repulsion balances the nominal pull.
# The rule only scales and shifts inputs along the line, so it cannot break the symmetry;
# any lateral perturbation does.  With an offset of `1e-3` the repulsion has a small lateral
# component that grows as the agents approach, and the pair slides past each other, with or
# without the rule.

# %%
b_col, b_tiny = names.index("collinear (offset 0)"), names.index("offset 1e-3")
for label, tr in runs.items():
    m_col, m_tiny = metrics[label][b_col], metrics[label][b_tiny]
    y_max = np.abs(tr.x[:, b_col, :, 1]).max()
    print(f"{label:>17}: offset 0: max |y| = {y_max:.1e}, final distance to goal {np.round(m_col['final_distance'], 3)}, "
          f"deadlocked {m_col['deadlocked']};  offset 1e-3: all arrived {m_tiny['all_arrived']}")
    assert y_max == 0.0 and not m_col["all_arrived"]
    assert m_tiny["all_arrived"]

fig, axes = plt.subplots(1, 2, figsize=(11, 3))
for ax, b in zip(axes, (b_col, b_tiny)):
    for label, style in zip(runs, ("-", "--", ":")):
        tr = runs[label]
        gap = np.linalg.norm(tr.x[:, b, 0] - tr.x[:, b, 1], axis=-1)
        ax.plot(tr.t, gap, style, lw=1.5, label=label)
    ax.set_title(names[b])
    ax.set_xlabel("t [s]")
    ax.set_ylabel("distance between the agents")
    ax.grid(alpha=0.3)
axes[0].legend()
fig.tight_layout()
show(fig)

# %% [markdown]
# On the collinear line the distance settles at a constant: the agents are stuck
# face to face (a deadlock).  With the tiny offset it dips to its minimum at the pass and
# grows back to 2 as they reach the other side.

# %% [markdown]
# ## The rules hold where they are feasible
#
# `rule_lhs` is the rule's left-hand side at the applied input (`<= 0`: the rule holds).

# %%
for label in ("first-order rule", "CCLF rule"):
    tr = runs[label]
    ok = tr.feasible & (tr.fallback == 0)
    print(f"{label:>17}: feasible on {ok.mean():.1%} of agent-steps, max lhs there {tr.rule_lhs[ok].max():.2e}")
    assert tr.rule_lhs[ok].max() <= 1e-8
