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
# # Eight agents swap places: Hamilton's rule with equal and unequal importance
#
# The paper's Fig. 2 and Fig. 3.  Eight single integrators start on the unit circle and must
# reach the antipodal points; every pair closer than `Delta = 0.5` repels
# (`gamma = 0.1`, the field as printed).  Each agent filters its nominal (min-norm CLF) input
# through Hamilton's rule, the CCLF rule `b_i + sum_{j in N_i^-} r_ij a_ji(u_i) <= 0` with
# `r_ij = w_j / w_i`.
#
# We compare
#
# * **equal weights** (`swap8`): every `w_i = 1`;
# * **unequal weights** (`swap8-weighted`): `w_blue = 1e6`, `w_orange = 1e3`, the others 1;
# * the **no-rule baseline**: the nominal input, clipped to `|u| <= 1`.
#
# The two rule runs share everything but the weights, so we run them as **one batch of two
# scenarios** (`weights` of shape `(B, n)`): one `simulate` call, one batched QP per step.

# %%
# %matplotlib inline
import time

import matplotlib.pyplot as plt
import numpy as np
import torch
from IPython.display import display

from netalt import HamiltonFilter, simulate
from netalt.metrics import compute_metrics
from netalt.plots import agent_colors, plot_phi2, plot_trajectories
from netalt.scenarios import apply_overrides, build, get_builtin

# netalt.plots selects the non-interactive Agg backend when it draws, so every figure
# below is shown explicitly with display(fig).


def show(fig):
    display(fig)
    plt.close(fig)


# %% [markdown]
# ## Build the scenarios
#
# `get_builtin` returns the scenario as a plain dict (the same one `netalt run swap8` uses);
# `apply_overrides` changes fields with the CLI's dotted keys.  With equal weights the swap is
# slow (the last agent arrives after about 16 s, see below), so we run 1700 steps of
# `dt = 0.01` instead of the built-in 1000; the baseline needs only 1000 to show the deadlock.
# Lower `STEPS` to make the notebook faster (with 1000 steps the weighted team still arrives).

# %%
STEPS = 1700
BASELINE_STEPS = 1000

spec_eq = apply_overrides(get_builtin("swap8"), [f"steps={STEPS}"])
spec_w = apply_overrides(get_builtin("swap8-weighted"), [f"steps={STEPS}"])
# The built-in swap8 jitters its starts by 1 cm; the rule runs above start from the exact
# circle (built_w.x0), so the baseline does too (agents.jitter=0).
spec_base = apply_overrides(get_builtin("swap8"), [f"steps={BASELINE_STEPS}", "rule.enabled=false", "agents.jitter=0"])

built_w = build(spec_w)
f = built_w.filter
print(built_w.net)
print("rule:", f.rule)
print("bounds:", f.bounds.kind, f.bounds.radius, " nominal:", f.nominal.to_dict(), " dt:", f.dt)

weights = torch.tensor([spec_eq["agents"]["weights"], spec_w["agents"]["weights"]], dtype=torch.float64)
print("weights (B, n):\n", weights.numpy())
labels = ["equal weights", "w_blue=1e6, w_orange=1e3"]

# %% [markdown]
# ## Run: two scenarios in one batch, and the baseline

# %%
batch_filter = HamiltonFilter(built_w.net, weights=weights, dt=f.dt, rule=f.rule, nominal=f.nominal,
                              bounds=f.bounds, solver=f.solver, objective=f.objective, bounds_on=f.bounds_on)
x0 = built_w.x0.expand(2, -1, -1).clone()  # (B=2, n=8, d=2)

t0 = time.perf_counter()
traj = simulate(batch_filter, x0, steps=STEPS, progress=False)
t_rule = time.perf_counter() - t0

built_base = build(spec_base)
t0 = time.perf_counter()
traj_base = simulate(built_base.filter, built_base.x0, steps=BASELINE_STEPS, progress=False)
t_base = time.perf_counter() - t0
print(f"rule runs (B=2, {STEPS} steps): {t_rule:.1f} s;  baseline ({BASELINE_STEPS} steps): {t_base:.1f} s")
print("x:", traj.x.shape, " phi2:", traj.phi2.shape, "(time, scenario, agent)")

metrics = [compute_metrics(traj, scenario=b) for b in range(2)]
metrics_base = compute_metrics(traj_base)

# %% [markdown]
# ## Trajectories
#
# Starts are hollow circles, goals are stars in the agent's colour.  Agent 0 is blue, agent 1
# orange.

# %%
fig, axes = plt.subplots(1, 3, figsize=(15, 5))
for b, ax in enumerate(axes[:2]):
    plot_trajectories(traj.x[:, b], traj.goals[b], ax=ax, title=f"Hamilton's rule, {labels[b]}")
plot_trajectories(traj_base.x[:, 0], traj_base.goals[0], ax=axes[2], title="no rule (baseline)")
axes[0].legend(fontsize=7, loc="lower left")
fig.tight_layout()
show(fig)

# %% [markdown]
# With unequal weights blue drives (almost) straight through and orange bends only a little;
# the unit-weight agents make room.  With equal weights the symmetric team turns into a slow
# roundabout.  Without the rule the repulsion and the nominal inputs cancel near the centre.

# %% [markdown]
# ## Detours and arrival times
#
# `detour` = path length minus the straight distance from the start to where the agent ended
# (2 for an agent that arrived); an agent has arrived once it is within `arrive_tol = 0.05` of
# its goal.

# %%
def fmt(v, spec="{:8.3f}"):
    return "     n/a" if v is None else spec.format(v)


w_row = spec_w["agents"]["weights"]
print(f"{'agent':>5} {'w (weighted)':>12} | {'detour eq':>9} {'arrive eq':>9} | {'detour w':>9} {'arrive w':>9} | {'baseline: dist to goal':>22}")
for i in range(8):
    print(f"{i:>5} {w_row[i]:>12.0e} | {metrics[0]['detour'][i]:9.3f} {fmt(metrics[0]['arrival_time'][i], '{:8.2f}s')} "
          f"| {metrics[1]['detour'][i]:9.3f} {fmt(metrics[1]['arrival_time'][i], '{:8.2f}s')} | {metrics_base['final_distance'][i]:22.3f}")
for b in range(2):
    print(f"{labels[b]}: all arrived = {metrics[b]['all_arrived']}, last arrival "
          f"{max(a for a in metrics[b]['arrival_time'] if a is not None):.2f} s, "
          f"min separation {metrics[b]['min_separation']:.3f}")

detour_w = np.array(metrics[1]["detour"])
assert metrics[1]["all_arrived"]
assert np.argmin(detour_w) == 0                  # blue (w = 1e6) detours least
assert detour_w[1] < detour_w[2:].mean()         # orange (w = 1e3) less than the unit agents

# %% [markdown]
# ## The no-rule baseline deadlocks
#
# Nobody reaches its goal: after a short approach the agents stall around the centre (they
# jitter where the hard-cutoff repulsion switches on and off, but make no progress).

# %%
print("baseline: all arrived =", metrics_base["all_arrived"])
print("baseline final distance to goal:", np.round(metrics_base["final_distance"], 3))
dist_base = np.linalg.norm(traj_base.x[:, 0] - traj_base.goals[0][None], axis=-1)
fig, ax = plt.subplots(figsize=(7, 3))
for i, c in enumerate(agent_colors(8)):
    ax.plot(traj_base.t, dist_base[:, i], color=c, lw=1.2)
ax.set_xlabel("t [s]")
ax.set_ylabel("distance to goal")
ax.set_title(f"baseline: no agent gets closer than {dist_base.min():.2f} to its goal")
ax.grid(alpha=0.3)
fig.tight_layout()
show(fig)
assert not metrics_base["all_arrived"]
assert min(metrics_base["final_distance"]) > 0.5

# %% [markdown]
# ## `phi2`: per agent and the weighted sum (Fig. 3)
#
# Top: `phi2_i`; a positive value means agent `i` is moving away from its own goal faster than
# its CCLF allows, i.e. it acts altruistically.  Bottom: `sum_i w_i phi2_i`, which Theorem 1
# says stays `<= 0` whenever every agent obeys its rule.  The axes are symmetric-log so that the
# `1e6`-weighted and the unit terms both show.

# %%
for b in range(2):
    fig = plot_phi2(traj.t[:-1], traj.phi2[:, b], traj.sum_w_phi2[:, b], title=labels[b])
    show(fig)

# %% [markdown]
# ## Theorem 1, checked step by step
#
# With exact accounting `sum_i w_i phi2_i` equals `sum_i w_i rule_lhs_i` (the rule rows add
# up to it), so Theorem 1's content is that every rule holds.  The monitor records on every
# step the team sum, the team bound `max(0, sum_i w_i m_i)` (`m_i` the least value agent i's
# rule can take within its input bounds), the number of infeasible rules, and the rule
# residual of every agent reported feasible (`residual_alarm` must stay 0: the non-trivial
# check).  The old check, `consistency_checked` / `consistency_violation`, compares the sum with
# the weighted positive residuals: an identity, it tests the bookkeeping.  On steps where some
# agent's rule was infeasible (erratum 2 in docs/theory.md) the theorem promises nothing, and
# the paper's filter can exceed the team bound; `RuleOptions(team="global")` cannot.

# %%
for b in range(2):
    checked = traj.consistency_checked[:, b]
    viol = traj.consistency_violation[:, b]
    s = traj.sum_w_phi2[:, b]
    print(f"{labels[b]}:")
    print(f"  consistency check: {int(checked.sum())} / {traj.T} steps, violations {int(viol.sum())}")
    print(f"  max sum_w_phi2 on checked steps {s[checked].max():.3e} "
          f"(relative to sum_i w_i: {s[checked].max() / weights[b].sum().item():.1e}); on all steps {s.max():.3e}")
    print(f"  steps with some infeasible rule: {int((~traj.feasible[:, b]).any(-1).sum())}, "
          f"team bound met on {int(traj.bound_holds[:, b].sum())} / {traj.T}, "
          f"residual alarms {int(traj.residual_alarm[:, b].sum())}")
    assert int(viol.sum()) == 0 and not traj.residual_alarm[:, b].any()

# %% [markdown]
# The maximum over checked steps is round-off: `sum_i w_i phi2_i <= 0` is a cancellation of
# terms weighted by up to `w_blue = 1e6`, and the solver meets each rule to about `1e-10`.  Where the sum is positive on
# *unchecked* steps, some agent's rule ball was empty and the filter applied the input that
# violates it least.

# %%
fig, axes = plt.subplots(1, 2, figsize=(12, 3.2), sharey=False)
for b, ax in enumerate(axes):
    s = traj.sum_w_phi2[:, b]
    checked = traj.consistency_checked[:, b]
    t = traj.t[:-1]
    ax.plot(t, np.where(checked, s, np.nan), ".", ms=2, color="k", label="checked")
    ax.plot(t, np.where(checked, np.nan, s), ".", ms=2, color="tab:red", label="not checked (infeasible rule)")
    ax.axhline(0, color="r", lw=0.8, ls="--")
    ax.set_yscale("symlog", linthresh=1e-2)
    ax.set_title(labels[b])
    ax.set_xlabel("t [s]")
    ax.grid(alpha=0.3)
axes[0].set_ylabel(r"$\sum_i w_i \phi^2_i$")
axes[0].legend(fontsize=8, markerscale=4)
fig.tight_layout()
show(fig)

# %% [markdown]
# ## Where the rule holds
#
# On every step where an agent's rule was feasible and solved without fallback, its
# left-hand side at the applied input is `<= 0` (up to the solver tolerance).

# %%
for b in range(2):
    ok = traj.feasible[:, b] & (traj.fallback[:, b] == 0)
    lhs = traj.rule_lhs[:, b]
    print(f"{labels[b]}: rule solved on {ok.mean():.1%} of agent-steps, "
          f"max lhs there {lhs[ok].max():.2e}, rule active on {traj.active[:, b].mean():.1%}")
    assert lhs[ok].max() <= 1e-8
