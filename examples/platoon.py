# %% [markdown]
# # Bicycle platoon: drafting on a directed, state-dependent graph
#
# Riders (`netalt.Rider`, state = position [m], speed [m/s], input = power per mass [W/kg])
# gain from the rider(s) ahead through `netalt.Drafting` (drag saved in the wake), never
# from those behind.  The leader (index 0, 3 W/kg, wants 14 m/s) starts at the back behind three
# domestiques (4.5 W/kg, want 10.5 m/s).  Does Hamilton's rule make them shelter it?
# The code lives in `examples/platoon_study.py`; this notebook runs its quick version.

# %%
import os
import sys

sys.path.insert(0, os.path.abspath("examples") if os.path.isdir("examples") else os.path.abspath("."))
from platoon_study import format_table, plot, run_study  # noqa: E402

rows = run_study(quick=True)
print(format_table(rows))

# %% [markdown]
# Columns: leader arrival time at the finish (300 m here), its gain over the no-rule baseline and
# over equal weights, the helpers' mean power and how often they are at their 4.5 W/kg limit,
# and the leader's final gap to the group.  With `w_L/w_h = 1e3` the helpers push harder, but
# the leader is dropped: the rule sees only the *instantaneous* benefit of a helper pedalling
# (the wake moves faster) and not the gap that opens afterwards.

# %%
import tempfile

from IPython.display import Image, display

# The figure goes to a temporary folder and is shown inline (the notebook writes nothing else).
png = os.path.join(tempfile.mkdtemp(), "platoon_notebook.png")
plot(rows, png)
display(Image(filename=png))
