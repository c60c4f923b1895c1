# %% [markdown]
# # Directed graphs beyond Theorem 1
#
# Theorem 1 assumes an undirected graph.  `docs/theory.md` shows that with exact
# out-neighbour accounting the bound `sum_i w_i phi2_i <= sum_i w_i max(lhs_i, 0)` holds on any
# digraph.  Here we check it on chains, trees, cycles, random digraphs of growing reciprocity
# and the drafting platoon, against three variants: an agent that only knows its
# in-neighbours (`accounting="in"`), `accounting="in_out"` and the paper's linear rule.
# The code lives in `examples/directed_study.py`; this runs its quick version.

# %%
import os
import sys

sys.path.insert(0, os.path.abspath("examples") if os.path.isdir("examples") else os.path.abspath("."))
from directed_study import format_table, headline, plot, run_study  # noqa: E402

rows = run_study(quick=True)
print(format_table(rows))
print(headline(rows))

# %% [markdown]
# `viol_frac`: fraction of (scenario, step) pairs where the excess is above `1e-8 * scale`;
# `viol_frac_feasible`: the same among steps where every rule was feasible without fallback.
# Exact accounting never violates on feasible steps (excess ~ -1e-14 at most).

# %%
import tempfile

from IPython.display import Image, display

# The figure goes to a temporary folder and is shown inline (the notebook writes nothing else).
png = os.path.join(tempfile.mkdtemp(), "directed_notebook.png")
plot(rows, png)
display(Image(filename=png))
