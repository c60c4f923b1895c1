#!/usr/bin/env bash
# Set up (if needed) and run the main demo: the paper's eight-agent swap with w_blue = 1e6,
# w_orange = 1e3, with and without the rule. Outputs in runs/swap8-weighted/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MPLBACKEND=Agg
.venv/bin/netalt run swap8-weighted --out runs/swap8-weighted --baseline --animate --rerun runs/swap8-weighted/run.rrd "$@"
echo "figures: runs/swap8-weighted/{trajectories,graph,phi2,comparison}.png, animation.gif (docs/figures.md); Rerun: .venv/bin/rerun runs/swap8-weighted/run.rrd"
