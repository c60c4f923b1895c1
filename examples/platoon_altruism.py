# %% [markdown]
# # Does Hamilton's rule make the domestiques help their leader?
#
# Four riders in single file (`netalt.Rider`, drafting with `r_max = 0.30`, see docs/platoon.md):
# the leader (rider 0, 3 W/kg) at the back, three domestiques (4.5 W/kg) ahead who want to ride
# at 10.5 m/s. The leader wants the speed it can hold in one wheel's draft at its limit
# (11.16 m/s), and a `WheelGap` barrier keeps it within 1 m of the wheel ahead. The same model and
# nominal controller run with and without the rule; only the weight ratio `w_L/w_h` changes.
#
# A short course here (300 m, about two minutes in all); the full study is
# `python examples/platoon_wheel.py --study` (1000 m, docs/platoon.md). The last section runs the
# headline design of docs/platoon.md ("Pacing, measured") on the same course.

# %%
# %matplotlib inline
import os
import sys

import torch

sys.path.insert(0, os.path.abspath("examples") if os.path.isdir("examples") else os.path.abspath("."))
from platoon_rule_terms import excess, rule_terms, table  # noqa: E402
from platoon_wheel import figure, run_one  # noqa: E402

torch.set_num_threads(1)
kw = dict(finish=300.0, steps=340)
terms = rule_terms(1e3, **kw)  # the w = 1e3 run, with the rule's terms recorded
rows = [run_one(1.0, rule=False, **kw), run_one(1.0, rule=True, **kw), terms["run"], run_one(1e6, rule=True, **kw)]
base = rows[0]["leader_arrival_s"]
for r in rows:
    gain = 100 * (base - r["leader_arrival_s"]) / base
    print(f"w_L/w_h = {r['ratio']:>7g}, rule {'on ' if r['rule'] else 'off'}: leader arrives {r['leader_arrival_s']:.2f} s "
          f"({gain:+.2f} % vs no rule), wheel gap at the finish {r['gap_at_finish_m']:.2f} m")

# %% [markdown]
# Equal weights change nothing, `w = 1e3` very little, `w = 1e6` a few per cent. The figure:
# the leader's speed, the helpers' mean power, the leader's wheel gap (the barrier holds it at
# 1 m or less) and the time the rule gains.

# %%
import tempfile  # noqa: E402

from IPython.display import Image, display  # noqa: E402

png = os.path.join(tempfile.mkdtemp(), "platoon_altruism.png")
figure(rows, png)
display(Image(filename=png))

# %% [markdown]
# ## Why so little at `w = 1e3`: the rule's terms, rider by rider
#
# Each domestique's rule is `b_i(u_i) + sum_j r_ij a_ji(u_i) <= 0`. The table gives, at the
# nominal input, its own part `b_i`, the benefit term's state part `sum_j r_ij L_fi L_fj V_j`
# and its input slope `sum_j r_ij L_gi L_fj V_j`, and how often the rule is infeasible within
# the power limits.

# %%
print(table(terms))

# %% [markdown]
# The state part (tens to a hundred and more) is the wake of a domestique that rides *away*
# from the leader at road speed, counted with the leader's own forward motion left in the
# leader's terms; no input within 0..4.5 W/kg offsets it, so the rules are infeasible and each
# domestique applies the input that violates its rule least. Only the slope moves that input:
# in a steady state it holds the rider at `dt sqrt(v^2 + v0^2) r |L_gi L_f0 V_0|` above its own
# target speed (docs/platoon.md). The pace of a single file is the front rider's, and the
# front rider's slope is the smallest: its wake reaches the leader over 5 m.

# %%
front = terms["ben_slope"][-1]
print(f"front rider: slope {front:.3g} per W/kg -> predicted speed excess {excess(front, terms['v'][-1]):.3f} m/s; "
      f"measured (median) {(2 * terms['V'][-1]) ** 0.5:.3f} m/s above its own 10.5 m/s")

# %% [markdown]
# ## The headline design: pacing, measured
#
# docs/platoon.md's headline changes the *model's goals*, not the rule: the domestiques'
# certificate target is the leader's draft speed (`leader_goal()`, `PACING` in
# `examples/platoon_wheel.py`), the leader's `WheelGap` barrier holds it within 0.5 m of the wheel
# ahead, and the rule uses the receiver's accounting of the drift-only cross terms
# (`HEADLINE_RULE = {"cross_drift": "receiver"}`). `headline()` runs the paper's scenario without
# the rule as the baseline (domestiques at 10.5 m/s, 1 m barrier), then this design at
# `w_L/w_h` = 1 and 1e3, each with and without the rule; same model and nominal throughout.
#
# Course: the same 300 m (`kw` above: `finish=300`, `steps=340`), five runs, to keep the
# notebook's CI run short. The full 1000 m numbers, all five ratios, come from
# `python examples/platoon_wheel.py --headline --out DIR` (docs/platoon.md, "Pacing, measured").
#
# Plainly: the rule's own contribution is small. Nearly all the leader's gain over the baseline
# comes from the domestiques' goal (the design without the rule); the rule adds little on top.
# The cell below prints that split from these runs and checks it.

# %%
from platoon_wheel import headline  # noqa: E402

hbase, hrows = headline(None, ratios=(1.0, 1e3), **kw)  # prints the table; out=None writes nothing
tb = hbase["leader_arrival_s"]
for off, on in zip(hrows[0::2], hrows[1::2]):
    goal_gain = tb - off["leader_arrival_s"]  # the domestiques' goal, no rule
    rule_gain = off["leader_arrival_s"] - on["leader_arrival_s"]  # the rule, same design
    print(f"w_L/w_h = {on['ratio']:g}: {tb - on['leader_arrival_s']:.3f} s gained over the baseline = "
          f"{goal_gain:.3f} s from the domestiques' goal + {rule_gain:.3f} s from the rule")
    assert goal_gain > 0 and abs(rule_gain) < 0.1 * goal_gain, "the split stated above no longer holds"

# %% [markdown]
# The figure: the leader's speed (the line that oscillates about 10.5 m/s is the baseline), the
# helpers' mean power, the leader's wheel gap (the barrier: at most 0.5 m in the design) and, on
# the right, the time the rule gains against the *same design without the rule*, the rule's own
# contribution: mind that panel's axis, which autoscales to the small gains printed above.

# %%
png = os.path.join(tempfile.mkdtemp(), "platoon_headline.png")
figure([hbase] + hrows, png)
display(Image(filename=png))
