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
# # The team rule and its variants on the weighted eight-agent swap
#
# A short version of `examples/team_study.py` (docs/experiments.md has the full table, with the
# random scenes, the directed formations, the platoon and unicycles): the first 400 of the 1000
# steps of `swap8-weighted` (the paper's Fig. 2b), the part with the crossing, under
#
# * `paper`: the paper's filter, each agent alone;
# * `team`: the team rule (`RuleOptions(team="global")`): one budget for the whole team;
# * `team (connected)`: one budget per connected component of the interaction graph;
# * `paper, adaptive sigma2` / `team, adaptive sigma2`: `RuleOptions(sigma2_range=(0.1, 10))`, each
#   agent's `sigma2` moved, on the steps where its rule is infeasible, to the nearest value that
#   makes it feasible (`phi2` is affine in `sigma2` with slope `phi1`).
#
# Columns as in docs/experiments.md: the fraction of steps with `sum_i w_i phi2_i > 0`, its
# maximum, the steps where the team bound `max(0, sum_i w_i m_i)` holds, the steps with an
# infeasible rule and with an infeasible team budget, arrivals and blue's (the important agent's)
# arrival time and detour, and the wall-clock cost per step (shared machine: compare within one run).

# %%
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.getcwd())  # the notebook runs in examples/
from team_study import VARIANTS, format_table, spec_run, summarise  # noqa: E402

torch.set_num_threads(1)
names = ["paper", "team", "team (connected)", "paper, adaptive sigma2", "team, adaptive sigma2"]
rows, runs = [], {}
for name in names:
    t0 = time.perf_counter()
    tr, tol = spec_run("swap8-weighted", VARIANTS[name], steps=400)
    runs[name] = tr
    rows.append({"case": "swap8-weighted, 400 steps", "variant": name, **summarise(tr, tol, time.perf_counter() - t0)})
print(format_table(rows))

# %% [markdown]
# The team rule meets the bound on every step; the paper's filter misses it on some.  In these
# 400 steps the agents with a deficit are in the crossing, with neighbours, so the neighbourhood
# variant does as well as the global one; over the whole run it does not (the deficits near the
# goals are isolated agents: docs/experiments.md).

# %%
for name in names:
    holds = runs[name].steps["bound_holds"]
    print(f"{name:24s} bound holds on {int(holds.sum())} / {holds.size} steps")
assert runs["team"].steps["bound_holds"].all() and runs["team, adaptive sigma2"].steps["bound_holds"].all()

# %% [markdown]
# ## What adaptive `sigma2` did
#
# The monitor records each agent's `sigma2` on every step (field `sigma2`).  Most of the
# changed values sit at an end of the range: there no `sigma2` in `[0.1, 10]` makes the rule
# feasible (the agent's input is saturated and its deficit is not one a gain can forgive), and
# the end with the smaller deficit is used.

# %%
sig = runs["paper, adaptive sigma2"].steps["sigma2"][:, 0]  # (T, n)
moved = sig != 1.0
at_end = moved & ((sig == 0.1) | (sig == 10.0))
print(f"agent-steps with sigma2 != 1: {int(moved.sum())} of {moved.size}; at an end of the range: {int(at_end.sum())}")
print("per agent:", moved.sum(0).tolist())
print("values in between:", np.round(np.sort(sig[moved & ~at_end]), 3)[:20])
